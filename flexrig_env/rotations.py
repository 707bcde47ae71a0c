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


def mat_to_quat(R: np.ndarray) -> np.ndarray:
    """The unit quaternion (w, x, y, z), w >= 0, of a rotation matrix (the inverse of :func:`quat_to_mat`),
    from the largest of its four squared components so that no division is by a small number."""
    R = np.asarray(R, dtype=float)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    squares = np.array([1 + tr, 1 + 2 * R[0, 0] - tr, 1 + 2 * R[1, 1] - tr, 1 + 2 * R[2, 2] - tr])  # 4 q_i^2
    k = int(np.argmax(squares))
    s = 2.0 * math.sqrt(squares[k])  # 4 |q_k|
    off = {0: (R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]),  # 4 w q_x, 4 w q_y, 4 w q_z
           1: (R[2, 1] - R[1, 2], R[0, 1] + R[1, 0], R[0, 2] + R[2, 0]),  # 4 x w, 4 x y, 4 x z
           2: (R[0, 2] - R[2, 0], R[0, 1] + R[1, 0], R[1, 2] + R[2, 1]),  # 4 y w, 4 y x, 4 y z
           3: (R[1, 0] - R[0, 1], R[0, 2] + R[2, 0], R[1, 2] + R[2, 1])}[k]  # 4 z w, 4 z x, 4 z y
    q = np.empty(4)
    q[k] = s / 4.0
    others = [i for i in range(4) if i != k]
    for i, v in zip(others, off):
        q[i] = v / s
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q
