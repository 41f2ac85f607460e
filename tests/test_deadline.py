"""train.time_reserve_s: a time-limited run whose steps become slower stops early by the reserve's growth, so
that the work the budget keeps for after training (baku demo's evaluation) still fits.

Clocks are simulated: a step costs a known number of seconds, so the stop is known exactly and no test
depends on this machine's speed.
"""

from __future__ import annotations

import json

import pytest

from baku.config import ConfigError, apply_overrides, preset
from baku.train import deadline as D
from baku.train import loop
from baku.train.checkpoint import trained_steps

from conftest import tiny_cfg


def _run(limit_min: float, reserve_s: float, seconds_per_step, earlier_limit_s=None, max_steps=100_000):
    """Step a Deadline with step i costing seconds_per_step(i); returns (steps run, clock at the stop, deadline)."""
    now = {"t": 0.0}
    dl = D.Deadline(limit_min, reserve_s, 0.0, lambda: now["t"], 0.0, earlier_limit_s=earlier_limit_s)
    for i in range(max_steps):
        now["t"] += seconds_per_step(i)
        if dl.out_of_time(i + 1):
            return i + 1, now["t"], dl
    raise AssertionError("never out of time")


def test_a_steady_run_trains_to_the_planned_limit():
    steps, t, dl = _run(10, 200, lambda i: 1.0)
    assert t == pytest.approx(600.0) and steps == 600
    assert dl.slowdown() == 1.0


def test_steps_twice_as_slow_stop_the_run_early_by_the_reserve():
    # 1 s a step for 5 minutes (the baseline is measured over the first 2), then 2 s a step.
    steps, t, dl = _run(10, 200, lambda i: 1.0 if i < 300 else 2.0)
    assert dl.baseline == pytest.approx(1.0)
    assert dl.slowdown() == pytest.approx(2.0, abs=0.1)  # the window still held a few fast steps at the stop
    # 600 s planned, minus the reserve's growth: 200 * (2 - 1) = 400 s, reached once the recent window
    # (RECENT_S = 120 s from t = 300) holds slow steps only.
    assert 400.0 <= t <= 300 + D.RECENT_S + 2, t
    # Without a reserve the same slowdown trains to the planned limit.
    assert _run(10, 0, lambda i: 1.0 if i < 300 else 2.0)[1] == pytest.approx(600.0, abs=2.0)


def test_a_faster_machine_never_trains_past_the_limit_and_a_stall_is_bounded():
    assert _run(10, 200, lambda i: 1.0 if i < 300 else 0.5)[1] == pytest.approx(600.0, abs=1.0)
    _, t, dl = _run(10, 100, lambda i: 1.0 if i < 200 else 20.0)
    assert dl.slowdown() == D.MAX_SLOWDOWN
    assert t >= 600 - 100 * (D.MAX_SLOWDOWN - 1) - 20


def test_a_resumed_run_keeps_the_limit_it_had_reached():
    steps, t, _ = _run(10, 200, lambda i: 1.0, earlier_limit_s=450.0)
    assert t == pytest.approx(450.0)
    # Without a reserve the earlier limit does not apply (no slowdown was ever scaled).
    assert _run(10, 0, lambda i: 1.0, earlier_limit_s=450.0)[1] == pytest.approx(600.0)


def test_negative_reserve_is_rejected_naming_the_key():
    with pytest.raises(ConfigError, match="train.time_reserve_s"):
        apply_overrides(preset("tiny"), ["train.time_reserve_s=-5"])


@pytest.fixture
def slowing_clock(monkeypatch):
    """The trainer's clock: each reading advances 5 s for the first 60 readings, then 10 s (steps twice as slow)."""
    t = {"now": 0.0, "n": 0}

    def clock():
        t["n"] += 1
        t["now"] += 5.0 if t["n"] <= 60 else 10.0
        return t["now"]

    monkeypatch.setattr(loop, "_clock", clock)
    return t


def _cfg(data, out, extra):
    return tiny_cfg(data, out, extra, steps=400)


def test_training_stops_early_when_its_steps_slow_down(toy_dataset, tmp_path, slowing_clock, capsys):
    # 10 min planned; 150 s kept for after training. The clock's readings (one per step, one per log row of
    # 10 steps) run at 5.5 s a step, then 11: the slowdown is 2, so the run stops at ~600 - 150 = 450 s, or a
    # few steps later (the recent rate, over 120 s of these coarse steps, takes a while to reach 2).
    run = loop.train(_cfg(toy_dataset, tmp_path, ["train.time_limit_min=10", "train.time_reserve_s=150"]))
    rows = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    last = rows[-1]
    assert last["step"] == trained_steps(run)
    assert 440 <= last["train_s"] <= 520, last
    assert last["deadline_slowdown"] == pytest.approx(2.0, abs=0.2)
    assert last["deadline_limit_s"] == pytest.approx(600 - 150 * (last["deadline_slowdown"] - 1), abs=1.0)
    assert "slower than in this run's first minutes" in capsys.readouterr().out

    # Re-running the stopped run does not train on to the planned 10 minutes.
    slowing_clock["n"] = 0
    again = loop.train(_cfg(toy_dataset, tmp_path, ["train.time_limit_min=10", "train.time_reserve_s=150"]),
                       resume=run)
    assert trained_steps(again) <= last["step"] + 1


def test_without_a_reserve_the_same_slowdown_trains_to_the_limit(toy_dataset, tmp_path, slowing_clock):
    run = loop.train(_cfg(toy_dataset, tmp_path, ["train.time_limit_min=10"]))
    rows = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    assert rows[-1]["train_s"] >= 600
    assert "deadline_slowdown" not in rows[-1]


def test_demo_passes_its_evaluation_reserve_and_reports_an_early_stop(tmp_path):
    from baku.demo import DemoConfig, _deadline_text, train_config

    cfg, _ = train_config(DemoConfig(), tmp_path / "data", tmp_path, 20.0, precision=("fp32", "test"), reserve_s=250.0)
    assert cfg.train.time_reserve_s == 250.0 and cfg.train.time_limit_min == 20.0
    s = {"budget": {"time_limit_min": 20.0}, "deadline": {"train_s": 1020.0, "limit_s": 1020.0, "slowdown": 1.72}}
    text = _deadline_text(s)
    assert "stopped at 17.0 min" in text and "1.72x slower" in text
    assert _deadline_text({**s, "deadline": {"train_s": 1200.0, "limit_s": 1200.0, "slowdown": 1.0}}) == ""
    assert _deadline_text({**s, "deadline": None}) == ""
