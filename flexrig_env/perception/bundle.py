"""Local bundle adjustment (the paper's Eq. 6): camera poses and points by robust least squares.

Minimises the reprojection error of every observation in normalised image coordinates with
``scipy.optimize.least_squares`` (trust region reflective with LSMR on an analytic sparse Jacobian,
Huber loss).
Poses are ``x_cam = R x_ref + t`` with R as a rotation vector. The gauge is fixed by holding the
listed cameras fixed; the scale, which images alone cannot give, by a prior on the distance
between two camera centres (the odometry baseline, the paper's external source).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import csr_matrix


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
                  fixed: tuple[int, ...] = (0,),
                  baseline_prior: tuple[int, int, float, float] | list[tuple[int, int, float, float]] | None = None,
                  f_scale: float = 2e-3, max_nfev: int = 100, loss: str = "huber",
                  rotation_prior: tuple[int, np.ndarray, float] | None = None,
                  centre_prior: tuple[int, np.ndarray, float] | None = None) -> BundleResult:
    """Adjust poses (except ``fixed``) and points to the observations.

    Args:
        rotations, translations: per camera, R (3, 3) and t (3,) with ``x_cam = R x + t``.
        points: initial points (P, 3) in the reference frame.
        cam_index, point_index: (M,) which camera saw which point.
        observed: (M, 2) normalised image coordinates of those observations.
        fixed: cameras held constant (the gauge).
        baseline_prior: ``(i, j, distance, weight)``, or a list of them: keep the centres of cameras i
            and j that far apart; the residual is ``weight * (|c_i - c_j| - distance)`` beside
            reprojection errors in normalised units, so a weight of 0.1 makes 1 cm cost about as
            much as 1 px.
        f_scale: robust-loss threshold in normalised units (about 1 px / f).
        loss: ``scipy.optimize.least_squares``'s robust loss ("huber", "soft_l1", "cauchy", ...).
        rotation_prior: ``(i, R, weight)``: keep camera i's rotation near R; the residual is
            ``weight * rotvec(R_i R^T)`` (radians), three rows beside the reprojection errors.
        centre_prior: ``(i, c, weight)``: keep camera i's centre ``-R_i^T t_i`` near c (the
            reference frame, metres); the residual is ``weight * (c_i - c)``, three rows: a
            positioning system's relative position, which fixes the translation's direction that
            images over a narrow depth range leave loose.
    """
    problem = bundle_problem(rotations, translations, points, cam_index, point_index, observed, fixed,
                             baseline_prior, rotation_prior, centre_prior)
    residuals, m = problem.residuals, len(observed)
    z0 = problem.z0
    r0 = residuals(z0)[: 2 * m]
    # Unit variable scaling and a tight LSMR: with x_scale="jac" (or LSMR's default tolerances) the
    # rotations stalled at their initial values in the tests' scene.
    sol = least_squares(residuals, z0, jac=problem.jacobian, loss=loss, f_scale=f_scale, x_scale=1.0,
                        method="trf", tr_solver="lsmr", tr_options={"atol": 1e-12, "btol": 1e-12},
                        max_nfev=max_nfev)
    rv, tv, X = problem.unpack(sol.x)
    r1 = residuals(sol.x)[: 2 * m]
    return BundleResult([rotation_matrix(v) for v in rv], list(tv), X, _rms(r0), _rms(r1), bool(sol.success),
                        str(sol.message))


@dataclass
class BundleProblem:
    """The least-squares problem of :func:`bundle_adjust`: residuals and analytic Jacobian of the
    stacked variables ``z`` (free poses as rotation vector + translation, then points), its start
    ``z0`` and ``unpack(z) -> (rotation vectors, translations, points)``."""

    residuals: Callable[[np.ndarray], np.ndarray]
    jacobian: Callable[[np.ndarray], csr_matrix]
    z0: np.ndarray
    unpack: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]


def bundle_problem(rotations: list[np.ndarray], translations: list[np.ndarray], points: np.ndarray,
                   cam_index: np.ndarray, point_index: np.ndarray, observed: np.ndarray,
                   fixed: tuple[int, ...] = (0,),
                   baseline_prior: tuple[int, int, float, float] | list[tuple[int, int, float, float]] | None = None,
                   rotation_prior: tuple[int, np.ndarray, float] | None = None,
                   centre_prior: tuple[int, np.ndarray, float] | None = None) -> BundleProblem:
    """Build :func:`bundle_adjust`'s problem (same arguments) without solving it."""
    n_cam, n_pt = len(rotations), len(points)
    priors = [] if baseline_prior is None else (
        [baseline_prior] if isinstance(baseline_prior, tuple) else list(baseline_prior))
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
        extra = prior_residuals(rv, tv)
        return np.concatenate([r, extra]) if len(extra) else r

    def prior_residuals(rv, tv):
        extra = []
        for i, j, dist, weight in priors:
            ci = -rotation_matrix(rv[i]).T @ tv[i]  # camera centres in the reference frame
            cj = -rotation_matrix(rv[j]).T @ tv[j]
            extra.append(weight * (np.linalg.norm(ci - cj) - dist))
        if rotation_prior is not None:
            i, R_p, weight = rotation_prior
            extra.extend(weight * rotation_vector(rotation_matrix(rv[i]) @ np.asarray(R_p).T))
        if centre_prior is not None:
            i, c_p, weight = centre_prior
            extra.extend(weight * (-rotation_matrix(rv[i]).T @ tv[i] - np.asarray(c_p, dtype=float)))
        return np.array(extra)

    m = len(observed)
    n_res = 2 * m + len(priors) + 3 * (rotation_prior is not None) + 3 * (centre_prior is not None)
    n_var = 6 * len(free) + 3 * n_pt
    cam_slot = np.array([slot.get(c, -1) for c in range(n_cam)])[cam_index]
    on_free = cam_slot >= 0
    extra_rows = _prior_rows(priors, rotation_prior, centre_prior, slot)

    def jacobian(z):
        """Analytic for the reprojection rows (the bulk); central differences for the few prior rows."""
        rv, tv, X = unpack(z)
        Rs = np.array([rotation_matrix(v) for v in rv])
        R, Xp = Rs[cam_index], X[point_index]
        pc = np.einsum("mij,mj->mi", R, Xp) + tv[cam_index]
        zc = np.where(np.abs(pc[:, 2]) > 1e-9, pc[:, 2], 1e-9)
        dproj = np.zeros((m, 2, 3))
        dproj[:, 0, 0] = dproj[:, 1, 1] = 1.0 / zc
        dproj[:, :, 2] = -pc[:, :2] / zc[:, None] ** 2
        J_X = dproj @ R  # (m, 2, 3)
        # d(R(w) X)/dw = -R [X]x Jr(w), with Jr the right Jacobian of SO(3).
        Jr = np.array([_right_jacobian(v) for v in rv])[cam_index]
        J_w = -(dproj @ R) @ _skew_batch(Xp) @ Jr
        rows2 = np.repeat(np.arange(2 * m).reshape(m, 2, 1), 3, axis=2)
        cols_X = np.broadcast_to((6 * len(free) + 3 * point_index)[:, None, None] + np.arange(3), (m, 2, 3))
        r_list, c_list, v_list = [rows2.ravel()], [cols_X.ravel()], [J_X.ravel()]
        if on_free.any():
            base = 6 * cam_slot[on_free][:, None, None]
            for offset, block in ((0, J_w[on_free]), (3, dproj[on_free])):
                r_list.append(rows2[on_free].ravel())
                c_list.append(np.broadcast_to(base + offset + np.arange(3), block.shape).ravel())
                v_list.append(block.ravel())
        if extra_rows:
            for col in sorted({c for _, cols in extra_rows for c in cols}):
                h = 1e-7
                zp, zm = z.copy(), z.copy()
                zp[col] += h
                zm[col] -= h
                d = (prior_residuals(*unpack(zp)[:2]) - prior_residuals(*unpack(zm)[:2])) / (2 * h)
                nz = np.flatnonzero(np.abs(d) > 0)
                r_list.append(2 * m + nz)
                c_list.append(np.full(len(nz), col))
                v_list.append(d[nz])
        return csr_matrix((np.concatenate(v_list), (np.concatenate(r_list), np.concatenate(c_list))),
                          shape=(n_res, n_var))

    z0 = np.concatenate([np.concatenate([rvecs[c], tvecs[c]]) for c in free] + [np.asarray(points, float).ravel()])
    return BundleProblem(residuals, jacobian, z0, unpack)


def _skew_batch(v: np.ndarray) -> np.ndarray:
    out = np.zeros((len(v), 3, 3))
    out[:, 0, 1], out[:, 0, 2], out[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    out[:, 1, 0], out[:, 2, 0], out[:, 2, 1] = v[:, 2], -v[:, 1], v[:, 0]
    return out


def _right_jacobian(w: np.ndarray) -> np.ndarray:
    """Right Jacobian of SO(3) at rotation vector w: R(w + dw) ~ R(w) exp(Jr(w) dw)."""
    theta = float(np.linalg.norm(w))
    W = _skew_batch(np.asarray(w, dtype=float)[None])[0]
    if theta < 1e-8:
        return np.eye(3) - 0.5 * W
    return (np.eye(3) - (1 - np.cos(theta)) / theta**2 * W
            + (theta - np.sin(theta)) / theta**3 * W @ W)


def _prior_rows(priors: list, rotation_prior, centre_prior, slot: dict[int, int]) -> list[tuple[int, list[int]]]:
    """The prior residual rows (the first of each prior) and the pose columns each depends on."""
    rows = []
    for k, prior in enumerate(priors):
        rows.append((k, [6 * slot[c] + d for c in prior[:2] if c in slot for d in range(6)]))
    if rotation_prior is not None and rotation_prior[0] in slot:
        rows.append((len(priors), [6 * slot[rotation_prior[0]] + d for d in range(3)]))
    if centre_prior is not None and centre_prior[0] in slot:  # the centre depends on R and t
        rows.append((len(priors) + 3 * (rotation_prior is not None), [6 * slot[centre_prior[0]] + d for d in range(6)]))
    return [r for r in rows if r[1]]


def _rms(r: np.ndarray) -> float:
    return float(np.sqrt(np.mean(r**2))) if len(r) else 0.0
