"""The robot adapter and simulated arm, recording, and the end-to-end loop: collect -> checkpoint -> serve
-> control at 10 Hz, with the server and the robot in separate processes over loopback."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from baku.data.store import EpisodeStore
from baku.robots.record import record, run_episode
from baku.robots.sim_arm import TASKS, SimArm
from baku.robots.trajectory import PoseTrajectory, axis_angle_to_quat, quat_to_axis_angle

SMALL = dict(cameras=("front", "wrist"), image_size=32)


def test_sim_arm_matches_the_paper_interface():
    with SimArm() as robot:
        s = robot.spec
        assert s.cameras == ["front", "side", "top", "wrist"] and s.image_size == 128
        assert (s.proprio_dim, s.action_dim, s.policy_hz, s.control_hz) == (8, 7, 10.0, 100.0)
        obs = robot.reset(task="red", seed=0)
        assert set(obs.images) == set(s.cameras)
        assert all(im.shape == (128, 128, 3) and im.dtype == np.uint8 for im in obs.images.values())
        assert obs.proprio.shape == (8,) and obs.proprio.dtype == np.float32
        assert robot.instruction == TASKS["red"]
        # One relative action = control_hz / policy_hz low-level ticks, ending at the target pose.
        before, ticks = obs.proprio[:3].copy(), robot.ticks
        robot.send_action(np.array([0.02, -0.01, 0.01, 0, 0, 0, 0], np.float32))
        assert robot.ticks - ticks == 10
        assert np.allclose(robot.observe().proprio[:3] - before, [0.02, -0.01, 0.01], atol=1e-6)
        # The wrist camera moves with the arm; the front camera sees the arm move.
        assert not np.array_equal(robot.observe().images["wrist"], obs.images["wrist"])


def test_safety_clipping_and_invalid_actions():
    robot = SimArm(**SMALL)
    a, clipped = robot.clip_action([1.0, 0, 0, 0, 0, 5.0, 2.0])
    assert clipped and a[0] == pytest.approx(0.03) and a[5] == pytest.approx(0.2) and a[6] == 1.0
    for bad in ([np.nan] * 7, [0.0] * 6):
        with pytest.raises(ValueError):
            robot.clip_action(bad)
    robot.reset(seed=0)
    for _ in range(30):  # pushing down forever never leaves the workspace
        robot.send_action([0, 0, -0.03, 0, 0, 0, 0])
    assert robot.observe().proprio[2] >= 0.0


def test_min_jerk_trajectory_and_rotations():
    tr = PoseTrajectory([0, 0, 0], [0, 0, 0, 1], [1, 0, 0], axis_angle_to_quat([0, 0, 0.4]), 0.1)
    p_mid, _ = tr.at(0.05)
    assert np.allclose(p_mid, [0.5, 0, 0]) and np.allclose(tr.at(0.1)[0], [1, 0, 0])
    assert tr.at(0.01)[0][0] < 0.01 * 10 * 0.1  # starts slowly (zero velocity at the ends)
    assert np.allclose(quat_to_axis_angle(tr.at(0.1)[1]), [0, 0, 0.4])


class NoneController:
    """A controller whose server never answers: the loop must hold and abort, never execute junk."""

    def reset(self, instruction):
        pass

    def act(self, obs):
        return None


def test_loop_holds_and_aborts_without_actions():
    robot = SimArm(**SMALL)
    res = run_episode(robot, NoneController(), max_steps=20, realtime=False, max_failures=3)
    assert res.held_steps == 3 and len(res.actions) == 0 and "consecutive" in res.aborted


class FailingController:
    """Moves once, then the server refuses a request: the arm must be held, not left moving."""

    def __init__(self):
        self.k = 0

    def reset(self, instruction):
        pass

    def act(self, obs):
        self.k += 1
        if self.k > 1:
            raise RuntimeError("server said no")
        return np.array([0.03, 0, 0, 0, 0, 0, 0], np.float32)


def test_errors_in_the_loop_hold_the_robot():
    robot = SimArm(**SMALL, realtime=True)
    try:
        with pytest.raises(RuntimeError, match="server said no"):
            run_episode(robot, FailingController(), max_steps=5, realtime=True)
        assert robot._traj is None  # the target trajectory was cancelled
        p0 = robot.observe().proprio[:3]
        time.sleep(0.15)
        assert np.allclose(robot.observe().proprio[:3], p0)
    finally:
        robot.close()


def test_scripted_recording_writes_episodes_with_instructions(tmp_path):
    robot = SimArm(**SMALL)
    summary = record(robot, lambda r: r.demonstrator(), tmp_path / "demos", episodes=4, max_steps=40,
                     log=lambda s: None)
    assert summary["kept"] == 4 and summary["success_rate"] == 1.0
    store = EpisodeStore(tmp_path / "demos")
    assert len(store) == 4 and set(store.instructions) == set(TASKS.values())
    assert store.cameras == ["front", "wrist"] and store.dim("proprio") == 8 and store.dim("actions") == 7
    assert store.info["fps"] == 10.0 and store.info["action_meaning"][0] == "dx"
    ep = store.episode(0)
    assert ep.images["front"].shape[1:] == (32, 32, 3) and len(ep.actions) == len(ep.proprio) > 5


class _FakeClock:
    """time.perf_counter / time.sleep on a virtual clock, for the controller loop; stops it at ``until``."""

    def __init__(self, robot: SimArm, until: float):
        self.now, self.until, self.robot, self.sleeps = 0.0, until, robot, []

    def perf_counter(self) -> float:
        return self.now

    def advance(self, d: float) -> None:
        self.now += d
        if self.now >= self.until:
            self.robot._stop.set()

    def sleep(self, d: float) -> None:
        self.sleeps.append(d)
        self.advance(d)


@pytest.mark.parametrize("first_tick_s,ticks", [(0.003, 30), (0.045, 27)])
def test_realtime_controller_keeps_absolute_deadlines_and_skips_when_late(monkeypatch, first_tick_s, ticks):
    """The 100 Hz controller on a virtual clock, each tick taking 3 ms of work: ticks still come every
    10 ms (absolute deadlines, no drift: 30 in 0.3 s). After one 45 ms tick it carries on from there
    instead of bursting through the 4 missed deadlines (27 ticks, a loop that catches up runs 30). No
    wall-clock rate is asserted: shared CI cores make those flaky; timing lives in benchmarks."""
    import baku.robots.sim_arm as sim

    robot = SimArm(**SMALL)  # not realtime: the controller loop is driven here, in this thread
    robot.reset(seed=0)
    clock = _FakeClock(robot, until=0.3 - 1e-9)
    real_tick, n0 = robot._control_tick, robot.ticks

    def tick(dt):
        real_tick(dt)
        clock.advance(first_tick_s if robot.ticks - n0 == 1 else 0.003)

    monkeypatch.setattr(sim, "time", clock)
    monkeypatch.setattr(robot, "_control_tick", tick)
    robot._run_controller()
    assert robot.ticks - n0 == ticks
    assert clock.sleeps == pytest.approx([0.007] * (ticks - (first_tick_s > 0.01)))  # one sleep per on-time tick


def test_realtime_controller_thread_moves_the_arm_by_itself():
    """With realtime=True the controller is a thread: the arm reaches a sent target without any further
    call from the policy loop (we only wait, with a generous deadline, never assert a rate)."""
    robot = SimArm(**SMALL, realtime=True)
    try:
        before = robot.reset(seed=0).proprio[:3].copy()
        n0 = robot.ticks
        robot.send_action(np.array([0.02, 0, 0, 0, 0, 0, 0], np.float32))
        deadline = time.monotonic() + 30
        while robot._traj is not None and time.monotonic() < deadline:
            time.sleep(0.01)
        assert robot._traj is None and robot.ticks - n0 >= 10  # one policy step = 10 control ticks
        assert np.allclose(robot.observe().proprio[:3] - before, [0.02, 0, 0], atol=1e-6)
    finally:
        robot.close()


@pytest.fixture(scope="module")
def sim_checkpoint(tmp_path_factory):
    """collect (scripted demos through the adapter) -> train (the real trainer, a few steps) -> checkpoint."""
    from baku.config import apply_overrides, preset
    from baku.train.checkpoint import resolve
    from baku.train.loop import train

    root = tmp_path_factory.mktemp("e2e")
    record(SimArm(**SMALL), lambda r: r.demonstrator(), root / "demos", episodes=4, max_steps=40, log=lambda s: None)
    cfg = apply_overrides(preset("tiny"), [f"data.path={root / 'demos'}", f"train.out_dir={root / 'runs'}",
                                           "train.run_name=sim", "train.steps=3", "train.progress=false",
                                           "data.val_fraction=0"])
    return resolve(train(cfg))


# The robot process runs with torch (and the policy code) made unimportable: a robot computer needs neither.
ROBOT_PROCESS = r"""
import sys
class _Block:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] == "torch" or name in ("baku.policy", "baku.serve.server"):
            raise ImportError(name + " is blocked on the robot side")
sys.meta_path.insert(0, _Block())
from baku.cli import UserError, build_parser
args = build_parser().parse_args(sys.argv[1:])
try:
    sys.exit(args.func(args))
except UserError as e:  # what baku.cli.main does (main itself imports torch for its error types)
    print(f"baku record: error: {e}", file=sys.stderr)
    sys.exit(2)
"""


def _robot(args: list[str], token: str | None = None) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    if token:
        env["BAKU_SERVE_TOKEN"] = token
    return subprocess.run([sys.executable, "-c", ROBOT_PROCESS, "record", *args], capture_output=True, text=True,
                          env=env, timeout=90)


def test_end_to_end_server_and_robot_in_separate_processes(sim_checkpoint, tmp_path):
    from baku.serve.process import ServerProcess

    with ServerProcess(sim_checkpoint, "--token", "t0k", "--no-new-instructions") as srv:
        common = ["--controller", "policy", "--url", srv.url, "--cameras", "front,wrist", "--episodes", "1"]
        out = _robot([str(tmp_path / "rollouts"), *common, "--image-size", "32", "--max-steps", "8", "--timeout",
                      "2", "--json"], token="t0k")
        assert out.returncode == 0, out.stderr + srv.stderr()
        summary = json.loads(out.stdout.strip().splitlines()[-1])
        assert "session" in srv.stderr()  # the server saw the robot's session
        # A robot whose cameras do not fit the policy is refused before it moves, saying what to change.
        bad = _robot([*common, "--image-size", "64"], token="t0k")
        assert bad.returncode == 2 and "do not fit" in bad.stderr and "--image-size 32" in bad.stderr, bad.stderr
        # A wrong token is refused with a clear message.
        denied = _robot([*common, "--image-size", "32"], token="wrong")
        assert denied.returncode == 2 and "unauthorized" in denied.stderr, denied.stderr
    loop = summary["loop"]
    assert loop["steps"] == 8 and loop["hz"] == 10.0
    # Paced on the 10 Hz grid, not as fast as possible: the 7 intervals span at least 7 (+ missed) periods,
    # less the first step's lateness. A lower bound on time, so a loaded machine cannot break it.
    span = (loop["steps"] - 1) / loop["achieved_hz"]
    assert span >= (loop["steps"] - 1 + loop["missed_deadlines"]) / 10.0 - loop["jitter_max_ms"] / 1e3 - 1e-6, loop
    assert loop["latency_p50_ms"] > 0 and loop["overruns"] >= 0, loop  # reported; its size is a benchmark
    store = EpisodeStore(tmp_path / "rollouts")  # deployment rollouts are recorded too
    assert len(store) == 1 and len(store.episode(0).actions) == 8
