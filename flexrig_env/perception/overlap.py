"""Geometric field-of-view overlap from the simulator's ground truth, by ray casting.

The overlap of camera A with camera B is the fraction of the world surface that A sees which B
sees too. It is estimated on a sparse pixel grid of A: one ray per grid pixel (``mj_multiRay``,
world geoms only, so the drones neither count as surface nor occlude); a hit point counts as shared
when it projects inside B's image, in front of B, and a ray from B's centre reaches it unoccluded.
This costs two ``mj_multiRay`` calls, not two renders.
"""

from __future__ import annotations

import mujoco
import numpy as np

from flexrig_env.perception.camera import CameraModel, CameraPose

RAY_TOLERANCE = 0.02  # m: a ray from B that stops this short of the point is still a hit


class GeometricOverlap:
    """Overlap fraction between two onboard cameras, from a ``grid`` = (columns, rows) of rays."""

    def __init__(self, model: mujoco.MjModel, camera: CameraModel, grid: tuple[int, int] = (12, 9),
                 geomgroup: int = 0) -> None:
        cols, rows = grid
        if cols < 1 or rows < 1:
            raise ValueError(f"overlap grid must be at least 1x1, got {grid!r}")
        self.model = model
        self.camera = camera
        u = (np.arange(cols) + 0.5) * camera.width / cols
        v = (np.arange(rows) + 0.5) * camera.height / rows
        uu, vv = np.meshgrid(u, v)
        pix = np.stack([uu.ravel(), vv.ravel(), np.ones(uu.size)], axis=1)
        # Ray directions in the OpenCV camera frame (the ideal pinhole: overlap is geometric).
        self.ray_directions = pix @ np.linalg.inv(camera.K).T
        self.ray_directions /= np.linalg.norm(self.ray_directions, axis=1, keepdims=True)
        self.nray = len(self.ray_directions)
        K = camera.K
        self.half_tan = np.array([K[0, 2] / K[0, 0], K[1, 2] / K[1, 1]])  # image half-extent / focal
        self.ray_tolerance = RAY_TOLERANCE
        self._group = np.zeros(mujoco.mjNGROUP, dtype=np.uint8)
        self._group[geomgroup] = 1
        self._geomid = np.zeros(self.nray, dtype=np.int32)
        self._dist = np.zeros(self.nray, dtype=np.float64)

    def cast_into(self, data: mujoco.MjData, origin: np.ndarray, dirs: np.ndarray, n: int, geomid: np.ndarray,
                  dist: np.ndarray) -> None:
        """Cast ``n`` rays from ``origin`` along ``dirs`` (flat, 3 n) against the world's geoms into
        ``geomid`` (-1: no hit) and ``dist``."""
        mujoco.mj_multiRay(self.model, data, origin, dirs, self._group, 1, -1, geomid, dist, None, n, mujoco.mjMAXVAL)

    def _cast(self, data: mujoco.MjData, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        n = len(dirs)
        self.cast_into(data, origin, np.ascontiguousarray(dirs).ravel(), n, self._geomid[:n], self._dist[:n])
        return np.where(self._geomid[:n] >= 0, self._dist[:n], np.inf)

    def visible_points(self, data: mujoco.MjData, pose: CameraPose) -> np.ndarray:
        """World points (M, 3) of surface seen through the grid of camera ``pose``."""
        dirs = self.ray_directions @ pose.rotation.T
        dist = self._cast(data, pose.position, dirs)
        hit = np.isfinite(dist)
        return pose.position + dirs[hit] * dist[hit, None]

    def fraction(self, data: mujoco.MjData, pose_a: CameraPose, pose_b: CameraPose) -> float:
        """Fraction in [0, 1] of what camera A sees that camera B also sees (0 when A sees nothing)."""
        points = self.visible_points(data, pose_a)
        if len(points) == 0:
            return 0.0
        # Inside B's image, in front of it: |x| < z cx / fx and |y| < z cy / fy in B's camera frame
        # (no division, so no NaN for points in B's plane; this runs inside env.step).
        delta = points - pose_b.position
        pc = delta @ pose_b.rotation
        candidate = (np.abs(pc[:, :2]) < pc[:, 2:3] * self.half_tan).all(axis=1)
        if not candidate.any():
            return 0.0
        delta = delta[candidate]
        rng = np.sqrt((delta * delta).sum(axis=1))
        dist = self._cast(data, pose_b.position, delta / rng[:, None])
        return float(np.count_nonzero(dist >= rng - self.ray_tolerance)) / len(points)
