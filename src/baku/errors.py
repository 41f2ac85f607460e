"""The errors baku raises for bad input, importable without torch.

Every one derives from :class:`BakuError`: the CLI catches that base once and prints the message as one line
(``baku COMMAND: error: ...``, exit status 2), without a traceback. Most also derive from ``ValueError``, so
library callers that catch that keep working. The others live beside what they check: ``ConfigError``
(``baku.config.schema``), ``DatasetError`` (``baku.data.store``), ``SuiteError`` (``baku.suites.base``),
``MergeError`` (``baku.eval.shard``), ``BudgetError`` (``baku.demo``).
"""


class BakuError(Exception):
    """Base of baku's input errors; the message names the option, file or value and what would work."""


class UserError(BakuError):
    """A command-line input that cannot run (raised by the commands)."""


class CheckpointError(BakuError, ValueError):
    """A path is not a (complete) baku checkpoint or run directory."""
