"""Simulated suites (task lists, instructions, cameras, success rules, environments).

``get_suite("metaworld")`` / ``get_suite("libero")`` / ``get_suite("dmc")`` imports the suite module on first use, so importing
``baku.suites`` never needs a simulator.
"""

from __future__ import annotations

import importlib

from baku.suites.base import (DEMO_SEEDS, EVAL_SEEDS, Suite, SuiteEnv, SuiteError, TaskInfo, demo_seed,
                              eval_seed)
from baku.suites import base as _base

_MODULES = {"metaworld": "baku.suites.metaworld", "libero": "baku.suites.libero", "dmc": "baku.suites.dmc"}


def get_suite(name: str) -> Suite:
    """The suite called ``name``; raises SuiteError listing the known suites."""
    if name in _MODULES:
        importlib.import_module(_MODULES[name])
    elif name not in _base._SUITES:
        raise SuiteError(f"unknown suite {name!r}; simulated suites: {', '.join(sorted(_MODULES))}")
    return _base.get_suite(name)


__all__ = ["DEMO_SEEDS", "EVAL_SEEDS", "Suite", "SuiteEnv", "SuiteError", "TaskInfo", "demo_seed", "eval_seed",
           "get_suite"]
