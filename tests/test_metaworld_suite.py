"""Meta-World suite definition: task sets, names, instructions, seeds, bad input, image orientation."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from baku.suites.base import DEMO_SEEDS, EVAL_SEEDS, SuiteError, demo_seed, eval_seed


def test_demo_and_eval_seed_ranges_are_disjoint():
    assert DEMO_SEEDS.stop <= EVAL_SEEDS.start
    assert max(DEMO_SEEDS) < min(EVAL_SEEDS)
    assert eval_seed(0) == 1_000_000_000 and demo_seed(0) == 0
    with pytest.raises(SuiteError):
        demo_seed(len(DEMO_SEEDS))  # a demo seed can never reach the evaluation range


def test_task_table():
    from baku.suites.metaworld_tasks import MT10, PAPER, TASKS, check_table

    check_table()
    assert len(PAPER) == 36 and len(MT10) == 10 and len(TASKS) == 50
    for name, (instruction, camera, horizon) in TASKS.items():
        assert camera in ("corner", "corner3") and horizon in (125, 175)
        assert instruction != name.replace("-", " "), f"{name}: the instruction must be a sentence, not the task id"
        assert len(instruction.split()) >= 2


def test_task_sets_and_names():
    pytest.importorskip("metaworld")
    from baku.suites import get_suite

    s = get_suite("metaworld")
    assert len(s.resolve_tasks("paper")) == 36
    assert len(s.resolve_tasks("mt50")) == 50
    assert s.resolve_tasks("drawer-open-v2,drawer-open,button-press-topdown-v3") == [
        "drawer-open-v3", "button-press-topdown-v3"]
    assert s.task("door-open").camera == "corner3"
    assert s.task("drawer-open-v3").instruction == "open the drawer"
    assert s.task("button-press-topdown").instruction == "press the button from the top"
    with pytest.raises(SuiteError) as e:
        s.resolve_tasks("drawer-opn,reach")
    assert "drawer-opn" in str(e.value) and "drawer-open-v3" in str(e.value) and "paper" in str(e.value)


def test_unknown_suite():
    from baku.suites import get_suite

    with pytest.raises(SuiteError, match="metaworld"):
        get_suite("nosuchsuite")


def _project(model, data, cam_id: int, point: np.ndarray, size: int) -> tuple[float, float]:
    """(row, col) of a world point in MuJoCo's raw size x size render of camera ``cam_id``."""
    pos, rot = data.cam_xpos[cam_id], data.cam_xmat[cam_id].reshape(3, 3)
    x, y, z = rot.T @ (point - pos)  # camera frame: x right, y up, looking along -z
    f = (size / 2) / np.tan(np.deg2rad(model.cam_fovy[cam_id]) / 2)
    return size / 2 - f * y / -z, size / 2 + f * x / -z


@pytest.mark.parametrize("task", ["drawer-close", "door-open"])  # corner and corner3
def test_image_orientation_matches_camera_geometry(task):
    """Paint the gripper magenta, the rest black. The corner cameras' frames are upside down
    in the world, so the upright image is the raw projection rotated by 180 degrees: the
    gripper must appear there, and a point above the gripper must land higher in the image."""
    pytest.importorskip("metaworld")
    from baku.suites import get_suite

    size = 64
    env = get_suite("metaworld").make_env(task, image_size=size)
    try:
        env.reset(0)
        m, d = env._env.model, env._env.data
        import mujoco

        hand = {mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, b) for b in ("rightclaw", "leftclaw", "rightpad",
                                                                           "leftpad", "hand")}
        m.geom_matid[:] = -1
        m.geom_rgba[:] = [0, 0, 0, 1]
        m.site_rgba[:, 3] = 0
        for g in range(m.ngeom):
            if m.geom_bodyid[g] in hand:
                m.geom_rgba[g] = [1, 0, 1, 1]
        img = env.step(np.zeros(4, np.float32))[0]["images"]["pixels"].astype(int)
        mask = (img[..., 0] > img[..., 1] + 40) & (img[..., 2] > img[..., 1] + 40)
        assert mask.sum() > 3, "the gripper is not visible"
        rows, cols = np.nonzero(mask)
        cam = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, env.camera)
        r, c = _project(m, d, cam, d.body("hand").xpos.copy(), size)
        want_r, want_c = size - r, size - c  # rotated by 180 degrees
        assert abs(rows.mean() - want_r) < size * 0.08 and abs(cols.mean() - want_c) < size * 0.08, (
            rows.mean(), cols.mean(), want_r, want_c)
        above_r, _ = _project(m, d, cam, d.body("hand").xpos + np.array([0, 0, 0.1]), size)
        assert size - above_r < want_r, "world up must be image up"
    finally:
        env.close()


@pytest.mark.parametrize("task", ["reach", "push", "pick-place"])
def test_first_frame_shows_the_episodes_goal(task):
    """Meta-World moves the goal marker after its reset's last mj_forward: unless the env refreshes
    positions, the first frame draws the goal where an earlier draw put it. Paint everything black
    but the goal (made larger), and find it in every first frame where the goal is, for several seeds."""
    pytest.importorskip("metaworld")
    import mujoco

    from baku.suites import get_suite

    size = 84
    env = get_suite("metaworld").make_env(task, image_size=size)
    try:
        m, d = env._env.model, env._env.data
        goal = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "goal")
        m.geom_matid[:] = -1
        m.geom_rgba[:] = [0, 0, 0, 1]
        m.site_rgba[:, 3] = 0
        m.site_rgba[goal] = [1, 0, 1, 1]
        m.site_size[goal, 0] = 0.04
        cam = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, env.camera)
        found = []
        for seed in (3, 4, 5):
            img = env.reset(seed)["images"]["pixels"].astype(int)
            target = np.asarray(env._env._target_pos, dtype=float)
            mask = (img[..., 0] > img[..., 1] + 40) & (img[..., 2] > img[..., 1] + 40)
            if mask.sum() < 3:  # hidden behind the (black) arm at this seed
                continue
            rows, cols = np.nonzero(mask)
            r, c = _project(m, d, cam, target, size)
            assert abs(rows.mean() - (size - r)) < 3 and abs(cols.mean() - (size - c)) < 3, (
                seed, rows.mean(), cols.mean(), size - r, size - c)
            found.append(seed)
        assert len(found) >= 2, "the goal was hidden in most first frames"
    finally:
        env.close()


def test_reset_refresh_leaves_the_physics_unchanged():
    """The refresh recomputes positions only: an expert episode after ``reset`` is bit-identical to
    one after Meta-World's own reset (mj_forward instead moved it by millimetres)."""
    pytest.importorskip("metaworld")
    from baku.suites import get_suite

    suite = get_suite("metaworld")
    ours, raw = suite.make_env("door-open", images=False), suite.make_env("door-open", images=False)
    try:
        ours.reset(7)
        raw._env.seed(7)
        raw._obs, _ = raw._env.reset()
        for _ in range(120):
            a = ours.expert_action()
            assert np.array_equal(a, raw.expert_action())
            ours.step(a), raw.step(a)
        assert np.array_equal(ours._env.data.qpos, raw._env.data.qpos)
        assert np.array_equal(ours._env.data.qvel, raw._env.data.qvel)
    finally:
        ours.close(), raw.close()


def _cli(args: list[str], env: dict | None = None) -> subprocess.CompletedProcess:
    import os

    e = {**os.environ, "OMP_NUM_THREADS": "1", **(env or {})}
    return subprocess.run([sys.executable, "-m", "baku", *args], capture_output=True, text=True, env=e, timeout=120)


@pytest.mark.parametrize("gl", ["glfw", "nonsense"])
def test_render_backend_failure_says_what_works(gl, tmp_path):
    pytest.importorskip("metaworld")
    r = _cli(["collect", "metaworld", "--tasks", "reach", "--demos", "1", "--out", str(tmp_path / "d")],
             env={"MUJOCO_GL": gl, "DISPLAY": "", "WAYLAND_DISPLAY": ""})
    assert r.returncode == 2, r.stderr
    assert "MUJOCO_GL=egl" in r.stderr and "libegl1" in r.stderr and "libosmesa6" in r.stderr
    assert "Traceback" not in r.stderr


def test_bad_task_and_camera_messages(tmp_path):
    pytest.importorskip("metaworld")
    r = _cli(["collect", "metaworld", "--tasks", "drawer-opn", "--demos", "1", "--out", str(tmp_path / "d")])
    assert r.returncode == 2 and "drawer-opn" in r.stderr and "drawer-open-v3" in r.stderr
    assert "Traceback" not in r.stderr
    r = _cli(["collect", "metaworld", "--tasks", "reach", "--camera", "nosuch", "--demos", "1",
              "--out", str(tmp_path / "d")])
    assert r.returncode == 2 and "nosuch" in r.stderr and "corner3" in r.stderr
    assert "Traceback" not in r.stderr
