"""Simulated suites (task lists, instructions, cameras, success rules, environments).

``get_suite("metaworld")`` / ``get_suite("libero")`` / ``get_suite("dmc")`` imports the suite module on first use, so importing
``baku.suites`` never needs a simulator.

Adding a suite: one module that subclasses ``Suite`` / ``SuiteEnv`` (``baku.suites.base``), declares what the rest of
baku asks of a suite (its preset, collection defaults, metric, ablation column) as class attributes and ends with
``register(name, SuiteClass)``; a module of this package is named in ``_MODULES`` so that it loads on first use, a
suite defined elsewhere (a plugin, a test) calls ``register`` itself. Presets, ``baku collect``, ``baku train``,
``baku eval`` and the experiment tables read the registry and name no suite.
"""

from __future__ import annotations

import importlib

from baku.suites.base import (DEMO_SEEDS, EVAL_SEEDS, Suite, SuiteEnv, SuiteError, TaskInfo, demo_seed,
                              eval_seed, register)
from baku.suites import base as _base

_MODULES = {"metaworld": "baku.suites.metaworld", "libero": "baku.suites.libero", "dmc": "baku.suites.dmc"}


def get_suite(name: str) -> Suite:
    """The suite called ``name``; raises SuiteError listing the known suites."""
    if name in _MODULES:
        importlib.import_module(_MODULES[name])
    elif name not in _base._SUITES:
        raise SuiteError(f"unknown suite {name!r}; simulated suites: {', '.join(sorted(suite_names()))}")
    return _base.get_suite(name)


def suite_type(name: str) -> type[Suite]:
    """The class of suite ``name``, for reading what it declares without building it (building LIBERO's suite
    imports LIBERO)."""
    if name in _MODULES:
        importlib.import_module(_MODULES[name])
    factory = _base._SUITES.get(name)
    if isinstance(factory, type):
        return factory
    return type(get_suite(name))


def suite_names() -> list[str]:
    """Every simulated suite: this package's (in ``_MODULES`` order), then those registered from elsewhere."""
    return [*_MODULES, *(n for n in _base._SUITES if n not in _MODULES)]


def unregister(name: str) -> None:
    """Forget a suite registered with ``register`` (a plugin's or a test's); this package's suites stay."""
    if name not in _MODULES:
        _base._SUITES.pop(name, None)


def run_suite(config_suite: str, dataset_suite: str | None) -> str | None:
    """The suite a run's data comes from: the config's, or the dataset's where the config names none (the
    ``custom`` presets such as ``tiny`` take whatever dataset they are given)."""
    return dataset_suite if config_suite in ("custom", "") else config_suite


def is_simulated(name: str | None) -> bool:
    """Whether ``name`` is a suite of this registry (one with a simulator), not data of another source."""
    return name in _MODULES or name in _base._SUITES


__all__ = ["DEMO_SEEDS", "EVAL_SEEDS", "Suite", "SuiteEnv", "SuiteError", "TaskInfo", "demo_seed", "eval_seed",
           "get_suite", "is_simulated", "register", "run_suite", "suite_names", "suite_type", "unregister"]
