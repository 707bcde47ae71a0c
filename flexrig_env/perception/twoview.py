"""Two-view geometry of the flexible stereo rig: the paper's Algorithm 1 and the structure step of
Algorithm 2, as separate functions.

- :func:`undistort` maps pixels to normalised image coordinates with the known K and d.
- :func:`relative_pose` verifies matches geometrically (RANSAC with local optimisation on the
  epipolar constraint ``x2^T E x1 = 0``), estimates E with the 5-point algorithm (Nistér, as
  OpenCV implements it) and
  decomposes it into R and a unit t with the cheirality check. Failures (too few matches, a
  ``None`` or stacked E from OpenCV, pure rotation) come back as a result with a reason.
- :func:`triangulate` is linear (DLT) triangulation; :func:`filter_points` drops points behind a
  camera, with large reprojection error, or with a small triangulation angle.

Convention: camera 1 at the origin, ``x_2 = R x_1 + t`` (OpenCV's), points in camera-1 coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import least_squares

MIN_MATCHES = 8  # the 5-point solver needs 5; RANSAC with fewer than 8 is not worth trusting
# RANSAC with local optimisation (OpenCV's USAC): on half-pixel noise it recovers the rotation to
# 0.03 degrees where plain RANSAC's best minimal sample gives 0.3 (measured in the tests' scene).
ROBUST_METHOD = getattr(cv2, "USAC_ACCURATE", cv2.RANSAC)
MIN_PARALLAX = 1e-3  # rad: median ray angle under which the two views cannot be told from pure rotation


@dataclass(frozen=True)
class RelativePose:
    """R (3, 3), unit t (3,) with ``x2 = R x1 + s t``, the inlier mask over the input matches."""

    ok: bool
    reason: str | None
    R: np.ndarray
    t: np.ndarray
    inliers: np.ndarray
    E: np.ndarray | None = None


def _failed(reason: str, n: int) -> RelativePose:
    return RelativePose(False, reason, np.eye(3), np.zeros(3), np.zeros(n, dtype=bool))


def undistort(points: np.ndarray, K: np.ndarray, dist: np.ndarray | None = None) -> np.ndarray:
    """Pixels (N, 2) to normalised coordinates (N, 2), removing the distortion d."""
    if len(points) == 0:
        return np.zeros((0, 2))
    pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 1, 2)
    d = np.zeros(5) if dist is None else np.asarray(dist, dtype=np.float64)
    return cv2.undistortPoints(pts, np.asarray(K, dtype=np.float64), d).reshape(-1, 2)


def relative_pose(x1: np.ndarray, x2: np.ndarray, threshold: float = 1e-3, confidence: float = 0.999,
                  rng_seed: int = 0, refine: bool = True) -> RelativePose:
    """Relative pose from matched *normalised* coordinates (N, 2) in view 1 and view 2.

    ``threshold`` is the RANSAC inlier distance in normalised units (1 px / f ~ 1.7e-3 here);
    ``refine`` polishes the 5-point solution on all inliers (:func:`refine_pose`).
    """
    n = len(x1)
    if len(x2) != n:
        return _failed(f"{n} points in view 1 but {len(x2)} in view 2", n)
    if n < MIN_MATCHES:
        return _failed(f"{n} matches, at least {MIN_MATCHES} needed", n)
    x1 = np.ascontiguousarray(x1, dtype=np.float64)
    x2 = np.ascontiguousarray(x2, dtype=np.float64)
    parallax = np.median(np.linalg.norm(x1 - x2, axis=1))
    cv2.setRNGSeed(rng_seed)  # RANSAC draws from OpenCV's RNG: deterministic results
    try:
        E, mask = cv2.findEssentialMat(x1, x2, np.eye(3), method=ROBUST_METHOD, prob=confidence, threshold=threshold)
    except cv2.error as exc:
        return _failed(f"essential matrix estimation failed: {exc}", n)
    if E is None or mask is None:
        return _failed("no essential matrix found", n)
    if E.shape != (3, 3):
        E = E[:3]  # OpenCV may return several stacked solutions; RANSAC ranked the first best
    inliers = mask.ravel().astype(bool)
    if inliers.sum() < MIN_MATCHES:
        return _failed(f"{int(inliers.sum())} inliers after RANSAC, at least {MIN_MATCHES} needed", n)
    if parallax < MIN_PARALLAX:
        return _failed(f"median parallax {parallax:.2e} rad: zero baseline or pure rotation", n)
    try:
        count, R, t, mask2 = cv2.recoverPose(E, x1[inliers], x2[inliers], np.eye(3))
    except cv2.error as exc:
        return _failed(f"pose recovery failed: {exc}", n)
    if count < MIN_MATCHES:
        return _failed(f"only {count} points in front of both cameras", n)
    keep = inliers.copy()
    keep[np.flatnonzero(inliers)] = mask2.ravel() > 0
    t = t.ravel() / np.linalg.norm(t)
    if refine:
        R, t = refine_pose(R, t, x1[keep], x2[keep], threshold)
    return RelativePose(True, None, R, t, keep, E)


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def sampson_distances(R: np.ndarray, t: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """First-order geometric distance (N,) of normalised matches to the epipolar geometry of (R, t)."""
    E = _skew(np.asarray(t, dtype=float).ravel()) @ R
    h1 = np.column_stack([x1, np.ones(len(x1))])
    h2 = np.column_stack([x2, np.ones(len(x2))])
    Ex1, Etx2 = h1 @ E.T, h2 @ E
    den = np.sqrt(Ex1[:, 0] ** 2 + Ex1[:, 1] ** 2 + Etx2[:, 0] ** 2 + Etx2[:, 1] ** 2)
    return (h2 * Ex1).sum(axis=1) / np.maximum(den, 1e-15)


def refine_pose(R: np.ndarray, t: np.ndarray, x1: np.ndarray, x2: np.ndarray,
                scale: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Minimise the Sampson distances of the inliers over the 5 degrees of freedom of (R, unit t),
    Huber loss at ``scale`` (normalised units); the 5-point solution of the best minimal sample is
    only as good as that sample. Keeps the input when the refinement does not lower the cost."""
    if len(x1) < MIN_MATCHES:
        return R, t

    def residuals(z: np.ndarray) -> np.ndarray:
        return sampson_distances(cv2.Rodrigues(z[:3].reshape(3, 1))[0], z[3:] / np.linalg.norm(z[3:]), x1, x2)

    z0 = np.concatenate([cv2.Rodrigues(np.asarray(R, dtype=np.float64))[0].ravel(), t])
    sol = least_squares(residuals, z0, loss="huber", f_scale=scale, method="trf", x_scale=1.0, max_nfev=50)
    if not np.all(np.isfinite(sol.x)) or sol.cost > 0.5 * np.sum(_huber(residuals(z0), scale)):
        return R, t
    return cv2.Rodrigues(sol.x[:3].reshape(3, 1))[0], sol.x[3:] / np.linalg.norm(sol.x[3:])


def _huber(r: np.ndarray, scale: float) -> np.ndarray:
    z = (r / scale) ** 2
    return scale**2 * np.where(z <= 1, z, 2 * np.sqrt(z) - 1)


def projection_matrices(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normalised projection matrices P1 = [I | 0], P2 = [R | t]."""
    return np.hstack([np.eye(3), np.zeros((3, 1))]), np.hstack([R, np.reshape(t, (3, 1))])


def triangulate(P1: np.ndarray, P2: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Linear (DLT) triangulation of normalised correspondences (N, 2) -> points (N, 3)."""
    n = len(x1)
    A = np.empty((n, 4, 4))
    A[:, 0] = x1[:, 0:1] * P1[2] - P1[0]
    A[:, 1] = x1[:, 1:2] * P1[2] - P1[1]
    A[:, 2] = x2[:, 0:1] * P2[2] - P2[0]
    A[:, 3] = x2[:, 1:2] * P2[2] - P2[1]
    _, _, vt = np.linalg.svd(A)
    X = vt[:, -1]
    with np.errstate(divide="ignore", invalid="ignore"):
        return X[:, :3] / X[:, 3:4]


def reprojection_error(P: np.ndarray, X: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Distance (N,) in normalised units between x and the projection of X by P."""
    h = X @ P[:, :3].T + P[:, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.linalg.norm(h[:, :2] / h[:, 2:3] - x, axis=1)


def filter_points(X: np.ndarray, P1: np.ndarray, P2: np.ndarray, x1: np.ndarray, x2: np.ndarray,
                  max_error: float = 2e-3, min_angle_deg: float = 1.0) -> np.ndarray:
    """Mask of triangulated points that are finite, in front of both cameras, reproject within
    ``max_error`` (normalised units) in both views and are seen under at least ``min_angle_deg``."""
    finite = np.isfinite(X).all(axis=1)
    Xs = np.where(finite[:, None], X, 0.0)
    z1 = Xs[:, 2]
    z2 = (Xs @ P2[:, :3].T + P2[:, 3])[:, 2]
    err = np.maximum(reprojection_error(P1, Xs, x1), reprojection_error(P2, Xs, x2))
    c2 = -P2[:, :3].T @ P2[:, 3]  # centre of camera 2 in camera-1 coordinates
    r1 = Xs / np.maximum(np.linalg.norm(Xs, axis=1, keepdims=True), 1e-12)
    r2 = Xs - c2
    r2 /= np.maximum(np.linalg.norm(r2, axis=1, keepdims=True), 1e-12)
    angle = np.degrees(np.arccos(np.clip((r1 * r2).sum(axis=1), -1.0, 1.0)))
    return finite & (z1 > 0) & (z2 > 0) & (err < max_error) & (angle >= min_angle_deg)
