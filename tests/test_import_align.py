"""LIBERO import alignment on files that encode time, so a one-step shift cannot pass.

A file is written the way LIBERO's scripts/create_dataset.py records it: for step t, ``actions[t]``,
``states[t]`` (the simulator state before the action) and ``obs/*[t]`` = the observation returned by
``env.step(actions[t])`` (after it). Here "the world after k actions" is encoded as the number k:
``actions[t] = t``, ``states[t] = t``, every obs pixel and low-dim value = t + 1. A policy must see the
observation before its action, so in a correctly aligned episode obs == state == action at every step.
"""

from __future__ import annotations

import re

import json

import numpy as np
import pytest

h5py = pytest.importorskip("h5py")

from baku.data import DatasetError, EpisodeStore  # noqa: E402
from baku.data.formats.robomimic_hdf5 import Hdf5Options, import_hdf5  # noqa: E402

NAME = "KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5"


def write_timed(path, lengths=(6, 4), instruction="turn on the stove", size=8, state_dim=5):
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["problem_info"] = json.dumps({"language_instruction": instruction})
        for i, T in enumerate(lengths):
            g = data.create_group(f"demo_{i}")
            t = np.arange(T, dtype=np.float64)
            g["actions"] = np.repeat(t[:, None], 7, axis=1)
            g["states"] = np.repeat(t[:, None], state_dim, axis=1)
            after = t + 1  # obs[t] is after actions[t]
            o = g.create_group("obs")
            frames = np.broadcast_to((10 * after).astype(np.uint8)[:, None, None, None], (T, size, size, 3))
            o["agentview_rgb"] = frames
            o["eye_in_hand_rgb"] = frames + 1
            o["joint_states"] = np.repeat(after[:, None], 7, axis=1)
            o["gripper_states"] = np.repeat(after[:, None], 2, axis=1)
            o["ee_pos"] = np.repeat(after[:, None], 3, axis=1)


def test_default_shift_pairs_each_action_with_the_observation_before_it(tmp_path):
    write_timed(tmp_path / NAME)
    summary = import_hdf5(tmp_path / NAME, tmp_path / "out", Hdf5Options(state=["states"], progress=False))
    assert summary["align"] == "shift"
    s = EpisodeStore(tmp_path / "out")
    assert s.info["import"]["align"] == "shift" and "obs[t-1]" in s.info["alignment"]
    assert list(s.lengths) == [5, 3]  # the first step of each demo is dropped
    for i, T in enumerate((6, 4)):
        ep = s.episode(i)
        a = ep.actions[:, 0]
        np.testing.assert_array_equal(a, np.arange(1, T))  # actions[1:], in order
        np.testing.assert_array_equal(ep.images["agentview"][:, 0, 0, 0], 10 * a)  # the world before the action
        np.testing.assert_array_equal(ep.images["eye_in_hand"][:, 0, 0, 0], 10 * a + 1)
        np.testing.assert_array_equal(ep.proprio, np.repeat(a[:, None], 9, axis=1))  # low-dim obs shifted too
        np.testing.assert_array_equal(ep.state, np.repeat(a[:, None], 5, axis=1))  # states[t] stays with actions[t]


def test_obs_keys_as_state_are_shifted_like_the_images(tmp_path):
    write_timed(tmp_path / NAME)
    import_hdf5(tmp_path / NAME, tmp_path / "out", Hdf5Options(state=["ee_pos", "states"], progress=False))
    ep = EpisodeStore(tmp_path / "out").episode(0)
    np.testing.assert_array_equal(ep.state, np.repeat(ep.actions[:, :1], 8, axis=1))


def test_align_none_keeps_the_stored_pairs(tmp_path):
    write_timed(tmp_path / NAME)
    import_hdf5(tmp_path / NAME, tmp_path / "out", Hdf5Options(align="none", state=["states"], progress=False))
    s = EpisodeStore(tmp_path / "out")
    assert s.info["import"]["align"] == "none" and list(s.lengths) == [6, 4]
    ep = s.episode(0)
    a = ep.actions[:, 0]
    np.testing.assert_array_equal(a, np.arange(6))
    np.testing.assert_array_equal(ep.images["agentview"][:, 0, 0, 0], 10 * (a + 1))  # as stored: after the action
    np.testing.assert_array_equal(ep.state[:, 0], a)


def test_robomimic_defaults_to_none_and_resume_refuses_another_alignment(tmp_path):
    assert Hdf5Options(preset="robomimic").resolved().align == "none"
    write_timed(tmp_path / NAME)
    import_hdf5(tmp_path / NAME, tmp_path / "out", Hdf5Options(progress=False))
    with pytest.raises(DatasetError, match=r"other options \{'align': \('shift', 'none'\)\}"):
        import_hdf5(tmp_path / NAME, tmp_path / "out", Hdf5Options(align="none", progress=False))
    with pytest.raises(DatasetError, match="unknown alignment 'later'"):
        import_hdf5(tmp_path / NAME, tmp_path / "o2", Hdf5Options(align="later"))
    with pytest.raises(DatasetError, match="only for 'baku import libero'"):
        import_hdf5(tmp_path / NAME, tmp_path / "o2", Hdf5Options(preset="robomimic", align="rerender"))


def test_one_step_demo_cannot_be_shifted(tmp_path):
    write_timed(tmp_path / NAME, lengths=(4, 1))
    with pytest.raises(DatasetError, match=r"demo_1: key 'actions' has 1 steps; --align shift"):
        import_hdf5(tmp_path / NAME, tmp_path / "out", Hdf5Options(progress=False))
    assert not (tmp_path / "out.partial").exists()


def test_tasks_info_names_every_task_even_with_one_instruction(tmp_path):
    src = tmp_path / "libero_90"
    src.mkdir()
    # Two LIBERO-90 tasks with the same instruction in different scenes.
    write_timed(src / "KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5")
    write_timed(src / "KITCHEN_SCENE8_turn_on_the_stove_demo.hdf5")
    import_hdf5(src, tmp_path / "out", Hdf5Options(progress=False))
    info = EpisodeStore(tmp_path / "out").info["tasks_info"]
    assert info == {t: {"name": t, "instruction": "turn on the stove"}
                    for t in ("KITCHEN_SCENE3_turn_on_the_stove", "KITCHEN_SCENE8_turn_on_the_stove")}
    other = tmp_path / "libero_10"
    other.mkdir()
    write_timed(other / "LIVING_ROOM_SCENE1_pick_up_the_book_demo.hdf5", instruction="pick up the book")
    import_hdf5(other, tmp_path / "out", Hdf5Options(progress=False))  # appended: merged, not replaced
    info = EpisodeStore(tmp_path / "out").info["tasks_info"]
    assert sorted(info) == ["KITCHEN_SCENE3_turn_on_the_stove", "KITCHEN_SCENE8_turn_on_the_stove",
                            "LIVING_ROOM_SCENE1_pick_up_the_book"]
    assert info["LIVING_ROOM_SCENE1_pick_up_the_book"]["instruction"] == "pick up the book"


class FakeLiberoEnv:
    """Stands in for the LIBERO suite's env: the observation of state s encodes s[0] (the step index)."""

    def __init__(self, task, image_size, render, log):
        self.size, self.log = image_size, log
        log.append(("make_env", task, image_size, render))

    def observe_state(self, state):
        t = float(state[0])
        frame = np.full((self.size, self.size, 3), 10 * t, np.uint8)
        return {"images": {"agentview": frame, "eye_in_hand": frame + 1}, "proprio": np.full(9, t, np.float32)}

    def close(self):
        self.log.append(("close",))


def fake_suite(monkeypatch, log):
    import baku.data.formats.libero_rerender as rr

    class Suite:
        def task(self, name):
            if "SCENE" not in name:
                raise KeyError(f"unknown LIBERO task {name!r}")

        def make_env(self, task, image_size=128, render="benchmark"):
            return FakeLiberoEnv(task, image_size, render, log)

    monkeypatch.setattr(rr, "libero_suite", lambda: Suite())


def test_rerender_pairs_actions_with_the_state_before_them(tmp_path, monkeypatch):
    log: list = []
    fake_suite(monkeypatch, log)
    write_timed(tmp_path / NAME)
    cams = {"agentview_rgb": "front", "eye_in_hand_rgb": "wrist"}
    opts = Hdf5Options(align="rerender", state=["states"], cameras=cams, progress=False)
    import_hdf5(tmp_path / NAME, tmp_path / "out", opts)
    s = EpisodeStore(tmp_path / "out")
    assert s.info["import"]["align"] == "rerender" and s.info["import"]["flip"] == "none"
    assert s.info["import"]["image_size"] == 8 == s.info["image_size"]  # the source frames' size
    assert list(s.lengths) == [6, 4]  # no step dropped
    ep = s.episode(0)
    a = ep.actions[:, 0]
    np.testing.assert_array_equal(a, np.arange(6))
    np.testing.assert_array_equal(ep.images["front"][:, 0, 0, 0], 10 * a)  # rendered from states[t]
    np.testing.assert_array_equal(ep.images["wrist"][:, 0, 0, 0], 10 * a + 1)
    np.testing.assert_array_equal(ep.proprio, np.repeat(a[:, None], 9, axis=1))
    np.testing.assert_array_equal(ep.state[:, 0], a)
    # one env per file, rendered with the files' setting (LIBERO's own frames: benchmark)
    assert log == [("make_env", "KITCHEN_SCENE3_turn_on_the_stove", 8, "benchmark"), ("close",)]
    write_timed(tmp_path / "pick_up_the_cup_demo.hdf5")
    with pytest.raises(DatasetError, match=r"cup_demo.hdf5: task 'pick_up_the_cup' .* is not a LIBERO task"):
        import_hdf5(tmp_path / "pick_up_the_cup_demo.hdf5", tmp_path / "o3", Hdf5Options(align="rerender"))
    assert not (tmp_path / "o3.partial").exists()
    with pytest.raises(DatasetError, match="--align rerender renders the image keys"):
        import_hdf5(tmp_path / NAME, tmp_path / "o2", Hdf5Options(align="rerender", proprio=["ee_pos"]))


def test_rerender_without_the_simulator_says_what_to_install(tmp_path, monkeypatch):
    import baku.suites as suites

    def missing(name):
        raise ImportError("No module named 'libero'")

    monkeypatch.setattr(suites, "get_suite", missing)
    write_timed(tmp_path / NAME)
    from baku.install import install_hint

    with pytest.raises(DatasetError, match="--align rerender needs the LIBERO simulator: " + re.escape(install_hint("libero"))):
        import_hdf5(tmp_path / NAME, tmp_path / "out", Hdf5Options(align="rerender", progress=False))
    assert not (tmp_path / "out").exists() and not (tmp_path / "out.partial").exists()
