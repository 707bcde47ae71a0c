"""Local bundle adjustment (the paper's Eq. 6): camera poses and points by robust least squares.

Minimises the reprojection error of every observation in normalised image coordinates with
``scipy.optimize.least_squares`` (trust region reflective with LSMR on a sparse Jacobian pattern,
Huber loss).
Poses are ``x_cam = R x_ref + t`` with R as a rotation vector. The gauge is fixed by holding the
listed cameras fixed; the scale, which images alone cannot give, by a prior on the distance
between two camera centres (the odometry baseline, the paper's external source).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix


def rotate(rvec: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Rotate points (N, 3) by rotation vectors (N, 3) (Rodrigues' formula, vectorised)."""
    theta = np.linalg.norm(rvec, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        k = np.where(theta > 1e-12, rvec / theta, 0.0)
    cos, sin = np.cos(theta), np.sin(theta)
    return points * cos + np.cross(k, points) * sin + k * (k * points).sum(axis=1, keepdims=True) * (1 - cos)


def rotation_vector(R: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.Rodrigues(np.asarray(R, dtype=np.float64))[0].ravel()


def rotation_matrix(rvec: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))[0]


@dataclass
class BundleResult:
    rotations: list[np.ndarray]
    translations: list[np.ndarray]
    points: np.ndarray
    initial_rms: float
    final_rms: float
    success: bool
    message: str


def bundle_adjust(rotations: list[np.ndarray], translations: list[np.ndarray], points: np.ndarray,
                  cam_index: np.ndarray, point_index: np.ndarray, observed: np.ndarray,
                  fixed: tuple[int, ...] = (0,), baseline_prior: tuple[int, int, float, float] | None = None,
                  f_scale: float = 2e-3, max_nfev: int = 100) -> BundleResult:
    """Adjust poses (except ``fixed``) and points to the observations.

    Args:
        rotations, translations: per camera, R (3, 3) and t (3,) with ``x_cam = R x + t``.
        points: initial points (P, 3) in the reference frame.
        cam_index, point_index: (M,) which camera saw which point.
        observed: (M, 2) normalised image coordinates of those observations.
        fixed: cameras held constant (the gauge).
        baseline_prior: ``(i, j, distance, weight)``: keep the centres of cameras i and j that far apart;
            the residual is ``weight * (|c_i - c_j| - distance)`` beside reprojection errors in
            normalised units, so a weight of 0.1 makes 1 cm cost about as much as 1 px.
        f_scale: Huber threshold in normalised units (about 1 px / f).
    """
    n_cam, n_pt = len(rotations), len(points)
    free = [c for c in range(n_cam) if c not in fixed]
    slot = {c: k for k, c in enumerate(free)}
    rvecs = np.array([rotation_vector(R) for R in rotations])
    tvecs = np.array([np.asarray(t, dtype=float).ravel() for t in translations])

    def unpack(z):
        rv, tv = rvecs.copy(), tvecs.copy()
        cams = z[: 6 * len(free)].reshape(-1, 6)
        for c, k in slot.items():
            rv[c], tv[c] = cams[k, :3], cams[k, 3:]
        return rv, tv, z[6 * len(free):].reshape(n_pt, 3)

    def residuals(z):
        rv, tv, X = unpack(z)
        pc = rotate(rv[cam_index], X[point_index]) + tv[cam_index]
        proj = pc[:, :2] / np.where(np.abs(pc[:, 2:3]) > 1e-9, pc[:, 2:3], 1e-9)
        r = (proj - observed).ravel()
        if baseline_prior is not None:
            i, j, dist, weight = baseline_prior
            ci = -rotation_matrix(rv[i]).T @ tv[i]  # camera centres in the reference frame
            cj = -rotation_matrix(rv[j]).T @ tv[j]
            r = np.append(r, weight * (np.linalg.norm(ci - cj) - dist))
        return r

    m = len(observed)
    n_res = 2 * m + (baseline_prior is not None)
    pattern = lil_matrix((n_res, 6 * len(free) + 3 * n_pt), dtype=np.int8)
    rows = np.arange(m)
    for c, k in slot.items():
        sel = rows[cam_index == c]
        for d in range(6):
            pattern[2 * sel, 6 * k + d] = 1
            pattern[2 * sel + 1, 6 * k + d] = 1
    for d in range(3):
        cols = 6 * len(free) + 3 * point_index + d
        pattern[2 * rows, cols] = 1
        pattern[2 * rows + 1, cols] = 1
    if baseline_prior is not None:
        for c in baseline_prior[:2]:
            if c in slot:
                pattern[n_res - 1, 6 * slot[c]:6 * slot[c] + 6] = 1

    z0 = np.concatenate([np.concatenate([rvecs[c], tvecs[c]]) for c in free] + [np.asarray(points, float).ravel()])
    r0 = residuals(z0)[: 2 * m]
    # Unit variable scaling and a tight LSMR: with x_scale="jac" (or LSMR's default tolerances) the
    # rotations stalled at their initial values in the tests' scene.
    sol = least_squares(residuals, z0, jac_sparsity=pattern, loss="huber", f_scale=f_scale, x_scale=1.0,
                        method="trf", tr_solver="lsmr", tr_options={"atol": 1e-12, "btol": 1e-12},
                        max_nfev=max_nfev)
    rv, tv, X = unpack(sol.x)
    r1 = residuals(sol.x)[: 2 * m]
    return BundleResult([rotation_matrix(v) for v in rv], list(tv), X, _rms(r0), _rms(r1), bool(sol.success),
                        str(sol.message))


def _rms(r: np.ndarray) -> float:
    return float(np.sqrt(np.mean(r**2))) if len(r) else 0.0
