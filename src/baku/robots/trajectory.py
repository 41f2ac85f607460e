"""End-effector pose math and the minimum-jerk interpolation a low-level controller streams.

The paper's xArm set-up (reference study sec. 7.5): the policy sends a *relative* pose at
10 Hz; the robot computes ``p* = p + dp``, ``R* = R * dR`` and streams a minimum-jerk
trajectory of ``control_hz / policy_hz`` (= 100 / 10) waypoints to the arm. This module is
that math, numpy only, so a real adapter can reuse it.

Quaternions are [x, y, z, w] (scalar last), unit norm. Rotation deltas are axis-angle
vectors [3] (direction = axis, norm = angle in radians).
"""

from __future__ import annotations

import numpy as np


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b of [x, y, z, w] quaternions."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz])


def axis_angle_to_quat(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, np.float64)
    angle = float(np.linalg.norm(v))
    if angle < 1e-12:
        return np.array([0.0, 0.0, 0.0, 1.0])
    axis = v / angle
    return np.concatenate([axis * np.sin(angle / 2), [np.cos(angle / 2)]])


def quat_to_axis_angle(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, np.float64)
    q = q if q[3] >= 0 else -q  # the shorter way round
    s = float(np.linalg.norm(q[:3]))
    if s < 1e-12:
        return np.zeros(3)
    return q[:3] / s * 2.0 * np.arctan2(s, q[3])


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    x, y, z, w = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def slerp(a: np.ndarray, b: np.ndarray, s: float) -> np.ndarray:
    d = float(np.dot(a, b))
    if d < 0:  # take the short arc
        b, d = -b, -d
    if d > 0.9995:
        q = a + s * (b - a)
        return q / np.linalg.norm(q)
    th = np.arccos(d)
    return (np.sin((1 - s) * th) * a + np.sin(s * th) * b) / np.sin(th)


def min_jerk(s: float) -> float:
    """Minimum-jerk time scaling: 0 -> 0, 1 -> 1, zero velocity and acceleration at both ends."""
    s = min(max(s, 0.0), 1.0)
    return s ** 3 * (10 - 15 * s + 6 * s * s)


def apply_delta(pos: np.ndarray, quat: np.ndarray, dpos: np.ndarray, drot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Target pose of a relative action: p + dp, R * dR (dR applied in the end-effector frame, as on the xArm)."""
    q = quat_mul(quat, axis_angle_to_quat(drot))
    return pos + dpos, q / np.linalg.norm(q)


class PoseTrajectory:
    """A minimum-jerk segment from (pos0, quat0) to (pos1, quat1) over ``duration`` seconds.

    at(t) -> (pos [3], quat [4]) for t seconds after the start (clamped to the segment).
    """

    def __init__(self, pos0, quat0, pos1, quat1, duration: float):
        self.p0, self.p1 = np.asarray(pos0, np.float64), np.asarray(pos1, np.float64)
        self.q0, self.q1 = np.asarray(quat0, np.float64), np.asarray(quat1, np.float64)
        self.duration = max(float(duration), 1e-6)

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        s = min_jerk(t / self.duration)
        return self.p0 + s * (self.p1 - self.p0), slerp(self.q0, self.q1, s)

    def done(self, t: float) -> bool:
        return t >= self.duration
