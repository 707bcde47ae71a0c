"""Quaternion helpers, (w, x, y, z) order as in MuJoCo, Hamilton product, body-to-world."""

from __future__ import annotations

import math

import numpy as np


def _mul(aw, ax, ay, az, bw, bx, by, bz) -> tuple[float, float, float, float]:
    return (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)


def quat_conj_mul(a, b) -> tuple[float, float, float, float]:
    """``a* ⊗ b`` on plain sequences, as a tuple (pure Python: the env's hot path)."""
    return _mul(a[0], -a[1], -a[2], -a[3], *b)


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


def wrap_angle(a: float | np.ndarray) -> float | np.ndarray:
    """Wrap to (-pi, pi]."""
    return (np.asarray(a) + math.pi) % (2 * math.pi) - math.pi
