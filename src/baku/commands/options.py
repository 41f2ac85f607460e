"""What every ``baku`` command's options share: help that shows defaults, and one meaning of ``--workers``.

``--workers N`` counts the processes that run simulators and renderers, in every command:
``1`` (the default) runs them in this process, ``N >= 2`` in N worker processes, each with its own
renderer. ``0``, which ``baku eval`` once took for "in this process", is read as ``1`` with a note.
"""

from __future__ import annotations

import argparse
import sys

WORKERS_HELP = ("processes that run the simulators and renderers: 1 = in this process, N >= 2 = N worker "
                "processes, each with its own renderer (0 is read as 1)")


class _DefaultsMixin:
    """Appends ``(default: X)`` to an option's help unless the help already says ``(default ...)``, or
    the default is not a value (None, False for a flag, an empty list or string)."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "%(default)" in text or "(default" in text.lower() or action.default is argparse.SUPPRESS:
            return text
        if action.default is None or action.default is False or action.default == [] or action.default == "":
            return text
        if not action.option_strings and action.nargs not in ("?", "*"):
            return text
        return text + " (default: %(default)s)"


class HelpFormatter(_DefaultsMixin, argparse.HelpFormatter):
    """Wrapped descriptions, defaults shown."""


class RawHelpFormatter(_DefaultsMixin, argparse.RawDescriptionHelpFormatter):
    """Descriptions and epilogs kept as written (examples, tables), defaults shown."""


class Parser(argparse.ArgumentParser):
    """The parser class of every ``baku`` sub-command: defaults shown in help, whichever of argparse's two
    description formatters the command asked for."""

    def __init__(self, *args, formatter_class=HelpFormatter, **kw):
        if formatter_class is argparse.RawDescriptionHelpFormatter:
            formatter_class = RawHelpFormatter
        elif formatter_class is argparse.HelpFormatter:
            formatter_class = HelpFormatter
        super().__init__(*args, formatter_class=formatter_class, **kw)


def add_workers(p, default: int = 1, what: str = "") -> None:
    """``--workers`` with the meaning every command shares (``what``: what the processes do here)."""
    p.add_argument("--workers", type=int, default=default, metavar="N",
                   help=WORKERS_HELP + (f"; {what}" if what else ""))


def processes(n: int, command: str = "") -> int:
    """``--workers N`` as a count of processes (>= 1); 0 is read as 1 with a one-line note."""
    if n < 0:
        from baku.cli import UserError

        raise UserError(f"--workers {n}: give 1 (in this process) or more")
    if n == 0:
        print(f"note: {('baku ' + command + ' ') if command else ''}--workers 0 now reads as --workers 1 "
              "(in this process); --workers counts processes in every baku command", file=sys.stderr)
        return 1
    return n


def eval_workers(n: int, command: str = "eval") -> int:
    """``--workers N`` as ``EvalConfig.workers``, which counts worker processes besides this one (0 = none)."""
    n = processes(n, command)
    return 0 if n == 1 else n


def cli_workers(eval_config_workers: int) -> int:
    """The ``--workers`` value that gives ``EvalConfig.workers`` (0 = in this process) on the command line."""
    return max(1, int(eval_config_workers))
