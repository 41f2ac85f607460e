"""Drawers, doors and knobs for the LIBERO expert: move a joint until the benchmark's test holds."""

from __future__ import annotations

from baku.experts.libero_planner import Actions, LiberoExpert


def container_joint(ex: LiberoExpert, region: str) -> str | None:
    """The joint that must open before something can go into ``region`` (a drawer's or a door's), if any."""
    joints = ex.scene.joints(region) if ex.scene.is_site(region) else []
    return joints[0] if joints else None
