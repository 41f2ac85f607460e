"""Closed-loop evaluation of a tiny Meta-World policy: report files, seeds, worker processes, bad input."""

from __future__ import annotations

import json

import pytest

pytest.importorskip("metaworld")

from baku.suites.base import DEMO_SEEDS, EVAL_SEEDS  # noqa: E402


@pytest.fixture(scope="module")
def mw_checkpoint(tmp_path_factory):
    """A tiny BAKU trained for a few steps on 2 real drawer-close demos at 32x32."""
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
