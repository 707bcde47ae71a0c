"""One synchronised frame pair of the flexible rig to a coloured point cloud in the world (the
paper's Algorithm 2 for one keyframe pair: relative pose, projection matrices, triangulation,
bundle adjustment).

Inputs are what a real rig has: the two images, the intrinsics and distortion, and odometry for
the scale and the anchor: the baseline length ``|c_right - c_left|`` and the left camera's pose in
the world. The relative orientation comes from the images alone.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field

import numpy as np

from flexrig_env.perception.bundle import bundle_adjust
from flexrig_env.perception.camera import CameraPose
from flexrig_env.perception.features import detect, match, refine_subpixel
from flexrig_env.perception.twoview import (
    filter_points,
    projection_matrices,
    refine_pose,
    relative_pose,
    triangulate,
    undistort,
)

MIN_POINTS = 8
BA_EVALUATIONS = 30  # residual evaluations of a pair's bundle adjustment
# With the rotation held (fused with odometry) the problem is well conditioned: 10 evaluations gave
# the same map as 30 on the benchmark flight (1.56 vs 1.57 cm confirmed median) at 3/4 of the time,
# and with the bias measured by the leader's motion 5 give the same maps as 10 on three worlds.
BA_EVALUATIONS_HELD = 5


@dataclass
class PairReconstruction:
    """Result of :func:`reconstruct_pair`; ``ok`` False with a ``reason`` when the pair was skipped."""

    ok: bool
    reason: str | None
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # world frame
    colors: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.uint8))
    R: np.ndarray = field(default_factory=lambda: np.eye(3))  # x_right = R x_left + t
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))
    matches: int = 0
    inliers: int = 0
    reprojection_rms_px: float = float("nan")
    from_odometry: bool = False  # the images' two-view solution was ambiguous; BA started from odometry
    observations: tuple[np.ndarray, np.ndarray] | None = None  # normalised (x_left, x_right) of the points
    two_view_R: np.ndarray | None = None  # the images' own rotation when R was fused with odometry
    fused: bool = False  # R was held near odometry's (bias-corrected) rotation by the pipeline
    frame: int = -1  # index of the frame pair in the pipeline's sequence
    voxels_added: int = 0  # new map voxels when merged
    icp_accepted: bool = False  # whether ICP's correction was applied when merged
    merged_points: np.ndarray | None = None  # what went into the map (after ICP), to take it out again
    merged_colors: np.ndarray | None = None
    merged_codes: np.ndarray | None = None  # the map voxel each merged point joined
    merged_information: np.ndarray | None = None  # their information matrices (a map fusing by them)
    merged_sigma: np.ndarray | None = None  # their standard deviations (m), the map's uncertainty
    dense_points: int = 0  # how many block-matched points the pipeline added beside the features'
    dense_reason: str | None = None  # why the pipeline's dense stage added none
    views: np.ndarray | None = None  # how many cameras each point was triangulated from (None: the pair's two)
    # a rig's further cameras (index: 0 the leader, j follower j) -> each point's normalised coordinates
    # there, NaN where the point was not triangulated with that camera (the multi-view step's)
    other_views: dict[int, np.ndarray] | None = None


def reconstruct_pair(left: np.ndarray, right: np.ndarray, K: np.ndarray, dist: np.ndarray | None,
                     baseline: float, left_pose: CameraPose, n_features: int = 2000, ratio: float = 0.8,
                     adjust: bool = True, odometry_pose: tuple[np.ndarray, np.ndarray] | None = None,
                     max_direction_error_deg: float = 20.0, adjusted_direction_error_deg: float = 20.0,
                     subpixel: bool = True, loss: str = "huber", loss_scale_px: float = 1.0,
                     feature_grid: tuple[int, int] | None = (16, 12), times=None) -> PairReconstruction:
    """Sparse 3D points (world frame) seen by both cameras of one synchronised pair (``times``: a
    :class:`~flexrig_env.perception.timing.StageTimes` the stages' seconds go to).

    Args:
        left, right: RGB uint8 images (H, W, 3) of the leader's and the follower's camera.
        K, dist: intrinsics and distortion (OpenCV).
        baseline: distance between the two camera centres from odometry (m): the scale.
        left_pose: the left camera's pose in the world from odometry (OpenCV axes): the anchor.
        odometry_pose: ``(R, t)`` of the right camera relative to the left (``x_right = R x_left + t``)
            as odometry has it, or None. When the two-view translation is more than
            ``max_direction_error_deg`` from odometry's, the images' solution is one of the 5-point
            problem's ambiguous minima (in this world a 6-15 degree rotation that trades lateral
            translation for forward motion over the cubes' narrow depth range, with as many inliers
            as the true one); the reconstruction then starts from odometry's pose and the images
            refine it by bundle adjustment. ``reason`` stays None and ``from_odometry`` is True. A pair
            whose adjusted translation is still more than ``adjusted_direction_error_deg`` from
            odometry's is rejected.
        subpixel: refine the right-image matches by Lucas-Kanade before geometry (0.25 -> 0.05 px).
        loss, loss_scale_px: the bundle adjustment's robust loss and its threshold (px).
        feature_grid: ``(columns, rows)`` over which the ORB keypoints are spread (see
            :func:`.features.detect`); None is plain ORB.
    """
    if isinstance(left, np.ndarray) and isinstance(right, np.ndarray) and left.shape != right.shape:
        return PairReconstruction(False, f"image sizes differ: {left.shape} and {right.shape}")
    if not (np.isfinite(baseline) and baseline > 0):
        return PairReconstruction(False, f"baseline {baseline!r} m from odometry is not positive")
    why = left_pose.reason()
    if why is not None:
        return PairReconstruction(False, f"left camera {why}")
    if odometry_pose is not None and CameraPose(*(np.asarray(v, dtype=float) for v in odometry_pose)).reason():
        return PairReconstruction(False, "relative pose from odometry: not a finite rotation and translation")
    timed = times.stage if times is not None else _untimed
    with timed("matching"):
        fa, fb = detect(left, n_features, grid=feature_grid), detect(right, n_features, grid=feature_grid)
        for name, f in (("left", fa), ("right", fb)):
            if f.reason is not None:
                return PairReconstruction(False, f"{name} frame: {f.reason}")
        pairs = match(fa, fb, ratio=ratio)
        if len(pairs) < MIN_POINTS:
            return PairReconstruction(False, f"{len(pairs)} matches, at least {MIN_POINTS} needed", matches=len(pairs))
        p2 = fb.points[pairs[:, 1]]
        if subpixel:
            p2, _ = refine_subpixel(left, right, fa.points[pairs[:, 0]], p2)
        x1 = undistort(fa.points[pairs[:, 0]], K, dist)
        x2 = undistort(p2, K, dist)
    with timed("two_view"):
        pose = relative_pose(x1, x2, threshold=1.5 / K[0, 0])
        if not pose.ok:
            return PairReconstruction(False, pose.reason, matches=len(pairs))
        R, t, from_odometry = pose.R, pose.t, False
        if odometry_pose is not None:
            R_odo, t_odo = (np.asarray(a, dtype=float) for a in odometry_pose)
            e = t_odo / max(np.linalg.norm(t_odo), 1e-12)
            if _angle_deg(pose.t, e) > max_direction_error_deg:
                # Odometry's basin; the 5-parameter epipolar refinement converges where the full bundle
                # adjustment, with its hundreds of points, would stall in the flat valley along the way.
                R, t = refine_pose(R_odo, e, x1[pose.inliers], x2[pose.inliers], 1.5 / K[0, 0])
                from_odometry = True
    inl = pose.inliers
    with timed("adjustment"):  # triangulation and (unless fusing later) the bundle adjustment
        rec = structure(x1[inl], x2[inl], fa.colors[pairs[inl, 0]], R, t * baseline, baseline, K, left_pose,
                        adjust=adjust or from_odometry, loss=loss, loss_scale_px=loss_scale_px,
                        max_error_px=6.0 if from_odometry else 2.0)
    rec.matches, rec.inliers, rec.from_odometry = len(pairs), int(inl.sum()), from_odometry
    if from_odometry and rec.reason is not None:
        rec.reason += " (started from odometry)"
    if rec.ok and odometry_pose is not None:
        angle = _angle_deg(rec.t, odometry_pose[1])
        if angle > adjusted_direction_error_deg:  # the adjustment slid into another minimum
            return PairReconstruction(False, f"adjusted translation disagrees with odometry by {angle:.0f} degrees",
                                      matches=len(pairs), inliers=int(inl.sum()))
    return rec


_untimed = contextlib.nullcontext


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    a = np.asarray(a, dtype=float) / max(np.linalg.norm(a), 1e-12)
    b = np.asarray(b, dtype=float) / max(np.linalg.norm(b), 1e-12)
    return float(np.degrees(np.arccos(np.clip(a @ b, -1.0, 1.0))))


def structure(x1: np.ndarray, x2: np.ndarray, colors: np.ndarray, R: np.ndarray, t: np.ndarray, baseline: float,
              K: np.ndarray, left_pose: CameraPose, adjust: bool = True, loss: str = "huber",
              loss_scale_px: float = 1.0, max_error_px: float = 2.0,
              rotation_prior: tuple[np.ndarray, float] | None = None,
              centre_prior: tuple[np.ndarray, float] | None = None) -> PairReconstruction:
    """The structure step of Algorithm 2 for one pair: DLT triangulation of the verified normalised
    matches (N, 2) from the metric pose ``x_right = R x_left + t``, filtering, and bundle adjustment
    (scale held by the odometry baseline; optionally the rotation held near ``rotation_prior = (R, weight)``
    and the right camera's centre, in left-camera coordinates, near ``centre_prior = (c, weight)``)."""
    P1, P2 = projection_matrices(R, t)
    X = triangulate(P1, P2, x1, x2)
    keep = filter_points(X, P1, P2, x1, x2, max_error=max_error_px / K[0, 0])
    if keep.sum() < MIN_POINTS:
        return PairReconstruction(False, f"{int(keep.sum())} points survive triangulation filtering")
    X, y1, y2, colors = X[keep], x1[keep], x2[keep], colors[keep]
    rms = float("nan")
    if adjust:
        n = len(X)
        prior = None if rotation_prior is None else (1, *rotation_prior)
        held = rotation_prior is not None or centre_prior is not None
        res = bundle_adjust([np.eye(3), R], [np.zeros(3), t], X, np.r_[np.zeros(n, int), np.ones(n, int)],
                            np.r_[np.arange(n), np.arange(n)], np.vstack([y1, y2]),
                            baseline_prior=(0, 1, baseline, 0.1), f_scale=loss_scale_px / K[0, 0],
                            max_nfev=BA_EVALUATIONS_HELD if held else BA_EVALUATIONS, loss=loss,
                            rotation_prior=prior, centre_prior=None if centre_prior is None else (1, *centre_prior))
        R, t, X = res.rotations[1], res.translations[1], res.points
        rms = res.final_rms * K[0, 0]
        P1, P2 = projection_matrices(R, t)
        good = filter_points(X, P1, P2, y1, y2, max_error=2.0 / K[0, 0])
        if good.sum() < max(MIN_POINTS, len(good) // 2):
            # Most points stopped fitting once adjusted: the two-view solution was wrong.
            return PairReconstruction(False, f"bundle adjustment kept {int(good.sum())} of {len(good)} points: "
                                      "inconsistent two-view solution")
        X, y1, y2, colors = X[good], y1[good], y2[good], colors[good]
    world = X @ left_pose.rotation.T + left_pose.position
    return PairReconstruction(True, None, world, colors, R, t, reprojection_rms_px=rms, observations=(y1, y2))
