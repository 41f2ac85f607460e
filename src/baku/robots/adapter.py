"""The robot interface BAKU deploys through, modelled on the paper's xArm set-up.

What the paper's robot looks like to the policy (reference study sec. 7.5):
- several RGB cameras (4 at 128x128 in the paper), resized on the robot side;
- proprioception: end-effector position, orientation and gripper state
  (``[x, y, z, qx, qy, qz, qw, gripper]``, 8-d);
- actions: *relative* end-effector poses plus an absolute gripper command
  (``[dx, dy, dz, drx, dry, drz, gripper]``, 7-d, rotation as axis-angle);
- a policy at 10 Hz and a low-level controller at 100 Hz that turns each relative
  target into a smooth (minimum-jerk) trajectory.

To put BAKU on a new robot, subclass ``RobotAdapter`` and implement five methods:
``reset``, ``observe``, ``send_action``, ``hold`` and (optionally) ``close``. Everything
else (the fixed-rate loop, safety clipping, recording, talking to the policy server)
is shared. This module is numpy only: a robot computer needs no torch.
"""

from __future__ import annotations

import abc
from dataclasses import asdict, dataclass, field

import numpy as np

PROPRIO_MEANING = ["x", "y", "z", "qx", "qy", "qz", "qw", "gripper"]
ACTION_MEANING = ["dx", "dy", "dz", "drx", "dry", "drz", "gripper"]


@dataclass
class RobotSpec:
    """What a robot offers; the policy's checkpoint must match it (cameras, image size, dims).

    action_low/action_high: per-step safety limits every action is clipped to (same order as
    action_meaning). workspace_low/high: end-effector position bounds [3] the controller never leaves.
    """

    name: str
    cameras: list[str]
    image_size: int
    policy_hz: float = 10.0
    control_hz: float = 100.0
    proprio_meaning: list[str] = field(default_factory=lambda: list(PROPRIO_MEANING))
    action_meaning: list[str] = field(default_factory=lambda: list(ACTION_MEANING))
    action_low: list[float] = field(default_factory=lambda: [-0.03] * 3 + [-0.2] * 3 + [0.0])
    action_high: list[float] = field(default_factory=lambda: [0.03] * 3 + [0.2] * 3 + [1.0])
    workspace_low: list[float] = field(default_factory=lambda: [-0.3, -0.3, 0.0])
    workspace_high: list[float] = field(default_factory=lambda: [0.3, 0.3, 0.4])
    tasks: dict[str, str] = field(default_factory=dict)
    """task name -> instruction, for robots that know their tasks (simulators, scripted demos)."""

    def __post_init__(self):
        if self.control_hz < self.policy_hz:
            raise ValueError(f"control_hz {self.control_hz} must be >= policy_hz {self.policy_hz}")
        if not (len(self.action_low) == len(self.action_high) == len(self.action_meaning)):
            raise ValueError("action_low, action_high and action_meaning must have the same length")

    @property
    def proprio_dim(self) -> int:
        return len(self.proprio_meaning)

    @property
    def action_dim(self) -> int:
        return len(self.action_meaning)

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class RobotObservation:
    """One observation. images: camera -> uint8[H, W, 3]; proprio: float32[P]; timestamp: seconds."""

    images: dict[str, np.ndarray]
    proprio: np.ndarray
    timestamp: float = 0.0
    info: dict = field(default_factory=dict)

    def to_policy(self, instruction: str) -> dict:
        """The observation map a PolicyClient sends."""
        return {"images": self.images, "proprio": self.proprio, "instruction": instruction}


class RobotAdapter(abc.ABC):
    """Base class of every robot. Subclasses set ``self.spec`` and implement the abstract methods.

    Contract:
    - ``reset`` moves to a start pose, blocks until settled, returns the first observation;
    - ``observe`` returns the latest frames and state without waiting for the next ones;
    - ``send_action`` hands one (already clipped) relative action to the low-level controller
      and returns at once; the controller executes it over one policy period;
    - ``hold`` stops motion and keeps the current pose (called on timeouts and errors).
    """

    spec: RobotSpec

    @abc.abstractmethod
    def reset(self, task: str | None = None, seed: int | None = None) -> RobotObservation: ...

    @abc.abstractmethod
    def observe(self) -> RobotObservation: ...

    @abc.abstractmethod
    def send_action(self, action: np.ndarray) -> None: ...

    @abc.abstractmethod
    def hold(self) -> None: ...

    def close(self) -> None:
        """Release the hardware (stop threads, close sockets)."""

    def success(self) -> bool | None:
        """Whether the current episode's task is achieved (None when the robot cannot tell)."""
        return None

    def __enter__(self) -> "RobotAdapter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- safety (shared) -------------------------------------------------------------------
    def clip_action(self, action) -> tuple[np.ndarray, bool]:
        """Safety-clip one action to the spec's limits -> (float32[A], whether anything was changed).

        A wrong-sized or non-finite action raises ValueError: it must never reach the arm, and
        the caller should ``hold()`` for that step instead.
        """
        a = np.asarray(action, np.float64).reshape(-1)
        if a.shape != (self.spec.action_dim,):
            raise ValueError(f"action has {a.size} values, the robot takes {self.spec.action_dim} "
                             f"({self.spec.action_meaning})")
        if not np.isfinite(a).all():
            raise ValueError(f"action contains NaN or inf: {a.tolist()}")
        lo, hi = np.asarray(self.spec.action_low), np.asarray(self.spec.action_high)
        c = np.clip(a, lo, hi)
        return c.astype(np.float32), bool(np.any(c != a))

    def clip_position(self, pos: np.ndarray) -> np.ndarray:
        """Keep an end-effector target inside the workspace box."""
        return np.clip(pos, self.spec.workspace_low, self.spec.workspace_high)
