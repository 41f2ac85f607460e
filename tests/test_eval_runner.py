"""Closed-loop evaluation of a tiny Meta-World policy: report files, seeds, worker processes, bad input;
the suite-generic parts (protocol from the suite, tasks from tasks_info, cameras, envs per process,
exact inference) on a fake suite without a simulator."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from baku.suites.base import DEMO_SEEDS, EVAL_SEEDS, Suite, SuiteEnv, SuiteError, TaskInfo


@pytest.fixture(scope="module")
def mw_checkpoint(tmp_path_factory):
    """A tiny BAKU trained for a few steps on 2 real drawer-close demos at 32x32."""
    pytest.importorskip("metaworld")
    from baku.config import apply_overrides, preset
    from baku.suites.collect import CollectConfig, collect
    from baku.train.checkpoint import resolve
    from baku.train.loop import train

    root = tmp_path_factory.mktemp("mweval")
    data = root / "demos"
    collect(CollectConfig(tasks="drawer-close", demos=2, image_size=32, out=str(data), tail=2), progress=False)
    cfg = apply_overrides(preset("tiny"), [
        "suite=metaworld", f"data.path={data}", "model.image_size=32", "data.use_proprio=false", "train.steps=10",
        "train.batch_size=8", f"train.out_dir={root}", "train.run_name=run", "train.progress=false",
        "train.log_every=5", "data.val_fraction=0"])
    return resolve(train(cfg)), data


def test_eval_writes_report_files(mw_checkpoint, tmp_path):
    from baku.eval.runner import evaluate_checkpoint

    ckpt, _ = mw_checkpoint
    out = tmp_path / "report"
    res = evaluate_checkpoint(ckpt, episodes=2, out=out, workers=0, videos=2, horizon=12, progress=False)
    assert list(res["tasks"]) == ["drawer-close-v3"]
    task = res["tasks"]["drawer-close-v3"]
    assert task["episodes"] == 2 and len(task["episodes_detail"]) == 2
    lo, hi = task["ci95"]
    assert 0 <= lo <= task["rate"] <= hi <= 1
    assert res["mean"]["episodes"] == 2 and res["render"] == "fast"
    for f in ("results.json", "results.md", "success.png"):
        assert (out / f).stat().st_size > 0
    videos = sorted((out / "videos").glob("*.mp4"))
    assert len(videos) == 2 and all(v.stat().st_size > 0 for v in videos)
    assert videos[0].name.startswith("drawer-close-v3_ep00_")
    saved = json.loads((out / "results.json").read_text())
    assert saved["mean"]["episodes"] == 2 and "drawer-close-v3" in (out / "results.md").read_text()
    seeds = [e["seed"] for e in saved["tasks"]["drawer-close-v3"]["episodes_detail"]]
    assert seeds == [EVAL_SEEDS[0], EVAL_SEEDS[1]]
    assert all(e["length"] <= 12 for e in saved["tasks"]["drawer-close-v3"]["episodes_detail"])


def test_sharded_pixel_eval_merges_videos_into_the_report(mw_checkpoint, tmp_path):
    from baku.eval.runner import evaluate_checkpoint
    from baku.eval.shard import merge_parts

    ckpt, _ = mw_checkpoint
    kw = dict(episodes=3, workers=0, videos=2, horizon=3, progress=False)
    for k in range(2):  # each shard in its own folder, as on separate machines
        evaluate_checkpoint(ckpt, out=tmp_path / f"s{k}", shard=(k, 2), **kw)
    assert sorted(p.name[:20] for p in (tmp_path / "s0" / "videos").glob("*.mp4")) == ["drawer-close-v3_ep00"]
    merged = merge_parts([str(tmp_path / "s0"), str(tmp_path / "s1")], tmp_path / "m")
    rows = merged["tasks"]["drawer-close-v3"]["episodes_detail"]
    assert [r["episode"] for r in rows] == [0, 1, 2] and [r["seed"] for r in rows] == list(EVAL_SEEDS[:3])
    videos = sorted((tmp_path / "m" / "videos").glob("*.mp4"))
    assert [v.name[:20] for v in videos] == ["drawer-close-v3_ep00", "drawer-close-v3_ep01"]
    assert [r.get("video") for r in rows[:2]] == [str(v) for v in videos] and "video" not in rows[2]
    assert json.loads((tmp_path / "m" / "results.json").read_text())["report"]["videos"] == [str(v) for v in videos]


def test_eval_and_demo_seeds_never_overlap(mw_checkpoint):
    from baku.data.store import EpisodeStore
    from baku.eval.runner import evaluate_checkpoint

    ckpt, data = mw_checkpoint
    demo = {e["meta"]["seed"] for e in EpisodeStore(data).episodes}
    res = evaluate_checkpoint(ckpt, episodes=1, workers=0, videos=0, horizon=3, seed_offset=5, progress=False)
    ev = {e["seed"] for t in res["tasks"].values() for e in t["episodes_detail"]}
    assert demo and ev and not demo & ev
    assert all(s in DEMO_SEEDS for s in demo) and all(s in EVAL_SEEDS for s in ev)


def test_eval_in_worker_processes_with_last_step_rule(mw_checkpoint):
    from baku.eval.runner import evaluate_checkpoint

    ckpt, _ = mw_checkpoint
    res = evaluate_checkpoint(ckpt, episodes=2, workers=2, envs=2, videos=0, horizon=6, success="last",
                              progress=False)
    rows = res["tasks"]["drawer-close-v3"]["episodes_detail"]
    assert [r["length"] for r in rows] == [6, 6]  # 'last' always runs the full horizon
    assert all(r["success"] == r["success_last"] for r in rows)
    assert all(r["success_any"] or not r["success_last"] for r in rows)  # success at the last step is a step
    assert set(res["by_rule"]) == {"any", "last"} and res["by_rule"]["last"] == res["mean"]
    assert res["timing"]["workers"] == 2 and res["timing"]["env_steps"] == 12


def test_eval_cli_rejects_a_checkpoint_from_another_suite(tmp_path, capsys):
    from baku.cli import main
    from baku.config import apply_overrides, preset
    from baku.data.synthetic import make_toy_dataset
    from baku.train.loop import train

    data = make_toy_dataset(tmp_path / "toy", episodes_per_task=2, image_size=16, length=(6, 8))
    cfg = apply_overrides(preset("tiny"), [f"data.path={data}", "model.image_size=16", "train.steps=1",
                                           "train.batch_size=2", f"train.out_dir={tmp_path}", "train.run_name=toy",
                                           "train.progress=false", "data.val_fraction=0"])
    assert main(["eval", str(train(cfg)), "--episodes", "1", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "synthetic" in err and "metaworld" in err and "Traceback" not in err


def test_eval_cli_rejects_tasks_not_trained(mw_checkpoint, capsys, tmp_path):
    from baku.cli import main

    ckpt, _ = mw_checkpoint
    assert main(["eval", str(ckpt), "--tasks", "reach", "--out", str(tmp_path), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "reach-v3" in err and "drawer-close-v3" in err
    assert main(["eval", str(ckpt), "--tasks", "nosuchtask", "--out", str(tmp_path), "--no-progress"]) == 2
    assert "Valid tasks" in capsys.readouterr().err


def test_background_eval_logs_results(mw_checkpoint, tmp_path):
    from baku.eval.background import BackgroundEval

    ckpt, _ = mw_checkpoint
    bg = BackgroundEval(tmp_path, every=10, episodes=1, horizon=3)
    assert not bg.maybe_start(5, ckpt)  # not a multiple of every
    assert bg.maybe_start(10, ckpt)
    assert not bg.maybe_start(10, ckpt) or not bg.running  # one at a time
    row = bg.poll(wait=True)
    assert row["eval_step"] == 10 and 0 <= row["eval_success"] <= 1, row
    assert "eval_success/drawer-close-v3" in row
    assert (tmp_path / "evals" / "step_00000010" / "results.json").exists()


def test_training_evaluates_in_the_background_and_logs_it(mw_checkpoint, tmp_path):
    from baku.config import apply_overrides, preset
    from baku.train.loop import train

    _, data = mw_checkpoint
    cfg = apply_overrides(preset("tiny"), [
        "suite=metaworld", f"data.path={data}", "model.image_size=32", "data.use_proprio=false", "train.steps=10",
        "train.batch_size=8", f"train.out_dir={tmp_path}", "train.run_name=run", "train.progress=false",
        "train.log_every=5", "data.val_fraction=0", "train.eval_every=5", "train.eval_episodes=1",
        "train.eval_horizon=3", "train.eval_success=last"])
    run = train(cfg)
    rows = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    evals = {r["step"]: r for r in rows if "eval_success" in r}
    assert 10 in evals, rows  # the final step is always evaluated when due
    assert all(0 <= r["eval_success"] <= 1 and "eval_success/drawer-close-v3" in r for r in evals.values())
    # the run's rule reaches the child: both rules logged, the deciding one as eval_success
    assert all(r["eval_success_rule"] == "last" and r["eval_success"] == r["eval_success_last"]
               and r["eval_success_any"] >= r["eval_success_last"] for r in evals.values()), evals
    assert (run / "evals" / "step_00000010" / "results.json").exists()
    assert max(r["step"] for r in rows if "loss" in r) == 10


def test_eval_during_training_refuses_a_suite_without_simulator(tmp_path):
    from baku.config import ConfigError, apply_overrides, preset
    from baku.data.synthetic import make_toy_dataset
    from baku.train.loop import train

    data = make_toy_dataset(tmp_path / "toy", episodes_per_task=2)
    cfg = apply_overrides(preset("tiny"), [f"data.path={data}", "train.steps=2", f"train.out_dir={tmp_path}",
                                           "train.progress=false", "train.eval_every=1"])
    with pytest.raises(ConfigError, match="eval_every"):
        train(cfg)


# --- the suite-generic runner, on a fake two-camera suite of one env per process ------------------------------

FAKE_TASKS = {"bowl-a": "pick up the bowl", "bowl-b": "pick up the bowl", "plate": "put the plate away"}


class FakeEnv(SuiteEnv):
    live = 0
    most_live = 0

    def __init__(self, task: TaskInfo, image_size: int, images: bool):
        self.task, self.image_size = task, image_size
        self.cameras = ["agentview", "eye_in_hand"] if images else []
        self.t = 0
        FakeEnv.live += 1
        FakeEnv.most_live = max(FakeEnv.most_live, FakeEnv.live)

    def _obs(self):
        return {"images": {c: np.zeros((self.image_size, self.image_size, 3), np.uint8) for c in self.cameras},
                "proprio": np.zeros(2, np.float32), "state": np.zeros(2, np.float32),
                "instruction": self.task.instruction}

    def reset(self, seed: int):
        self.t = 0
        return self._obs()

    def step(self, action):
        self.t += 1
        return self._obs(), False, {}

    def expert_action(self):
        return np.zeros(2, np.float32)

    def close(self):
        FakeEnv.live -= 1


class FakeSuite(Suite):
    name, action_dim, action_meaning, fps = "fakesim", 2, ["a", "b"], 10.0
    max_horizon, default_episodes, envs_per_process = 20, 3, 1

    def task_names(self):
        return list(FAKE_TASKS)

    def task_sets(self):
        return {"all": list(FAKE_TASKS)}

    def task(self, name):
        if name not in FAKE_TASKS:
            raise SuiteError(f"unknown task {name}")
        return TaskInfo(name=name, instruction=FAKE_TASKS[name], camera="agentview", horizon=4)

    def cameras_for(self, task):
        return ["agentview", "eye_in_hand"]

    def make_env(self, task, image_size=128, render="fast", camera=None, images=True):
        return FakeEnv(self.task(task), image_size, images)


class FakePolicy:
    """The parts of ``baku.policy.Policy`` the runner uses; records the env ids of every call."""

    def __init__(self, cameras=("agentview", "eye_in_hand"), image_size=16, tasks_info=True,
                 instructions=("pick up the bowl",)):
        info = {"suite": "fakesim", "image_size": image_size}
        if tasks_info:
            info["tasks_info"] = {t: {"name": t, "instruction": i} for t, i in FAKE_TASKS.items()}
        self.cfg = SimpleNamespace(suite="fakesim", model=SimpleNamespace(prompt="text"))
        self.meta = {"path": "fake", "step": 0, "dataset": {"info": info}}
        self.spec = SimpleNamespace(instructions=list(instructions), image_size=image_size, fps=10.0)
        self.model = SimpleNamespace(cameras=list(cameras))
        self.mode, self.calls = "exp", []

    def reset(self, num_envs=None, env_ids=None):
        pass

    def act(self, batch, env_ids):
        assert all(len(v) == len(env_ids) for v in batch["images"].values())
        self.calls.append(list(env_ids))
        return np.zeros((len(env_ids), 2), np.float32)


@pytest.fixture
def fakesim(monkeypatch):
    from baku.suites import base

    monkeypatch.setitem(base._SUITES, "fakesim", FakeSuite)
    FakeEnv.live = FakeEnv.most_live = 0


def _run(policy, **kw):
    from baku.eval.runner import EvalConfig, evaluate_policy

    return evaluate_policy(policy, EvalConfig(**{"workers": 0, "videos": 0, "progress": False, **kw}))


def test_simulated_suites_come_from_the_registry(fakesim):
    from baku.suites import _MODULES, is_simulated, suite_names

    assert suite_names()[:len(_MODULES)] == list(_MODULES) and "fakesim" in suite_names()
    assert is_simulated("fakesim") and not is_simulated("xarm")


def test_protocol_from_the_suite_and_tasks_from_tasks_info(fakesim):
    res = _run(FakePolicy())
    # both tasks of the shared instruction, from tasks_info (an instruction -> task map would keep one)
    assert list(res["tasks"]) == ["bowl-a", "bowl-b"]
    assert res["episodes_per_task"] == 3 and all(r["episodes"] == 3 for r in res["tasks"].values())
    assert res["timing"]["envs"] == 1 and FakeEnv.most_live == 1  # envs_per_process: one env in this process
    assert res["settings"]["inference"] == "exact"  # one env per process: exact inference costs nothing
    assert _run(FakePolicy(), horizon=20)["tasks"]["bowl-a"]["mean_length"] == 20
    with pytest.raises(SuiteError, match=r"\[1, 20\]"):
        _run(FakePolicy(), horizon=21)
    with pytest.raises(SuiteError, match="at most 1 env.*--workers 2"):
        _run(FakePolicy(), envs=2)


def test_shared_instruction_without_tasks_info_asks_for_tasks(fakesim):
    with pytest.raises(SuiteError, match="bowl-a, bowl-b.*--tasks"):
        _run(FakePolicy(tasks_info=False))
    res = _run(FakePolicy(tasks_info=False), tasks="bowl-b", episodes=1)
    assert list(res["tasks"]) == ["bowl-b"]
    res = _run(FakePolicy(tasks_info=False, instructions=["put the plate away"]), episodes=1)
    assert list(res["tasks"]) == ["plate"]  # one task per instruction: no --tasks needed


def test_cameras_and_image_size_must_fit_the_suite(fakesim):
    with pytest.raises(SuiteError, match="cameras pixels.*renders cameras agentview, eye_in_hand, not pixels"):
        _run(FakePolicy(cameras=["pixels"]))
    with pytest.raises(SuiteError, match="4x4 images.*8 to 1024"):
        _run(FakePolicy(image_size=4))


def test_exact_inference_calls_the_policy_one_env_at_a_time(fakesim, monkeypatch):
    from baku.eval.runner import EvalConfig, env_slots

    monkeypatch.setattr(FakeSuite, "envs_per_process", None)
    batched, exact = FakePolicy(), FakePolicy()
    _run(batched, envs=3, episodes=3, exact=False)
    _run(exact, envs=3, episodes=3)  # no longer one env per process: exact only when asked
    assert max(map(len, batched.calls)) == 3 and max(map(len, exact.calls)) == 3
    one = FakePolicy()
    res = _run(one, envs=3, episodes=3, exact=True)
    assert res["settings"]["inference"] == "exact" and set(map(len, one.calls)) == {1}
    assert len(one.calls) == len(batched.calls) * 3  # every step of every env, singly
    assert env_slots(FakeSuite(), EvalConfig(workers=3), 100) == (10, 3)
    monkeypatch.setattr(FakeSuite, "envs_per_process", 2)
    assert env_slots(FakeSuite(), EvalConfig(workers=3), 100) == (6, 3)
    assert env_slots(FakeSuite(), EvalConfig(workers=0), 100) == (2, 0)
