"""Closed-loop evaluation of goal-conditioned Meta-World policies (model.prompt=goal|intermediate_goal)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

pytest.importorskip("metaworld")

TASK = "drawer-close-v3"


@pytest.fixture(scope="module")
def goal_checkpoints(tmp_path_factory):
    """Tiny BAKUs conditioned on goal / intermediate-goal images, trained briefly on 2 real drawer-close demos."""
    from baku.config import apply_overrides, preset
    from baku.suites.collect import CollectConfig, collect
    from baku.train.checkpoint import resolve
    from baku.train.loop import train

    root = tmp_path_factory.mktemp("mwgoals")
    data = root / "demos"
    collect(CollectConfig(tasks="drawer-close", demos=2, image_size=32, out=str(data), tail=2), progress=False)
    ckpts = {}
    for prompt in ("goal", "intermediate_goal"):
        cfg = apply_overrides(preset("tiny"), [
            "suite=metaworld", f"data.path={data}", "model.image_size=32", "data.use_proprio=false",
            "train.steps=4", "train.batch_size=4", f"train.out_dir={root}", f"train.run_name={prompt}",
            "train.progress=false", "train.log_every=2", "data.val_fraction=0", f"model.prompt={prompt}",
            "data.goal_k=2"])
        ckpts[prompt] = resolve(train(cfg))
    return ckpts, data


def _spy(monkeypatch):
    """Record every GoalProvider.goal call (env_id, t, frames) and the goal images each Policy.act gets."""
    from baku.goals import GoalProvider
    from baku.policy import Policy

    calls, acts = [], []
    goal, act = GoalProvider.goal, Policy.act

    def spy_goal(self, env_id, t):
        out = goal(self, env_id, t)
        calls.append((env_id, t, self.chosen[env_id][0], out))
        return out

    def spy_act(self, obs, env_ids=None):
        acts.append((list(env_ids), {c: np.array(v) for c, v in obs["goal_images"].items()}))
        return act(self, obs, env_ids)

    monkeypatch.setattr(GoalProvider, "goal", spy_goal)
    monkeypatch.setattr(Policy, "act", spy_act)
    return calls, acts


def test_goal_policy_gets_the_last_frame_of_a_recorded_demo(goal_checkpoints, tmp_path, monkeypatch):
    from baku.data.store import EpisodeStore
    from baku.eval.runner import evaluate_checkpoint

    ckpts, data = goal_checkpoints
    calls, acts = _spy(monkeypatch)
    out = tmp_path / "report"
    res = evaluate_checkpoint(ckpts["goal"], episodes=2, out=out, workers=0, videos=0, horizon=4, success="last",
                              progress=False)
    rows = json.loads((out / "results.json").read_text())["tasks"][TASK]["episodes_detail"]
    store = EpisodeStore(data)
    ids = {e["id"] for e in store.episodes if e["task"] == TASK}
    assert len(rows) == 2 and all(r["length"] == 4 and r["goal_episode"] in ids for r in rows)
    assert res["goals"]["prompt"] == "goal" and res["goals"]["dataset"] == str(data)
    # every decision of every env got the chosen demo's last frame, as uint8 [N, H, W, 3]
    assert len(calls) == 8 and sum(len(ids_) for ids_, _ in acts) == 8
    for _, _, ep, frames in calls:
        L = store.episodes[ep]["length"]
        assert np.array_equal(frames, store.read(ep, "images.pixels", L - 1, L))
    assert all(g["pixels"].dtype == np.uint8 and g["pixels"].shape == (len(e), 32, 32, 3) for e, g in acts)
    # the demonstration is drawn from the episode's evaluation seed: the same on a re-run
    again = evaluate_checkpoint(ckpts["goal"], episodes=2, workers=0, videos=0, horizon=1, progress=False)
    assert [r["goal_episode"] for r in again["tasks"][TASK]["episodes_detail"]] == [r["goal_episode"] for r in rows]


def test_intermediate_goal_advances_with_each_env_step(goal_checkpoints, monkeypatch):
    from baku.data.store import EpisodeStore
    from baku.eval.runner import evaluate_checkpoint

    ckpts, data = goal_checkpoints
    calls, acts = _spy(monkeypatch)
    res = evaluate_checkpoint(ckpts["intermediate_goal"], episodes=2, envs=2, workers=0, videos=0, horizon=4,
                              success="last", progress=False)
    rows = res["tasks"][TASK]["episodes_detail"]
    assert len(rows) == 2 and all("goal_episode" in r for r in rows) and res["goals"]["goal_k"] == 2
    store = EpisodeStore(data)
    by_env: dict[int, list[int]] = {}
    for env, t, ep, frames in calls:
        by_env.setdefault(env, []).append(t)
        row = min(t + 2, store.episodes[ep]["length"] - 1)
        assert np.array_equal(frames, store.read(ep, "images.pixels", row, row + 1))
    assert by_env == {0: [0, 1, 2, 3], 1: [0, 1, 2, 3]}
    # what the policy received, env by env, is what the provider gave for that env's step
    fed = [(e, g["pixels"][i]) for envs, g in acts for i, e in enumerate(envs)]
    assert len(fed) == len(calls)
    assert all(e == c[0] and np.array_equal(img, c[3][0]) for (e, img), c in zip(fed, calls))


def test_missing_goal_dataset_is_one_clear_error(goal_checkpoints, tmp_path, capsys):
    from baku.cli import main
    from baku.data.store import DatasetError
    from baku.eval.runner import evaluate_checkpoint

    ckpts, data = goal_checkpoints
    gone = tmp_path / "moved-away"
    with pytest.raises(DatasetError, match="--dataset") as e:
        evaluate_checkpoint(ckpts["goal"], episodes=1, workers=0, videos=0, horizon=2, progress=False,
                            dataset=str(gone))
    assert str(ckpts["goal"]) in str(e.value) and str(gone) in str(e.value) and "\n" not in str(e.value)
    assert main(["eval", str(ckpts["goal"]), "--dataset", str(gone), "--episodes", "1", "--workers", "1",
                 "--out", str(tmp_path / "r1"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--dataset" in err and str(ckpts["goal"]) in err and "Traceback" not in err and len(err.splitlines()) == 1
    # a dataset that moved: --dataset points eval at its new place
    moved = shutil.copytree(data, tmp_path / "demos-copy")
    assert main(["eval", str(ckpts["goal"]), "--dataset", str(moved), "--episodes", "1", "--workers", "1",
                 "--horizon", "2", "--videos", "0", "--out", str(tmp_path / "r2"), "--no-progress", "--json"]) == 0
    saved = json.loads((tmp_path / "r2" / "results.json").read_text())
    assert saved["goals"]["dataset"] == str(moved)
    assert "goal_episode" in saved["tasks"][TASK]["episodes_detail"][0]
