"""The SfM's map predicted without rendering: which 25 cm cells it would fill, and how far off.

At an emulated keyframe (the pipeline only maps keyframes: :meth:`PredictedMap.tick`), the surface
cells (:func:`~.evaluation.surface_cells`) that both cameras see, in their images, within range and
unoccluded (rays cast with ``mj_multiRay`` as :mod:`.overlap` does) each get

- the probability that the pipeline puts a point there: block matching inside its depth window
  (the same window and disparity limits as :mod:`.dense`), fading with the disparity gradient
  (the surface's slant against the baseline) and a small footprint, beside matched ORB features
  whose number grows with the cell's footprint in pixels;
- that point's error normal to the surface from the closed-form stereo model
  (:func:`stereo_error`): range, the parallax between the two rays, the incidence, pixel noise and
  the relative-rotation uncertainty, plus a floor and a fraction of outliers.

"Predicted within 5 cm" is a probability, not a threshold: a keyframe's point in a cell is within
5 cm with ``P(|e| <= 5 cm)`` under a zero-mean normal ``e``; keyframes draw their errors
independently (each has its own rotation error) and their features too, but whether block
matching works on a cell is the cell's own texture, the same at every keyframe: it matches at a
keyframe when its texture quantile (``LEVELS``, integrated over) lies below that keyframe's chance.
Completeness is the expected fraction of the cells seen that hold a point within 5 cm; a cell
counts as covered once that probability reaches one half. The parameters are fitted to real SfM
flights (``CALIBRATED``); docs/decisions.md, "The predicted map", says what the model ignores.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

from flexrig_env.assets.world import WorldGeometry
from flexrig_env.perception.camera import CameraModel, CameraPose
from flexrig_env.perception.evaluation import surface_cells
from flexrig_env.perception.stereo_model import (  # noqa: F401 (the model's names, importable from here too)
    CALIBRATED, DENSE_MAX_DEPTH, DENSE_MIN_DEPTH, KEYFRAME_RATIO, MAX_DEPTH, MAX_INTERVAL, REFERENCE_PARALLAX,
    TOLERANCE, StereoErrorParams, dense_window, rotation_sigma, stereo_error, within_probability)

RAY_TOLERANCE = 0.02  # m: as evaluation's visibility test
TRACKED = 64  # cells standing in for the tracked corners between keyframes
# Occlusion verdicts reused while both cameras stay this close (m, their positions together) to
# where the rays were cast: a hidden cell is near an occluding edge more often than a visible one.
OCCLUSION_REUSE, VISIBLE_REUSE = 0.25, 1.0
SETTLED = 0.005  # a seen cell whose chances this keyframe would change by less: no rays
LEVELS = (np.arange(16) + 0.5) / 16  # quantiles of a cell's texture (how hard it is to match)
ERROR_BINS = np.geomspace(1e-3, 3.0, 64)  # m: the predicted errors' histogram (for the median)
_BIN_STEP = math.log(ERROR_BINS[1] / ERROR_BINS[0])


@dataclass
class KeyframeObservation:
    """The cells both cameras of one keyframe see (indices into ``PredictedMap.cells``) and, per
    cell, the chance of a point, its error's standard deviation and the chance it is within 5 cm;
    ``ok`` False: the keyframe fails (too few shared cells)."""

    cells: np.ndarray
    p_dense: np.ndarray
    p_feature: np.ndarray
    sigma: np.ndarray
    p_within: np.ndarray
    ok: bool
    features: dict[str, np.ndarray]
    viewpoint: float = 0.0  # rad: the median parallax over the cells both cameras see
    # the cells' merged chances as observe computed them, for integrate (None: integrate merges)
    merged: tuple | None = field(default=None, init=False, repr=False, compare=False)

    @property
    def p_point(self) -> np.ndarray:
        """Chance that the keyframe puts a point (block-matched or a feature) in each cell."""
        return 1.0 - (1.0 - self.p_dense) * (1.0 - self.p_feature)


def cell_normals(world: WorldGeometry, centres: np.ndarray) -> np.ndarray:
    """Outward unit normal (N, 3) of each surface cell: the face of the box it lies on, else +z."""
    normals = np.tile([0.0, 0.0, 1.0], (len(centres), 1))
    for box in world.boxes:
        local = (centres - box.center) @ box.rotation
        gap = np.abs(np.abs(local) - box.half_extents)
        axis = np.argmin(gap, axis=1)
        on = (gap[np.arange(len(local)), axis] < 1e-6) & np.all(np.abs(local) <= box.half_extents + 1e-6, axis=1)
        sign = np.sign(local[np.arange(len(local)), axis])
        normals[on] = box.rotation[:, axis[on]].T * sign[on, None]
    return normals


class PredictedMap:
    """The predicted map of one episode over ``world``'s surface cells.

    Args:
        model: the compiled scene (its world geoms, group 0, are cast against).
        camera: both onboard cameras' model (intrinsics, image size).
        world: the ground truth (boxes and floor).
        params: the error and coverage model (the fitted one by default).
        cell_size: the cells' edge (m), as the ground-truth evaluation's.
    """

    def __init__(self, model: mujoco.MjModel, camera: CameraModel, world: WorldGeometry,
                 params: StereoErrorParams = CALIBRATED, cell_size: float = 0.25) -> None:
        self.model, self.camera, self.world, self.params = model, camera, world, params
        self.cells = surface_cells(world, cell_size)
        self.normals = cell_normals(world, self.cells)
        self.is_floor = (np.abs(self.cells[:, 2] - world.floor_height) < 1e-9) & (self.normals[:, 2] > 0.5)
        self.cell_size = cell_size
        K = camera.K
        self.focal = float(K[0, 0])
        self._K = K
        # Tiles of about 1 m (a cube face, a floor square): culled against both frusta before cells.
        key = np.floor(self.cells + 1e-6).astype(np.int64)
        key = np.column_stack([key, np.argmax(np.abs(self.normals), axis=1) * 2 + (self.normals.sum(1) > 0)])
        _, tile, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
        order = np.argsort(tile, kind="stable")
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        members = np.full((len(counts), counts.max()), -1, dtype=np.int64)
        rank = np.arange(len(order)) - starts[tile[order]]
        members[tile[order], rank] = order
        self._tile_members = members
        self._tile_centre = np.column_stack([np.bincount(tile, weights=self.cells[:, k]) for k in range(3)])
        self._tile_centre /= counts[:, None]
        spread = np.linalg.norm(self.cells - self._tile_centre[tile], axis=1)
        self._tile_radius = np.zeros(len(counts))
        np.maximum.at(self._tile_radius, tile, spread)
        self._tile_radius += 1e-6
        self._tile_ht = np.vstack([self._tile_centre.T, np.ones(len(counts))])  # homogeneous, by column
        self._tile_sq = (self._tile_centre * self._tile_centre).sum(axis=1)
        self._half_tan = np.array([K[0, 2] / K[0, 0], K[1, 2] / K[1, 1]])
        tx, ty = self._half_tan  # the image's side planes and the near plane, camera frame: a . x + c > 0
        self._frustum = np.array([[-1.0, 1.0, 0.0, 0.0, 0.0], [0.0, 0.0, -1.0, 1.0, 0.0], [tx, tx, ty, ty, 1.0]])
        self._frustum_offset = np.array([0.0, 0.0, 0.0, 0.0, -0.1])
        self._side_planes = self._frustum / np.linalg.norm(self._frustum, axis=0)  # unit normals, camera frame
        self._planes = np.empty((5, 4))  # the frustum's planes in the world at a frame (needs_keyframe's buffer)
        self._group = np.zeros(mujoco.mjNGROUP, dtype=np.uint8)
        self._group[0] = 1
        self.reset()

    def reset(self) -> None:
        """Forget the episode: nothing seen, nothing mapped."""
        n = len(self.cells)
        self.seen = np.zeros(n, dtype=bool)
        self.empty = np.ones(n)  # P(no point yet)
        self.uncovered = np.ones(n)  # P(no point within 5 cm yet)
        self._empty_levels = np.ones((n, len(LEVELS)))  # the same, per texture quantile
        self._cast_from = np.full((n, 6), np.inf)  # both cameras' positions at a cell's last occlusion test
        self._cast_visible = np.zeros(n, dtype=bool)  # its verdict
        self._uncovered_levels = np.ones((n, len(LEVELS)))
        self.error_weights = np.zeros(len(ERROR_BINS))
        self.keyframes = self.failed_keyframes = 0
        self.last_gain = 0.0  # expected newly covered cells of the last keyframe
        self._track: np.ndarray | None = None
        self._alive = np.zeros(0, dtype=bool)
        self._track_start = 0
        self._since = 0

    # -- keyframes ----------------------------------------------------------------------------------
    def tick(self, data: mujoco.MjData, left: CameraPose, right) -> KeyframeObservation | None:
        """One frame pair seen by the pipeline: a keyframe (observed and integrated) when the tracked
        cells fall below the pipeline's keyframe ratio or after its longest interval, else None.
        ``right``: the right camera's pose, or a function returning it (only keyframes need it). A
        rig of more than two drones: a list of poses (every follower's), each pair with the left
        camera observed and integrated in turn (each another chance for a cell, correlated with the
        others through the cells' texture quantiles as keyframes are), and the list of observations
        returned."""
        if not self.needs_keyframe(left):
            return None
        rights = right() if callable(right) else right
        self._since = 0
        if isinstance(rights, CameraPose):
            obs = self.observe(data, left, rights)
            self.last_gain = self.integrate(obs)
            return obs
        counts = self.keyframes, self.failed_keyframes
        pairs, self.last_gain = [], 0.0
        for r in rights:  # each observed after the last pair's integration: it sees what that one mapped
            pairs.append(self.observe(data, left, r))
            self.last_gain += self.integrate(pairs[-1])
        ok = any(o.ok for o in pairs)  # one keyframe of the rig, however many pairs map
        self.keyframes, self.failed_keyframes = counts[0] + ok, counts[1] + (not ok)
        return pairs

    def needs_keyframe(self, left: CameraPose) -> bool:
        """Whether the pipeline would make this frame a keyframe (counts the frame)."""
        self._since += 1
        if self._track is None or self._since >= MAX_INTERVAL:
            return True
        # A tracked point once out of the image is lost for good (as the tracker drops it). Inside:
        # on the positive side of the image's four side planes and the near plane, all five in one
        # product with the points in homogeneous coordinates (planes by points: numpy reduces the
        # long axis faster).
        planes = self._planes  # (5, 4): each plane's world normal and offset
        ra = left.rotation @ self._frustum
        planes[:, :3] = ra.T
        planes[:, 3] = self._frustum_offset - left.position @ ra  # the products as they were, bit for bit
        self._alive &= (planes @ self._track_ht).min(axis=0) > 0
        return int(np.count_nonzero(self._alive)) < KEYFRAME_RATIO * self._track_start

    def observe(self, data: mujoco.MjData, left: CameraPose, right: CameraPose) -> KeyframeObservation:
        """The cells both cameras see from ``left`` and ``right`` now, with the model's predictions.
        Rays are cast only for cells not seen before and those whose outcome can still change."""
        params = self.params
        cand = self._in_view(left, right)
        at = self.cells.take(cand, axis=0)  # take: row gathers at a quarter of indexing's cost
        delta_l = at - left.position
        pc = delta_l @ left.rotation
        left_in = self._in_image(pc)
        # the tracked corners until the next keyframe: cells in the left image, occlusion aside
        in_left = cand[left_in]
        self._track = self.cells[in_left[:: max(1, len(in_left) // TRACKED)]]
        self._track_ht = np.vstack([self._track.T, np.ones(len(self._track))])
        self._track_start = len(self._track)
        self._alive = np.ones(len(self._track), dtype=bool)
        delta_r = at - right.position
        both = left_in & self._in_image(delta_r @ right.rotation)
        # a face turned away from either camera is hidden by its own box: no ray needed for that.
        # Each product once over the candidates, subset below (the same values as computed there).
        normals = self.normals.take(cand, axis=0)
        face_l, face_r = _dot(delta_l, normals), _dot(delta_r, normals)
        both &= (face_l < 0) & (face_r < 0)
        shared = int(both.sum())
        sq_l, sq_r, lr = _dot(delta_l, delta_l), _dot(delta_r, delta_r), _dot(delta_l, delta_r)
        # the dense search reaches the nearest features (as the pipeline: a low percentile); the
        # pair's rotation uncertainty follows its median parallax
        nearest = _low_percentile(pc[:, 2][both]) if shared else DENSE_MIN_DEPTH
        cos_parallax = lr[both] / np.sqrt(sq_l[both] * sq_r[both])
        viewpoint = float(np.arccos(np.clip(_median(cos_parallax), -1.0, 1.0))) if shared else 0.0
        # settled cells (no chance left to change) need nothing more
        empty, uncovered = self.empty[cand], self.uncovered[cand]
        sub = np.flatnonzero(both & ~(self.seen[cand] & (np.maximum(empty, uncovered) < SETTLED)))
        cand, z, empty, uncovered = cand[sub], pc[sub, 2], empty[sub], uncovered[sub]
        r_l, r_r = np.sqrt(sq_l[sub]), np.sqrt(sq_r[sub])
        n = normals.take(sub, axis=0)
        cos_l = np.abs(face_l[sub]) / r_l
        cos_r = np.abs(face_r[sub]) / r_r
        parallax = np.arccos(np.clip(lr[sub] / (r_l * r_r), -1.0, 1.0))
        baseline = float(np.linalg.norm(right.position - left.position))
        z_lo, z_hi = dense_window(self.focal, baseline, nearest)
        footprint = (self.focal * self.cell_size / r_l) ** 2 * cos_l  # px
        tilt = np.sqrt(np.maximum(0.0, 1.0 - (n @ left.rotation[:, 2]) ** 2))
        gradient = baseline * tilt / np.maximum(r_l * cos_l, 1e-6)
        features = {"z": z, "range_left": r_l, "range_right": r_r, "parallax": parallax, "cos_left": cos_l,
                    "cos_right": cos_r, "footprint": footprint, "gradient": gradient, "floor": self.is_floor[cand],
                    "window": (z >= z_lo) & (z <= z_hi)}
        p_dense, p_feature = match_probabilities(features, params)
        sigma = stereo_error(r_l, r_r, parallax, cos_l, self.focal, params, rotation_sigma(viewpoint, params))
        p_within = within_probability(sigma, params)
        # What this keyframe would change in each seen cell (its texture quantiles already matched
        # gain only from new draws): cells where that is negligible are not cast for.
        unseen = ~self.seen[cand]
        # Occlusion depends on the two cameras' positions only: a verdict cast from within
        # OCCLUSION_REUSE of both stands (the drones move a few cm between frames).
        here = np.concatenate([left.position, right.position])
        gap = self._cast_from.take(cand, axis=0) - here
        gap *= gap
        moved = gap[:, 0] + gap[:, 1] + gap[:, 2] + gap[:, 3] + gap[:, 4] + gap[:, 5]  # np.sum's order
        fresh = moved < np.where(self._cast_visible[cand], VISIBLE_REUSE, OCCLUSION_REUSE) ** 2
        reuse = np.flatnonzero(fresh)
        # What this keyframe would change in each cell (its texture quantiles already matched gain
        # only from new draws): a seen cell where that is negligible is not cast for.
        unc, emp = _merge(self._uncovered_levels.take(cand, axis=0), self._empty_levels.take(cand, axis=0), p_dense,
                          p_feature, p_within)
        unc_mean, emp_mean = unc.mean(axis=1), emp.mean(axis=1)
        change = np.maximum(uncovered - unc_mean, empty - emp_mean)
        need = np.flatnonzero((unseen | (change > SETTLED)) & ~fresh)
        visible = need[self._unoccluded(data, left.position, delta_l.take(sub[need], axis=0), r_l[need])]
        visible = visible[self._unoccluded(data, right.position, delta_r.take(sub[visible], axis=0), r_r[visible])]
        self._cast_from[cand[need]] = here
        self._cast_visible[cand[need]] = False
        self._cast_visible[cand[visible]] = True
        kept = np.zeros(len(cand), dtype=bool)
        kept[visible] = True
        kept[reuse[self._cast_visible[cand[reuse]]]] = True
        keep = np.flatnonzero(kept)
        obs = KeyframeObservation(cand[keep], p_dense[keep], p_feature[keep], sigma[keep], p_within[keep],
                                  shared >= params.min_shared_cells, {k: v[keep] for k, v in features.items()},
                                  viewpoint)
        obs.merged = (unc.take(keep, axis=0), emp.take(keep, axis=0), unc_mean[keep], emp_mean[keep])
        return obs

    def integrate(self, obs: KeyframeObservation) -> float:
        """Merge one keyframe's prediction; returns the expected number of newly covered cells."""
        self.seen[obs.cells] = True  # seen by both cameras of a keyframe, whether it maps or not
        if not obs.ok:
            self.failed_keyframes += 1
            return 0.0
        self.keyframes += 1
        idx = obs.cells
        before, empty_before = self.uncovered[idx].copy(), self.empty[idx].copy()
        merged = obs.merged
        if merged is None:
            uncovered, empty = merge_levels(self._uncovered_levels[idx], self._empty_levels[idx], obs)
            merged = (uncovered, empty, uncovered.mean(axis=1), empty.mean(axis=1))
        self._uncovered_levels[idx], self._empty_levels[idx], self.uncovered[idx], self.empty[idx] = merged
        # The voxels' errors: a cell's voxels are opened by its first points (later ones join them
        # along their rays, the map's merge_reach), so each keyframe's weigh by the chance they are the first.
        bins = np.clip(np.rint(np.log(obs.sigma / ERROR_BINS[0]) / _BIN_STEP), 0, len(ERROR_BINS) - 1).astype(int)
        self.error_weights += np.bincount(bins, weights=empty_before - self.empty[idx], minlength=len(ERROR_BINS))
        return float((before - self.uncovered[idx]).sum())

    # -- summaries ----------------------------------------------------------------------------------
    @property
    def covered(self) -> np.ndarray:
        """Mask of the cells covered with a probability of at least one half."""
        return self.seen & (self.uncovered <= 0.5)

    def completeness(self) -> float | None:
        """Expected fraction of the cells seen by both cameras of a keyframe that hold a point within 5 cm."""
        if not self.seen.any():
            return None
        return float((1.0 - self.uncovered[self.seen]).mean())

    def median_error(self) -> float | None:
        """Median predicted distance (m) of the map's points to the true surface (None: no points)."""
        return mixture_median(self.error_weights, self.params)

    # -- geometry -----------------------------------------------------------------------------------
    def _in_view(self, left: CameraPose, right: CameraPose) -> np.ndarray:
        """Indices of the cells of the tiles that may lie in both frusta within range: for each
        camera, no farther than a tile's radius behind its near plane or its four image sides
        (unit normals), and within ``MAX_DEPTH`` plus the radius; one product for all the planes."""
        rows, ranges = [], []
        for pose in (left, right):
            ra = pose.rotation @ self._side_planes  # the five planes' normals (world), by column
            rows.append(np.column_stack([ra.T, -pose.position @ ra]))
            ranges.append(pose.position)
        ranges = np.array(ranges)
        # planes by tiles (numpy reduces the long axis faster): ten signed distances, then the two
        # cameras' positions dotted with each tile's centre
        signed = np.vstack([*rows, np.column_stack([ranges, np.zeros(2)])]) @ self._tile_ht
        r = self._tile_radius
        sq = self._tile_sq - 2.0 * signed[10:] + (ranges * ranges).sum(axis=1)[:, None]
        keep = ((signed[:10] + r).min(axis=0) >= 0) & (sq.max(axis=0) <= (MAX_DEPTH + r) ** 2)
        idx = self._tile_members.take(np.flatnonzero(keep), axis=0).ravel()
        return idx[idx >= 0]

    def _in_image(self, pc: np.ndarray) -> np.ndarray:
        """As evaluation's visibility test: in front, inside the image, within range."""
        K, z = self._K, pc[:, 2]
        front = z > 0.1
        zs = np.where(front, z, 1.0)
        u = pc[:, 0] / zs * K[0, 0] + K[0, 2]
        v = pc[:, 1] / zs * K[1, 1] + K[1, 2]
        return (front & (u >= 0) & (u < self.camera.width) & (v >= 0) & (v < self.camera.height)
                & (_dot(pc, pc) <= MAX_DEPTH ** 2))

    def _unoccluded(self, data: mujoco.MjData, origin: np.ndarray, delta: np.ndarray, rng: np.ndarray) -> np.ndarray:
        n = len(delta)
        if n == 0:
            return np.zeros(0, dtype=bool)
        geomid = np.empty(n, dtype=np.int32)
        dist = np.empty(n)
        dirs = np.ascontiguousarray(delta / rng[:, None])
        mujoco.mj_multiRay(self.model, data, np.asarray(origin, dtype=float), dirs.ravel(), self._group, 1, -1,
                           geomid, dist, None, n, mujoco.mjMAXVAL)
        return (geomid >= 0) & (dist >= rng - RAY_TOLERANCE)


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot products of (N, 3) arrays: ``(a * b).sum(axis=1)`` bit for bit (the same
    left-to-right sum), at a quarter of its cost (numpy reduces a short last axis slowly)."""
    return a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1] + a[:, 2] * b[:, 2]


def _median(values: np.ndarray) -> float:
    """np.median(values) bit for bit (the mean of the middle two for an even count), by one partial sort."""
    n = len(values)
    half = n // 2
    if n % 2:
        return float(np.partition(values, half)[half])
    part = np.partition(values, [half - 1, half])
    return float((part[half - 1] + part[half]) / 2.0)


def _low_percentile(values: np.ndarray, q: float = 2.0) -> float:
    """np.percentile(values, q) by a partial sort (the pipeline's 'nearest features' percentile)."""
    k = (len(values) - 1) * q / 100.0
    lo = int(math.floor(k))
    part = np.partition(values, [lo, min(lo + 1, len(values) - 1)])
    return float(part[lo] + (k - lo) * (part[min(lo + 1, len(values) - 1)] - part[lo]))


def merge_levels(uncovered: np.ndarray, empty: np.ndarray, obs: KeyframeObservation) -> tuple[np.ndarray, np.ndarray]:
    """One keyframe merged into cells' chances of no good point and of no point yet (M, ``LEVELS``):
    at a texture quantile block matching works when the keyframe's chance exceeds it; a feature and
    each point's error are this keyframe's own draws."""
    return _merge(np.array(uncovered, dtype=float), np.array(empty, dtype=float), obs.p_dense, obs.p_feature,
                  obs.p_within)


def _merge(uncovered, empty, p_dense, p_feature, p_within) -> tuple[np.ndarray, np.ndarray]:
    """merge_levels on arrays it may overwrite (gathered copies)."""
    hit = p_dense[:, None] > LEVELS[None, :]
    # no good point: no good feature, and no good block-matched one where the texture matches
    # (in place: the callers pass gathered copies)
    np.multiply(uncovered, (1.0 - p_feature * p_within)[:, None], out=uncovered)
    np.multiply(uncovered, (1.0 - p_within)[:, None], out=uncovered, where=hit)
    np.multiply(empty, (1.0 - p_feature)[:, None], out=empty)
    np.copyto(empty, 0.0, where=hit)
    return uncovered, empty


def match_probabilities(f: dict[str, np.ndarray], params: StereoErrorParams = CALIBRATED) -> tuple:
    """Chances that a keyframe puts a point in each cell by block matching (in its depth window,
    fading with the disparity gradient, the surface's slant against the baseline, and with a
    small footprint) and by a matched feature (Poisson in the cell's footprint)."""
    fill = np.where(f["floor"], params.dense_fill_floor, params.dense_fill_cube)
    slant = 1.0 / (1.0 + np.exp(np.minimum(50.0, (f["gradient"] - params.gradient_limit) / params.gradient_width)))
    dense = fill * slant * (1.0 - np.exp(-f["footprint"] / params.footprint_px)) * f["window"]
    return dense, 1.0 - np.exp(-params.feature_density * f["footprint"])


def mixture_median(weights: np.ndarray, params: StereoErrorParams = CALIBRATED) -> float | None:
    """Median of |e| over the mixture of the histogram's errors (``ERROR_BINS`` sigmas) and outliers."""
    from scipy.special import erf

    total = float(weights.sum())
    if total <= 0:
        return None
    w = weights / total
    eps = params.outlier_fraction

    def cdf(m: float) -> float:
        return float((w * ((1 - eps) * erf(m / (math.sqrt(2.0) * ERROR_BINS)) + eps * min(1.0, m))).sum())

    lo, hi = 0.0, 3.0
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if cdf(mid) < 0.5 else (lo, mid)
    return 0.5 * (lo + hi)
