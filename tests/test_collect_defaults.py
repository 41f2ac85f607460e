"""``baku collect`` without ``--tail`` / ``--after-success``: the suite's defaults for a new dataset (Meta-World:
25 held-still steps), and a dataset being resumed keeps what it was collected with (real Meta-World, states)."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("metaworld")

from baku.cli import main  # noqa: E402
from baku.data.store import EpisodeStore  # noqa: E402
from baku.suites import get_suite  # noqa: E402
from baku.suites.base import SuiteError  # noqa: E402
from baku.suites.collect import CollectConfig, collect  # noqa: E402

TASK = "plate-slide-side-v3"  # its expert keeps pushing after the plate reaches the goal


def _held(ep, tail: int) -> bool:
    """The last ``tail`` actions are zero motion with the success step's gripper command."""
    k = ep.meta["success_step"]
    want = np.array([0.0, 0.0, 0.0, ep.actions[k, 3]], np.float32)
    return len(ep.actions) == k + 1 + tail and bool(np.all(ep.actions[k + 1:] == want))


def test_a_new_metaworld_dataset_gets_25_held_still_steps_from_the_cli(tmp_path):
    suite = get_suite("metaworld")
    assert (suite.collect_tail, suite.collect_after_success) == (25, "hold")
    out = tmp_path / "d"
    assert main(["collect", "metaworld", "--tasks", TASK, "--demos", "1", "--no-images", "--no-progress",
                 "--out", str(out)]) == 0
    store = EpisodeStore(out)
    assert (store.info["tail"], store.info["after_success"]) == (25, "hold")
    assert _held(store.episode(0), 25)


def test_resuming_an_expert_dataset_with_the_defaults_keeps_its_settings(tmp_path):
    out = tmp_path / "d"
    collect(CollectConfig(tasks=TASK, demos=1, images=False, out=str(out), tail=7, after_success="expert"),
            progress=False)
    collect(CollectConfig(tasks=TASK, demos=2, images=False, out=str(out)), progress=False)  # no clash
    store = EpisodeStore(out)
    assert len(store) == 2 and (store.info["tail"], store.info["after_success"]) == (7, "expert")
    second = store.episode(1)
    k = second.meta["success_step"]
    assert second.meta["seed"] == 1 and len(second.actions) == k + 1 + 7
    assert np.abs(second.actions[k + 1:, :3]).max() > 0.1  # the expert's own tail, not a held hand


def test_a_dataset_from_before_the_settings_were_recorded_resumes_as_it_was(tmp_path):
    out = tmp_path / "d"
    collect(CollectConfig(tasks=TASK, demos=1, images=False, out=str(out), tail=5, after_success="expert"),
            progress=False)
    meta_path = out / "meta.json"
    meta = json.loads(meta_path.read_text())
    del meta["info"]["tail"], meta["info"]["after_success"]
    meta_path.write_text(json.dumps(meta))
    collect(CollectConfig(tasks=TASK, demos=2, images=False, out=str(out)), progress=False)
    second = EpisodeStore(out).episode(1)
    assert len(second.actions) == second.meta["success_step"] + 1 + 5 and not _held(second, 5)


def test_a_partial_dataset_resumes_with_its_own_settings(tmp_path):
    out = tmp_path / "d"
    partial = tmp_path / "d.partial"
    collect(CollectConfig(tasks=TASK, demos=1, images=False, out=str(out), tail=3, after_success="expert"),
            progress=False)
    out.rename(partial)  # as an interrupted first run leaves it
    cfg = CollectConfig(tasks=TASK, demos=2, images=False, out=str(out))
    collect(cfg, progress=False)
    assert (cfg.tail, cfg.after_success) == (3, "expert") and len(EpisodeStore(out)) == 2


def test_a_negative_tail_is_refused_before_anything_is_written(tmp_path):
    with pytest.raises(SuiteError, match="--tail -1"):
        collect(CollectConfig(tasks=TASK, demos=1, images=False, out=str(tmp_path / "x"), tail=-1), progress=False)
    assert not (tmp_path / "x").exists() and not (tmp_path / "x.partial").exists()


def test_dmc_keeps_the_experts_tail():
    pytest.importorskip("dm_control")
    suite = get_suite("dmc")
    assert (suite.collect_tail, suite.collect_after_success) == (5, "expert")
