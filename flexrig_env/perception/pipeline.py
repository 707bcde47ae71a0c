"""The flexible-stereo SfM loop (the paper's Algorithm 2): track, keyframe, reconstruct, register.

Frames arrive synchronised from the two cameras with odometry (the left camera's pose and the
baseline length). Features of the last keyframe's left image are tracked through the following
left frames with pyramidal Lucas-Kanade optical flow; when fewer than ``keyframe_ratio`` of them
survive, the pair becomes a new keyframe: features are detected and matched across the pair, the
relative pose, triangulation and bundle adjustment give a cloud (:mod:`.stereo`), the block
matcher on the pair rectified with that pose adds the textured surfaces between the features
(:mod:`.dense`), and the cloud is aligned to the global map with ICP (optional) and merged
(:mod:`.map`). Perception consumes frames, intrinsics and
odometry only, so it runs on recorded images as well as inside the env.
"""

from __future__ import annotations

import math
import numbers
import time
from collections import Counter
from dataclasses import dataclass, field

import cv2
import numpy as np

from flexrig_env.perception.bundle import rotation_vector
from flexrig_env.perception.camera import CameraPose
from flexrig_env.perception.dense import DenseCloud, DenseConfig, dense_points, retriangulate
from flexrig_env.perception.features import check_image, track
from flexrig_env.perception.map import VoxelMap, stereo_information, stereo_sigma
from flexrig_env.perception.motion_bias import BiasMeasurement, measure_bias
from flexrig_env.perception.options import RELATIVE_POSES
from flexrig_env.perception.relative_pose import BiasWindow, fuse
from flexrig_env.perception.stereo import PairReconstruction, reconstruct_pair
from flexrig_env.perception.timing import StageTimes



@dataclass
class FrameResult:
    """What one frame pair did: tracked features, whether it became a keyframe, and why not."""

    keyframe: bool
    reason: str | None
    tracked: int
    new_voxels: int = 0
    map_points: int = 0
    matches: int = 0
    inliers: int = 0
    seconds: float = 0.0
    reconstruction: PairReconstruction | None = None  # this pair's (before any rotation fusion)
    merged: list[PairReconstruction] = field(default_factory=list)  # merged into the map by this call
    bias: BiasMeasurement | None = None  # the leader-motion measurement of odometry's bias made here


class SfMPipeline:
    """Holds the map and the keyframe state; :meth:`process` takes one synchronised pair.

    Args:
        K, dist: intrinsics and distortion of both cameras.
        voxel_size: map resolution (m).
        keyframe_ratio: a new keyframe when fewer than this fraction of tracked features survive
            (the paper's criterion; tracks must pass a forward-backward check).
        max_interval: a new keyframe after this many frames at the latest (20: 1 s at 20 Hz), so
            that a slow, smooth flight still adds to the map.
        max_depth: points farther from the left camera are not mapped (m): over a ~1 m baseline
            their depth error grows as z^2.
        icp: align each keyframe cloud to the map with ICP before merging (the paper's step; off by
            default: clouds arrive anchored by odometry, and ICP then only fits each cloud's depth
            errors to the map's; on the benchmark flight it turned a 1.6 cm confirmed median into
            31 cm, see docs/decisions.md).
        rotation_window: 0 (the paper's Algorithm 1: the relative rotation from each keyframe pair's
            images alone) or the number of recent keyframes over which the images' measurements of
            odometry's relative-attitude error are averaged (needs ``right_pose``). Two-view rotation
            in this world is good to about 0.15 degrees per keyframe (the cubes span a narrow depth
            range), and at 6 m depth over a 1 m baseline each 0.01 degree costs 6 mm of depth
            (z^2 dθ / b); odometry's relative attitude changes are precise but its absolute
            relative attitude carries a slowly varying bias. The robust average of
            ``R_images R_odometry^T`` over the window estimates that bias; each keyframe is then
            re-adjusted with its rotation held near ``bias R_odometry``.
        rotation_weight: how hard the fused rotation is held (weight per radian, against reprojection
            residuals in normalised units).
        rotation_settle: keyframes merged before this many measurements of the bias exist (or the
            window's size, if smaller) are provisional: once the estimate has settled they are taken
            out of the map and merged again with it.
        bias_from_motion: measure that bias instead from the leader camera's own motion between
            keyframes (:mod:`.motion_bias`: the previous pair's points, triangulated under the
            bias, must reproject where they are tracked in this keyframe's left image, whose pose
            odometry knows), and average these measurements over the same window. One pair then
            measures the bias to about 0.01 degrees, where the images' two-view rotation gives
            0.1-0.15; the images' window is the fallback until the first motion measurement and
            whenever the leader does not move enough to measure with.
        bias_trim: each motion measurement of the bias solved again without the points whose
            reprojection error exceeds this many times the median one (None: Huber weights only,
            which let every outlier pull with a constant force). At 2.5 the per-keyframe
            measurements scatter less, and the window's estimate with them
            (``benchmarks/map_error_budget.py``).
        feature_grid: ``(columns, rows)`` over which each image's ORB keypoints are spread.
        dense: a :class:`~.dense.DenseConfig` (or True for the default one) to add the block
            matcher's points of each keyframe pair, rectified with its fused relative pose
            (:mod:`.dense`), to the map beside the features' points; None or False: features only
            (the paper's sparse map). Its depth range: from ``dense_min_depth`` (m; the nearest
            feature point's depth, if nearer) to ``max_depth``.
        merge_reach: how far (m) along its viewing ray from the left camera a new point looks for an
            existing map voxel to join when its own voxel is empty (:meth:`.map.VoxelMap.assign`);
            0: every point into its own voxel. Each keyframe's points lie 97-99% within 5 cm of the
            true surfaces, but each one off by more than half a voxel opened a voxel of its own,
            so that over every voxel the map's precision was 0.82 (paper world).
        map_fusion: how a voxel's points make its point (:class:`~.map.VoxelMap`): ``"mean"``;
            ``"inverse_variance"``, weighted by ``1 / sigma^2`` of each point's depth (below); or
            ``"information"``, weighted by each point's stereo information matrix
            (:func:`~.map.stereo_information`: its depth along the ray from the keyframe's
            left camera, and the pair's baseline).
        relative_pose: ``"estimated"`` (the default: each keyframe pair's relative pose from its
            images, the rotation held near odometry's corrected by the bias estimate, above);
            ``"odometry_position"``: the rotation estimated so, the translation's direction from
            odometry's relative position (the right camera's centre held there, ``POSITION_WEIGHT``
            per metre), for a rig whose positions a motion-capture or RTK system gives to a few
            millimetres (the follower's attitude, and so its bias, does not enter that
            direction). Over the cubes' narrow depth range the images leave the forward part of
            the translation loose (it trades with every depth of the pair; the fused adjustment
            stalls where it starts, in a long flat valley of its cost): the error budget's
            median direction error falls from 0.22-0.26 degrees to 0.005-0.013
            (``map_error_budget.json``). Needs ``right_pose`` and ``rotation_window`` > 0. Or
            ``"odometry"``: triangulate with odometry's relative pose as given (rotation and
            translation direction, no adjustment, no bias correction), for odometry as precise as
            motion capture (the paper's laboratory; the env's default exact sensors); no bias is
            estimated and no keyframe is provisional, and a keyframe whose matches odometry's pose
            does not explain is not mapped (its reason says so). Needs ``right_pose`` at every
            frame. With exact odometry it measures what the pose estimate costs the map
            (``benchmarks/map_error_budget.py``).
        matching_noise_px: the standard deviation (px) of the stereo model's matching noise
            sigma_d, which gives each merged point the standard deviation of its depth,
            ``z^2 sigma_d / (f b)`` (z along the optical axis), and the map's voxels their
            uncertainty (``map.ply``'s): 0.89 px is the Gaussian whose median absolute error is
            the 0.60 px that ``benchmarks/reconstruction.py`` fits to the median depth errors of
            its 1 m hovering pairs (0.60 / 0.6745).
    """

    def __init__(self, K: np.ndarray, dist: np.ndarray | None = None, voxel_size: float = 0.05,
                 keyframe_ratio: float = 0.6, max_interval: int = 20, max_depth: float = 12.0, n_features: int = 2000,
                 icp: bool = False, rotation_window: int = 40, rotation_weight: float = 100.0,
                 rotation_settle: int = 10, feature_grid: tuple[int, int] | None = (16, 12),
                 bias_from_motion: bool = True, dense: DenseConfig | bool | None = True,
                 dense_min_depth: float = 3.0, merge_reach: float = 0.2, map_fusion: str = "mean",
                 matching_noise_px: float = 0.89, relative_pose: str = "estimated",
                 bias_trim: float | None = None) -> None:
        if not (isinstance(rotation_window, int) and rotation_window >= 0):
            raise ValueError(f"rotation_window must be an int >= 0, got {rotation_window!r}")
        if not (isinstance(rotation_settle, int) and rotation_settle >= 1):
            raise ValueError(f"rotation_settle must be an int >= 1, got {rotation_settle!r}")
        self.K = np.asarray(K, dtype=float)
        self.dist = None if dist is None else np.asarray(dist, dtype=float)
        if not (isinstance(matching_noise_px, numbers.Real) and not isinstance(matching_noise_px, bool)
                and np.isfinite(matching_noise_px) and matching_noise_px > 0):
            raise ValueError(f"matching_noise_px must be a finite number > 0, got {matching_noise_px!r}")
        if relative_pose not in RELATIVE_POSES:
            raise ValueError(f"relative_pose must be one of {list(RELATIVE_POSES)}, got {relative_pose!r}")
        self.relative_pose = relative_pose
        if not (bias_trim is None or (isinstance(bias_trim, numbers.Real) and not isinstance(bias_trim, bool)
                                      and np.isfinite(bias_trim) and bias_trim > 1)):
            raise ValueError(f"bias_trim must be None or a finite number > 1 (times the median error), "
                             f"got {bias_trim!r}")
        self.bias_trim = None if bias_trim is None else float(bias_trim)
        self.map = VoxelMap(voxel_size, fusion=map_fusion)
        self.matching_noise_px = float(matching_noise_px)
        self.keyframe_ratio = keyframe_ratio
        self.max_interval = max_interval
        self.max_depth = max_depth
        self.n_features = n_features
        self.feature_grid = feature_grid
        self.icp = icp
        self.rotation_window = rotation_window
        if relative_pose == "odometry_position" and not rotation_window:
            raise ValueError("relative_pose='odometry_position' holds the fused adjustment's translation; "
                             "rotation_window=0 has no fused adjustment")
        self.rotation_weight = float(rotation_weight)
        self.rotation_settle = rotation_settle
        self.bias_from_motion = bias_from_motion
        if dense is True:
            dense = DenseConfig()
        if not (dense is None or dense is False or isinstance(dense, DenseConfig)):
            raise ValueError(f"dense must be a DenseConfig, True, False or None, got {dense!r}")
        if not (isinstance(dense_min_depth, (int, float)) and 0 < dense_min_depth < max_depth):
            raise ValueError(f"dense_min_depth must lie in (0, max_depth={max_depth}) m, got {dense_min_depth!r}")
        self.dense: DenseConfig | None = dense or None
        self.dense_min_depth = float(dense_min_depth)
        if not (isinstance(merge_reach, (int, float)) and 0 <= merge_reach < 10 * voxel_size):
            raise ValueError(f"merge_reach must lie in [0, {10 * voxel_size:g}) m (ten voxels), got {merge_reach!r}")
        self.merge_reach = float(merge_reach)
        self.bias = BiasWindow(rotation_window, rotation_settle)  # odometry's relative-attitude bias
        self._previous: tuple | None = None  # the last keyframe pair, for the next motion measurement
        # (rec, odometry (R, t), baseline, left_pose, merged, images, its dense cloud)
        self._provisional: list[tuple] = []
        self._last_dense: DenseCloud | None = None  # the dense cloud of the last _integrate
        self.frames = 0
        self.keyframes = 0
        self.times = StageTimes()  # seconds per stage per frame (processing time against the budgets)
        self.skipped: Counter[str] = Counter()  # frames not used, by reason (a lost frame, a bad image, bad odometry)
        self.last_odometry: tuple[CameraPose, float, CameraPose | None] | None = None  # the last process()'s
        self.last_result: FrameResult | None = None
        # A rig's multi-view step (:class:`.multibaseline.RigViews`): called with every keyframe
        # cloud about to be merged (refits too), it returns the cloud to merge instead.
        self.views = None
        self._gray: np.ndarray | None = None
        self._track: np.ndarray | None = None
        self._track_start = 0
        self._since = 0

    def process(self, left: np.ndarray, right: np.ndarray, left_pose: CameraPose, baseline: float,
                right_pose: CameraPose | None = None) -> FrameResult:
        """One synchronised pair with odometry: the left camera's pose, the baseline length, and
        optionally the right camera's pose from odometry (then the start for the images' refinement
        when the two-view solution is an ambiguous one: see :func:`.stereo.reconstruct_pair`).
        The odometry and the result stay in ``last_odometry`` and ``last_result`` (for exports)."""
        if right_pose is None and self.relative_pose != "estimated":
            raise ValueError(f"relative_pose={self.relative_pose!r} needs right_pose (the follower camera's "
                             "odometry) at every frame")
        self.last_odometry = (left_pose, baseline, right_pose)
        self.last_result = self._process(left, right, left_pose, baseline, right_pose)
        self.times.end_frame(self.frames if self.last_result.keyframe else None)
        return self.last_result

    def skip(self, reason: str) -> FrameResult:
        """A frame pair that never arrived (``reason``: e.g. a lost frame): counted, nothing else."""
        self.frames += 1
        self.skipped[reason] += 1
        self.last_result = FrameResult(False, f"frame skipped: {reason}", 0, map_points=len(self.map))
        self.times.end_frame()
        return self.last_result

    def _process(self, left: np.ndarray, right: np.ndarray, left_pose: CameraPose, baseline: float,
                 right_pose: CameraPose | None) -> FrameResult:
        start = time.perf_counter()
        self.frames += 1
        reason = check_image(left) or check_image(right) or self._odometry_reason(left_pose, baseline, right_pose)
        if reason is not None:
            self.skipped[reason] += 1
            return FrameResult(False, f"frame skipped: {reason}", 0, map_points=len(self.map))
        with self.times.stage("tracking"):
            gray = cv2.cvtColor(left, cv2.COLOR_RGB2GRAY)
            tracked = self._track_features(gray)
        self._since += 1
        if (self._track is not None and tracked >= self.keyframe_ratio * self._track_start
                and self._since < self.max_interval):
            return FrameResult(False, None, tracked, map_points=len(self.map), seconds=time.perf_counter() - start)
        odometry = None
        if right_pose is not None:  # x_right = R x_left + t: R = R_r^T R_l, t = R_r^T (c_l - c_r)
            odometry = (right_pose.rotation.T @ left_pose.rotation,
                        right_pose.rotation.T @ (left_pose.position - right_pose.position))
        fusing = bool(self.rotation_window and odometry is not None)
        # When fusing, the one bundle adjustment runs in _fuse(), with the fused rotation.
        rec = reconstruct_pair(left, right, self.K, self.dist, baseline, left_pose, n_features=self.n_features,
                               odometry_pose=odometry, adjust=not fusing, feature_grid=self.feature_grid,
                               times=self.times)
        with self.times.stage("tracking"):
            self._start_tracking(gray)
        self._since = 0
        rec.frame = self.frames - 1
        if rec.ok and self.relative_pose == "odometry":  # nothing estimated: no bias, no provisional keyframes
            with self.times.stage("adjustment"):
                rec = self._fuse(rec, odometry, baseline, left_pose)
        if not rec.ok:
            return FrameResult(False, rec.reason, tracked, map_points=len(self.map), matches=rec.matches,
                               inliers=rec.inliers, seconds=time.perf_counter() - start, reconstruction=rec)
        self.keyframes += 1
        before = len(self.map)
        images = (left, right)
        if not fusing or self.relative_pose == "odometry":
            return self._result(start, tracked, rec, [self._integrate(rec, left_pose, images)], before)
        if not rec.from_odometry:  # an ambiguous two-view solution measures nothing
            self.bias.two_view.append(rotation_vector(rec.R @ odometry[0].T))
        bias_measurement = None
        if self.bias_from_motion:
            b_left = left_pose.rotation.T @ (left_pose.position - right_pose.position)
            if self._previous is not None:
                g0, pose0, (x1, x2), R0, b0 = self._previous
                start_bias = self.bias.estimate()
                bias_measurement = measure_bias(g0, gray, pose0, left_pose, self.K, self.dist, x1, x2, R0, b0,
                                                np.zeros(3) if start_bias is None else start_bias,
                                                trim=self.bias_trim)
                if bias_measurement.ok:
                    self.bias.motion.append(bias_measurement.bias)
            self._previous = (gray, left_pose, rec.observations, odometry[0], b_left)
        # Settled once either estimator has enough measurements (a hovering leader measures nothing
        # by its motion, and the provisional keyframes must not wait for it forever).
        settling = not self.settled
        if self.views is not None and not settling:  # a rig's pair waits for the other pairs' views
            settling = not self.views.settled and len(self._provisional) < self.rotation_window
        with self.times.stage("adjustment"):
            fused_rec = self._fuse(rec, odometry, baseline, left_pose)
        if not fused_rec.ok:  # "odometry_position" whose held pose the matches do not fit: not mapped
            self.keyframes -= 1
            result = FrameResult(False, fused_rec.reason, tracked, map_points=len(self.map), matches=rec.matches,
                                 inliers=rec.inliers, seconds=time.perf_counter() - start, reconstruction=fused_rec)
            result.bias = bias_measurement
            return result
        merged = [self._integrate(fused_rec, left_pose, images)]
        if settling:  # merged now, re-estimated once the bias estimate has settled
            self._provisional.append((rec, odometry, baseline, left_pose, merged[0], images, self._last_dense))
        elif self._provisional:
            merged += self._refit_provisional()
        result = self._result(start, tracked, rec, merged, before)
        result.bias = bias_measurement
        return result

    def _odometry_reason(self, left_pose: CameraPose, baseline: float, right_pose: CameraPose | None) -> str | None:
        """Why the odometry cannot anchor this pair (None when it can): a pose that is not finite
        or not a rotation, or a baseline that is not a positive length within the mapped depth
        (longer, every point it triangulates lies beyond ``max_depth``: a keyframe of no points)."""
        for name, pose in (("left", left_pose), ("right", right_pose)):
            why = None if pose is None else pose.reason()
            if why is not None:
                return f"odometry: the {name} camera's {why}"
        if not (isinstance(baseline, (int, float, np.floating, np.integer)) and math.isfinite(baseline)
                and 0 < baseline <= self.max_depth):
            return f"odometry: baseline {baseline!r} m is not a length in (0, max_depth = {self.max_depth:g}] m"
        return None

    @property
    def settled(self) -> bool:
        """Whether odometry's relative attitude is trusted as corrected now: no bias estimation at
        all (``rotation_window`` 0), or enough measurements of the bias for its estimate to settle."""
        return not self.rotation_window or self.bias.settled

    @property
    def provisional_frames(self) -> list[int]:
        """The frames of the keyframes merged provisionally, to be merged again once settled."""
        return [entry[0].frame for entry in self._provisional]

    def corrected_odometry(self, odometry: tuple[np.ndarray, np.ndarray], baseline: float) -> tuple[np.ndarray,
                                                                                                     np.ndarray]:
        """Odometry's relative pose ``(R, t)`` corrected by the current bias estimate (none yet:
        odometry's own), ``t`` scaled to ``baseline``: the pose :meth:`_fuse` holds a keyframe near."""
        return self.bias.corrected(odometry, baseline)

    def _fuse(self, rec: PairReconstruction, odometry: tuple[np.ndarray, np.ndarray], baseline: float,
              left_pose: CameraPose) -> PairReconstruction:
        """``rec`` re-adjusted with odometry's pose corrected by the bias estimate (:func:`.relative_pose.fuse`)."""
        corrected = None if self.relative_pose == "odometry" else self.corrected_odometry(odometry, baseline)
        return fuse(rec, odometry, baseline, left_pose, self.K, self.relative_pose, corrected, self.rotation_weight)

    def _refit_provisional(self) -> list[PairReconstruction]:
        """The keyframes merged while the bias estimate was young, taken out of the map and merged
        again with the settled estimate (each was off by its young estimate's error)."""
        refits = []
        for rec, odometry, baseline, left_pose, merged, images, dense in self._provisional:
            if merged.merged_points is not None:
                self.map.remove(merged.merged_points, merged.merged_colors, merged.merged_codes,
                                merged.merged_information, merged.merged_sigma)
            refit = self._fuse(rec, odometry, baseline, left_pose)
            if refit.ok:  # else out of the map (a held pose the settled bias no longer fits)
                refits.append(self._integrate(refit, left_pose, images, dense))
        self._provisional.clear()
        return refits

    def _integrate(self, rec: PairReconstruction, left_pose: CameraPose, images: tuple[np.ndarray, np.ndarray],
                   matched: DenseCloud | None = None) -> PairReconstruction:
        """Merge ``rec``'s points and its pair's block-matched points into the map; ``matched``: the
        pair's earlier dense cloud, triangulated again with ``rec``'s pose instead of matching the
        pair again (a provisional keyframe's refit: its pose changed by the settled bias, a few
        hundredths of a degree)."""
        depth = (rec.points - left_pose.position) @ left_pose.rotation[:, 2]
        own_depth = depth  # the pair's own points set where its block matching searches from
        if self.views is not None:
            rec = self.views(self, rec, left_pose)
            depth = (rec.points - left_pose.position) @ left_pose.rotation[:, 2]
        near = depth <= self.max_depth
        points, colors = rec.points[near], rec.colors[near]
        self._last_dense = None
        if self.dense is not None and (rec.fused or not self.rotation_window):
            # the search reaches the nearest features (a low percentile: one bad point must not
            # widen it to the matcher's limit)
            nearest = float(np.percentile(own_depth, 2)) if len(own_depth) else self.dense_min_depth
            depths = (max(0.5, min(self.dense_min_depth, 0.9 * nearest)),
                      min(self.dense.max_depth or self.max_depth, self.max_depth))  # max_depth: nothing farther
            with self.times.stage("block_matching"):
                if matched is not None and matched.rays is not None:
                    cloud = retriangulate(matched, rec.R, rec.t, left_pose, *depths)
                else:
                    cloud = dense_points(*images, self.K, self.dist, rec.R, rec.t, left_pose, *depths, self.dense)
            self._last_dense = cloud  # the pair's own matches, for a refit to triangulate again
            if self.views is not None and self.views.dense_step:
                cloud = self.views.dense(self, rec, cloud, left_pose)
            rec.dense_points, rec.dense_reason = len(cloud), cloud.reason
            points, colors = np.vstack([points, cloud.points]), np.vstack([colors, cloud.colors])
        with self.times.stage("map_merge"):
            camera = (left_pose.position, left_pose.rotation[:, 2], float(self.K[0, 0]),
                      max(float(np.linalg.norm(rec.t)), 1e-3), self.matching_noise_px)
            information = stereo_information(points, *camera) if self.map.fusion == "information" else None
            stats = self.map.integrate(points, colors, icp=self.icp, origin=left_pose.position,
                                       reach=self.merge_reach, information=information,
                                       sigma=stereo_sigma(points, *camera))
        rec.voxels_added, rec.icp_accepted = stats.voxels_added, stats.icp_accepted
        rec.merged_points, rec.merged_colors, rec.merged_codes = stats.merged, colors, stats.codes
        rec.merged_information, rec.merged_sigma = stats.information, stats.sigma
        return rec

    def _result(self, start: float, tracked: int, rec: PairReconstruction, merged: list[PairReconstruction],
                before: int) -> FrameResult:
        new = max(0, len(self.map) - before)  # net: a refit may drop voxels as well as add them
        return FrameResult(True, None, tracked, new, len(self.map), rec.matches,
                           rec.inliers, time.perf_counter() - start, rec, merged)

    def _start_tracking(self, gray: np.ndarray) -> None:
        corners = cv2.goodFeaturesToTrack(gray, maxCorners=500, qualityLevel=0.01, minDistance=8)
        self._track = None if corners is None else corners.astype(np.float32)
        self._track_start = 0 if corners is None else len(corners)
        self._gray = gray

    def _track_features(self, gray: np.ndarray) -> int:
        if self._track is None or self._gray is None or len(self._track) == 0 or self._gray.shape != gray.shape:
            return 0
        p, ok = track(self._gray, gray, self._track)
        h, w = gray.shape
        ok &= (p[:, 0] >= 0) & (p[:, 0] < w) & (p[:, 1] >= 0) & (p[:, 1] < h)
        self._track = p[ok].reshape(-1, 1, 2)
        self._gray = gray
        return int(ok.sum())
