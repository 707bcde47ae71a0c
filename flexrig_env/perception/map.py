"""The global sparse map: a voxel structure in the world frame, ICP alignment, binary PLY export.

Each keyframe's cloud is aligned to the map with kiss-icp's point-to-point registration
(``Registration.align_points_to_map`` on a ``VoxelHashMap``, coarse to fine, starting from the
odometry-anchored pose: identity) and merged. A voxel keeps the running mean of its points, their
mean colour and how often it was seen, so memory is bounded by the mapped volume, not the flight
time.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flexrig_env.runs import atomic_write_bytes

ICP_STAGES = ((0.5, 1.0), (0.2, 0.4), (0.08, 0.16))  # (voxel size, max correspondence distance), m


@dataclass
class MapStats:
    points: int
    voxels_added: int
    icp_correction: float  # m: how far ICP moved the new cloud


class VoxelMap:
    """Points merged per voxel of ``voxel_size`` metres."""

    def __init__(self, voxel_size: float = 0.05) -> None:
        if not voxel_size > 0:
            raise ValueError(f"voxel_size must be > 0, got {voxel_size!r}")
        self.voxel_size = float(voxel_size)
        self._index: dict[tuple[int, int, int], int] = {}
        self._sum = np.zeros((0, 3))
        self._color_sum = np.zeros((0, 3))
        self._count = np.zeros(0, dtype=np.int64)

    def __len__(self) -> int:
        return len(self._count)

    @property
    def points(self) -> np.ndarray:
        return self._sum / self._count[:, None] if len(self) else np.zeros((0, 3))

    @property
    def colors(self) -> np.ndarray:
        return np.clip(np.round(self._color_sum / np.maximum(self._count[:, None], 1)), 0, 255).astype(np.uint8)

    @property
    def counts(self) -> np.ndarray:
        return self._count.copy()

    def add(self, points: np.ndarray, colors: np.ndarray) -> int:
        """Merge points (N, 3) with colours (N, 3); returns how many voxels were new."""
        points = np.asarray(points, dtype=float).reshape(-1, 3)
        colors = np.asarray(colors, dtype=float).reshape(-1, 3)
        keys = np.floor(points / self.voxel_size).astype(np.int64)
        slots = np.empty(len(points), dtype=np.int64)
        new = 0
        for i, key in enumerate(map(tuple, keys)):
            slot = self._index.get(key)
            if slot is None:
                slot = self._index[key] = len(self._index)
                new += 1
            slots[i] = slot
        if new:
            self._sum = np.vstack([self._sum, np.zeros((new, 3))])
            self._color_sum = np.vstack([self._color_sum, np.zeros((new, 3))])
            self._count = np.concatenate([self._count, np.zeros(new, dtype=np.int64)])
        np.add.at(self._sum, slots, points)
        np.add.at(self._color_sum, slots, colors)
        np.add.at(self._count, slots, 1)
        return new

    def align(self, points: np.ndarray) -> np.ndarray:
        """The 4x4 transform that moves ``points`` onto the map (identity when the map is empty)."""
        if len(self) < 20 or len(points) < 20:
            return np.eye(4)
        from kiss_icp.mapping import VoxelHashMap
        from kiss_icp.registration import Registration
        from kiss_icp.voxelization import voxel_down_sample

        reg = Registration(max_num_iterations=50, convergence_criterion=1e-4, max_num_threads=1)
        pose = np.eye(4)
        target = self.points
        for voxel, max_dist in ICP_STAGES:
            voxel_map = VoxelHashMap(voxel_size=voxel, max_distance=1e3, max_points_per_voxel=20)
            voxel_map.add_points(voxel_down_sample(target, voxel * 0.5))
            source = voxel_down_sample(np.ascontiguousarray(points, dtype=np.float64), voxel * 0.5)
            pose = reg.align_points_to_map(points=source, voxel_map=voxel_map, initial_guess=pose,
                                           max_correspondance_distance=max_dist, kernel=max_dist / 3.0)
        return pose

    def integrate(self, points: np.ndarray, colors: np.ndarray, icp: bool = True) -> MapStats:
        """Align (optionally) and merge one keyframe's cloud."""
        pose = self.align(points) if icp else np.eye(4)
        moved = points @ pose[:3, :3].T + pose[:3, 3]
        correction = float(np.linalg.norm(moved - points, axis=1).mean()) if len(points) else 0.0
        return MapStats(len(self), self.add(moved, colors), correction)

    def write_ply(self, path: str | Path) -> Path:
        """Binary little-endian PLY: x, y, z (float32, metres, world frame), red, green, blue (uint8),
        count (uint32)."""
        pts, col, cnt = self.points.astype("<f4"), self.colors, self._count.astype("<u4")
        header = ("ply\nformat binary_little_endian 1.0\ncomment flexrig_env sparse map, world frame, metres\n"
                  f"element vertex {len(pts)}\nproperty float x\nproperty float y\nproperty float z\n"
                  "property uchar red\nproperty uchar green\nproperty uchar blue\nproperty uint count\nend_header\n")
        record = np.dtype([("xyz", "<f4", 3), ("rgb", "u1", 3), ("count", "<u4")])
        body = np.empty(len(pts), dtype=record)
        body["xyz"], body["rgb"], body["count"] = pts, col, cnt
        return atomic_write_bytes(path, header.encode("ascii") + body.tobytes())


def read_ply(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Points and colours of a PLY written by :meth:`VoxelMap.write_ply` (a minimal reader for tests/tools)."""
    data = Path(path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    n = int(next(line.split()[2] for line in data[:end].decode().splitlines() if line.startswith("element vertex")))
    record = np.dtype([("xyz", "<f4", 3), ("rgb", "u1", 3), ("count", "<u4")])
    body = np.frombuffer(data[end:end + n * record.itemsize], dtype=record)
    return body["xyz"].astype(float), body["rgb"].copy()
