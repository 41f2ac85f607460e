"""baku.train.contention: the thread governor's decisions from synthetic /proc readings and step times.

A simulated machine advances a fake clock per step and accumulates busy CPU-seconds (ours plus the
other processes') and our own CPU-seconds, so no test depends on the real machine's load or speed.
"""

from __future__ import annotations

import pytest

from baku.config import ConfigError, apply_overrides, preset
from baku.train.contention import OwnCpu, ThreadGovernor, read_busy_seconds, read_process_seconds


class Machine:
    """Fake /proc and clock. ``step_s[threads]``: step time at that count; ``others``: cores used by
    other processes; our process uses as many cores as it has threads (spinning team)."""

    def __init__(self, step_s: dict[int, float], others: float):
        self.step_s, self.others = step_s, others
        self.t = self.busy = self.own = 0.0
        self.n = 0
        self.set_calls: list[int] = []
        self.threads = 2

    def governor(self, max_threads=2, cores=2, **kw) -> ThreadGovernor:
        self.threads = max_threads

        def set_threads(n):
            self.set_calls.append(n)
            self.threads = n
        return ThreadGovernor(max_threads, cores=cores, read_busy=lambda: self.busy, read_own=lambda: self.own,
                              clock=lambda: self.t, set_threads=set_threads, **kw)

    def run(self, gov: ThreadGovernor, steps: int) -> list:
        changes = []
        for i in range(steps):
            dt = self.step_s[self.threads]
            if isinstance(dt, list):  # a repeating pattern of step times
                dt = dt[self.n % len(dt)]
            self.n += 1
            self.t += dt
            self.own += self.threads * dt
            self.busy += (self.threads + self.others) * dt
            if (c := gov.step(i + 1)) is not None:
                changes.append(c)
        return changes


def test_proposal_leaves_the_others_their_cores_and_stays_within_the_configured_count():
    g = Machine({1: 1, 2: 1}, 0).governor(max_threads=2, cores=2)
    assert g.proposal(0.0) == 2 and g.proposal(0.1) == 2  # background noise is not a competitor
    assert g.proposal(0.5) == 1 and g.proposal(0.95) == 1
    assert g.proposal(3.0) == 1  # never below one thread
    big = Machine({1: 1}, 0).governor(max_threads=2, cores=8)
    assert big.proposal(0.0) == 2 and big.proposal(4.0) == 2  # never above the configured count
    workers = Machine({1: 1}, 0).governor(max_threads=6, cores=8, reserved=2)
    assert workers.proposal(0.0) == 6 and workers.proposal(1.0) == 5 and workers.proposal(2.0) == 4


def test_a_busy_competitor_makes_it_drop_to_one_thread_when_that_is_faster():
    m = Machine({2: 1.0, 1: 0.3}, others=0.9)  # the stalled team: 1 s per step at 2, 0.3 s at 1
    g = m.governor()
    changes = m.run(g, 12)
    assert g.threads == 1 and m.set_calls == [1]
    (c,) = changes
    assert (c.previous, c.threads) == (2, 1) and c.others == pytest.approx(0.9)
    assert c.step_s == (pytest.approx(1.0), pytest.approx(0.3))
    assert "2 -> 1" in c.log_line(2) and "train.adapt_threads=false" in c.log_line(2)
    assert g.metrics()["threads"] == 1 and g.metrics()["thread_changes"] == 1


def test_a_competitor_starting_mid_window_is_judged_on_a_window_of_its_own():
    # The window in which it starts holds fast quiet steps: a trial measured against their median
    # would look slower and be rejected (seen in a real run), so the baseline is the next window.
    m = Machine({2: 0.2, 1: 0.3}, others=0.0)
    g = m.governor()
    m.run(g, 6)
    m.others, m.step_s = 0.9, {2: 1.0, 1: 0.3}
    m.run(g, 12)
    assert g.threads == 1 and len(g.changes) == 1 and g.trials == 1
    assert g.changes[0].step_s[0] == pytest.approx(1.0)


def test_intermittent_stalls_are_judged_by_throughput_not_by_the_typical_step():
    # Beside a nice-10 loop the team stalls on some steps: the median 2-thread step (0.15 s) looks
    # faster than 1 thread's 0.3 s, the mean (0.43 s) is not.
    m = Machine({2: [0.15, 0.15, 1.0], 1: 0.3}, others=0.5)
    g = m.governor()
    m.run(g, 30)
    assert g.threads == 1 and len(g.changes) == 1
    before, after = g.changes[0].step_s
    assert before > after == pytest.approx(0.3)


def test_quiet_machine_keeps_the_configured_threads_and_never_tries_another_count():
    m = Machine({2: 0.2, 1: 0.3}, others=0.05)
    g = m.governor()
    assert m.run(g, 200) == [] and m.set_calls == [] and g.threads == 2 and g.trials == 0


def test_a_trial_that_is_not_faster_goes_back_and_holds_then_retries_later():
    m = Machine({2: 0.5, 1: 0.55}, others=0.45)  # fp32 beside a nice-10 loop: 2 threads stay faster
    g = m.governor(hold_s=30.0)
    m.run(g, 12)  # ~6 s: one trial, rejected
    assert m.set_calls == [1, 2] and g.threads == 2 and g.trials == 1 and g.changes == []
    m.run(g, 40)  # 20 s more: still held
    assert g.trials == 1
    m.run(g, 40)  # past the 30 s hold: one more trial, rejected, and the hold doubles to 60 s
    assert g.trials == 2 and g.threads == 2
    m.run(g, 80)  # 40 s: held
    assert g.trials == 2


def test_a_large_change_of_the_others_load_ends_the_hold():
    m = Machine({2: 0.5, 1: 0.55}, others=0.45)
    g = m.governor(hold_s=300.0)
    m.run(g, 12)
    assert g.trials == 1 and g.threads == 2
    m.others, m.step_s = 1.0, {2: 2.0, 1: 0.4}  # a second competitor: now 1 thread wins
    m.run(g, 12)
    assert g.threads == 1 and len(g.changes) == 1


def test_back_to_the_configured_count_after_the_others_stop_with_hysteresis():
    m = Machine({2: 1.0, 1: 0.3}, others=0.9)
    g = m.governor(up_windows=3, interval=1.5)
    m.run(g, 12)
    assert g.threads == 1
    m.others, m.step_s = 0.0, {2: 0.2, 1: 0.3}
    # Two readings (~3 s) that leave room are not enough: a competitor pausing for a second is ignored.
    m.run(g, 10)
    assert g.threads == 1 and m.set_calls == [1]
    m.run(g, 20)
    assert g.threads == 2 and m.set_calls == [1, 2]
    assert (g.changes[-1].previous, g.changes[-1].threads) == (1, 2)
    assert "now use 0.0 of 2 cores" in g.changes[-1].log_line(2)


def test_a_pause_of_the_competitor_shorter_than_the_hysteresis_does_not_flap():
    m = Machine({2: 1.0, 1: 0.3}, others=0.9)
    g = m.governor(up_windows=3, interval=1.5)
    m.run(g, 12)
    for _ in range(5):  # 3.3 s quiet (two readings), then 3 s busy again, five times
        m.others = 0.0
        m.run(g, 11)
        m.others = 0.9
        m.run(g, 10)
    assert m.set_calls == [1] and g.threads == 1


def test_never_above_the_configured_count_even_on_an_idle_many_core_machine():
    m = Machine({1: 0.3, 2: 0.2, 3: 0.15, 4: 0.1}, others=0.0)
    g = m.governor(max_threads=3, cores=4)
    m.threads = 3
    m.run(g, 300)
    assert g.threads == 3 and all(n <= 3 for n in m.set_calls)


def test_without_proc_the_governor_leaves_threads_alone(capsys):
    calls = []
    g = ThreadGovernor(2, cores=2, read_busy=lambda: None, read_own=lambda: 0.0, clock=lambda: 0.0,
                       set_threads=calls.append)
    for i in range(5):
        assert g.step(i) is None
    assert calls == [] and not g.available and "not readable" in capsys.readouterr().out


PROC_STAT = """cpu  500 10 100 9000 50 5 5 20 0 0
cpu0 200 10 50 4500 25 2 3 10 0 0
cpu1 300 0 50 4500 25 3 2 10 0 0
intr 12345 1 2 3
ctxt 999
cpu_extra_line_that_is_not_a_cpu 1 2 3
"""


def test_read_busy_seconds_sums_busy_fields_of_the_allowed_cpus(monkeypatch):
    import baku.train.contention as c

    monkeypatch.setattr(c, "_TICK", 100)
    # user + nice + system + irq + softirq + steal; idle and iowait excluded
    assert c.read_busy_seconds({0}, PROC_STAT) == pytest.approx((200 + 10 + 50 + 2 + 3 + 10) / 100)
    assert c.read_busy_seconds({0, 1}, PROC_STAT) == pytest.approx((275 + 300 + 50 + 3 + 2 + 10) / 100)
    assert c.read_busy_seconds({5}, PROC_STAT) is None


def test_read_process_seconds_survives_a_command_name_with_spaces_and_parentheses(monkeypatch):
    import baku.train.contention as c

    monkeypatch.setattr(c, "_TICK", 100)
    fields = ["S"] + ["0"] * 10 + ["150", "50"] + ["0"] * 30
    text = "4242 (python (my job) x) " + " ".join(fields)
    assert read_process_seconds(text=text) == pytest.approx(2.0)
    assert read_process_seconds("self") > 0 and read_busy_seconds({0, 1, 2, 3}) is not None


def test_own_cpu_counts_only_what_each_pid_used_between_readings():
    vals = {"self": 10.0, 7: 5.0}
    pids = [7]
    own = OwnCpu(lambda: list(pids), read=lambda p: vals.get(p))
    assert own() == 0.0
    vals.update({"self": 11.0, 7: 5.5})
    assert own() == pytest.approx(1.5)
    pids.clear()  # the worker exited: its 5.5 s leave the sum, but not the total
    vals["self"] = 12.0
    assert own() == pytest.approx(2.5)
    pids.append(9)  # a new worker: its CPU before the first reading does not count
    vals.update({9: 3.0, "self": 12.5})
    assert own() == pytest.approx(3.0)
    vals.update({9: 3.25})
    assert own() == pytest.approx(3.25)


def test_config_key_default_and_validation():
    assert preset("metaworld").train.adapt_threads is True
    assert apply_overrides(preset("metaworld"), ["train.adapt_threads=false"]).train.adapt_threads is False
    with pytest.raises(ConfigError, match="train.adapt_threads"):
        apply_overrides(preset("metaworld"), ["train.adapt_threads=sometimes"])


def test_training_logs_its_threads_and_leaves_the_configured_count(tmp_path):
    import json

    import torch

    from baku.data.synthetic import make_toy_dataset
    from baku.train.loop import train

    data = make_toy_dataset(tmp_path / "toy", episodes_per_task=2, image_size=32)
    before = torch.get_num_threads()
    try:
        for adapt in (True, False):
            cfg = apply_overrides(preset("tiny"), [
                f"data.path={data}", "train.steps=2", "train.batch_size=4", "train.log_every=1", "train.threads=1",
                f"train.out_dir={tmp_path}", f"train.run_name=r{adapt}", "train.progress=false",
                "data.val_fraction=0", "model.n_layer=1", f"train.adapt_threads={adapt}"])
            rows = [json.loads(x) for x in (train(cfg) / "log.jsonl").read_text().splitlines()]
            assert len(rows) == 2
            if adapt:
                assert all(r["threads"] == 1 and r["thread_changes"] == 0 for r in rows)  # 1 configured: nothing lower
            else:
                assert not any("threads" in r for r in rows)
            assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)
