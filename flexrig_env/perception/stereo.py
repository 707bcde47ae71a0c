"""One synchronised frame pair of the flexible rig to a coloured point cloud in the world (the
paper's Algorithm 2 for one keyframe pair: relative pose, projection matrices, triangulation,
bundle adjustment).

Inputs are what a real rig has: the two images, the intrinsics and distortion, and odometry for
the scale and the anchor: the baseline length ``|c_right - c_left|`` and the left camera's pose in
the world. The relative orientation comes from the images alone.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from flexrig_env.perception.bundle import bundle_adjust
from flexrig_env.perception.camera import CameraPose
from flexrig_env.perception.features import detect, match
from flexrig_env.perception.twoview import (
    filter_points,
    projection_matrices,
    relative_pose,
    triangulate,
    undistort,
)

MIN_POINTS = 8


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


def reconstruct_pair(left: np.ndarray, right: np.ndarray, K: np.ndarray, dist: np.ndarray | None,
                     baseline: float, left_pose: CameraPose, n_features: int = 2000, ratio: float = 0.8,
                     adjust: bool = True, expected_direction: np.ndarray | None = None,
                     max_direction_error_deg: float = 20.0) -> PairReconstruction:
    """Sparse 3D points (world frame) seen by both cameras of one synchronised pair.

    Args:
        left, right: RGB uint8 images (H, W, 3) of the leader's and the follower's camera.
        K, dist: intrinsics and distortion (OpenCV).
        baseline: distance between the two camera centres from odometry (m): the scale.
        left_pose: the left camera's pose in the world from odometry (OpenCV axes): the anchor.
        expected_direction: the unit translation ``t`` (right camera frame) that odometry expects;
            a two-view solution more than ``max_direction_error_deg`` away is rejected. Scenes
            dominated by one plane (the floor) make the 5-point solution ambiguous; odometry, which
            the rig has anyway for the scale, tells the right solution from the wrong one.
    """
    if isinstance(left, np.ndarray) and isinstance(right, np.ndarray) and left.shape != right.shape:
        return PairReconstruction(False, f"image sizes differ: {left.shape} and {right.shape}")
    if not (np.isfinite(baseline) and baseline > 0):
        return PairReconstruction(False, f"baseline {baseline!r} m from odometry is not positive")
    fa, fb = detect(left, n_features), detect(right, n_features)
    for name, f in (("left", fa), ("right", fb)):
        if f.reason is not None:
            return PairReconstruction(False, f"{name} frame: {f.reason}")
    pairs = match(fa, fb, ratio=ratio)
    if len(pairs) < MIN_POINTS:
        return PairReconstruction(False, f"{len(pairs)} matches, at least {MIN_POINTS} needed", matches=len(pairs))
    x1 = undistort(fa.points[pairs[:, 0]], K, dist)
    x2 = undistort(fb.points[pairs[:, 1]], K, dist)
    pose = relative_pose(x1, x2, threshold=1.5 / K[0, 0])
    if not pose.ok:
        return PairReconstruction(False, pose.reason, matches=len(pairs))
    if expected_direction is not None:
        e = np.asarray(expected_direction, dtype=float)
        angle = float(np.degrees(np.arccos(np.clip(pose.t @ e / max(np.linalg.norm(e), 1e-12), -1.0, 1.0))))
        if angle > max_direction_error_deg:
            return PairReconstruction(False, f"two-view solution disagrees with odometry by {angle:.0f} degrees "
                                      "(degenerate, e.g. planar, scene)", matches=len(pairs),
                                      inliers=int(pose.inliers.sum()))
    t = pose.t * baseline  # metric: |t| = |c_right - c_left| for x_right = R x_left + t
    P1, P2 = projection_matrices(pose.R, t)
    inl = pose.inliers
    X = triangulate(P1, P2, x1[inl], x2[inl])
    keep = filter_points(X, P1, P2, x1[inl], x2[inl], max_error=2.0 / K[0, 0])
    if keep.sum() < MIN_POINTS:
        return PairReconstruction(False, f"{int(keep.sum())} points survive triangulation filtering",
                                  matches=len(pairs), inliers=int(inl.sum()))
    X, y1, y2 = X[keep], x1[inl][keep], x2[inl][keep]
    colors = fa.colors[pairs[inl][keep, 0]]
    R, tt = pose.R, t
    rms = float("nan")
    if adjust:
        n = len(X)
        res = bundle_adjust([np.eye(3), R], [np.zeros(3), tt], X, np.r_[np.zeros(n, int), np.ones(n, int)],
                            np.r_[np.arange(n), np.arange(n)], np.vstack([y1, y2]),
                            baseline_prior=(0, 1, baseline, 0.1), f_scale=1.0 / K[0, 0], max_nfev=30)
        R, tt, X = res.rotations[1], res.translations[1], res.points
        rms = res.final_rms * K[0, 0]
        P1, P2 = projection_matrices(R, tt)
        good = filter_points(X, P1, P2, y1, y2, max_error=2.0 / K[0, 0])
        if good.sum() < max(MIN_POINTS, len(good) // 2):
            # Most points stopped fitting once adjusted: the two-view solution was wrong.
            return PairReconstruction(False, f"bundle adjustment kept {int(good.sum())} of {len(good)} points: "
                                      "inconsistent two-view solution", matches=len(pairs), inliers=int(inl.sum()))
        X, colors = X[good], colors[good]
    world = X @ left_pose.rotation.T + left_pose.position
    return PairReconstruction(True, None, world, colors, R, tt, len(pairs), int(inl.sum()), rms)
