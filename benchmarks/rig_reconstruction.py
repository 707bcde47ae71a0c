"""What a third camera buys, measured (issue 20): the SfM map of the three-drone line rig against pairs.

The paper's path and world flown from formation for the scenario's 40 s by the reference
controllers with ``perception="sfm"`` (the onboard images rendered, the pipeline run): the line
rig of ``paper_three_drones`` (0.6 m and 1.4 m, 2 m end to end), a pipeline per leader-follower
pair merging into one map, against the pairs at 0.6 m (its short pair alone), 1 m (the paper's)
and 2 m (its long pair alone, the best pair of the rig's span). Per flight: the map's median
error, precision at 5 cm and completeness (of the 25 cm cells the leader and a follower saw at a
keyframe), and the median error of the points by the depth they were merged at (from the leader
camera of the keyframe that made them, refits included: 4-6, 6-8, 8-10 m). Seed 0.

    python benchmarks/rig_reconstruction.py [--duration 40] [--out benchmarks/results/rig_reconstruction.json]

The issue's goal: the rig's median error at 8-10 m at most half the best pair's, at equal or better
completeness.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(__file__))
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
from _common import machine, write_json
from rig_prediction import cases

import flexrig_env
from flexrig_env.controllers import ReferenceController
from flexrig_env.perception.evaluation import map_report
from flexrig_env.provenance import map_completeness

DEPTH_BINS = ((4.0, 6.0), (6.0, 8.0), (8.0, 10.0))  # m


def fly(scenario, seed: int) -> dict:
    env = flexrig_env.parallel_env(scenario=scenario, perception="sfm")
    policies = {a: ReferenceController(env, a) for a in env.possible_agents}
    obs, infos = env.reset(seed=seed)
    pipelines = env._sfm.pipelines
    leader_at: dict[int, np.ndarray] = {}  # a frame's index -> the leader camera's (position, axis)
    depths, errors, keyframe_poses, seen = [], [], [], set()
    start = time.perf_counter()

    def account() -> None:
        pose = env.camera_pose("leader")
        leader_at[pipelines[0].frames - 1] = (pose.position, pose.rotation[:, 2])
        if infos["leader"].get("map", {}).get("keyframes", 0) > len(keyframe_poses):
            keyframe_poses.append(tuple(env.camera_pose(a) for a in env.possible_agents))
        for p in pipelines:
            result = p.last_result
            if result is None or id(result) in seen:
                continue
            seen.add(id(result))
            for rec in result.merged:  # this keyframe's cloud, or a provisional one's refit
                if rec.merged_points is None or rec.frame not in leader_at:
                    continue
                origin, axis = leader_at[rec.frame]
                depths.append((rec.merged_points - origin) @ axis)
                errors.append(env.world.distance_to_surface(rec.merged_points))

    account()
    while env.agents:
        obs, _, _, _, infos = env.step({a: policies[a].act(obs[a], infos[a]) for a in env.agents})
        if env.step_count % env.camera_period == 0:
            account()
    wall = time.perf_counter() - start
    depth, error = (np.concatenate(x) if x else np.zeros(0) for x in (depths, errors))
    bins = {}
    for lo, hi in DEPTH_BINS:
        inside = (depth >= lo) & (depth < hi)
        bins[f"{lo:g}-{hi:g}"] = {"points": int(inside.sum()),
                                  "median": float(np.median(error[inside])) if inside.any() else None}
    report = map_report(env.sfm.map, env.world, env.sfm.keyframes)
    complete = map_completeness(env, keyframe_poses)
    return {"agents": list(env.possible_agents), "wall_s": wall, "keyframes": env.sfm.keyframes,
            "crashed": any(i["termination_reason"] for i in infos.values()),
            "points": report["points"], "median": report["median"], "precision_5cm": report["precision_5cm"],
            "completeness": complete["of_stereo_seen_cells"], "cells_stereo_seen": complete["cells_stereo_seen"],
            "merged_points_by_depth": bins}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--duration", type=float, default=40.0)
    parser.add_argument("--out", default="benchmarks/results/rig_reconstruction.json")
    args = parser.parse_args()
    results = {}
    for name, scenario in cases(args.duration).items():
        results[name] = r = fly(scenario, args.seed)
        far = r["merged_points_by_depth"]["8-10"]["median"]
        print(f"{name:22s} {r['points']:6d} voxels, median {100 * r['median']:.2f} cm, precision@5cm "
              f"{r['precision_5cm']:.2f}, completeness {r['completeness']:.2f}, 8-10 m median "
              f"{'n/a' if far is None else f'{100 * far:.2f} cm'} ({r['wall_s']:.0f} s)")
    pairs = [k for k in results if k.startswith("pair")]
    rig = results["three_drones_0.6+1.4"]
    far = {k: results[k]["merged_points_by_depth"]["8-10"]["median"] for k in results}
    best = min((k for k in pairs if far[k] is not None), key=lambda k: far[k], default=None)
    goal = None
    if best is not None and far["three_drones_0.6+1.4"] is not None:
        ratio = far["three_drones_0.6+1.4"] / far[best]
        goal = {"best_pair": best, "ratio_8_10m": ratio, "completeness_not_lower":
                rig["completeness"] >= results[best]["completeness"],
                "met": ratio <= 0.5 and rig["completeness"] >= results[best]["completeness"]}
    print("goal:", goal)
    print("wrote", write_json(args.out, {"benchmark": "rig_reconstruction", "machine": machine(), "seed": args.seed,
                                         "duration_s": args.duration, "results": results, "goal": goal}))


if __name__ == "__main__":
    main()
