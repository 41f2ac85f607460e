"""``baku collect --after-success hold``: what the tail after the expert's first success records (real Meta-World)."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("metaworld")

from baku.data.store import EpisodeStore  # noqa: E402
from baku.suites.base import SuiteError  # noqa: E402
from baku.suites.collect import CollectConfig, collect  # noqa: E402

TASK = "plate-slide-side"  # its expert keeps pushing after the plate reaches the goal
TAIL = 6


def _collect(out, after_success: str, demos: int = 1):
    return collect(CollectConfig(tasks=TASK, demos=demos, images=False, out=str(out), tail=TAIL,
                                 after_success=after_success), progress=False)


@pytest.fixture(scope="module")
def both(tmp_path_factory):
    root = tmp_path_factory.mktemp("hold")
    _collect(root / "expert", "expert")
    _collect(root / "hold", "hold")
    return root, EpisodeStore(root / "expert").episode(0), EpisodeStore(root / "hold").episode(0)


def test_hold_records_a_still_hand_after_the_first_success(both):
    root, expert, hold = both
    k = hold.meta["success_step"]
    assert hold.meta["seed"] == expert.meta["seed"] == 0 and k == expert.meta["success_step"] > 0
    assert len(hold.actions) == len(expert.actions) == k + 1 + TAIL
    # Up to and including the success step both are the expert's own rollout from the same seed.
    np.testing.assert_array_equal(hold.actions[:k + 1], expert.actions[:k + 1])
    np.testing.assert_array_equal(hold.proprio[:k + 1], expert.proprio[:k + 1])
    # After it: zero motion with the gripper command of the success step, every step.
    want = np.array([0.0, 0.0, 0.0, expert.actions[k, 3]], np.float32)
    np.testing.assert_array_equal(hold.actions[k + 1:], np.tile(want, (TAIL, 1)))
    # The expert itself moves on (what hold is for). With hold the hand only catches up with its mocap
    # target, which stopped: each step it moves less, and at the end it has nearly stopped.
    assert np.abs(expert.actions[k + 1:, :3]).max() > 0.1
    speed = np.linalg.norm(np.diff(hold.proprio[k + 1:, :3], axis=0), axis=1)
    assert np.all(np.diff(speed) < 0) and speed[-1] < speed[0] / 3 and speed[-1] < 0.003
    expert_speed = np.linalg.norm(np.diff(expert.proprio[k + 1:, :3], axis=0), axis=1)
    assert expert_speed[-1] > 2 * speed[-1]
    assert EpisodeStore(root / "hold").info["after_success"] == "hold"
    assert EpisodeStore(root / "expert").info["after_success"] == "expert"


def test_resuming_with_the_other_tail_action_is_refused(both):
    root, _, _ = both
    with pytest.raises(SuiteError, match=r"after_success: 'hold' there, 'expert' now"):
        _collect(root / "hold", "expert", demos=2)
    assert len(EpisodeStore(root / "hold")) == 1  # nothing was added or lost


def test_a_dataset_from_before_the_setting_counts_as_expert(both):
    root, _, _ = both
    meta_path = root / "expert" / "meta.json"
    meta = json.loads(meta_path.read_text())
    del meta["info"]["after_success"]
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(SuiteError, match=r"after_success: 'expert' there, 'hold' now"):
        _collect(root / "expert", "hold", demos=2)
    _collect(root / "expert", "expert", demos=2)  # the same setting resumes it
    assert len(EpisodeStore(root / "expert")) == 2


def test_bad_after_success_is_refused(tmp_path):
    with pytest.raises(SuiteError, match="--after-success 'stay'"):
        _collect(tmp_path / "x", "stay")
    assert not (tmp_path / "x").exists() and not (tmp_path / "x.partial").exists()


def test_a_suite_without_a_hold_action_is_refused(tmp_path):
    pytest.importorskip("dm_control")
    with pytest.raises(SuiteError, match="no hold action"):
        collect(CollectConfig(suite="dmc", tasks="cheetah_run", demos=1, images=False, out=str(tmp_path / "d"),
                              after_success="hold"), progress=False)
    assert not (tmp_path / "d").exists() and not (tmp_path / "d.partial").exists()
