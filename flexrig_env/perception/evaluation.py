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


def map_report(voxel_map, world: WorldGeometry, keyframes: int | None = None, transform=None) -> dict:
    """:func:`map_accuracy` of every voxel of a :class:`~flexrig_env.perception.map.VoxelMap`, with
    the same for its confirmed part (voxels seen by two or more keyframes) under ``"confirmed"``;
    ``transform`` (R, t) moves the map (``R p + t``) first."""
    points = voxel_map.points
    if transform is not None:
        points = points @ np.asarray(transform[0]).T + np.asarray(transform[1])
    report = {**map_accuracy(points, world), "confirmed": map_accuracy(points[voxel_map.confirmed(2)], world)}
    if keyframes is not None:
        report["keyframes"] = int(keyframes)
    return report


ROTATION_WEIGHT = 1.0  # m²: one radian of camera attitude weighs as one metre of camera position


def rigid_alignment(estimated: list, true: list) -> tuple[np.ndarray, np.ndarray]:
    """The rotation R and translation t that best move the ``estimated`` camera poses onto the
    ``true`` ones (:class:`~flexrig_env.perception.camera.CameraPose` lists): least squares over
    the centres, ``|R c_e + t - c_t|^2``, and the orientations, ``ROTATION_WEIGHT |R R_e - R_t|_F^2``
    (a rig flying along a line constrains the roll about it by the attitudes alone): Kabsch's
    solution of the summed cross-covariance. No scale: the rig's scale is its baseline. Identity
    for no poses."""
    if len(estimated) != len(true):
        raise ValueError(f"rigid_alignment: {len(estimated)} estimated poses against {len(true)} true ones")
    if not estimated:
        return np.eye(3), np.zeros(3)
    ce = np.array([p.position for p in estimated])
    ct = np.array([p.position for p in true])
    me, mt = ce.mean(axis=0), ct.mean(axis=0)
    h = (ce - me).T @ (ct - mt)
    for e, t in zip(estimated, true):
        h = h + ROTATION_WEIGHT * (np.asarray(e.rotation) @ np.asarray(t.rotation).T)
    u, _, vt = np.linalg.svd(h)
    d = 1.0 if np.linalg.det(vt.T @ u.T) >= 0 else -1.0
    rotation = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return rotation, mt - rotation @ me


def relative_pose_error(R_est: np.ndarray, t_est: np.ndarray, R_true: np.ndarray,
                        t_true: np.ndarray) -> tuple[float, float]:
    """Rotation error and translation-direction error (degrees) of an estimated relative pose."""
    dR = np.asarray(R_est).T @ np.asarray(R_true)
    rot = float(np.degrees(np.arccos(np.clip((np.trace(dR) - 1.0) / 2.0, -1.0, 1.0))))
    a = np.asarray(t_est, dtype=float) / max(np.linalg.norm(t_est), 1e-12)
    b = np.asarray(t_true, dtype=float) / max(np.linalg.norm(t_true), 1e-12)
    return rot, float(np.degrees(np.arccos(np.clip(a @ b, -1.0, 1.0))))


def surface_cells(world: WorldGeometry, size: float = 0.25, floor_extent: float = 15.0) -> np.ndarray:
    """Centres (N, 3) of a ``size`` grid of cells on the visible surfaces: every box face and the
    floor within ``floor_extent`` of the origin. A cell counts when a point just off it, along its
    outward normal, is in free space: faces between stacked cubes and floor under cubes drop out."""
    centres, normals = [], []
    for box in world.boxes:
        h = box.half_extents
        for axis in range(3):
            u, v = [a for a in range(3) if a != axis]
            nu, nv = max(1, int(round(2 * h[u] / size))), max(1, int(round(2 * h[v] / size)))
            uu, vv = np.meshgrid((np.arange(nu) + 0.5) / nu * 2 * h[u] - h[u],
                                 (np.arange(nv) + 0.5) / nv * 2 * h[v] - h[v])
            for sign in (-1.0, 1.0):
                local = np.zeros((uu.size, 3))
                local[:, u], local[:, v], local[:, axis] = uu.ravel(), vv.ravel(), sign * h[axis]
                centres.append(local @ box.rotation.T + box.center)
                normals.append(np.tile(box.rotation[:, axis] * sign, (uu.size, 1)))
    g = (np.arange(int(round(2 * floor_extent / size))) + 0.5) * size - floor_extent
    fx, fy = np.meshgrid(g, g)
    centres.append(np.column_stack([fx.ravel(), fy.ravel(), np.full(fx.size, world.floor_height)]))
    normals.append(np.tile([0.0, 0.0, 1.0], (fx.size, 1)))
    centres, normals = np.vstack(centres), np.vstack(normals)
    probe = centres + 1e-3 * normals
    free = probe[:, 2] > world.floor_height
    for box in world.boxes:
        free &= ~np.all(np.abs((probe - box.center) @ box.rotation) < box.half_extents, axis=1)
    return centres[free]


def seen_cells(model, data, centres: np.ndarray, poses, K: np.ndarray, width: int, height: int,
               max_range: float = 12.0) -> np.ndarray:
    """Mask of cell centres that some camera pose saw: in front, inside the image, within
    ``max_range`` and not occluded (a ray from the camera reaches the cell)."""
    seen = np.zeros(len(centres), dtype=bool)
    for pose in poses:
        seen |= _visible(model, data, centres, pose, K, width, height, max_range, ~seen)
    return seen


def stereo_seen_cells(model, data, centres: np.ndarray, pairs, K: np.ndarray, width: int, height: int,
                      max_range: float = 12.0) -> np.ndarray:
    """Mask of cell centres that both cameras of some keyframe pair ``(left_pose, right_pose)`` saw
    (as :func:`seen_cells` counts a view): what a two-view reconstruction can place at all."""
    seen = np.zeros(len(centres), dtype=bool)
    for left, right in pairs:
        in_left = _visible(model, data, centres, left, K, width, height, max_range, ~seen)
        seen |= _visible(model, data, centres, right, K, width, height, max_range, in_left)
    return seen


def _visible(model, data, centres: np.ndarray, pose, K: np.ndarray, width: int, height: int, max_range: float,
             among: np.ndarray) -> np.ndarray:
    """Mask of the cells in ``among`` that camera ``pose`` sees (unoccluded by the world's geoms)."""
    import mujoco

    visible = np.zeros(len(centres), dtype=bool)
    delta = centres - pose.position
    pc = delta @ pose.rotation
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = pc[:, 0] / z * K[0, 0] + K[0, 2]
        v = pc[:, 1] / z * K[1, 1] + K[1, 2]
    rng = np.linalg.norm(delta, axis=1)
    cand = np.flatnonzero((z > 0.1) & (u >= 0) & (u < width) & (v >= 0) & (v < height) & (rng <= max_range)
                          & among)
    if len(cand) == 0:
        return visible
    group = np.zeros(mujoco.mjNGROUP, dtype=np.uint8)
    group[0] = 1
    dirs = np.ascontiguousarray(delta[cand] / rng[cand, None])
    geomid = np.zeros(len(cand), dtype=np.int32)
    dist = np.zeros(len(cand))
    mujoco.mj_multiRay(model, data, pose.position, dirs.ravel(), group, 1, -1, geomid, dist, None, len(cand),
                       mujoco.mjMAXVAL)
    hit = np.where(geomid >= 0, dist, np.inf)
    visible[cand[hit >= rng[cand] - 0.02]] = True
    return visible


def completeness(points: np.ndarray, world: WorldGeometry, centres: np.ndarray, seen: np.ndarray,
                 size: float = 0.25, tau: float = 0.05) -> float | None:
    """Fraction of the seen cells that hold at least one map point within ``tau`` of the surface."""
    if not seen.any():
        return None
    held = held_cells(points, world, centres, size, tau)
    return float((held & seen).sum() / seen.sum())


def held_cells(points: np.ndarray, world: WorldGeometry, centres: np.ndarray, size: float = 0.25,
               tau: float = 0.05) -> np.ndarray:
    """Mask of the cells (centres (N, 3), ``size`` apart) that hold a map point within ``tau`` of
    the true surface."""
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    near = points[world.distance_to_surface(points) <= tau] if len(points) else points
    held = np.zeros(len(centres), dtype=bool)
    if len(near):
        from scipy.spatial import cKDTree

        tree = cKDTree(centres)
        dist, idx = tree.query(near)
        ok = dist <= size / 2 * np.sqrt(2) + tau
        held[idx[ok]] = True
    return held
