"""The follower's attitude bias measured from the leader camera's own motion between keyframes.

Two views of the flexible rig observe the follower's rotation about the camera's vertical axis
only weakly: over the cubes' narrow depth range a small turn about that axis is absorbed by
scaling every depth of the pair, which is why the images' two-view rotation (0.1-0.15 degrees
per keyframe) sets the map's accuracy. The leader camera's next keyframe sees the same points
from a pose that odometry knows exactly (the map's anchor), 0.5-1 m further along the path. The
pair's points, triangulated under a correction ``delta`` of the follower's rotation, reproject
there where the tracked points are only for the right ``delta``: a measurement of odometry's
relative-attitude bias that owes nothing to the two-view problem. On the benchmark flight one
keyframe pair measures it to about 0.01 degrees on each axis (the images' window: 0.03-0.06
degrees about the vertical axis).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from flexrig_env.perception.bundle import rotation_matrix, rotation_vector
from flexrig_env.perception.camera import CameraPose
from flexrig_env.perception.features import track
from flexrig_env.perception.twoview import undistort

ROBUST_SCALE_PX = 1.0  # Huber threshold of the reprojection residuals
STEP = 1e-6  # rad: finite-difference step of the Jacobian (three columns), applied to the matrix:
# OpenCV rounds matrix -> vector to zero below about 1e-5 rad, so B stays a matrix throughout


@dataclass
class BiasMeasurement:
    """One measurement; ``ok`` False with a ``reason`` when the motion or the tracks do not decide it."""

    ok: bool
    reason: str | None
    bias: np.ndarray = field(default_factory=lambda: np.zeros(3))  # rotation vector of R_true R_odometry^T
    sigma_deg: np.ndarray = field(default_factory=lambda: np.full(3, np.inf))  # its standard deviation
    points: int = 0
    rms_px: float = float("nan")


def triangulate_known_baseline(R: np.ndarray, b_left: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Points (N, 3) in the left camera frame from normalised matches (N, 2) when the right camera's
    rotation ``R`` (``x_right = R x_left + t``) and the baseline ``b_left = c_left - c_right`` in the
    left frame are known (``t = R b_left``).

    The DLT's four equations per point, solved in the inhomogeneous form (3x3 normal equations
    for all points at once: a tenth of the time of one SVD per point). The algebraic solution
    matters here: a rotation about the baseline shows only as vertical disparity, which moves the
    DLT's point but not the rays' midpoint, so only the former lets the next view measure it.
    """
    t = R @ b_left
    A = np.zeros((len(x1), 4, 3))
    rhs = np.zeros((len(x1), 4))
    # The left camera is [I | 0]: x1 * row 3 - row 1 (or 2), with nothing on the right-hand side.
    A[:, 0, 0] = A[:, 1, 1] = -1.0
    A[:, 0, 2], A[:, 1, 2] = x1[:, 0], x1[:, 1]
    A[:, 2] = x2[:, 0:1] * R[2] - R[0]
    A[:, 3] = x2[:, 1:2] * R[2] - R[1]
    rhs[:, 2] = t[0] - x2[:, 0] * t[2]
    rhs[:, 3] = t[1] - x2[:, 1] * t[2]
    AtA = np.einsum("nki,nkj->nij", A, A)
    Atb = np.einsum("nki,nk->ni", A, rhs)
    try:
        return np.linalg.solve(AtA, Atb[..., None])[..., 0]
    except np.linalg.LinAlgError:  # a degenerate point: fall back to one least squares per point
        return np.array([np.linalg.lstsq(a, b, rcond=None)[0] for a, b in zip(A, rhs)])


def measure_bias(gray0: np.ndarray, gray1: np.ndarray, left0: CameraPose, left1: CameraPose, K: np.ndarray,
                 dist: np.ndarray | None, x1: np.ndarray, x2: np.ndarray, R_odometry: np.ndarray,
                 b_left: np.ndarray, start: np.ndarray, iterations: int = 3, min_points: int = 30,
                 max_points: int = 150, max_sigma_deg: float = 0.05, trim: float | None = None) -> BiasMeasurement:
    """Odometry's relative-attitude bias from one keyframe pair and the leader's next keyframe.

    Args:
        gray0, gray1: the left (leader) camera's grey images at the pair's keyframe and at the next.
        left0, left1: the left camera's poses there (odometry: the map's anchor).
        K, dist: intrinsics and distortion.
        x1, x2: the pair's verified matches, normalised (N, 2), left and right.
        R_odometry: odometry's relative rotation of the pair (``x_right = R x_left + t``).
        b_left: ``c_left - c_right`` in the left camera's frame, from odometry's positions.
        start: the current bias estimate (rotation vector), the Gauss-Newton start.
        max_points: at most this many of the pair's points are tracked (evenly spread over the
            list): the tracking is most of the cost, and 150 measured the bias as well as 300.
        max_sigma_deg: a measurement whose standard deviation exceeds this on any axis is refused
            (a leader that barely moved gives no parallax to measure with).
        trim: see :func:`estimate_bias`.
    """
    if len(x1) < min_points:
        return BiasMeasurement(False, f"{len(x1)} pair points, at least {min_points} needed")
    if len(x1) > max_points:
        pick = np.linspace(0, len(x1) - 1, max_points).round().astype(int)
        x1, x2 = x1[pick], x2[pick]
    if gray0.shape != gray1.shape:
        return BiasMeasurement(False, f"image sizes differ: {gray0.shape} and {gray1.shape}")
    h = np.column_stack([x1, np.ones(len(x1))])
    px, _ = cv2.projectPoints(h, np.zeros(3), np.zeros(3), K, dist if dist is not None else np.zeros(5))
    moved, ok = track(gray0, gray1, px.reshape(-1, 2))
    if ok.sum() < min_points:
        return BiasMeasurement(False, f"{int(ok.sum())} points tracked to the next keyframe, at least {min_points} "
                                      "needed", points=int(ok.sum()))
    seen = undistort(moved[ok].astype(float), K, dist)
    R_rel = left1.rotation.T @ left0.rotation
    t_rel = left1.rotation.T @ (left0.position - left1.position)
    return estimate_bias(x1[ok], x2[ok], seen, R_rel, t_rel, R_odometry, b_left, start, K[0, 0], iterations,
                         max_sigma_deg, trim)


def estimate_bias(x1: np.ndarray, x2: np.ndarray, seen: np.ndarray, R_rel: np.ndarray, t_rel: np.ndarray,
                  R_odometry: np.ndarray, b_left: np.ndarray, start: np.ndarray, focal: float,
                  iterations: int = 3, max_sigma_deg: float = 0.05, trim: float | None = None) -> BiasMeasurement:
    """The geometric core of :func:`measure_bias`: the bias ``B`` (rotation vector; the right
    camera's rotation is ``B R_odometry``) that makes the pair's points, triangulated from the
    normalised matches ``x1, x2`` (N, 2), project onto ``seen`` (N, 2, normalised) in the left
    camera's next view, ``x_next = R_rel x_left + t_rel``. Gauss-Newton with Huber weights (1 px at
    ``focal``) from ``start``; the standard deviation from the weighted residuals. ``trim``: then
    leave out the points whose reprojection error exceeds ``trim`` times the median one and solve
    again from there (Huber still lets each outlier pull with a constant force)."""

    def residuals(B: np.ndarray, keep: np.ndarray) -> np.ndarray:
        X = triangulate_known_baseline(B @ R_odometry, b_left, x1[keep], x2[keep])
        Xc = X @ R_rel.T + t_rel
        with np.errstate(divide="ignore", invalid="ignore"):
            return (Xc[:, :2] / Xc[:, 2:3] - seen[keep]).ravel()

    scale = ROBUST_SCALE_PX / focal
    B = rotation_matrix(np.asarray(start, dtype=float))
    keep = np.ones(len(x1), dtype=bool)
    r = np.zeros(2 * len(x1))
    for solve in range(1 if trim is None else 2):
        if solve:  # the trimmed pass, from the first pass's estimate
            errors = np.linalg.norm(r.reshape(-1, 2), axis=1)
            keep[np.flatnonzero(keep)] = errors <= trim * np.median(errors)
        for iteration in range(iterations + 1):
            r = residuals(B, keep)
            if not np.isfinite(r).all():
                return BiasMeasurement(False, "points behind a camera under the current estimate",
                                       points=int(keep.sum()))
            J = np.column_stack([(residuals(rotation_matrix(e) @ B, keep) - r) / STEP for e in np.eye(3) * STEP])
            w = np.sqrt(np.minimum(1.0, scale / np.maximum(np.abs(r), 1e-15)))  # Huber as reweighting
            Jw = J * w[:, None]
            if iteration == iterations:  # the last pass only weighs the final residuals
                break
            B = rotation_matrix(np.linalg.lstsq(Jw, -r * w, rcond=None)[0]) @ B
    bias = rotation_vector(B)
    used = int(keep.sum())
    try:
        cov = np.linalg.inv(Jw.T @ Jw) * float(((r * w) ** 2).sum() / max(len(r) - 3, 1))
    except np.linalg.LinAlgError:
        return BiasMeasurement(False, "the motion does not observe the bias (singular)", points=used)
    sigma = np.degrees(np.sqrt(np.clip(np.diag(cov), 0.0, None)))
    rms = float(np.sqrt(np.mean(r**2)) * focal)
    if not np.all(sigma <= max_sigma_deg):
        return BiasMeasurement(False, f"too little parallax: sigma {np.round(sigma, 3).tolist()} deg", bias, sigma,
                               used, rms)
    return BiasMeasurement(True, None, bias, sigma, used, rms)
