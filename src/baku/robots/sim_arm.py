"""``SimArm``: a simulated xArm-like robot implementing ``RobotAdapter``, plus its scripted demonstrator.

A kinematic end-effector with a parallel gripper above a table with a red and a blue
cube. Tasks: "pick up the red cube" / "pick up the blue cube" (the same scene needs
different actions under the two instructions, so the policy must read the language).

Faithful to the paper's set-up where it matters for deployment code:
- 4 cameras (front, side, top, wrist) at 128x128 by default, the wrist one moving with
  the end effector;
- proprio ``[x, y, z, qx, qy, qz, qw, gripper]``; actions ``[dx, dy, dz, drx, dry, drz,
  gripper]`` relative to the current pose (axis-angle rotation), gripper closes above 0.5;
- a 100 Hz low-level controller streaming a minimum-jerk trajectory to each 10 Hz target.
  With ``realtime=True`` it runs in its own thread against the wall clock (as a real arm
  does, so the control loop's timing is exercised); with ``realtime=False`` each
  ``send_action`` runs its 10 controller ticks at once (fast data collection).
Grasping is kinematic: a closed gripper within 2.5 cm of a cube carries it.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from baku.robots.adapter import RobotAdapter, RobotObservation, RobotSpec
from baku.robots.render import Camera, Sprite
from baku.robots.trajectory import PoseTrajectory, apply_delta, quat_to_matrix

TASKS = {"red": "pick up the red cube", "blue": "pick up the blue cube"}
COLORS = {"red": (215, 45, 40), "blue": (40, 75, 215)}
CUBE = 0.02            # cube half-size, m
HOME = np.array([0.0, 0.0, 0.22])
DOWN = np.array([1.0, 0.0, 0.0, 0.0])  # gripper pointing down: 180 deg about x ([x, y, z, w])
GRASP_DIST, LIFT_Z = 0.025, 0.08
STATIC_CAMERAS = {"front": ((0.0, 0.4, 0.3), (0.0, 0.0, 0.03)), "side": ((0.4, 0.04, 0.26), (0.0, 0.0, 0.03)),
                  "top": ((0.0, 0.02, 0.55), (0.0, 0.0, 0.0))}
ALL_CAMERAS = ("front", "side", "top", "wrist")


class SimArm(RobotAdapter):
    """cameras: any of front, side, top, wrist; image_size: square frames (paper: 128)."""

    def __init__(self, cameras=ALL_CAMERAS, image_size: int = 128, realtime: bool = False, policy_hz: float = 10.0,
                 control_hz: float = 100.0, seed: int = 0):
        bad = [c for c in cameras if c not in ALL_CAMERAS]
        if bad or not cameras:
            raise ValueError(f"unknown camera {bad[0] if bad else None!r}; SimArm has {list(ALL_CAMERAS)}")
        self.spec = RobotSpec(name="sim_arm", cameras=list(cameras), image_size=int(image_size), policy_hz=policy_hz,
                              control_hz=control_hz, tasks=dict(TASKS))
        self.realtime = realtime
        self.rng = np.random.default_rng(seed)
        self.cams = {c: Camera(*STATIC_CAMERAS[c], size=image_size) if c in STATIC_CAMERAS
                     else Camera((0, 0, 0.3), (0, 0, 0), size=image_size, fov=80) for c in cameras}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.task = "red"
        self._set_home()

    # --- state ------------------------------------------------------------------------------
    def _set_home(self) -> None:
        self.pos, self.quat = HOME.copy(), DOWN.copy()
        self.gripper, self.gripper_target = 0.0, 0.0
        self.cubes = {"red": np.array([0.1, 0.0, CUBE]), "blue": np.array([-0.1, 0.0, CUBE])}
        self.held: str | None = None
        self._traj: PoseTrajectory | None = None
        self._traj_t = 0.0
        self.ticks = 0

    def reset(self, task: str | None = None, seed: int | None = None) -> RobotObservation:
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        if task is not None and task not in TASKS:
            inv = {v: k for k, v in TASKS.items()}
            if task not in inv:
                raise ValueError(f"unknown task {task!r}; SimArm knows {TASKS}")
            task = inv[task]
        with self._lock:
            self._set_home()
            self.task = task or str(self.rng.choice(list(TASKS)))
            while True:  # two cubes in reach, at least 10 cm apart
                a, b = (self.rng.uniform([-0.16, -0.14], [0.16, 0.14]) for _ in range(2))
                if np.linalg.norm(a - b) > 0.1:
                    break
            self.cubes = {"red": np.array([*a, CUBE]), "blue": np.array([*b, CUBE])}
        if self.realtime and self._thread is None:
            self._thread = threading.Thread(target=self._run_controller, name="sim-arm-100hz", daemon=True)
            self._thread.start()
        return self.observe()

    @property
    def instruction(self) -> str:
        return TASKS[self.task]

    def privileged(self) -> dict:
        """Simulator-only ground truth (for scripted demonstrations and success checks)."""
        with self._lock:
            cubes = {k: v.copy() for k, v in self.cubes.items()}
            return {"pos": self.pos.copy(), "gripper": self.gripper, "cubes": cubes, "held": self.held,
                    "task": self.task}

    def demonstrator(self, seed: int = 0) -> "ScriptedPicker":
        """The scripted expert ``baku record --controller scripted`` uses."""
        return ScriptedPicker(self, seed=seed)

    def success(self) -> bool:
        with self._lock:
            return bool(self.held == self.task and self.cubes[self.task][2] > LIFT_Z)

    # --- the low-level controller -----------------------------------------------------------
    def send_action(self, action: np.ndarray) -> None:
        a, _ = self.clip_action(action)
        with self._lock:
            p, q = apply_delta(self.pos, self.quat, a[:3].astype(np.float64), a[3:6].astype(np.float64))
            self._traj = PoseTrajectory(self.pos, self.quat, self.clip_position(p), q, 1.0 / self.spec.policy_hz)
            self._traj_t = 0.0
            self.gripper_target = 1.0 if a[6] > 0.5 else 0.0
        if not self.realtime:
            for _ in range(int(round(self.spec.control_hz / self.spec.policy_hz))):
                self._control_tick(1.0 / self.spec.control_hz)

    def hold(self) -> None:
        with self._lock:
            self._traj = None  # stop where we are; the gripper keeps its state

    def _control_tick(self, dt: float) -> None:
        with self._lock:
            self.ticks += 1
            if self._traj is not None:
                self._traj_t += dt
                self.pos, self.quat = self._traj.at(self._traj_t)
                if self._traj.done(self._traj_t):
                    self._traj = None
            # The gripper closes/opens fully in 0.1 s (one policy step).
            step = dt * 10.0
            self.gripper = float(np.clip(self.gripper + np.clip(self.gripper_target - self.gripper, -step, step), 0, 1))
            tip = self.pos - np.array([0.0, 0.0, 0.01])
            if self.held is None and self.gripper > 0.8:
                for name, c in self.cubes.items():
                    if np.linalg.norm(c - tip) < GRASP_DIST:
                        self.held = name
                        break
            elif self.held is not None and self.gripper < 0.5:
                self.cubes[self.held][2] = CUBE  # released: it drops onto the table
                self.held = None
            if self.held is not None:
                self.cubes[self.held] = np.array([tip[0], tip[1], max(tip[2], CUBE)])

    def _run_controller(self) -> None:
        # Absolute deadlines, so the 100 Hz loop does not drift with the work done per tick.
        dt = 1.0 / self.spec.control_hz
        nxt = time.perf_counter()
        while not self._stop.is_set():
            self._control_tick(dt)
            nxt += dt
            delay = nxt - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            else:
                nxt = time.perf_counter()  # fell behind: skip ticks rather than burst

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None

    # --- sensing ----------------------------------------------------------------------------
    def observe(self) -> RobotObservation:
        with self._lock:
            pos, quat, grip = self.pos.copy(), self.quat.copy(), self.gripper
            cubes = {k: v.copy() for k, v in self.cubes.items()}
        sprites = [Sprite(c, CUBE, COLORS[k], "box") for k, c in cubes.items()]
        rot = quat_to_matrix(quat)
        gap = 0.012 + 0.018 * (1.0 - grip)
        # Tool frame: +z is the approach direction (down when the gripper points down).
        fingers = [Sprite(pos + rot @ np.array([g, 0, 0.01]), 0.007, (235, 200, 40)) for g in (gap, -gap)]
        sprites += fingers + [Sprite(pos + rot @ np.array([0, 0, -0.035]), 0.018, (60, 60, 66))]  # wrist
        sprites += [Sprite(pos + np.array([0, 0, 0.06 + 0.05 * i]), 0.014, (120, 120, 128), shadow=False)
                    for i in range(5)]  # the arm's forearm rising out of view
        images = {}
        for name, cam in self.cams.items():
            if name == "wrist":  # looks along the gripper's approach axis, fingers in view
                cam.set_pose(pos + rot @ np.array([0, 0.03, -0.02]), pos + rot @ np.array([0, 0, 1.0]),
                             up=rot @ np.array([0, -1.0, 0]))
                images[name] = cam.render(sprites[:len(cubes)] + fingers)
            else:
                images[name] = cam.render(sprites)
        proprio = np.concatenate([pos, quat, [grip]]).astype(np.float32)
        return RobotObservation(images, proprio, time.time(), {"task": self.task})


class ScriptedPicker:
    """A scripted demonstrator for SimArm (a ``Controller``): above the cube, down, close, lift.

    noise: std of Gaussian noise (m) added to each translation, so demonstrations differ.
    """

    def __init__(self, robot: SimArm, noise: float = 0.002, seed: int = 0):
        self.robot, self.noise = robot, noise
        self.rng = np.random.default_rng(seed)
        self.closed_steps = 0

    def reset(self, instruction: str) -> None:
        self.closed_steps = 0

    def act(self, obs: RobotObservation) -> np.ndarray:
        st = self.robot.privileged()
        pos, cube = st["pos"], st["cubes"][st["task"]]
        lim = np.asarray(self.robot.spec.action_high[:3])
        grip = 0.0
        if st["held"] == st["task"] or self.closed_steps > 0:
            self.closed_steps += 1
            grip = 1.0
            target = np.array([pos[0], pos[1], 0.2]) if self.closed_steps > 2 else pos
        elif np.linalg.norm(pos[:2] - cube[:2]) > 0.01:
            target = np.array([cube[0], cube[1], max(0.1, pos[2] - 0.01)])
        else:
            target = cube + np.array([0.0, 0.0, 0.008])
            if abs(pos[2] - target[2]) < 0.006:
                self.closed_steps, grip = 1, 1.0
        d = np.clip(target - pos + self.rng.normal(0, self.noise, 3), -lim, lim)
        return np.concatenate([d, np.zeros(3), [grip]]).astype(np.float32)
