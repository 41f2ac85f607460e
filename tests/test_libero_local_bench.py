"""``benchmarks/libero.py local``: the plan (--dry-run) names each stage's command, input, output and estimate; a
stage whose output is complete is skipped; the report puts the experts' success beside each method's with Wilson
intervals. Fake stage outputs only: no simulator, no training."""

from __future__ import annotations

import argparse
import importlib.util
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from baku.data.store import DatasetWriter, Episode
from baku.eval.stats import wilson

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "libero_local.py"
TASKS = {"put_the_bowl_on_the_plate": 300, "pick_up_the_milk_and_place_it_in_the_basket": 280}
HELPERS = {"load_info": lambda: {"load1": 0.5}, "machine_info": lambda: {"cpu": "Test CPU", "cores": 2},
           "quiet_label": lambda b, a, own_threads: {"label": "quiet (test)", "own_threads": own_threads}}


@pytest.fixture(scope="module")
def ll():
    spec = importlib.util.spec_from_file_location("libero_local_under_test", BENCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def args_for(out, **kw):
    base = dict(tasks="libero_goal:8,libero_object:7", demos=10, image_size=128, render="lowpoly", minutes=30.0,
                methods="baku", episodes=50, workers=2, out=str(out), dry_run=False)
    return argparse.Namespace(**{**base, **kw})


def never(cmd):
    raise AssertionError(f"ran {cmd}")


def test_task_sets_can_be_listed_together():
    from baku.suites import get_suite

    suite = get_suite("libero")
    both = suite.resolve_tasks("libero_object,libero_spatial,libero_goal")
    sets = suite.task_sets()
    assert both == [*sets["libero_object"], *sets["libero_spatial"], *sets["libero_goal"]] and len(set(both)) == 30
    assert suite.resolve_tasks("libero_10:0,libero_goal")[1:] == list(sets["libero_goal"])


def test_dry_run_prints_every_stage_and_runs_nothing(ll, tmp_path, capsys):
    assert ll.local(args_for(tmp_path, dry_run=True), TASKS, HELPERS, run=never) is None
    out = capsys.readouterr().out
    for stage, words in [("collect", ["collect libero --tasks libero_goal:8,libero_object:7 --demos 10 --image-size "
                                      "128 --render lowpoly --workers 2 --out"]),
                         ("import", [f"import libero {tmp_path}/demos --out {tmp_path}/data"]),
                         ("train", ["train libero", "train.time_limit_min=30", f"data.path={tmp_path}/data"]),
                         ("eval", [f"eval {tmp_path}/runs/baku --episodes 50 --workers 2"])]:
        assert f"] {stage}: ~" in out and all(w in out for w in words), stage
    assert "13.1 env steps/s" in out and "to run: ~" in out and "needs: the LIBERO simulator" in out
    assert not tmp_path.joinpath("local.json").exists()


def test_dry_run_with_baselines_plans_one_compare(ll, tmp_path, capsys):
    ll.local(args_for(tmp_path, dry_run=True, methods="baku,rt1,mtact"), TASKS, HELPERS, run=never)
    out = capsys.readouterr().out
    assert "[4/3]" not in out and "] compare: ~" in out and "] eval:" not in out
    assert f"compare libero data.path={tmp_path}/data train.time_limit_min=30" in out
    with pytest.raises(SystemExit, match="--methods"):
        ll.local(args_for(tmp_path, dry_run=True, methods="baku,octo"), TASKS, HELPERS, run=never)


def fake_outputs(out: Path, methods=("baku",)):
    """What each stage leaves when complete: expert_success.json, the dataset, a run at its budget, results."""
    t1, t2 = TASKS
    (out / "demos").mkdir(parents=True)
    (out / "demos" / "expert_success.json").write_text(json.dumps({"tasks": {
        t1: {"attempts": 12, "successes": 10, "status": "complete"},
        t2: {"attempts": 30, "successes": 4, "status": "short: 4/10 within 30 attempts"}}}))
    with DatasetWriter(out / "data", meta={"suite": "libero"}) as w:  # a real (tiny) dataset: its own completion marker
        w.add(Episode(actions=np.zeros((3, 7), np.float32), instruction="put the bowl on the plate", task=t1,
                      images={"agentview": np.zeros((3, 8, 8, 3), np.uint8)}))
    ev = {t1: {"successes": 20, "episodes": 50, "rate": 0.4, "ci95": list(wilson(20, 50))},
          t2: {"successes": 0, "episodes": 50, "rate": 0.0, "ci95": list(wilson(0, 50))}}
    if methods == ("baku",):
        run = out / "runs" / "baku"
        (run / "checkpoints" / "latest").mkdir(parents=True)
        (run / "config.json").write_text(json.dumps({"train": {"steps": 600000}}))
        (run / "log.jsonl").write_text(json.dumps({"step": 900, "train_s": 1800.2}) + "\n")
        (out / "runs" / "baku-eval").mkdir()
        (out / "runs" / "baku-eval" / "results.json").write_text(json.dumps({"episodes_per_task": 50, "tasks": ev}))
    else:
        (out / "compare").mkdir()
        ms = [{"method": ll_label, "arch": a, "success": 0.2, "tasks": ev} for a, ll_label in
              (("baku", "BAKU"), ("rt1", "RT-1"), ("mtact", "MT-ACT"))]
        ms[1]["tasks"] = {t1: {"episodes": 50, "rate": 0.1, "ci95": list(wilson(5, 50))}}  # compare.json: no counts
        (out / "compare" / "compare.json").write_text(json.dumps({"methods": ms}))


def test_complete_stages_are_skipped_and_the_table_pairs_expert_and_policy(ll, tmp_path, capsys):
    fake_outputs(tmp_path)
    body = ll.local(args_for(tmp_path), TASKS, HELPERS, run=never)
    out = capsys.readouterr().out
    assert out.count("skipped") == 4 and "to run: ~0 s" in out
    t1, t2 = TASKS
    lo, hi = wilson(10, 12)
    md = (tmp_path / "local.md").read_text()
    assert f"| {t1} | 0.83 [{lo:.2f}, {hi:.2f}] (n=12) | 0.40 [{wilson(20, 50)[0]:.2f}, " in md
    assert f"| {t2} | 0.13 [" in md and "; short: 4/10 within 30 attempts | 0.00 [0.00, " in md
    pooled = wilson(14, 42)
    assert f"| **all (pooled)** | 0.33 [{pooled[0]:.2f}, {pooled[1]:.2f}] (n=42) | 0.20 [" in md
    assert "Test CPU (quiet (test))" in md and "| collect | — | `" in md
    saved = json.loads((tmp_path / "local.json").read_text())
    assert saved == json.loads(json.dumps(body, default=str))
    assert saved["machine"]["cpu"] == "Test CPU" and saved["load"]["own_threads"] == 2 and saved["command"]
    row = saved["tasks"][0]
    assert row["expert"]["ci95"] == pytest.approx([lo, hi]) and row["baku"]["successes"] == 20
    assert [s["name"] for s in saved["stages"]] == ["collect", "import", "train", "eval"]


def test_compare_methods_table_and_missing_cells(ll, tmp_path):
    fake_outputs(tmp_path, methods=("baku", "rt1", "mtact"))
    ll.local(args_for(tmp_path, methods="baku,rt1"), TASKS, HELPERS, run=never)
    md = (tmp_path / "local.md").read_text()
    assert "| task | expert (kept / attempts) | BAKU | RT-1 |" in md and "MT-ACT |" not in md
    t1, t2 = TASKS
    row2 = next(ln for ln in md.splitlines() if ln.startswith(f"| {t2} |"))
    assert row2.endswith("| — |")  # RT-1 has no result for this task
    saved = json.loads((tmp_path / "local.json").read_text())
    assert saved["tasks"][0]["rt1"]["successes"] == 5  # counted from rate x episodes


def test_stages_run_in_order_and_a_short_collection_goes_on(ll, tmp_path, capsys):
    ran, clock = [], iter(range(0, 10000, 7))

    def run(cmd):
        ran.append(cmd[3])
        if cmd[3] == "collect":  # the collection ends with one task short: exit 1, both tasks in the summary
            fake_outputs(tmp_path)  # (the later stages were planned before: they run all the same)
            return 1
        return 0

    ll.local(args_for(tmp_path), TASKS, HELPERS, run=run, now=lambda: float(next(clock)))
    assert ran == ["collect", "import", "train", "eval"]
    out = capsys.readouterr().out
    assert "[1/4] collect: ~" in out and "ETA" in out and "collect: exit 1 after 7 s" in out
    assert json.loads((tmp_path / "local_stages.json").read_text()) == {"collect": 7, "import": 7, "train": 7,
                                                                      "eval": 7}
    with pytest.raises(SystemExit, match="import failed"):
        shutil.rmtree(tmp_path / "data")
        ll.local(args_for(tmp_path), TASKS, HELPERS, run=lambda cmd: 2)


def test_set_overrides_reach_the_train_and_compare_commands(ll, tmp_path, capsys):
    sets = ["model.encoder_width=32", "model.trunk=mlp"]
    ll.local(args_for(tmp_path, dry_run=True, set=sets), TASKS, HELPERS, run=never)
    assert "train.time_limit_min=30 model.image_size=128 model.encoder_width=32 model.trunk=mlp" in capsys.readouterr().out
    ll.local(args_for(tmp_path, dry_run=True, set=sets, methods="baku,rt1"), TASKS, HELPERS, run=never)
    assert "model.encoder_width=32 model.trunk=mlp --episodes 50" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="KEY=VALUE"):
        ll.local(args_for(tmp_path, dry_run=True, set=["model.trunk"]), TASKS, HELPERS, run=never)


def test_stage_seconds_are_kept_when_a_later_stage_fails_and_summed_over_calls(ll, tmp_path):
    clock = iter(range(0, 10000, 5))

    def run(cmd):  # collect and import succeed, train fails: the first call stops there
        if cmd[3] == "collect":
            fake_outputs(tmp_path)
            shutil.rmtree(tmp_path / "data")
            shutil.rmtree(tmp_path / "runs")
        return 2 if cmd[3] == "train" else 0

    with pytest.raises(SystemExit, match="train failed"):
        ll.local(args_for(tmp_path), TASKS, HELPERS, run=run, now=lambda: float(next(clock)))
    stages = tmp_path / "local_stages.json"
    assert json.loads(stages.read_text()) == {"collect": 5, "import": 5, "train": 5}
    with pytest.raises(SystemExit, match="train failed"):  # resumed: collect done; import again (no dataset)
        ll.local(args_for(tmp_path), TASKS, HELPERS, run=run, now=lambda: float(next(clock)))
    assert json.loads(stages.read_text()) == {"collect": 5, "import": 10, "train": 10}
