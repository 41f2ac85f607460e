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


def run_suite(config_suite: str, dataset_suite: str | None) -> str | None:
    """The suite a run's data comes from: the config's, or the dataset's where the config names none (the
    ``custom`` presets such as ``tiny`` take whatever dataset they are given)."""
    return dataset_suite if config_suite in ("custom", "") else config_suite


def is_simulated(name: str | None) -> bool:
    """Whether ``name`` is a suite of this registry (one with a simulator), not data of another source."""
    return name in _MODULES or name in _base._SUITES


__all__ = ["DEMO_SEEDS", "EVAL_SEEDS", "Suite", "SuiteEnv", "SuiteError", "TaskInfo", "demo_seed", "eval_seed",
           "get_suite", "is_simulated", "run_suite"]
