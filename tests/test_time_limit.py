"""train.time_limit_min stops a run at the step its training clock runs out, saves it, and a resumed run
with the clock already spent trains nothing; ``baku demo`` plans that limit from its --minutes budget.

The training clock is simulated (every reading advances it by 1 s), so the step where the limit bites
is known exactly and no test depends on this machine's speed.
"""

from __future__ import annotations

import json

import pytest

from baku.config import ConfigError, apply_overrides, preset
from baku.train import loop
from baku.train.checkpoint import trained_steps

from conftest import TINY


@pytest.fixture
def simulated_clock(monkeypatch):
    t = {"now": 0.0}

    def clock():
        t["now"] += 1.0
        return t["now"]

    monkeypatch.setattr(loop, "_clock", clock)
    return t


def _cfg(data, out, extra):
    return apply_overrides(preset("tiny"), [f"data.path={data}", f"train.out_dir={out}", "train.run_name=r",
                                            "train.steps=200", *TINY, *extra])


def test_limit_stops_and_saves_at_the_step_reached(toy_dataset, tmp_path, simulated_clock):
    # Readings: 1 at the start (t_clock), then one per step for the limit and one per log row (every 10
    # steps); a 0.5-min limit (30 s) is crossed after 27 steps: 1 + 27 + 2 log rows = 30.
    run = loop.train(_cfg(toy_dataset, tmp_path, ["train.time_limit_min=0.5"]))
    reached = trained_steps(run)
    assert 20 < reached < 40, reached
    rows = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    assert rows[-1]["step"] == reached  # the last step is logged and saved, not lost
    assert rows[-1]["train_s"] >= 29

    # Resuming with the clock spent trains nothing more.
    again = loop.train(_cfg(toy_dataset, tmp_path, ["train.time_limit_min=0.5"]), resume=run)
    assert trained_steps(again) == reached


def test_no_limit_trains_every_step(toy_dataset, tmp_path, simulated_clock):
    run = loop.train(_cfg(toy_dataset, tmp_path, ["train.steps=40"]))
    assert trained_steps(run) == 40


def test_negative_limit_is_rejected_naming_the_key():
    with pytest.raises(ConfigError, match="train.time_limit_min"):
        apply_overrides(preset("tiny"), ["train.time_limit_min=-1"])


def test_demo_plans_training_from_the_budget(tmp_path):
    from baku.demo import BudgetError, DemoConfig, eval_reserve_s, plan_training

    tasks = ["reach-v3", "push-v3"]
    reserve = eval_reserve_s(tasks, 10, 2, collect_steps_per_s=100.0, render="fast")
    dc = DemoConfig(out=str(tmp_path), minutes=20.0, episodes=10, workers=2, render="fast")
    plan = plan_training(dc, tmp_path, elapsed_s=120.0, tasks=tasks, collect_rate=100.0)
    assert plan["time_limit_min"] == pytest.approx((20 * 60 - 120 - reserve) / 60, abs=0.01)
    # A re-run keeps the first plan (collection is then instant, so re-planning would train longer).
    assert plan_training(dc, tmp_path, elapsed_s=1.0, tasks=tasks, collect_rate=0.0) == plan
    # Full horizons at 45% of the collection rate, plus the fixed margin.
    from baku.suites import get_suite

    steps = 10 * sum(get_suite("metaworld").task(t).horizon for t in tasks)
    assert reserve == pytest.approx(steps / 45.0 + 45.0)
    # No measured collection rate (a reused dataset that recorded none): 20 steps/s per worker.
    assert eval_reserve_s(tasks, 10, 2, collect_steps_per_s=0.0, render="fast") == pytest.approx(steps / 40.0 + 45.0)
    # lowpoly collects faster than it evaluates: a quarter of its collection rate
    assert eval_reserve_s(tasks, 10, 2, 100.0, render="lowpoly") == pytest.approx(steps / 25.0 + 45.0)
    (tmp_path / "low").mkdir()
    low = plan_training(DemoConfig(out=str(tmp_path / "low"), minutes=20.0, episodes=10, workers=2, render="lowpoly"),
                        tmp_path / "low", elapsed_s=120.0, tasks=tasks, collect_rate=100.0)
    assert low["eval_reserve_s"] == pytest.approx(steps / 25.0 + 45.0, abs=0.1)
    with pytest.raises(BudgetError, match="--minutes 2 leaves"):
        plan_training(DemoConfig(minutes=2.0), tmp_path / "other", 100.0, tasks, 100.0)


def test_progress_under_a_limit_shows_time_left_not_the_step_total(toy_dataset, tmp_path, simulated_clock, capsys):
    """With a time limit the run ends long before train.steps: the bar must not print that total (with its
    ETA of hours) but the steps done and the minutes left, the clock's limit being the nearer end here."""
    cfg = apply_overrides(preset("tiny"), [f"data.path={toy_dataset}", f"train.out_dir={tmp_path}",
                                           "train.run_name=p", "train.steps=99999", "train.log_every=10",
                                           "train.progress=true", "train.time_limit_min=0.5"])
    loop.train(cfg)
    err = capsys.readouterr().err
    assert "99999" not in err
    lefts = [float(x.split("min")[0]) for x in err.split("left=")[1:]]
    assert lefts and all(0.0 <= x <= 0.5 for x in lefts), lefts
    assert lefts[-1] < lefts[0]  # counts down with the simulated clock


def test_progress_without_a_limit_counts_to_the_step_total(toy_dataset, tmp_path, simulated_clock, capsys):
    cfg = apply_overrides(preset("tiny"), [f"data.path={toy_dataset}", f"train.out_dir={tmp_path}",
                                           "train.run_name=q", "train.steps=30", "train.log_every=10",
                                           "train.progress=true"])
    loop.train(cfg)
    err = capsys.readouterr().err
    assert "/30" in err and "left=" not in err


def test_ablation_rows_trained_to_their_minutes_are_reused_with_their_evaluation(toy_dataset, tmp_path,
                                                                                simulated_clock, monkeypatch):
    """A row stopped by train.time_limit_min is finished (a resumed run would train nothing): a re-run of
    ``baku ablate`` / ``baku compare`` neither trains it again nor evaluates it again."""
    import baku.eval.runner as runner
    from baku.ablate import run_group

    calls = []

    def fake_eval(path, out=None, **kw):  # writes what evaluate_checkpoint writes, without a simulator
        calls.append(str(path))
        res = {"mean": {"rate": 0.5, "ci95": [0.1, 0.9], "episodes": 2}, "success_rule": "any"}
        out.mkdir(parents=True, exist_ok=True)
        (out / "results.json").write_text(json.dumps(res))
        return res

    monkeypatch.setattr(runner, "evaluate_checkpoint", fake_eval)
    base = apply_overrides(preset("tiny"), [f"data.path={toy_dataset}", "train.steps=200", *TINY,
                                            "train.time_limit_min=0.5"])
    out = tmp_path / "abl"
    first = run_group("film", base, out, {"episodes": 2}, log=lambda *a: None)
    steps = [trained_steps(r["run"]) for r in first["rows"]]
    assert all(0 < s < 200 for s in steps) and calls == [r["run"] for r in first["rows"]]
    calls.clear()
    logs: list[str] = []
    again = run_group("film", base, out, {"episodes": 2}, log=logs.append)
    assert calls == [] and sum("reusing" in line for line in logs) == 2, logs
    assert [trained_steps(r["run"]) for r in again["rows"]] == steps
    assert [r["train_s"] for r in again["rows"]] == [r["train_s"] for r in first["rows"]]
