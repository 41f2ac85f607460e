"""The scripted LIBERO expert on the real simulator: one task of each goal predicate, solved from a fresh
placement (physics only, no rendering), and the planner's refusal of a goal it does not know.

Each solved task checks the benchmark's own success test (``_check_success``: the BDDL goal), so a skill that
moves the arm without changing the scene, or a success read from the wrong object, fails here.
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("libero.libero", reason="LIBERO simulator not installed (pip install -e '.[libero]')")

from baku.experts.libero_planner import LiberoExpert, PlanError, plan_support  # noqa: E402
from baku.suites import get_suite  # noqa: E402
from baku.suites.base import demo_seed  # noqa: E402
from baku.suites.libero_demos import sample_start  # noqa: E402

# One task per goal predicate: (task, its predicate, a seed the expert solves it from).
CASES = [
    ("libero_object:0", "in", 0),  # alphabet soup into the basket: solid grasp, release over a region
    ("libero_spatial:0", "on", 0),  # black bowl onto the plate: rim grasp, release over an object
    ("libero_goal:0", "open", 0),  # pull the middle drawer out by its handle
    ("KITCHEN_SCENE10_close_the_top_drawer_of_the_cabinet", "close", 0),  # push the open drawer shut
    ("libero_goal:7", "turnon", 0),  # turn the stove's knob
]


def _solve(task: str, seed: int) -> tuple[bool, int, LiberoExpert, object]:
    suite = get_suite("libero")
    env = suite.make_env(task, images=False)
    try:
        sample_start(env, demo_seed(seed))
        expert = LiberoExpert(env)
        expert.reset()
        inner = env._env
        horizon = suite.task(task).horizon
        assert not inner.env._check_success(), "the goal must not hold at the start, or the test shows nothing"
        for t in range(horizon):
            inner.step(expert.act())
            if inner.env._check_success():
                return True, t + 1, expert, inner.env.parsed_problem["goal_state"]
        return False, horizon, expert, inner.env.parsed_problem["goal_state"]
    finally:
        env.close()


@pytest.mark.parametrize("task,predicate,seed", CASES, ids=[c[1] for c in CASES])
def test_expert_solves_one_task_of_each_predicate(task, predicate, seed):
    ok, steps, expert, goals = _solve(task, seed)
    assert [g[0] for g in goals][0] == predicate  # the case covers the predicate it names
    assert ok, f"{task}: not solved in {steps} steps ({expert.failure}); log: {expert.log}"
    assert expert.failure is None


def test_every_goal_of_the_five_suites_is_one_the_planner_knows():
    from baku.suites.libero import catalogue

    unsupported = {t: why for t in catalogue() if (why := plan_support(t))}
    assert not unsupported


def test_an_unknown_predicate_is_refused_naming_it_and_its_objects():
    suite = get_suite("libero")
    env = suite.make_env("libero_goal:7", images=False)
    try:
        sample_start(env, demo_seed(0))
        env._env.env.parsed_problem["goal_state"] = [["stack", "plate_1", "flat_stove_1"]]
        with pytest.raises(PlanError, match=r"'stack' on plate_1 flat_stove_1"):
            LiberoExpert(env).reset()
    finally:
        env.close()


def test_actions_are_osc_pose_deltas_within_the_action_box():
    suite = get_suite("libero")
    env = suite.make_env("libero_goal:7", images=False)
    try:
        sample_start(env, demo_seed(1))
        expert = LiberoExpert(env)
        expert.reset()
        acts = []
        for _ in range(40):
            a = expert.act()
            acts.append(a)
            env._env.step(a)
        acts = np.stack(acts)
        assert acts.shape == (40, 7) and np.all(np.abs(acts) <= 1.0)
        assert np.abs(acts[:, :3]).max() > 0.2  # it moves towards the knob, not only holds
        assert set(np.unique(acts[:, 6])) <= {-1.0, 1.0}  # the gripper is commanded open or closed
    finally:
        env.close()
