"""Learning curves: the training clock is logged and continues across a resume; success is plotted
against training minutes when the run evaluated."""

from __future__ import annotations

import json

import pytest

from baku.config import apply_overrides, preset
from baku.data.synthetic import make_toy_dataset
from baku.eval.report import success_curve, success_points


def _rows(run):
    return [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines() if x.strip()]


def test_training_clock_is_logged_and_continues_on_resume(tmp_path):
    from baku.train.loop import train

    data = make_toy_dataset(tmp_path / "toy", episodes_per_task=3, image_size=32)
    cfg = apply_overrides(preset("tiny"), [f"data.path={data}", "train.steps=4", "train.batch_size=4",
                                           "train.log_every=2", f"train.out_dir={tmp_path}", "train.run_name=r",
                                           "train.progress=false", "data.val_fraction=0", "model.n_layer=1"])
    run = train(cfg)
    first = [r["train_s"] for r in _rows(run) if "train_s" in r]
    assert len(first) == 2 and 0 < first[0] < first[1]
    train(apply_overrides(cfg, ["train.steps=6"]), resume=str(run))
    after = [r["train_s"] for r in _rows(run) if "train_s" in r]
    assert len(after) == 3 and after[2] > first[1]  # continued, not restarted at 0


def test_success_curve_maps_eval_steps_to_training_minutes(tmp_path):
    log = tmp_path / "log.jsonl"
    rows = [{"step": 100, "loss": 1.0, "train_s": 60.0}, {"step": 200, "loss": 0.5, "train_s": 180.0},
            {"step": 200, "eval_step": 200, "eval_success": 0.4}, {"step": 100, "eval_step": 100, "eval_success": 0.1}]
    log.write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    pts = success_points(rows)
    assert pts["eval_success"] == [(1.0, 0.1), (3.0, 0.4)]  # step 100 -> 60 s, step 200 -> 180 s
    assert pts["eval_success_last"] == []
    out = success_curve(log, tmp_path / "curve.png")
    assert out and (tmp_path / "curve.png").stat().st_size > 1000
    log.write_text("\n".join(json.dumps(r) for r in rows[:2]) + "\n")
    assert success_curve(log, tmp_path / "none.png") is None and not (tmp_path / "none.png").exists()


def test_checkpoint_curve_places_each_evaluation_at_its_training_minute(tmp_path, import_benchmark):
    """Post-hoc curve of a resumed run: the clock continues across the resume, each evaluation JSON shape
    (``baku eval --json``: step; benchmarks/metaworld.py: steps) lands at its own step's minute, and the two
    success rules keep their own rates."""
    bench = import_benchmark("checkpoint_curve")
    log = tmp_path / "log.jsonl"
    rows = [{"step": 0, "train_s": 0.0}, {"step": 24000, "train_s": 5400.0},  # first run: 90 min
            {"step": 32000, "train_s": 7200.0}, {"step": 44000, "train_s": 10800.0}]  # resumed: 120 -> 180 min
    log.write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    e24 = {"step": 24000, "success_rule": "last",
           "by_rule": {"any": {"rate": 0.61, "ci95": [0.56, 0.66]}, "last": {"rate": 0.42, "ci95": [0.37, 0.47]}}}
    e44 = {"steps": 44000, "success_rule": "last",
           "by_rule": {"any": {"rate": 0.72, "ci95": [0.67, 0.76]}, "last": {"rate": 0.55, "ci95": [0.50, 0.60]}}}
    e28 = {"step": 28000, "by_rule": {"last": {"rate": 0.47, "ci95": [0.42, 0.52]}}}  # between two clock rows
    files = []
    for name, d in (("e44.json", e44), ("e24.json", e24), ("e28.json", e28)):
        (tmp_path / name).write_text(json.dumps(d))
        files.append(str(tmp_path / name))
    out = tmp_path / "curve"
    assert bench.main(["--log", str(log), "--evals", *files, "--out", str(out)]) == 0
    rec = json.loads((out / "curve.json").read_text())
    got = [(p["step"], p["train_min"], {r: v["rate"] for r, v in p["rules"].items()}) for p in rec["points"]]
    assert got == [(24000, 90.0, {"any": 0.61, "last": 0.42}), (28000, 105.0, {"last": 0.47}),
                   (44000, 180.0, {"any": 0.72, "last": 0.55})]
    assert (out / "success_vs_minutes.png").stat().st_size > 1000


def test_checkpoint_curve_refuses_an_evaluation_the_log_cannot_place(tmp_path, import_benchmark):
    bench = import_benchmark("checkpoint_curve")
    rows = [{"step": 100, "train_s": 60.0}, {"step": 200, "train_s": 120.0}]
    with pytest.raises(ValueError, match="step 300 is past the log's last clocked step 200"):
        bench.curve(rows, [bench.eval_point({"step": 300, "by_rule": {"any": {"rate": 0.5}}}, "e.json")])
    with pytest.raises(ValueError, match="e.json: no checkpoint step"):
        bench.eval_point({"by_rule": {"any": {"rate": 0.5}}}, "e.json")
    with pytest.raises(ValueError, match="no training clock"):
        bench.curve([{"step": 100, "loss": 1.0}], [bench.eval_point({"step": 100, "by_rule": {"any": {"rate": 0.5}}},
                                                                   "e.json")])


def test_checkpoint_curve_of_a_dmc_run_with_three_checkpoints(tmp_path, import_benchmark):
    """DMC is scored by normalized return: three checkpoints' `baku eval --json` land at their training minutes
    with the suite mean and its t interval; success rules do not appear."""
    bench = import_benchmark("checkpoint_curve")
    log = tmp_path / "log.jsonl"
    log.write_text("".join(json.dumps({"step": s, "train_s": 1.5 * s}) + "\n" for s in (0, 2000, 4000, 6000)))
    files = []
    for step, mean in ((2000, 0.21), (6000, 0.58), (4000, 0.44)):
        d = {"metric": "normalized_return", "step": step, "by_rule": None,
             "mean": {"rate": mean, "ci95": [mean - 0.05, mean + 0.05], "episodes": 90, "successes": None}}
        (tmp_path / f"e{step}.json").write_text(json.dumps(d))
        files.append(str(tmp_path / f"e{step}.json"))
    out = tmp_path / "curve"
    assert bench.main(["--log", str(log), "--evals", *files, "--out", str(out)]) == 0
    rec = json.loads((out / "curve.json").read_text())
    got = [(p["step"], p["train_min"], p["rules"]["return"]["rate"], set(p["rules"])) for p in rec["points"]]
    assert got == [(2000, 50.0, 0.21, {"return"}), (4000, 100.0, 0.44, {"return"}), (6000, 150.0, 0.58, {"return"})]
    assert (out / "success_vs_minutes.png").stat().st_size > 1000
    with pytest.raises(ValueError, match="without its 'mean'"):
        bench.eval_point({"metric": "normalized_return", "step": 1}, "e.json")
