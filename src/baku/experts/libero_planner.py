"""A scripted LIBERO expert: plans from the task's parsed BDDL goal, acts through OSC_POSE deltas.

One planner covers every task of the five suites because it reads the goal, not the task's name:
each goal predicate becomes a skill (``In`` / ``On``: pick and place; ``Open`` / ``Close``: move a
drawer or door along its joint; ``Turnon`` / ``Turnoff``: turn a knob), chained in the goal's order,
and a goal that already holds is skipped. An ``In`` whose region lies inside a closed drawer opens
the drawer first. Actions are what a learned policy emits: 7-d [dx, dy, dz, droll, dpitch, dyaw,
gripper] in [-1, 1] (OSC_POSE, world-frame deltas scaled by 0.05 m and 0.5 rad; gripper -1 open,
+1 closed), chosen by a proportional controller on the grip site's pose from privileged state
(``baku.experts.libero_scene``).

The skills are generators that yield one action per env step, so each reads top to bottom as the
motion it makes; ``LiberoExpert.act`` advances them by one step.
"""

from __future__ import annotations

from typing import Iterator

import numpy as np

from baku.experts.libero_scene import Scene, Shape
from baku.suites.base import SuiteError

POS_SCALE, ROT_SCALE = 0.05, 0.5  # OSC_POSE output limits: an action of 1 asks for 5 cm / 0.5 rad
OPEN, CLOSED = -1.0, 1.0
FINGER_SPAN = 0.075  # widest object the open gripper closes around, with margin (fully open ~0.08 m)
STALL_STEPS, STALL_M = 10, 0.002  # a move that gains less than 2 mm in 10 steps is blocked
SUPPORTED = ("in", "on", "open", "close", "turnon", "turnoff")

Actions = Iterator[np.ndarray]


class PlanError(SuiteError):
    """A goal the planner cannot plan (the message names the predicate and object)."""


def plan_support(task: str) -> str | None:
    """None when the planner supports every goal predicate of LIBERO task ``task``, else why not."""
    from libero.libero.envs.bddl_utils import robosuite_parse_problem

    from baku.suites.libero import catalogue

    for goal in robosuite_parse_problem(catalogue()[task]["bddl"])["goal_state"]:
        if goal[0] not in SUPPORTED:
            return f"goal predicate {goal[0]!r} on {' '.join(goal[1:])} is not one the planner knows"
    return None


def _yaw_of(direction: np.ndarray) -> float:
    """The gripper yaw whose fingers close along horizontal ``direction`` (folded to [-pi/2, pi/2))."""
    yaw = float(np.arctan2(direction[1], direction[0]))
    return (yaw + np.pi / 2) % np.pi - np.pi / 2


class LiberoExpert:
    """The scripted expert of one LIBERO env (``baku.suites.libero.LiberoEnv``).

    Call ``reset()`` after each env reset (it re-reads the scene and re-plans), then ``act()`` once
    per env step. ``failure`` is set (and the expert holds still) when a skill runs out of steps
    or of retries; the attempt can end there."""

    def __init__(self, env, max_retries: int = 2):
        self.env = env
        self.max_retries = max_retries
        self.failure: str | None = None
        self._script: Actions | None = None

    # --- the public loop -----------------------------------------------------------------------
    def reset(self) -> None:
        self.scene = Scene(self.env._env.env)
        self.goals = [list(g) for g in self.scene.env.parsed_problem["goal_state"]]
        for g in self.goals:
            if g[0] not in SUPPORTED:
                raise PlanError(f"{self.env.task.name}: goal predicate {g[0]!r} on {' '.join(g[1:])} is not one the "
                                "planner knows")
        self.failure = None
        self.log: list[str] = []
        self.t = 0
        m = self.scene.eef_mat()
        self._down = m  # the reset orientation: gripper pointing down, fingers closing along its x axis (world y)
        self._base_yaw = _yaw_of(m[:, 0])
        self._base_angle = float(np.arctan2(m[1, 0], m[0, 0]))
        self._yaw = 0.0
        self.orient: np.ndarray | None = None
        self._grip = OPEN
        self._script = self._run()

    def act(self) -> np.ndarray:
        if self._script is None:
            raise RuntimeError("LiberoExpert.act before reset()")
        self.t += 1
        try:
            return next(self._script)
        except StopIteration:
            return self._hold()

    def note(self, message: str) -> None:
        """Record what the expert decided at this step (read when an attempt fails)."""
        self.log.append(f"t={self.t} {message}")

    # --- the plan --------------------------------------------------------------------------------
    def _holds(self, goal: list[str]) -> bool:
        return bool(self.scene.env._eval_predicate(goal))

    def _run(self) -> Actions:
        from baku.experts.libero_articulation import articulate, turn
        from baku.experts.libero_skills import pick_place

        yield from self.wait_still()
        for goal in self.goals:
            if self._holds(goal):
                continue
            pred, *args = goal
            for attempt in range(self.max_retries + 1):
                if pred in ("in", "on"):
                    yield from pick_place(self, args[0], args[1], inside=pred == "in")
                elif pred in ("open", "close"):
                    yield from articulate(self, args[0], pred)
                else:
                    yield from turn(self, args[0], pred)
                # The goal decides, not the skill's own report: a release that stopped short of its height
                # (the object met the basket's floor first) may have done the job, and a retry would undo it.
                if (yield from self.settle(goal)):
                    break
                if self.failure is not None and self.failure.startswith("fatal"):
                    break
            else:
                self.failure = self.failure or f"{pred} {' '.join(args)}: not reached after {attempt + 1} tries"
            if self.failure is not None and not self._holds(goal):
                break
        while True:
            yield self._hold()

    def wait_still(self, min_steps: int = 5, max_steps: int = 30, speed: float = 0.02) -> Actions:
        """Hold still until every free object has come to rest: a fresh placement leaves objects a little above
        their support, at rest until the first physics step lets them fall."""
        d = self.scene.sim.data
        for i in range(max_steps):
            if i >= min_steps and float(np.abs(d.qvel).max()) < speed:
                return True
            yield self._hold()
        return False

    def settle(self, goal: list[str], steps: int = 15) -> Actions:
        """Hold still until ``goal`` holds (objects come to rest after a release); True if it did."""
        for _ in range(steps):
            if self._holds(goal):
                return True
            yield self._hold()
        return self._holds(goal)

    # --- motion ------------------------------------------------------------------------------------
    def _action(self, target: np.ndarray, gain: float = 1.5, speed: float = 1.0) -> np.ndarray:
        """The OSC_POSE action toward grip-site position ``target`` at the current yaw and gripper."""
        dpos = np.clip(gain * (np.asarray(target) - self.scene.eef_pos()) / POS_SCALE, -speed, speed)
        rel = self._want() @ self.scene.eef_mat().T
        angle = np.arccos(np.clip((np.trace(rel) - 1) / 2, -1, 1))
        if angle < 1e-6:
            drot = np.zeros(3)
        else:
            axis = np.array([rel[2, 1] - rel[1, 2], rel[0, 2] - rel[2, 0], rel[1, 0] - rel[0, 1]]) / (2 * np.sin(angle))
            drot = np.clip(1.5 * axis * angle / ROT_SCALE, -1, 1)
        return np.r_[dpos, drot, self._grip].astype(np.float64)

    def _hold(self) -> np.ndarray:
        a = self._action(self.scene.eef_pos())
        a[:6] = 0.0
        return a

    def move(self, target, tol: float = 0.01, max_steps: int = 80, speed: float = 1.0, yaw: float | None = None,
             settle_rot: bool = True) -> Actions:
        """Move the grip site to ``target`` (float[3]); True once within ``tol`` metres (and the yaw within ~3°)."""
        target = np.asarray(target, dtype=float)
        if yaw is not None:
            self._yaw = yaw
        trail: list[float] = []
        for _ in range(max_steps):
            gap = float(np.linalg.norm(target - self.scene.eef_pos()))
            if gap < tol and (not settle_rot or self._yaw_error() < 0.05):
                return True
            trail.append(gap)
            if len(trail) > STALL_STEPS and trail[-STALL_STEPS - 1] - gap < STALL_M and self._yaw_error() < 0.1:
                return False  # blocked (an object met its support first, a drawer at its end): stop pushing
            yield self._action(target, speed=speed)
        return bool(np.linalg.norm(target - self.scene.eef_pos()) < 2 * tol)

    def path(self, waypoints: list[np.ndarray], tol: float = 0.015, final_tol: float = 0.008,
             speed: float = 1.0) -> Actions:
        """Move through ``waypoints`` in turn; True if the last one was reached."""
        for i, w in enumerate(waypoints):
            last = i == len(waypoints) - 1
            ok = yield from self.move(w, tol=final_tol if last else tol, speed=speed, settle_rot=last)
            if not ok and last:
                return False
        return True

    def gripper(self, value: float, steps: int = 8) -> Actions:
        """Open (-1) or close (+1) the gripper in place over ``steps`` steps."""
        self._grip = value
        hold = self.scene.eef_pos()
        for _ in range(steps):
            yield self._action(hold)

    def _want(self) -> np.ndarray:
        """float[3, 3]: the grip site orientation the controller steers to: ``orient`` when a skill set one
        (a horizontal hand for a drawer handle), else the reset pose turned by ``_yaw`` about world z."""
        if self.orient is not None:
            return self.orient
        c, s = np.cos(self._yaw), np.sin(self._yaw)
        return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ self._down

    def _yaw_error(self) -> float:
        rel = self._want() @ self.scene.eef_mat().T
        return float(np.arccos(np.clip((np.trace(rel) - 1) / 2, -1, 1)))

    def yaw_for(self, direction: np.ndarray) -> float:
        """The yaw (relative to the reset pose) that closes the fingers along ``direction``: in [-pi/2, pi/2)
        (the hand is symmetric), or the equivalent half a turn away where that is much nearer the hand's yaw
        now and still within reach of the wrist."""
        yaw = (_yaw_of(direction) - self._base_yaw + np.pi / 2) % np.pi - np.pi / 2
        x = self.scene.eef_mat()[:, 0]
        if abs(x[2]) > 0.7:  # the hand is horizontal (a drawer skill): its yaw is not defined
            return yaw
        now = (float(np.arctan2(x[1], x[0])) - self._base_angle + np.pi) % (2 * np.pi) - np.pi
        other = yaw - np.pi if yaw > 0 else yaw + np.pi
        return other if abs(other) < 2.2 and abs(other - now) + 0.5 < abs(yaw - now) else yaw

    def shape(self, name: str) -> Shape:
        return self.scene.shape(name)
