"""The global map (feature and block-matched points): voxels in the world frame, ICP, binary PLY export.

Each keyframe's cloud is aligned to the map with kiss-icp's point-to-point registration
(``Registration.align_points_to_map`` on a ``VoxelHashMap``, coarse to fine, starting from the
odometry-anchored pose: identity) and merged. A voxel keeps the running mean of its points, their
mean colour and how often it was seen, so memory is bounded by the mapped volume, not the flight
time.

A stereo point is uncertain along its viewing ray (its depth) and precise across it. Merged with
an ``origin`` and a ``reach``, a point whose own voxel is still empty joins the nearest existing
voxel along its ray from the camera within ``reach`` instead of opening a voxel of its own: a
second look at a surface refines that surface's voxel rather than adding one beside it, as depth
fusion does along rays.

With ``fusion="information"`` a voxel's point is the information-weighted mean of its points
instead of their plain mean: each point comes with its 3x3 information matrix (the inverse of its
covariance: :func:`stereo_information`, uncertain along the viewing ray by the depth's error, ``z /
b`` times more than across it), and the voxel holds ``(sum L_i)^-1 sum L_i x_i``, so that a close
look outweighs a far one and looks from two directions meet where their rays cross. With
``fusion="inverse_variance"`` it is the mean weighted by each point's scalar ``1 / sigma^2`` (its
depth's variance): a close look still outweighs a far one, and since every weight is a scalar the
weighted centroid of points on a plane stays on it.

Each voxel carries its point's uncertainty (metres, one standard deviation along its worst
direction, predicted by the stereo model: :meth:`VoxelMap.uncertainty`) and how many points made
it (:attr:`VoxelMap.observations`); ``map.ply`` holds both beside the keyframe count
(:mod:`.ply`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flexrig_env.perception.ply import PLY_PROPERTIES, encode_ply
from flexrig_env.runs import atomic_write_bytes

ICP_STAGES = ((0.5, 1.0), (0.2, 0.4), (0.08, 0.16))  # (voxel size, max correspondence distance), m
ICP_GATE = 0.2  # m: points this close to the map count as its overlap when judging an ICP correction
KEY_OFFSET = 1 << 20  # voxel indices within +-2^20 of the origin pack into 21 bits each
FUSIONS = ("mean", "inverse_variance", "information")


def stereo_depths(points: np.ndarray, origin: np.ndarray, axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each point's depth along the optical ``axis`` of the camera centred at ``origin`` (<= 0 for a
    point behind it), and its unit viewing ray."""
    rays = np.asarray(points, dtype=float).reshape(-1, 3) - np.asarray(origin, dtype=float).reshape(1, 3)
    depth = rays @ np.asarray(axis, dtype=float).reshape(3)
    return depth, rays / np.maximum(np.linalg.norm(rays, axis=1, keepdims=True), 1e-12)


def stereo_sigma(points: np.ndarray, origin: np.ndarray, axis: np.ndarray, focal: float, baseline: float,
                 noise_px: float) -> np.ndarray:
    """Each stereo point's standard deviation (m) of its depth z (along the optical axis; the error
    lies along the point's viewing ray): ``z^2 sigma_d / (f b)`` for a matching noise of standard
    deviation ``noise_px`` (sigma_d), a camera of ``focal`` px and a ``baseline`` of metres (the
    standard stereo model, e.g. Hartley and Zisserman, 2003). NaN for a point not in front of the
    camera (which :meth:`VoxelMap.add` refuses)."""
    depth, _ = stereo_depths(points, origin, axis)
    return np.where(depth > 0, depth ** 2 * noise_px / (focal * baseline), np.nan)


def stereo_information(points: np.ndarray, origin: np.ndarray, axis: np.ndarray, focal: float,
                       baseline: float, noise_px: float = 1.0) -> np.ndarray:
    """The information matrices (N, 3, 3) of stereo points seen from the camera centre ``origin``
    along the optical ``axis``, by a camera of ``focal`` px on a ``baseline`` of metres, for a
    matching noise of ``noise_px`` (a common factor, which cancels in the weighted mean and sets
    the fused uncertainty's scale): ``sigma_z = z^2 sigma_d / (f b)`` along the viewing ray,
    ``sigma_perp = z sigma_d / f`` across it, with z the depth along the axis."""
    depth, unit = stereo_depths(points, origin, axis)
    depth = np.maximum(depth, 1e-6)
    along = (focal * baseline / (depth ** 2 * noise_px)) ** 2  # 1 / sigma_z^2
    across = (focal / (depth * noise_px)) ** 2  # 1 / sigma_perp^2
    outer = unit[:, :, None] * unit[:, None, :]
    return across[:, None, None] * np.eye(3) + (along - across)[:, None, None] * outer


@dataclass
class MapStats:
    points: int
    voxels_added: int
    icp_correction: float  # m: how far ICP moved the new cloud (0 when its correction was rejected)
    icp_accepted: bool = False
    merged: np.ndarray | None = None  # the points as merged (after any ICP correction), for remove()
    codes: np.ndarray | None = None  # the voxel each merged point joined, for remove()
    information: np.ndarray | None = None  # their information matrices as merged, for remove()
    sigma: np.ndarray | None = None  # their standard deviations as merged, for remove()


class VoxelMap:
    """Points merged per voxel of ``voxel_size`` metres: their mean; with ``fusion="inverse_variance"``
    their mean weighted by ``1 / sigma^2`` (each :meth:`add` then takes the points' ``sigma``); or
    with ``fusion="information"`` their information-weighted mean (each :meth:`add` then takes the
    points' information matrices).
    Given each point's standard deviation (``sigma``) a voxel also carries its point's
    (:meth:`uncertainty`)."""

    def __init__(self, voxel_size: float = 0.05, fusion: str = "mean") -> None:
        if not voxel_size > 0:
            raise ValueError(f"voxel_size must be > 0, got {voxel_size!r}")
        if fusion not in FUSIONS:
            raise ValueError(f"fusion must be one of {list(FUSIONS)}, got {fusion!r}")
        self.voxel_size = float(voxel_size)
        self.fusion = fusion
        self._info = np.zeros((0, 3, 3))  # sum of the points' information matrices (fusion="information")
        self._info_x = np.zeros((0, 3))  # sum of information @ point
        self._keys = np.zeros(0, dtype=np.int64)  # packed voxel indices, sorted
        self._slots = np.zeros(0, dtype=np.int64)  # the row of each key in the arrays below
        self._sum = np.zeros((0, 3))
        self._color_sum = np.zeros((0, 3))
        self._count = np.zeros(0, dtype=np.int64)  # points merged into each voxel
        self._seen = np.zeros(0, dtype=np.int64)  # keyframes (add calls) that put a point in it
        self._var_sum = np.zeros(0)  # sum of the points' variances (m^2), of those given a sigma
        self._unknown = np.zeros(0, dtype=np.int64)  # points merged without a sigma
        self._weight = np.zeros(0)  # sum of 1 / sigma^2 (fusion="inverse_variance")
        self._weight_x = np.zeros((0, 3))  # sum of point / sigma^2

    def __len__(self) -> int:
        return len(self._count)

    @property
    def points(self) -> np.ndarray:
        if not len(self):
            return np.zeros((0, 3))
        if self.fusion == "information":
            return np.linalg.solve(self._info, self._info_x[:, :, None])[:, :, 0]
        if self.fusion == "inverse_variance":
            return self._weight_x / self._weight[:, None]
        return self._sum / self._count[:, None]

    @property
    def colors(self) -> np.ndarray:
        return np.clip(np.round(self._color_sum / np.maximum(self._count[:, None], 1)), 0, 255).astype(np.uint8)

    @property
    def counts(self) -> np.ndarray:
        """How many keyframes saw each voxel (independent estimates of its point)."""
        return self._seen.copy()

    @property
    def observations(self) -> np.ndarray:
        """How many points were merged into each voxel (a keyframe may put several in one)."""
        return self._count.copy()

    def uncertainty(self) -> np.ndarray:
        """Each voxel's point's standard deviation (m) along its worst direction, for independent
        points: with the plain mean ``sqrt(sum sigma_i^2) / n`` (each point's ``sigma``: its
        depth's, where a stereo point is least certain); with ``fusion="inverse_variance"``
        ``(sum sigma_i^-2)^-1/2``; with ``fusion="information"`` the
        square root of the largest eigenvalue of ``(sum L_i)^-1``, in the information matrices'
        units (metres when they are metric, as the pipeline's). NaN (unknown) for a voxel with a
        point merged without a sigma (mean fusion). Errors that points share (a keyframe's pose)
        are not in it: ``benchmarks/map_uncertainty.py`` measures how it compares with the truth."""
        if not len(self):
            return np.zeros(0)
        if self.fusion == "information":
            return np.sqrt(1.0 / np.linalg.eigvalsh(self._info)[:, 0])
        if self.fusion == "inverse_variance":
            return np.sqrt(1.0 / self._weight)
        out = np.sqrt(np.maximum(self._var_sum, 0.0)) / self._count
        out[self._unknown > 0] = np.nan
        return out

    def confirmed(self, min_seen: int = 2) -> np.ndarray:
        """Mask of voxels seen by at least ``min_seen`` keyframes: a mismatch along an epipolar line
        triangulates consistently in its own pair but rarely lands in the same voxel twice."""
        return self._seen >= min_seen

    def _codes(self, points: np.ndarray) -> np.ndarray:
        """One int64 per point: its voxel's three indices packed (21 bits each)."""
        keys = np.floor(points / self.voxel_size).astype(np.int64) + KEY_OFFSET
        if len(keys) and (keys.min() < 0 or keys.max() >= 2 * KEY_OFFSET):
            raise ValueError(f"points lie beyond the map's reach of +-{KEY_OFFSET * self.voxel_size:.0f} m "
                             f"(voxel {self.voxel_size} m)")
        return (keys[:, 0] << 42) | (keys[:, 1] << 21) | keys[:, 2]

    def _accumulate(self, slots: np.ndarray, points: np.ndarray, colors: np.ndarray, sign: int,
                    information: np.ndarray | None = None, sigma: np.ndarray | None = None) -> None:
        n = len(self)
        for k in range(3):
            self._sum[:, k] += sign * np.bincount(slots, weights=points[:, k], minlength=n)
            self._color_sum[:, k] += sign * np.bincount(slots, weights=colors[:, k], minlength=n)
        self._count += sign * np.bincount(slots, minlength=n)
        if sigma is None:
            self._unknown += sign * np.bincount(slots, minlength=n)
        else:
            self._var_sum += sign * np.bincount(slots, weights=sigma ** 2, minlength=n)
        if self.fusion == "inverse_variance":
            weight = 1.0 / sigma ** 2
            self._weight += sign * np.bincount(slots, weights=weight, minlength=n)
            for k in range(3):
                self._weight_x[:, k] += sign * np.bincount(slots, weights=weight * points[:, k], minlength=n)
        if self.fusion == "information":
            weighted = np.einsum("nij,nj->ni", information, points)
            for i in range(3):
                self._info_x[:, i] += sign * np.bincount(slots, weights=weighted[:, i], minlength=n)
                for j in range(3):
                    self._info[:, i, j] += sign * np.bincount(slots, weights=information[:, i, j], minlength=n)

    def _information(self, information: np.ndarray | None, n: int) -> np.ndarray | None:
        if self.fusion != "information":
            return None
        if information is None:
            raise ValueError("a map with fusion='information' needs each point's information matrix (N, 3, 3)")
        information = np.asarray(information, dtype=float)
        if information.shape != (n, 3, 3):
            raise ValueError(f"information must have shape ({n}, 3, 3), got {information.shape}")
        return information

    def _sigma(self, sigma: np.ndarray | None, n: int) -> np.ndarray | None:
        if sigma is None:
            if self.fusion == "inverse_variance":
                raise ValueError("a map with fusion='inverse_variance' needs each point's sigma (N,)")
            return None
        sigma = np.asarray(sigma, dtype=float).reshape(-1)
        if sigma.shape != (n,):
            raise ValueError(f"sigma must have one value per point ({n}), got shape {sigma.shape}")
        if not (np.isfinite(sigma).all() and (sigma > 0).all()):
            raise ValueError("sigma must be finite and > 0 for every point (m)")
        return sigma

    def _find(self, codes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions of sorted ``codes`` among the map's keys and whether each is there."""
        pos = np.searchsorted(self._keys, codes)
        found = pos < len(self._keys)
        found[found] = self._keys[pos[found]] == codes[found]
        return pos, found

    def rows(self, codes: np.ndarray) -> np.ndarray:
        """The row of :attr:`points` of each voxel code (as :meth:`assign` gives), -1 where the map has
        no such voxel (never filled, or emptied by :meth:`remove`)."""
        codes = np.asarray(codes, dtype=np.int64).reshape(-1)
        pos, found = self._find(codes) if len(self._keys) else (np.zeros(len(codes), np.int64),
                                                                np.zeros(len(codes), bool))
        out = np.full(len(codes), -1, dtype=np.int64)
        out[found] = self._slots[pos[found]]
        return out

    def _exists(self, codes: np.ndarray) -> np.ndarray:
        """Whether each of ``codes`` (any order) is a voxel of the map (searched in sorted order:
        three times faster on tens of thousands of codes)."""
        unique, inverse = np.unique(codes, return_inverse=True)
        return self._find(unique)[1][inverse.ravel()]

    def assign(self, points: np.ndarray, origin: np.ndarray | None = None, reach: float = 0.0) -> np.ndarray:
        """The voxel code each point (N, 3) joins: its own voxel; or, with ``origin`` and its own
        voxel still empty, the nearest existing voxel along the ray from ``origin`` through it
        within ``reach`` metres (either side, in steps of one voxel; in front first at equal
        distance)."""
        codes = self._codes(points)
        steps = int(reach // self.voxel_size)
        if origin is None or steps < 1 or not len(self._keys) or not len(points):
            return codes
        idx = np.flatnonzero(~self._exists(codes))
        if not len(idx):
            return codes
        rays = points[idx] - np.asarray(origin, dtype=float).reshape(1, 3)
        rays *= self.voxel_size / np.maximum(np.linalg.norm(rays, axis=1, keepdims=True), 1e-12)
        for k in range(1, steps + 1):  # one voxel further each round, for the points still unmatched
            pts, ray = points[idx], rays
            step_codes = self._codes(np.concatenate([pts - k * ray, pts + k * ray]))  # towards the camera first
            hit = self._exists(step_codes).reshape(2, len(idx))
            joined = hit.any(axis=0)
            codes[idx[joined]] = np.where(hit[0, joined], step_codes[:len(idx)][joined], step_codes[len(idx):][joined])
            idx, rays = idx[~joined], rays[~joined]
            if not len(idx):
                break
        return codes

    def add(self, points: np.ndarray, colors: np.ndarray, codes: np.ndarray | None = None,
            information: np.ndarray | None = None, sigma: np.ndarray | None = None) -> int:
        """Merge points (N, 3) with colours (N, 3), each into its own voxel or into ``codes``
        (from :meth:`assign`), with their ``information`` matrices (N, 3, 3) when the map fuses by
        them and their standard deviations ``sigma`` (N,: m, for :meth:`uncertainty`); returns how
        many voxels were new."""
        points = np.asarray(points, dtype=float).reshape(-1, 3)
        colors = np.asarray(colors, dtype=float).reshape(-1, 3)
        information = self._information(information, len(points))
        sigma = self._sigma(sigma, len(points))
        codes, inverse = np.unique(self._codes(points) if codes is None else codes, return_inverse=True)
        pos, found = self._find(codes)
        slot = np.empty(len(codes), dtype=np.int64)
        slot[found] = self._slots[pos[found]]
        new = int(len(codes) - found.sum())
        slot[~found] = len(self) + np.arange(new)
        self._keys = np.insert(self._keys, pos[~found], codes[~found])  # stays sorted
        self._slots = np.insert(self._slots, pos[~found], slot[~found])
        if new:
            self._sum = np.vstack([self._sum, np.zeros((new, 3))])
            self._color_sum = np.vstack([self._color_sum, np.zeros((new, 3))])
            self._count = np.concatenate([self._count, np.zeros(new, dtype=np.int64)])
            self._seen = np.concatenate([self._seen, np.zeros(new, dtype=np.int64)])
            self._info = np.concatenate([self._info, np.zeros((new, 3, 3))])
            self._info_x = np.vstack([self._info_x, np.zeros((new, 3))])
            self._var_sum = np.concatenate([self._var_sum, np.zeros(new)])
            self._unknown = np.concatenate([self._unknown, np.zeros(new, dtype=np.int64)])
            self._weight = np.concatenate([self._weight, np.zeros(new)])
            self._weight_x = np.vstack([self._weight_x, np.zeros((new, 3))])
        self._accumulate(slot[inverse.ravel()], points, colors, 1, information, sigma)
        self._seen[slot] += 1
        return new

    def remove(self, points: np.ndarray, colors: np.ndarray, codes: np.ndarray | None = None,
               information: np.ndarray | None = None, sigma: np.ndarray | None = None) -> int:
        """Take back one earlier :meth:`add` of exactly these points and colours (with the ``codes``,
        ``information`` and ``sigma`` it was given, if any): a keyframe being re-estimated. Voxels
        left empty are dropped. Returns how many voxels were dropped."""
        points = np.asarray(points, dtype=float).reshape(-1, 3)
        colors = np.asarray(colors, dtype=float).reshape(-1, 3)
        information = self._information(information, len(points))
        sigma = self._sigma(sigma, len(points))
        codes, inverse = np.unique(self._codes(points) if codes is None else codes, return_inverse=True)
        pos = np.minimum(np.searchsorted(self._keys, codes), max(len(self._keys) - 1, 0))
        if len(codes) and (not len(self._keys) or (self._keys[pos] != codes).any()):
            raise ValueError("remove(): a voxel holds none of these points; only a cloud that was added can be removed")
        slot = self._slots[pos]
        self._accumulate(slot[inverse.ravel()], points, colors, -1, information, sigma)
        self._seen[slot] -= 1
        keep = self._count > 0
        dropped = int((~keep).sum())
        if dropped:
            renumber = np.cumsum(keep) - 1
            kept_keys = keep[self._slots]
            self._keys, self._slots = self._keys[kept_keys], renumber[self._slots[kept_keys]]
            self._sum, self._color_sum = self._sum[keep], self._color_sum[keep]
            self._count, self._seen = self._count[keep], self._seen[keep]
            self._info, self._info_x = self._info[keep], self._info_x[keep]
            self._var_sum, self._unknown = self._var_sum[keep], self._unknown[keep]
            self._weight, self._weight_x = self._weight[keep], self._weight_x[keep]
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
                  icp_min_gain: float = 0.3, origin: np.ndarray | None = None, reach: float = 0.0,
                  information: np.ndarray | None = None, sigma: np.ndarray | None = None) -> MapStats:
        """Align (optionally) and merge one keyframe's cloud seen from ``origin`` (``reach``: see
        :meth:`assign`; ``information``: the points' information matrices, for a map that fuses by
        them, turned with the cloud when ICP moves it; ``sigma``: see :meth:`add`).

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
        information = self._information(information, len(points))
        sigma = self._sigma(sigma, len(points))
        if not accepted:
            moved = points
        elif information is not None:
            information = pose[:3, :3] @ information @ pose[:3, :3].T
        correction = float(np.linalg.norm(moved - points, axis=1).mean()) if len(points) else 0.0
        codes = self.assign(moved, origin, reach)
        return MapStats(len(self), self.add(moved, colors, codes, information, sigma), correction, accepted, moved,
                        codes, information, sigma)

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
        """Binary little-endian PLY of :data:`~.ply.PLY_PROPERTIES`: x, y, z (float32, metres, world
        frame), red, green, blue (uint8), count (uint32: keyframes that saw the voxel), uncertainty
        (float32: :meth:`uncertainty`, metres), observations (uint32: points merged into it)."""
        values = (*self.points.T, *self.colors.T, self._seen, self.uncertainty(), self._count)
        return atomic_write_bytes(path, encode_ply(dict(zip((name for _, name, _ in PLY_PROPERTIES), values))))
