"""Learning curves: the training clock is logged and continues across a resume; success is plotted
against training minutes when the run evaluated."""

from __future__ import annotations

import json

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
