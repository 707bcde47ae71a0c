"""Ground-truth evaluation of maps and poses (public: use it on any reconstruction).

Accuracy is the distance from every map point to the nearest true surface (the world's boxes and
the floor, exactly, from :class:`~flexrig_env.assets.world.WorldGeometry`); precision at τ is the
fraction of points within τ of a surface, as Tanks and Temples and ETH3D define it.
"""

from __future__ import annotations

import numpy as np

from flexrig_env.assets.world import WorldGeometry


def map_accuracy(points: np.ndarray, world: WorldGeometry, taus: tuple[float, ...] = (0.05, 0.10)) -> dict:
    """Median, mean and p90 distance (m) of ``points`` (N, 3) to the true surfaces, and precision at each τ."""
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    if len(points) == 0:
        return {"points": 0, "median": None, "mean": None, "p90": None,
                **{f"precision_{int(round(t * 100))}cm": None for t in taus}}
    d = world.distance_to_surface(points)
    return {"points": int(len(points)), "median": float(np.median(d)), "mean": float(d.mean()),
            "p90": float(np.percentile(d, 90)),
            **{f"precision_{int(round(t * 100))}cm": float((d <= t).mean()) for t in taus}}


def relative_pose_error(R_est: np.ndarray, t_est: np.ndarray, R_true: np.ndarray,
                        t_true: np.ndarray) -> tuple[float, float]:
    """Rotation error and translation-direction error (degrees) of an estimated relative pose."""
    dR = np.asarray(R_est).T @ np.asarray(R_true)
    rot = float(np.degrees(np.arccos(np.clip((np.trace(dR) - 1.0) / 2.0, -1.0, 1.0))))
    a = np.asarray(t_est, dtype=float) / max(np.linalg.norm(t_est), 1e-12)
    b = np.asarray(t_true, dtype=float) / max(np.linalg.norm(t_true), 1e-12)
    return rot, float(np.degrees(np.arccos(np.clip(a @ b, -1.0, 1.0))))
