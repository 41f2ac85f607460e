"""A suite defined outside baku, registered through ``baku.suites.register`` alone, goes through ``baku collect``,
``baku train`` (with the preset the suite declares) and ``baku eval`` without a line of baku naming it.

The suite: a point in the plane moved by bounded steps towards a target drawn from the seed (task ``goal``) or
towards the origin (task ``center``); its scripted expert heads straight for the target. Everything the commands
need of a suite (collection defaults, the training preset, the metric, the paper's column) it declares itself,
so this test fails whenever a command grows a special case for the suites baku ships.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from baku.cli import main
from baku.data.store import EpisodeStore
from baku.suites import Suite, SuiteEnv, SuiteError, TaskInfo, register, unregister

STEP = 0.25  # the distance one action of norm 1 per axis moves the point
REACHED = 0.05
TASKS = {"goal": TaskInfo(name="goal", instruction="move the point to the target", camera="top", horizon=16),
         "center": TaskInfo(name="center", instruction="move the point to the center", camera="top", horizon=16)}


class PointEnv(SuiteEnv):
    def __init__(self, task: TaskInfo):
        self.task, self.camera, self.cameras, self.image_size = task, task.camera, [], 0

    def reset(self, seed: int) -> dict:
        rng = np.random.default_rng(seed)
        self.pos = rng.uniform(-1, 1, 2).astype(np.float32)
        self.target = (rng.uniform(-1, 1, 2) if self.task.name == "goal" else np.zeros(2)).astype(np.float32)
        return self._obs()

    def _obs(self) -> dict:
        return {"images": {}, "proprio": self.pos.copy(), "state": np.concatenate([self.pos, self.target]),
                "instruction": self.task.instruction}

    def step(self, action):
        self.pos = np.clip(self.pos + STEP * np.clip(np.asarray(action, np.float32), -1, 1), -1, 1)
        dist = float(np.linalg.norm(self.pos - self.target))
        return self._obs(), dist < REACHED, {"reward": -dist}

    def expert_action(self):
        return np.clip((self.target - self.pos) / STEP, -1, 1).astype(np.float32)

    def hold_action(self, last):
        return np.zeros(2, np.float32)


class PointSuite(Suite):
    name, action_dim, action_meaning, fps = "point", 2, ["dx", "dy"], 10.0
    max_horizon, default_episodes = 32, 3
    collect_demos, collect_images, collect_tail = 6, False, 2
    preset = {"data.obs": "state", "data.chunk": 2, "data.val_fraction": 0.0, "model.n_layer": 1,
              "model.hidden_dim": 32, "model.repr_dim": 32, "model.head_hidden": 32, "model.dropout": 0.0,
              "train.steps": 12, "train.batch_size": 8, "train.lr": 1e-3, "train.log_every": 6,
              "train.save_every": 12, "train.progress": False}

    def task_names(self):
        return list(TASKS)

    def task_sets(self):
        return {"all": list(TASKS)}

    def task(self, name):
        if name not in TASKS:
            raise SuiteError(f"unknown point task {name!r}. Valid tasks: {', '.join(TASKS)}")
        return TASKS[name]

    def make_env(self, task, image_size=84, render="fast", camera=None, images=True):
        return PointEnv(self.task(task))


@pytest.fixture
def point_suite():
    import torch

    from baku import kernels

    # baku train sets this process's threads and kernels for its run; later tests expect them as they were
    threads, fused = torch.get_num_threads(), kernels._enabled
    register("point", PointSuite)
    yield
    unregister("point")
    torch.set_num_threads(threads)
    kernels.set_enabled(fused)


def test_a_registered_suite_collects_trains_and_evaluates_through_the_cli(point_suite, tmp_path, capsys):
    from baku.ablate import paper_column
    from baku.config import PRESETS, preset

    assert {"point", "rt1-point", "mtact-point"} <= set(PRESETS)
    cfg = preset("point")
    assert (cfg.preset, cfg.suite, cfg.data.obs, cfg.train.steps) == ("point", "point", "state", 12)
    assert paper_column("point") is None

    data = tmp_path / "demos"
    assert main(["collect", "point", "--out", str(data), "--no-progress"]) == 0
    store = EpisodeStore(data)
    assert store.info["suite"] == "point" and not store.info["images"] and store.cameras == []
    assert store.tasks == ["goal", "center"] and len(store) == 2 * PointSuite.collect_demos
    assert all(e["meta"]["success_step"] >= 0 for e in store.episodes)

    assert main(["train", "point", f"data.path={data}", f"train.out_dir={tmp_path / 'runs'}",
                 "train.run_name=point"]) == 0
    run = tmp_path / "runs" / "point"
    assert json.loads((run / "config.json").read_text())["suite"] == "point"

    capsys.readouterr()
    assert main(["eval", str(run), "--workers", "1", "--videos", "0", "--no-progress", "--json",
                 "--out", str(tmp_path / "eval")]) == 0
    results = json.loads((tmp_path / "eval" / "results.json").read_text())
    assert results["suite"] == "point" and list(results["tasks"]) == ["goal", "center"]
    assert all(r["episodes"] == PointSuite.default_episodes for r in results["tasks"].values())
    assert results["metric"] == "success"


def test_an_unregistered_suite_is_gone_from_the_commands():
    from baku.config import PRESETS
    from baku.suites import is_simulated

    assert "point" not in PRESETS and not is_simulated("point")
    with pytest.raises(SystemExit):
        main(["collect", "point", "--out", "x"])
