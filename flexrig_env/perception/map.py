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
ICP_GATE = 0.2  # m: points this close to the map count as its overlap when judging an ICP correction


@dataclass
class MapStats:
    points: int
    voxels_added: int
    icp_correction: float  # m: how far ICP moved the new cloud (0 when its correction was rejected)
    icp_accepted: bool = False
    merged: np.ndarray | None = None  # the points as merged (after any ICP correction), for remove()


class VoxelMap:
    """Points merged per voxel of ``voxel_size`` metres."""

    def __init__(self, voxel_size: float = 0.05) -> None:
        if not voxel_size > 0:
            raise ValueError(f"voxel_size must be > 0, got {voxel_size!r}")
        self.voxel_size = float(voxel_size)
        self._index: dict[tuple[int, int, int], int] = {}
        self._sum = np.zeros((0, 3))
        self._color_sum = np.zeros((0, 3))
        self._count = np.zeros(0, dtype=np.int64)  # points merged into each voxel
        self._seen = np.zeros(0, dtype=np.int64)  # keyframes (add calls) that put a point in it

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
        """How many keyframes saw each voxel (independent estimates of its point)."""
        return self._seen.copy()

    def confirmed(self, min_seen: int = 2) -> np.ndarray:
        """Mask of voxels seen by at least ``min_seen`` keyframes: a mismatch along an epipolar line
        triangulates consistently in its own pair but rarely lands in the same voxel twice."""
        return self._seen >= min_seen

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
            self._seen = np.concatenate([self._seen, np.zeros(new, dtype=np.int64)])
        np.add.at(self._sum, slots, points)
        np.add.at(self._color_sum, slots, colors)
        np.add.at(self._count, slots, 1)
        self._seen[np.unique(slots)] += 1
        return new

    def remove(self, points: np.ndarray, colors: np.ndarray) -> int:
        """Take back one earlier :meth:`add` of exactly these points and colours (a keyframe being
        re-estimated); voxels left empty are dropped. Returns how many voxels were dropped."""
        points = np.asarray(points, dtype=float).reshape(-1, 3)
        colors = np.asarray(colors, dtype=float).reshape(-1, 3)
        keys = map(tuple, np.floor(points / self.voxel_size).astype(np.int64))
        try:
            slots = np.fromiter((self._index[k] for k in keys), dtype=np.int64, count=len(points))
        except KeyError as exc:
            raise ValueError(f"remove(): voxel {exc.args[0]} holds none of these points; "
                             "only a cloud that was added can be removed") from None
        np.subtract.at(self._sum, slots, points)
        np.subtract.at(self._color_sum, slots, colors)
        np.subtract.at(self._count, slots, 1)
        self._seen[np.unique(slots)] -= 1
        keep = self._count > 0
        dropped = int((~keep).sum())
        if dropped:
            order = sorted(self._index, key=self._index.__getitem__)  # keys by slot
            self._index = {k: i for i, k in enumerate(k for k, kept in zip(order, keep) if kept)}
            self._sum, self._color_sum = self._sum[keep], self._color_sum[keep]
            self._count, self._seen = self._count[keep], self._seen[keep]
        return dropped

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

    def integrate(self, points: np.ndarray, colors: np.ndarray, icp: bool = True,
                  icp_min_gain: float = 0.3) -> MapStats:
        """Align (optionally) and merge one keyframe's cloud.

        ICP's correction is kept only when it brings the cloud's overlap with the map at least
        ``icp_min_gain`` closer (median distance of the points within ``ICP_GATE`` m of the map).
        Clouds arrive anchored by odometry; with a good anchor ICP can only fit the clouds' own
        non-rigid depth errors to each other, which moved the map away from the true surfaces
        (measured: see docs/decisions.md), while a real anchor error shows as a large gain.
        """
        points = np.asarray(points, dtype=float).reshape(-1, 3)
        pose = self.align(points) if icp else np.eye(4)
        moved = points @ pose[:3, :3].T + pose[:3, 3]
        accepted = bool(icp and not np.allclose(pose, np.eye(4)))
        if accepted:
            before, after = self.overlap_distance(points), self.overlap_distance(moved)
            accepted = before is not None and after is not None and after <= (1.0 - icp_min_gain) * before
        if not accepted:
            moved = points
        correction = float(np.linalg.norm(moved - points, axis=1).mean()) if len(points) else 0.0
        return MapStats(len(self), self.add(moved, colors), correction, accepted, moved)

    def overlap_distance(self, points: np.ndarray) -> float | None:
        """Median distance from ``points`` to the nearest map point, over those within ``ICP_GATE``
        m (the overlap); None when fewer than 20 overlap."""
        if len(self) < 20 or len(points) < 20:
            return None
        from scipy.spatial import cKDTree

        d, _ = cKDTree(self.points).query(points, distance_upper_bound=ICP_GATE)
        d = d[np.isfinite(d)]
        return float(np.median(d)) if len(d) >= 20 else None

    def write_ply(self, path: str | Path) -> Path:
        """Binary little-endian PLY: x, y, z (float32, metres, world frame), red, green, blue (uint8),
        count (uint32: keyframes that saw the voxel)."""
        pts, col, cnt = self.points.astype("<f4"), self.colors, self._seen.astype("<u4")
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
