"""Quaternion helpers, (w, x, y, z) order as in MuJoCo, Hamilton product, body-to-world."""

from __future__ import annotations

import math

import numpy as np


def _mul(aw, ax, ay, az, bw, bx, by, bz) -> tuple[float, float, float, float]:
    return (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a ⊗ b``."""
    return np.array(_mul(*a, *b))


def quat_conj_mul(a, b) -> tuple[float, float, float, float]:
    """``a* ⊗ b`` on plain sequences, as a tuple (pure Python: the env's hot path)."""
    return _mul(a[0], -a[1], -a[2], -a[3], *b)


def quat_conj(q: np.ndarray) -> np.ndarray:
    return np.array([q[0], -q[1], -q[2], -q[3]])


def quat_relative(q_from: np.ndarray, q_to: np.ndarray) -> np.ndarray:
    """``q_from* ⊗ q_to``: the rotation from frame ``q_from`` to frame ``q_to``, in ``q_from``'s axes."""
    return quat_mul(quat_conj(q_from), q_to)


def quat_angle(q: np.ndarray) -> float:
    """Rotation angle (rad, in [0, pi]) of a unit quaternion."""
    return 2.0 * math.acos(min(1.0, abs(float(q[0]))))


def quat_to_mat(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def yaw_quat(yaw: float) -> np.ndarray:
    return np.array([math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0)])


def euler_from_quat(q) -> tuple[float, float, float]:
    """Roll, pitch, yaw (rad), ZYX convention, of a quaternion given as any sequence (pure Python)."""
    w, x, y, z = q
    return (math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)),
            math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x)))),
            math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def quat_to_euler(q: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw (rad), ZYX convention."""
    return np.array(euler_from_quat(q))


def wrap_angle(a: float | np.ndarray) -> float | np.ndarray:
    """Wrap to (-pi, pi]."""
    return (np.asarray(a) + math.pi) % (2 * math.pi) - math.pi
