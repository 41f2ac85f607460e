"""DMC suite: reset/step shapes and padding for every paper task, determinism, task names, missing extra."""

from __future__ import annotations

import sys

import numpy as np
import pytest

pytest.importorskip("dm_control")

from baku.suites import get_suite  # noqa: E402
from baku.suites.base import SuiteError  # noqa: E402
from baku.suites.dmc_tasks import HORIZON, MAX_ACTION_DIM, MAX_STATE_DIM, PAPER, TASKS  # noqa: E402
from baku.suites.metric import Metric  # noqa: E402


@pytest.fixture(scope="module")
def suite():
    return get_suite("dmc")


@pytest.mark.parametrize("task", PAPER)
def test_reset_step_shapes_and_padding(suite, task):
    env = suite.make_env(task)
    s_dim, a_dim = suite.widths(task)
    assert (s_dim, a_dim) == TASKS[task][2:]
    obs = env.reset(7)
    assert obs["images"] == {} and env.cameras == []  # no rendering unless asked
    assert obs["state"].shape == (MAX_STATE_DIM,) and obs["state"].dtype == np.float32
    assert obs["proprio"].shape == (0,) and obs["instruction"] == task.replace("_", " ")
    # the true width is dm_control's flattened observation; the rest is zero padding
    assert env.true_state.shape == (s_dim,)
    np.testing.assert_array_equal(obs["state"][:s_dim], env.true_state)
    assert not obs["state"][s_dim:].any()
    rng = np.random.default_rng(0)
    a = np.zeros(MAX_ACTION_DIM, np.float32)
    a[:a_dim] = rng.uniform(-1, 1, a_dim)
    a[a_dim:] = 5.0  # padded columns are ignored, not applied
    obs2, ok, info = env.step(a)
    assert ok is False and isinstance(info["reward"], float) and 0.0 <= info["reward"] <= 2.0  # 2 env steps
    np.testing.assert_array_equal(info["action"][a_dim:], 0.0)
    assert not np.array_equal(obs2["state"], obs["state"])
    env.step(a[:a_dim])  # the task's own width is accepted too
    with pytest.raises(ValueError, match="takes"):
        env.step(np.zeros(a_dim + 1 if a_dim + 1 != MAX_ACTION_DIM else a_dim + 2))
    env.close()


def test_reset_is_a_function_of_the_seed(suite):
    env = suite.make_env("walker_walk")
    first = env.reset(3)["state"]
    for _ in range(5):
        env.step(np.ones(6))
    other = env.reset(4)["state"]
    again = env.reset(3)["state"]
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(first, other)
    env.close()


def test_episode_is_500_policy_steps_of_action_repeat_2(suite):
    env = suite.make_env("cartpole_balance")
    env.reset(0)
    for t in range(HORIZON):
        _, _, info = env.step(np.zeros(1))
        assert info["last"] == (t == HORIZON - 1)  # dm_control's 1000 env steps end exactly here
    with pytest.raises(RuntimeError, match="500 policy steps"):
        env.step(np.zeros(1))
    env.close()


def test_task_names_and_sets(suite):
    assert suite.resolve_tasks("paper") == PAPER and len(PAPER) == 9
    assert suite.resolve_tasks("walker-walk,Walker Walk,teacher easy") == ["walker_walk", "reacher_easy"]
    with pytest.raises(SuiteError) as e:
        suite.resolve_tasks("walker_fly")
    assert "walker_fly" in str(e.value) and "cartpole_swingup" in str(e.value) and "quadruped_run" in str(e.value)
    with pytest.raises(SuiteError, match="Valid tasks: .*hopper_stand"):
        suite.task("hopper_hop")
    assert suite.metric is Metric.NORMALIZED_RETURN and suite.metric.setting == "return"
    assert suite.max_horizon == HORIZON


def test_missing_dm_control_names_the_extra(monkeypatch):
    from baku.suites import dmc

    monkeypatch.setitem(sys.modules, "dm_control", None)  # import dm_control -> ImportError
    with pytest.raises(SuiteError, match=r"\.\[dmc\].*dm_control==1.0.28"):
        dmc._import_dm_control()


def test_pixels_only_when_asked(suite):
    pytest.importorskip("mujoco")
    try:
        env = suite.make_env("cartpole_swingup", images=True, image_size=32)
    except Exception as e:  # noqa: BLE001  a machine without a GL backend
        pytest.skip(f"no rendering here: {e}")
    obs = env.reset(0)
    img = obs["images"]["pixels"]
    assert img.shape == (32, 32, 3) and img.dtype == np.uint8 and img.std() > 3
    env.close()
