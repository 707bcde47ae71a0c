"""What a third camera buys, measured (issue 20): the SfM map of the three-drone line rig against pairs.

The paper's path and world flown from formation for the scenario's 40 s by the reference
controllers with ``perception="sfm"`` (the onboard images rendered, the pipeline run): the line
rig of ``paper_three_drones`` (0.6 m and 1.4 m, 2 m end to end), a pipeline per leader-follower
pair merging into one map, against the pairs at 0.6 m (its short pair alone), 1 m (the paper's)
and 2 m (its long pair alone, the best pair of the rig's span), and the rig once more with its
multi-view step off (each pair's cloud merged as it is: what that step buys), and the four-drone
line of ``paper_four_drones`` (0.6, 0.8 and 1.0 m apart, 2.4 m end to end). Per flight: the
map's median error, precision at 5 cm and completeness (of the 25 cm cells the leader and a
follower saw at a keyframe), the median error of the points in the map by the depth they were
merged at (from the leader camera of the keyframe that made them; a provisional keyframe counted
as merged again: 4-6, 6-8, 8-10 m), and of the feature points among them by how many cameras
triangulated them. The paper's world and two more of the same statistics (``--worlds``). Seed 0.

    python benchmarks/rig_reconstruction.py [--duration 40] [--worlds 8 9] [--out FILE.json]

The issue's goal: the rig's median error at 8-10 m at most half the best pair's, at equal or better
completeness.
"""

from __future__ import annotations

import argparse
import dataclasses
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
from flexrig_env.missions import FOUR_DRONE_LINE
from flexrig_env.perception.evaluation import map_report
from flexrig_env.provenance import map_completeness
from flexrig_env.scenario import DronePose, builtin_scenario

DEPTH_BINS = ((4.0, 6.0), (6.0, 8.0), (8.0, 10.0))  # m


def fly(scenario, seed: int, multiview: bool = True) -> dict:
    env = flexrig_env.parallel_env(scenario=scenario, perception="sfm")
    env._sfm.multiview = multiview  # False: the pairs' clouds alone (the ablation)
    policies = {a: ReferenceController(env, a) for a in env.possible_agents}
    obs, infos = env.reset(seed=seed)
    pipelines = env._sfm.pipelines
    leader_at: dict[int, tuple] = {}  # a frame's index -> the leader camera's (position, axis)
    latest: list[dict] = [{} for _ in pipelines]  # per pair: frame -> its cloud as last merged (refits replace)
    handled = [None] * len(pipelines)
    keyframe_poses: list = []
    start = time.perf_counter()

    def account() -> None:
        pose = env.camera_pose("leader")  # at the tick that made the frame (not while the gate held it)
        leader_at.setdefault(pipelines[0].frames - 1, (pose.position, pose.rotation[:, 2]))
        if infos["leader"].get("map", {}).get("keyframes", 0) > len(keyframe_poses):
            keyframe_poses.append(tuple(env.camera_pose(a) for a in env.possible_agents))
        for i, p in enumerate(pipelines):
            if p.last_result is not None and p.last_result is not handled[i]:
                handled[i] = p.last_result
                latest[i].update({rec.frame: rec for rec in p.last_result.merged if rec.merged_points is not None})

    account()
    while env.agents:
        obs, _, _, _, infos = env.step({a: policies[a].act(obs[a], infos[a]) for a in env.agents})
        if env.step_count % env.camera_period == 0:
            account()
    wall = time.perf_counter() - start
    depths, errors, features = [], [], []  # every merged point; the features' (depth, error, views)
    for clouds in latest:
        for frame, rec in clouds.items():
            origin, axis = leader_at[frame]
            depths.append((rec.merged_points - origin) @ axis)
            errors.append(env.world.distance_to_surface(rec.merged_points))
            views = rec.views if rec.views is not None else np.full(len(rec.points), 2)
            features.append(np.c_[(rec.points - origin) @ axis, env.world.distance_to_surface(rec.points), views])
    depth, error = (np.concatenate(x) if x else np.zeros(0) for x in (depths, errors))
    feature = np.vstack(features) if features else np.zeros((0, 3))
    bins, feature_bins = {}, {}
    for lo, hi in DEPTH_BINS:
        name = f"{lo:g}-{hi:g}"
        bins[name] = _median(error[(depth >= lo) & (depth < hi)])
        inside = (feature[:, 0] >= lo) & (feature[:, 0] < hi)
        feature_bins[name] = {"two_views": _median(feature[inside & (feature[:, 2] == 2), 1]),
                              "three_or_more_views": _median(feature[inside & (feature[:, 2] >= 3), 1])}
    report = map_report(env.sfm.map, env.world, env.sfm.keyframes)
    complete = map_completeness(env, keyframe_poses)
    return {"agents": list(env.possible_agents), "multiview": multiview and len(pipelines) > 1, "wall_s": wall,
            "keyframes": env.sfm.keyframes, "crashed": any(i["termination_reason"] for i in infos.values()),
            "points": report["points"], "median": report["median"], "precision_5cm": report["precision_5cm"],
            "completeness": complete["of_stereo_seen_cells"], "cells_stereo_seen": complete["cells_stereo_seen"],
            "merged_points_by_depth": bins, "feature_points_by_depth_and_views": feature_bins}


def four_drones(duration: float):
    """``paper_four_drones`` (0.6, 0.8 and 1.0 m apart, 2.4 m end to end) starting in formation, as
    the other cases do."""
    rig = builtin_scenario("paper_four_drones").replace(duration=duration)
    first = FOUR_DRONE_LINE[0]
    return rig.replace(initial=rig.initial.__class__(follower=DronePose((first[0], first[1], 2.0), 0.0)))


def _median(errors: np.ndarray) -> dict:
    return {"points": int(len(errors)), "median": float(np.median(errors)) if len(errors) else None}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--duration", type=float, default=40.0)
    parser.add_argument("--worlds", type=int, nargs="*", default=[8, 9],
                        help="seeds of the other benchmark worlds flown besides the paper's")
    parser.add_argument("--out", default="benchmarks/results/rig_reconstruction.json")
    args = parser.parse_args()
    worlds = {}
    for world in [None, *args.worlds]:
        flights = [(name, scenario, True) for name, scenario in cases(args.duration).items()]
        flights.insert(1, ("three_drones_pairs_only", flights[0][1], False))  # the multi-view step off
        flights.insert(2, ("four_drones_0.6+0.8+1.0", four_drones(args.duration), True))
        label = "paper" if world is None else str(world)
        worlds[label] = results = {}
        for name, scenario, multiview in flights:
            if world is not None:
                scenario = scenario.replace(world=dataclasses.replace(scenario.world, seed=world))
            results[name] = r = fly(scenario, args.seed, multiview)
            far = r["merged_points_by_depth"]["8-10"]["median"]
            print(f"world {label:5s} {name:24s} {r['points']:6d} voxels, median {100 * r['median']:.2f} cm, "
                  f"precision@5cm {r['precision_5cm']:.2f}, completeness {r['completeness']:.2f}, 8-10 m median "
                  f"{'n/a' if far is None else f'{100 * far:.2f} cm'} ({r['wall_s']:.0f} s)", flush=True)
    goals = {label: goal(results) for label, results in worlds.items()}
    print("goal:", goals)
    print("wrote", write_json(args.out, {"benchmark": "rig_reconstruction", "machine": machine(), "seed": args.seed,
                                         "duration_s": args.duration, "worlds": worlds, "goal": goals,
                                         "goal_met": all(g is not None and g["met"] for g in goals.values())}))


def goal(results: dict) -> dict | None:
    """The issue's goal on one world: the rig's median at 8-10 m against the best pair's there (the
    pair with the lowest), at half or less, with completeness not lower."""
    far = {k: r["merged_points_by_depth"]["8-10"]["median"] for k, r in results.items()}
    pairs = [k for k in results if k.startswith("pair_") and far[k] is not None]
    rig = results["three_drones_0.6+1.4"]
    if not pairs or far["three_drones_0.6+1.4"] is None:
        return None
    best = min(pairs, key=lambda k: far[k])
    ratio = far["three_drones_0.6+1.4"] / far[best]
    not_lower = rig["completeness"] >= results[best]["completeness"]
    return {"best_pair": best, "ratio_8_10m": ratio, "completeness_not_lower": not_lower,
            "met": ratio <= 0.5 and not_lower}


if __name__ == "__main__":
    main()
