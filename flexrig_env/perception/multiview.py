"""Points seen by more than two cameras at once, triangulated from every view and refined together.

A rig of three or more drones sees a point with several baselines at once: the short ones match
reliably, the long ones fix the depth (multi-baseline stereo, Okutomi and Kanade, 1993). Given the
cameras' normalised projection matrices ``P_v = [R_v | t_v]`` (world to camera ``v``) and each
point's normalised image coordinates in the views that see it, :func:`triangulate_views` solves
the linear (DLT) system of all its views (Hartley and Zisserman, 2nd ed., section 12.2) and then
minimises the sum of squared reprojection errors of all its views by Gauss-Newton, point by point
(the cameras fixed: the structure half of a multi-view adjustment, section 18.1).

Failures are values: a point seen by fewer than two views, behind a camera, or whose linear system
is degenerate comes back as NaN with its reason in :attr:`MultiViewPoints.reasons`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class MultiViewPoints:
    """Triangulated points: ``points`` (N, 3) (NaN where it failed), ``rms`` (N,) the RMS
    reprojection error over the point's views in normalised units, ``views`` (N,) how many views
    saw it, ``reasons`` (N,) None or why the point failed."""

    points: np.ndarray
    rms: np.ndarray
    views: np.ndarray
    reasons: tuple[str | None, ...]

    @property
    def valid(self) -> np.ndarray:
        return np.array([r is None for r in self.reasons], dtype=bool)


def triangulate_views(projections: list[np.ndarray], observations: np.ndarray, seen: np.ndarray | None = None,
                      iterations: int = 10) -> MultiViewPoints:
    """Triangulate N points from V views.

    Args:
        projections: V normalised 3x4 projection matrices (world to camera).
        observations: (V, N, 2) normalised image coordinates of each point in each view (ignored
            where ``seen`` is False).
        seen: (V, N) bool, which view sees which point (default: every view sees every point).
        iterations: Gauss-Newton steps on the reprojection error (0: the linear solution only).
    """
    P = np.asarray(projections, dtype=np.float64)
    x = np.asarray(observations, dtype=np.float64)
    if P.ndim != 3 or P.shape[1:] != (3, 4):
        raise ValueError(f"projections must be V 3x4 matrices, got shape {P.shape}")
    if x.ndim != 3 or x.shape[0] != len(P) or x.shape[2] != 2:
        raise ValueError(f"observations must have shape (V={len(P)}, N, 2), got {x.shape}")
    mask = np.ones(x.shape[:2], dtype=bool) if seen is None else np.asarray(seen, dtype=bool)
    if mask.shape != x.shape[:2]:
        raise ValueError(f"seen must have shape {x.shape[:2]}, got {mask.shape}")
    if not np.isfinite(P).all():
        raise ValueError("projections contain NaN or Inf")
    if not np.isfinite(x[mask]).all():
        raise ValueError("observations of seen points contain NaN or Inf")
    if iterations < 0:
        raise ValueError(f"iterations must be >= 0, got {iterations}")
    n = x.shape[1]
    views = mask.sum(axis=0)
    X = _linear(P, x, mask)
    for _ in range(iterations):
        X = _gauss_newton_step(P, x, mask, X)
    depth = np.einsum("vij,nj->vni", P[:, :, :3], X)[..., 2] + P[:, 2, 3][:, None]  # (V, N)
    residual = _residuals(P, x, X)  # (V, N, 2)
    sq = np.where(mask[..., None], residual**2, 0.0).sum(axis=(0, 2))
    with np.errstate(invalid="ignore", divide="ignore"):
        rms = np.sqrt(sq / np.maximum(views, 1))
    reasons: list[str | None] = []
    for i in range(n):
        if views[i] < 2:
            reasons.append(f"seen by {int(views[i])} view(s); triangulation needs two")
        elif not np.isfinite(X[i]).all():
            reasons.append("degenerate linear system (rays parallel or point at infinity)")
        elif (depth[mask[:, i], i] <= 0).any():
            reasons.append("behind a camera that sees it")
        else:
            reasons.append(None)
    ok = np.array([r is None for r in reasons], dtype=bool)
    X = np.where(ok[:, None], X, np.nan)
    return MultiViewPoints(points=X, rms=np.where(ok, rms, np.nan), views=views, reasons=tuple(reasons))


def _linear(P: np.ndarray, x: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """DLT over every seen view: rows ``u P3 - P1`` and ``v P3 - P2`` per view, zero rows where unseen."""
    A = np.concatenate([x[:, :, 0:1] * P[:, None, 2] - P[:, None, 0],
                        x[:, :, 1:2] * P[:, None, 2] - P[:, None, 1]], axis=0)  # (2V, N, 4)
    A = np.where(np.concatenate([mask, mask], axis=0)[..., None], A, 0.0).transpose(1, 0, 2)  # (N, 2V, 4)
    _, _, vt = np.linalg.svd(A)
    Xh = vt[:, -1]
    with np.errstate(divide="ignore", invalid="ignore"):
        X = Xh[:, :3] / Xh[:, 3:4]
    return np.where(np.abs(Xh[:, 3:4]) > 1e-12, X, np.nan)


def _residuals(P: np.ndarray, x: np.ndarray, X: np.ndarray) -> np.ndarray:
    h = np.einsum("vij,nj->vni", P[:, :, :3], X) + P[:, None, :, 3]  # (V, N, 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        return h[..., :2] / h[..., 2:3] - x


def _gauss_newton_step(P: np.ndarray, x: np.ndarray, mask: np.ndarray, X: np.ndarray) -> np.ndarray:
    """One Gauss-Newton step of every point's reprojection error over its seen views (3x3 normal
    equations per point); points whose step is not finite keep their estimate."""
    h = np.einsum("vij,nj->vni", P[:, :, :3], X) + P[:, None, :, 3]  # (V, N, 3)
    z = h[..., 2:3]
    with np.errstate(divide="ignore", invalid="ignore"):
        r = h[..., :2] / z - x  # (V, N, 2)
        # d(h_k / h_3)/dX = (P_k - (h_k / h_3) P_3) / h_3 for k = 1, 2
        J = (P[:, None, :2, :3] - (h[..., :2] / z)[..., None] * P[:, None, 2:3, :3]) / z[..., None]  # (V, N, 2, 3)
    w = mask[..., None, None]
    J = np.where(w, J, 0.0)
    r = np.where(mask[..., None], r, 0.0)
    H = np.einsum("vnki,vnkj->nij", J, J)
    g = np.einsum("vnki,vnk->ni", J, r)
    finite = np.isfinite(H).all(axis=(1, 2)) & np.isfinite(g).all(axis=1)
    finite[finite] = np.abs(np.linalg.det(H[finite])) > 1e-300
    step = np.zeros_like(X)
    if finite.any():
        step[finite] = np.linalg.solve(H[finite], -g[finite][..., None])[..., 0]
    return np.where(finite[:, None], X + step, X)
