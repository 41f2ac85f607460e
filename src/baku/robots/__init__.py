"""Robots BAKU deploys on: the adapter interface, a simulated arm, and the record/deploy loop.

numpy only (no torch): a robot computer can run these with just the client package
(``baku-policy-client``, imported as ``baku_client``) beside them.
Robots are named like ``sim`` (built in) or ``package.module:ClassName`` (your own adapter).
"""

from __future__ import annotations

import importlib

from baku.robots.adapter import ACTION_MEANING, PROPRIO_MEANING, RobotAdapter, RobotObservation, RobotSpec

ROBOTS = {"sim": "baku.robots.sim_arm:SimArm"}


def load_object(ref: str):
    """'package.module:Name' -> the object (for user-supplied robots and controllers)."""
    ref = ROBOTS.get(ref, ref)
    mod_name, sep, attr = ref.partition(":")
    if not sep or not mod_name or not attr:
        raise ValueError(f"{ref!r} is not a known robot ({sorted(ROBOTS)}) nor 'package.module:Name'")
    try:
        mod = importlib.import_module(mod_name)
    except ImportError as e:
        raise ValueError(f"cannot import {mod_name!r} for {ref!r}: {e}") from None
    try:
        return getattr(mod, attr)
    except AttributeError:
        raise ValueError(f"{mod_name!r} has no attribute {attr!r}") from None


__all__ = ["ACTION_MEANING", "PROPRIO_MEANING", "ROBOTS", "RobotAdapter", "RobotObservation", "RobotSpec",
           "load_object"]
