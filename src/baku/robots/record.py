"""Drive a robot with a controller at a fixed rate, and record the episodes into the dataset store.

One loop serves the whole real-robot workflow:
- **collect**: a scripted or teleoperated ``Controller`` drives the robot; each episode
  (frames, proprio, the executed actions, the instruction) is written with
  ``DatasetWriter`` so ``baku train`` can learn from it;
- **deploy**: ``PolicyController`` asks a ``baku serve`` server for every action; the
  same loop runs it at the policy's rate, safety-clips every action, holds the arm
  when the server does not answer in time, and stops after too many misses.

A controller is anything with ``reset(instruction)`` and ``act(obs) -> float32[A] | None``
(None = no action this step: the robot holds). Teleoperation is a controller that reads
a device (spacemouse, VR hand tracker) in ``act``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

import baku.serve.protocol  # noqa: F401  (makes baku_client importable from a source checkout)
from baku.data.store import DatasetWriter, Episode
from baku.robots.adapter import RobotAdapter, RobotObservation


class Controller(Protocol):
    def reset(self, instruction: str) -> None: ...

    def act(self, obs: RobotObservation) -> np.ndarray | None: ...


class PolicyController:
    """Actions from a policy server. client: a ``baku_client.PolicyClient`` (no torch needed).

    A timeout or lost connection returns None for that step (the loop holds the robot) and is
    counted in ``failures``; the client reconnects on the next step by itself.
    """

    def __init__(self, client, instruction: str | None = None):
        from baku_client import PolicyError, PolicyTimeout, PolicyUnavailable

        self.client, self.instruction = client, instruction
        self._transient = (PolicyTimeout, PolicyUnavailable)
        self._policy_error = PolicyError
        self.failures = 0
        self.server_ms: list[float] = []
        self.rtt_ms: list[float] = []

    def reset(self, instruction: str) -> None:
        self.instruction = self.instruction or instruction
        self.failures = 0
        try:
            self.client.reset()
        except self._transient:
            self.failures += 1

    def act(self, obs: RobotObservation) -> np.ndarray | None:
        try:
            out = self.client.infer(obs.to_policy(self.instruction))
        except self._transient:
            self.failures += 1
            return None
        self.rtt_ms.append(out["rtt_ms"])
        self.server_ms.append(out["timing"]["server_ms"])
        return out["action"]


@dataclass
class EpisodeResult:
    """frames: camera -> uint8[T, H, W, 3]; proprio float32[T, P]; actions float32[T, A] (as executed)."""

    instruction: str
    images: dict[str, np.ndarray]
    proprio: np.ndarray
    actions: np.ndarray
    success: bool | None
    held_steps: int = 0
    clipped_steps: int = 0
    aborted: str = ""
    loop: dict = field(default_factory=dict)

    def to_episode(self, task: str = "") -> Episode:
        return Episode(actions=self.actions, instruction=self.instruction, images=self.images, proprio=self.proprio,
                       task=task, meta={"success": None if self.success is None else bool(self.success),
                                        "held_steps": int(self.held_steps), "clipped_steps": int(self.clipped_steps)})


def run_episode(robot: RobotAdapter, controller: Controller, task: str | None = None, max_steps: int = 60,
                realtime: bool = True, seed: int | None = None, max_failures: int = 5,
                stop_on_success: bool = True, instruction: str | None = None) -> EpisodeResult:
    """One episode at ``robot.spec.policy_hz`` (realtime) or as fast as possible (realtime=False).

    Every step: observe -> controller.act -> safety clip -> send_action. A step with no action
    (controller returned None, or an invalid action) holds the robot; ``max_failures`` consecutive
    such steps abort the episode.
    """
    from baku_client import FixedRateLoop

    obs = robot.reset(task=task, seed=seed)
    instr = instruction or getattr(robot, "instruction", None) or task
    if not instr:
        raise ValueError("no instruction: pass instruction= (this robot does not know its task)")
    controller.reset(instr)
    frames: dict[str, list] = {c: [] for c in robot.spec.cameras}
    proprio, actions = [], []
    loop = FixedRateLoop(robot.spec.policy_hz) if realtime else None
    steps = loop.ticks(max_steps) if loop else range(max_steps)
    try:
        aborted, held, clipped = _steps(robot, controller, obs, steps, frames, proprio, actions, max_failures,
                                        stop_on_success)
    except BaseException:
        robot.hold()  # whatever went wrong (a server error, Ctrl-C), the arm must not keep moving
        raise
    if realtime:
        time.sleep(1.0 / robot.spec.policy_hz)  # let the last target finish before judging
    robot.hold()
    cams = robot.spec.cameras
    T = len(actions)
    return EpisodeResult(
        instr, {c: np.stack(frames[c]) if T else np.zeros((0, robot.spec.image_size, robot.spec.image_size, 3),
                                                             np.uint8) for c in cams},
        np.stack(proprio) if T else np.zeros((0, robot.spec.proprio_dim), np.float32),
        np.stack(actions) if T else np.zeros((0, robot.spec.action_dim), np.float32),
        robot.success(), held, clipped, aborted, loop.stats.summary() if loop else {})


def record(robot: RobotAdapter, make_controller, out, episodes: int, tasks: list[str | None] | None = None,
           max_steps: int = 60, realtime: bool = False, only_success: bool = False, seed: int = 0,
           log=print) -> dict:
    """Run ``episodes`` episodes (cycling through ``tasks``) and append them to the dataset ``out``
    (None = record nothing, e.g. a deployment run). make_controller(robot) -> a fresh Controller.
    Returns a summary: episodes run/kept, success rate, loop timing of the last episode."""
    tasks = tasks or list(robot.spec.tasks) or [None]
    meta = {"suite": robot.spec.name, "fps": robot.spec.policy_hz, "action_meaning": robot.spec.action_meaning,
            "proprio_meaning": robot.spec.proprio_meaning, "robot": robot.spec.to_dict(),
            "source": "baku record"}
    writer = DatasetWriter(out, meta=meta) if out is not None else None
    kept = succ = 0
    last: EpisodeResult | None = None
    try:
        for i in range(episodes):
            task = tasks[i % len(tasks)]
            last = run_episode(robot, make_controller(robot), task=task, max_steps=max_steps, realtime=realtime,
                               seed=seed + i)
            succ += bool(last.success)
            keep = writer is not None and len(last.actions) > 0 and (last.success or not only_success)
            if keep:
                writer.add(last.to_episode(task=getattr(robot, "task", "") or ""))
                kept += 1
            log(f"episode {i}: {last.instruction!r}, {len(last.actions)} steps, success={last.success}"
                + (f", held {last.held_steps}" if last.held_steps else "")
                + (f", aborted: {last.aborted}" if last.aborted else "") + (", saved" if keep else ""))
    finally:
        # Commit what was recorded, even after Ctrl-C; a new dataset with no episode stays ``.partial``.
        if writer is not None and len(writer):
            writer.close()
    return {"episodes": episodes, "kept": kept, "success_rate": succ / max(episodes, 1),
            "loop": last.loop if last else {}}


def _steps(robot, controller, obs, steps, frames, proprio, actions, max_failures, stop_on_success):
    """The step loop of run_episode; appends to frames/proprio/actions, returns (aborted, held, clipped)."""
    held = clipped = streak = 0
    aborted = ""
    for k in steps:
        if k > 0:
            obs = robot.observe()
        a = controller.act(obs)
        try:
            a, was_clipped = (None, False) if a is None else robot.clip_action(a)
        except ValueError:
            a = None
        if a is None:  # safety: never execute a missing or malformed action, keep the pose
            robot.hold()
            held += 1
            streak += 1
            if streak >= max_failures:
                aborted = f"{streak} consecutive steps without a valid action"
                break
            continue
        streak = 0
        clipped += was_clipped
        for c in frames:
            frames[c].append(obs.images[c])
        proprio.append(obs.proprio)
        actions.append(a)
        robot.send_action(a)
        if stop_on_success and robot.success():
            break
    return aborted, held, clipped
