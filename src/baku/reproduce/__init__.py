"""``baku reproduce SUITE``: the paper's protocol for one suite as a plan of ``baku`` commands.

A plan is a list of steps (data, training at the paper's settings, evaluation under the paper's
rule and the standard one), each the exact ``baku ...`` command it runs, what it writes, whether
that output is already complete (then it is skipped: a re-run resumes) and an estimated time on
this machine from figures measured in the repository (or "unknown" where there is none).

- :mod:`baku.reproduce.plan`: the step and its settings, the completeness checks, the printout;
- :mod:`baku.reproduce.recipes`: the steps of Meta-World, LIBERO and DMC, for each method of Table 1;
- :mod:`baku.reproduce.table`: the methods' reports beside the paper's figures;
- :mod:`baku.reproduce.figures`: this machine, the measured figures, each step's estimate;
- :mod:`baku.reproduce.execute`: the extras a suite needs, the no-GPU gate, running the steps.
"""

from __future__ import annotations

SUITES = ("metaworld", "libero", "dmc")
METHODS = ("baku", "rt1", "mtact")
"""The methods of the paper's Table 1, in its order: each trains from its preset (``SUITE``, ``rt1-SUITE``,
``mtact-SUITE``) on the same data and is evaluated on the same seeds."""
LABELS = {"baku": "BAKU", "rt1": "RT-1", "mtact": "MT-ACT"}
