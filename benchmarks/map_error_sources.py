"""Where the online map's errors come from: points by their source, voxels by their support (issue 21, section 3).

The error budget (``map_error_budget.py``) takes the known pose errors out one at a time; this
looks at what is left with the true relative pose, on the same recordings (the paper's flight,
both drones on the reference controllers, exact odometry; ``relative_pose="odometry"``, the
renderer's principal point, inverse-variance voxels): as it is, without the block matcher's lone
vertical edges (``DenseConfig(lone_edge=0.95)``), and without them and with the block matches
refined on slanted surfaces (``slanted=True``). For each world:

- ``points``: the points merged into the map by source (``features``: the keyframe pairs'
  triangulated ORB features; ``block_matched``: the pairs' dense points), with the share more
  than 5 cm off and the median distance, the features also beyond 8 m (where block matching
  stops);
- ``voxels``: the map's voxels by support (seen by one keyframe or more; fewer than ten points
  merged or more) and by surface (``floor``: within 6 cm of its plane; ``cubes``: the rest), each
  with its share of the voxels, precision at 5 cm and median distance;
- ``lone_edges``: on every keyframe pair, block matching with the true pose run with and without
  the filter: the share of the block-matched points it leaves out, the share of the points more
  than 5 cm off among those, and among those it keeps.

    python benchmarks/map_error_sources.py [--duration 40] [--worlds 7 8 9]

Writes ``benchmarks/results/map_error_sources.json``. One core, pinned.
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(__file__))

import numpy as np
from _common import machine, pin_to_one_core, write_json
from map_error_budget import LONE_EDGE
from reconstruction import recordings, recordings_parser
from scipy.spatial import cKDTree

from flexrig_env.perception.camera import rendered_intrinsics
from flexrig_env.perception.dense import DenseConfig, dense_points
from flexrig_env.perception.pipeline import SfMPipeline

OFF = 0.05  # m: "off" is beyond the precision target's 5 cm
FLOOR_BAND = 0.06  # m above the floor: a floor voxel
FEATURE_FAR = 8.0  # m: the block matcher's default max_depth


def share(d: np.ndarray) -> dict:
    """Count, share more than ``OFF`` away, and the median distance (m) of distances ``d``."""
    return {"n": int(len(d)), "off": float(np.mean(d > OFF)) if len(d) else None,
            "median": float(np.median(d)) if len(d) else None}


def flight(env, frames, dense: DenseConfig) -> dict:
    """The recording through the true-pose pipeline: its points by source, its voxels by support."""
    pipe = SfMPipeline(rendered_intrinsics(env.scenario.camera), env.distortion, map_fusion="inverse_variance",
                       relative_pose="odometry", dense=dense)
    world = env.world
    features, matched, far, keyframes = [], [], [], []
    for k, (left, right, pl, pf) in enumerate(frames):
        res = pipe.process(left, right, pl, float(np.linalg.norm(pf.position - pl.position)), right_pose=pf)
        for rec in res.merged:  # this pipeline merges each keyframe once (nothing provisional)
            n_features = len(rec.merged_points) - rec.dense_points
            pts = rec.merged_points
            features.append(world.distance_to_surface(pts[:n_features]))
            matched.append(world.distance_to_surface(pts[n_features:]))
            depth = (pts[:n_features] - pl.position) @ pl.rotation[:, 2]
            far.append(features[-1][depth > FEATURE_FAR])
            keyframes.append(k)
    points, d = pipe.map.points, world.distance_to_surface(pipe.map.points)
    seen, observations = pipe.map.counts, pipe.map.observations
    floor = np.abs(points[:, 2] - world.floor_height) <= FLOOR_BAND

    def voxels(mask: np.ndarray) -> dict:
        return {"share": float(mask.mean()), "precision_5cm": float(np.mean(d[mask] <= OFF)),
                "median": float(np.median(d[mask]))}

    return {"keyframes": keyframes,
            "points": {"features": share(np.concatenate(features)),
                       "features_beyond_8m": share(np.concatenate(far)),
                       "block_matched": share(np.concatenate(matched))},
            "voxels": {"all": voxels(np.ones(len(d), bool)), "one_keyframe": voxels(seen == 1),
                       "two_or_more_keyframes": voxels(seen >= 2), "under_10_points": voxels(observations < 10),
                       "10_or_more_points": voxels(observations >= 10), "floor": voxels(floor),
                       "cubes": voxels(~floor), "cubes_10_or_more_points": voxels(~floor & (observations >= 10))}}


def lone_edges(env, frames, keyframes: list[int]) -> dict:
    """Block matching of each keyframe pair with the true pose, with and without the filter."""
    K, world = rendered_intrinsics(env.scenario.camera), env.world
    dropped, kept = [], []
    for k in keyframes:
        left, right, pl, pf = frames[k]
        R, t = pf.rotation.T @ pl.rotation, pf.rotation.T @ (pl.position - pf.position)
        every = dense_points(left, right, K, env.distortion, R, t, pl, 3.0, 8.0)
        filtered = dense_points(left, right, K, env.distortion, R, t, pl, 3.0, 8.0, DenseConfig(lone_edge=LONE_EDGE))
        out = cKDTree(filtered.points).query(every.points)[0] > 1e-9  # a subset: the points not in it
        d = world.distance_to_surface(every.points)
        dropped.append(d[out])
        kept.append(d[~out])
    dropped, kept = np.concatenate(dropped), np.concatenate(kept)
    off = np.concatenate([dropped, kept]) > OFF
    return {"share_left_out": float(len(dropped) / (len(dropped) + len(kept))),
            "share_of_off_points_left_out": float(np.sum(dropped > OFF) / max(1, off.sum())),
            "off_among_left_out": share(dropped)["off"], "off_among_kept": share(kept)["off"]}


def main() -> None:
    parser = recordings_parser(__doc__, "map_error_sources")
    args = parser.parse_args()
    core = pin_to_one_core()
    worlds = {}
    for seed, env, frames in recordings(args.duration, args.worlds):
        plain = flight(env, frames, DenseConfig())
        filtered = flight(env, frames, DenseConfig(lone_edge=LONE_EDGE))
        slanted = flight(env, frames, DenseConfig(lone_edge=LONE_EDGE, slanted=True))
        worlds[str(seed)] = {"true_pose": plain, "true_pose_lone_edge": filtered, "true_pose_slanted": slanted,
                             "lone_edges": lone_edges(env, frames, plain["keyframes"])}
        for name, row in (("true pose", plain), ("lone edges out", filtered), ("and slanted", slanted)):
            p, v = row["points"], row["voxels"]
            print(f"world {seed} {name}: features {p['features']['off']:.3f} off, block-matched "
                  f"{p['block_matched']['off']:.3f}; voxels of one keyframe {v['one_keyframe']['share']:.2f} "
                  f"of the map at precision {v['one_keyframe']['precision_5cm']:.3f}; floor "
                  f"{v['floor']['share']:.2f} at {100 * v['floor']['median']:.2f} cm", flush=True)
        print(f"world {seed} lone edges: {worlds[str(seed)]['lone_edges']}", flush=True)
        for row in (plain, filtered, slanted):
            del row["keyframes"]
    print("wrote", write_json(args.out, {"benchmark": "map_error_sources", "machine": machine(), "pinned_core": core,
                                         "duration_s": args.duration, "lone_edge": LONE_EDGE, "worlds": worlds}))


if __name__ == "__main__":
    main()
