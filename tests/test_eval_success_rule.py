"""The two success rules (``any`` / ``last``) on scripted per-step success flags that toggle over time.

A scripted suite's env reports success on a fixed schedule per evaluation episode (set at
step 5, lost at step 8; only at the last step; only one step past the horizon; ...), so
the two rules disagree and an off-by-one in step counting (the reset counted as a step,
the horizon read one step early or late) changes the expected numbers.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from baku.eval.outcome import EpisodeOutcome
from baku.suites.base import EVAL_SEEDS, Suite, SuiteEnv, TaskInfo

H = 8
# Episode k's steps (1-based) whose success flag is set.
SCHEDULES = [
    {5, 6, 7},          # set at 5, lost at 8:        any yes (length 5), last no
    {H},                # only at the final step:     any yes (length 8), last yes
    {H + 1},            # one step past the horizon:  neither
    set(range(3, 40)),  # from step 3 on:             any yes (length 3), last yes
    set(),              # never:                      neither
]
ANY = [True, True, False, True, False]
LAST = [False, True, False, True, False]


class ScriptedEnv(SuiteEnv):
    def __init__(self, task: TaskInfo):
        self.task, self.cameras, self.image_size = task, [], 8
        self.t, self.on, self.steps_taken = 0, set(), 0

    def _obs(self):
        return {"images": {}, "proprio": np.zeros(4, np.float32), "state": np.full(3, self.t, np.float32),
                "instruction": self.task.instruction}

    def reset(self, seed: int):
        self.t, self.on = 0, SCHEDULES[seed - EVAL_SEEDS[0]]
        return self._obs()

    def step(self, action):
        assert np.asarray(action).shape == (4,)
        self.t += 1
        self.steps_taken += 1
        return self._obs(), self.t in self.on, {}

    def expert_action(self):
        return np.zeros(4, np.float32)


class ScriptedSuite(Suite):
    name, action_dim, action_meaning, fps = "scripted", 4, ["a", "b", "c", "d"], 10.0

    def task_names(self):
        return ["toggle"]

    def task_sets(self):
        return {"all": ["toggle"]}

    def task(self, name):
        return TaskInfo(name="toggle", instruction="toggle the flag", camera="none", horizon=H)

    def make_env(self, task, image_size=84, render="fast", camera=None, images=True):
        return ScriptedEnv(self.task(task))


class ScriptedPolicy:
    """The parts of ``baku.policy.Policy`` the evaluation runner uses; acts with zeros."""

    def __init__(self):
        self.cfg = SimpleNamespace(suite="scripted", model=SimpleNamespace(prompt="text"))
        self.meta = {"path": "scripted", "step": 0, "dataset": {"info": {"suite": "scripted", "image_size": 8}}}
        self.spec = SimpleNamespace(instructions=["toggle the flag"], image_size=8, fps=10.0)
        self.model = SimpleNamespace(cameras=[])
        self.mode = "exp"

    def reset(self, num_envs=None, env_ids=None):
        pass

    def act(self, batch, env_ids):
        return np.zeros((len(env_ids), 4), np.float32)


@pytest.fixture
def scripted(monkeypatch):
    from baku.suites import base

    monkeypatch.setitem(base._SUITES, "scripted", ScriptedSuite)
    return ScriptedPolicy()


def _evaluate(policy, rule: str, horizon: int = 0, envs: int = 2):
    from baku.eval.runner import EvalConfig, evaluate_policy

    return evaluate_policy(policy, EvalConfig(episodes=len(SCHEDULES), workers=0, envs=envs, horizon=horizon,
                                              success=rule, videos=0, progress=False))


@pytest.mark.parametrize("flags,horizon,any_,last,length_any", [
    ([0, 0, 0, 0, 1, 1, 1, 0], 8, True, False, 5),
    ([0, 0, 0, 0, 0, 0, 0, 1], 8, True, True, 8),
    ([0, 0, 0, 0, 0, 0, 0, 0, 1], 8, False, False, 8),
    ([0, 0, 0, 0, 1, 1, 1, 0], 7, True, True, 5),
    ([1], 1, True, True, 1),
])
def test_outcome_folds_flags_into_both_rules(flags, horizon, any_, last, length_any):
    for rule in ("any", "last"):
        o = EpisodeOutcome(rule, horizon)
        for f in flags:
            if o.done:
                break
            o.record(bool(f))
        assert o.done
        assert o.success == (any_ if rule == "any" else last)
        assert o.success_any == any_
        assert o.t == (length_any if rule == "any" else horizon)
        if rule == "last":
            assert o.success_last == last
        elif o.t < horizon:
            assert o.success_last is None  # flags after the first success were never observed
        with pytest.raises(RuntimeError, match="already over"):
            o.record(True)


def test_outcome_rejects_unknown_rules_and_horizons():
    with pytest.raises(ValueError, match="rule"):
        EpisodeOutcome("first", 5)
    with pytest.raises(ValueError, match="horizon"):
        EpisodeOutcome("any", 0)


@pytest.mark.parametrize("envs", [1, 2])
def test_last_rule_reports_both_rules_from_the_same_episodes(scripted, envs):
    res = _evaluate(scripted, "last", envs=envs)
    rows = res["tasks"]["toggle"]["episodes_detail"]
    assert [r["success"] for r in rows] == LAST
    assert [r["success_last"] for r in rows] == LAST and [r["success_any"] for r in rows] == ANY
    assert [r["first_success"] for r in rows] == [5, 8, None, 3, None]
    assert [r["length"] for r in rows] == [H] * 5
    assert res["success_rule"] == "last" and res["mean"]["successes"] == 2
    assert res["by_rule"]["last"]["successes"] == 2 and res["by_rule"]["any"]["successes"] == 3
    assert res["tasks"]["toggle"]["by_rule"]["any"]["rate"] == pytest.approx(0.6)
    assert res["timing"]["env_steps"] == 5 * H  # every episode ran exactly to its horizon


def test_any_rule_stops_at_the_first_success(scripted):
    res = _evaluate(scripted, "any")
    rows = res["tasks"]["toggle"]["episodes_detail"]
    assert [r["success"] for r in rows] == ANY
    assert [r["length"] for r in rows] == [5, 8, 8, 3, 8]
    assert [r["success_last"] for r in rows] == [None, True, False, None, False]
    assert res["timing"]["env_steps"] == 5 + 8 + 8 + 3 + 8
    assert list(res["by_rule"]) == ["any"] and res["mean"]["successes"] == 3


def test_a_shorter_horizon_moves_the_last_step(scripted):
    res = _evaluate(scripted, "last", horizon=7)  # episode 0's flag is still set at step 7; episode 1's not yet
    rows = res["tasks"]["toggle"]["episodes_detail"]
    assert [r["success_last"] for r in rows] == [True, False, False, True, False]
    assert [r["success_any"] for r in rows] == [True, False, False, True, False]
    assert res["timing"]["env_steps"] == 5 * 7


def test_reports_name_the_rule_and_give_both_columns(scripted, tmp_path):
    from baku.ablate import markdown as ablate_markdown
    from baku.eval.background import to_log_row
    from baku.eval.report import markdown, write_report

    last, any_ = _evaluate(scripted, "last"), _evaluate(scripted, "any")
    md = markdown(last)
    assert "success rule: `last`" in md and "success `any`" in md and "success `last`" in md
    assert "**2/5 (40%)**" in md and "**3/5 (60%)**" in md
    md_any = markdown(any_)
    assert "success rule: `any`" in md_any and "success `last`" not in md_any and "**3/5 (60%)**" in md_any
    files = write_report(last, tmp_path)
    assert (tmp_path / "success.png").stat().st_size > 0 and files["json"].endswith("results.json")
    row = to_log_row(last, 10)
    assert row["eval_success"] == pytest.approx(0.4) and row["eval_success_rule"] == "last"
    assert row["eval_success_any"] == pytest.approx(0.6) and row["eval_success_last"] == pytest.approx(0.4)
    assert "eval_success_last" not in to_log_row(any_, 10)
    entry = {"label": "x", "overrides": [], "run": "r", "train_s": 60.0, "paper": 0.79, "success": 0.4,
             "ci95": last["mean"]["ci95"], "episodes": 5, "success_rule": "last",
             "by_rule": {k: {"rate": v["rate"], "ci95": v["ci95"]} for k, v in last["by_rule"].items()}}
    table = ablate_markdown({"group": "g", "suite": "metaworld", "steps": 1, "dataset": "d", "rows": [entry]})
    assert "success rule `last`" in table and "success `any` (95% CI)" in table and "| 0.60 [" in table
    assert "| 0.40 [" in table
