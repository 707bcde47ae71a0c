"""Structure-from-motion against ground truth on the paper's experiment, and depth error vs baseline.

Part 1: the paper's experiment (1 m baseline, both drones on the reference controller, which
flies the same formation as the MPC to a millimetre and is faster), the SfM pipeline on both
camera streams at 20 Hz once in formation. Reports map accuracy (distance of every map point to
the true surfaces: median, mean, p90), precision at 5 and 10 cm (all points, and points within
10 m of the leader camera at some keyframe), relative-pose errors per keyframe pair against the
true camera poses, and timing per frame pair (between keyframes) and per keyframe.

Part 2: the flexible-baseline study the paper argues for: both drones hovering side by side at
baselines 0.25, 0.5, 1, 2 and 4 m facing the cubes; one pair reconstructed per baseline; depth
error binned by depth, beside the stereo model sigma_z = z^2 sigma_d / (f b) with sigma_d fitted
to the 1 m baseline. Writes a plot.

Targets (issue "structure from motion"): median point error <= 2 cm, precision at 5 cm >= 0.9
within 10 m, median relative rotation error <= 0.2 degrees and translation direction <= 1 degree,
<= 25 ms per frame pair between keyframes and <= 150 ms per keyframe.

    python benchmarks/reconstruction.py [--duration 40] [--out benchmarks/results/reconstruction.json]
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(__file__))

import numpy as np
from _common import machine, pin_to_one_core, write_json

import flexrig_env
from flexrig_env.controllers import ReferenceController
from flexrig_env.perception.evaluation import completeness, map_accuracy, relative_pose_error, seen_cells, surface_cells
from flexrig_env.perception.pipeline import SfMPipeline
from flexrig_env.perception.stereo import reconstruct_pair
from flexrig_env.scenario import DronePose, InitialConditions, PathSpec

BASELINES = (0.25, 0.5, 1.0, 2.0, 4.0)
DEPTH_BINS = (2.0, 4.0, 6.0, 8.0, 10.0, 14.0)


def paper_flight(duration: float) -> dict:
    scenario = flexrig_env.builtin_scenario("paper_sinusoid").replace(duration=duration)
    env = flexrig_env.parallel_env(scenario=scenario, perception=None)
    pol = {a: ReferenceController(env, a) for a in env.possible_agents}
    pipe = SfMPipeline(env.intrinsics, env.distortion)
    obs, infos = env.reset(seed=0)
    frame_s, key_s, rot_err, dir_err, centres, failures, kf_poses = [], [], [], [], [], [], []
    while env.agents:
        obs, _, _, _, infos = env.step({a: pol[a].act(obs[a], infos[a]) for a in env.agents})
        if env._steps % env.camera_period or infos["follower"]["time"] < 4.0:
            continue  # camera ticks only, once the formation is reached (3.3 s)
        im = env.camera_images()
        pl, pf = env.camera_pose("leader"), env.camera_pose("follower")
        res = pipe.process(im["leader"], im["follower"], pl, float(np.linalg.norm(pf.position - pl.position)),
                           right_pose=pf)
        if res.keyframe:
            key_s.append(res.seconds)
            r, d = relative_pose_error(res.reconstruction.R, res.reconstruction.t, pf.rotation.T @ pl.rotation,
                                       pf.rotation.T @ (pl.position - pf.position))
            rot_err.append(r)
            dir_err.append(d)
            centres.append(pl.position)
            kf_poses += [pl, pf]
        elif res.reason is None:
            frame_s.append(res.seconds)
        else:
            key_s.append(res.seconds)
            failures.append(res.reason)
    points = pipe.map.points
    cells = surface_cells(env.world)
    cam = env.scenario.camera
    seen = seen_cells(env.model, env.data, cells, kf_poses, env.intrinsics, cam.width, cam.height)
    near = np.zeros(len(points), dtype=bool)
    for c in centres:
        near |= np.linalg.norm(points - c, axis=1) <= 10.0
    return {
        "keyframes": pipe.keyframes, "failed_keyframes": len(failures), "failure_reasons": sorted(set(failures)),
        "map_all": map_accuracy(points, env.world), "map_within_10m": map_accuracy(points[near], env.world),
        "completeness_of_seen_cells": completeness(points, env.world, cells, seen), "cells_seen": int(seen.sum()),
        "relative_rotation_error_deg": {"median": float(np.median(rot_err)), "max": float(np.max(rot_err))},
        "translation_direction_error_deg": {"median": float(np.median(dir_err)), "max": float(np.max(dir_err))},
        "ms_per_frame_between_keyframes": {"mean": 1e3 * float(np.mean(frame_s)),
                                           "median": 1e3 * float(np.median(frame_s))},
        "ms_per_keyframe": {"mean": 1e3 * float(np.mean(key_s)), "median": 1e3 * float(np.median(key_s))},
    }


def baseline_study() -> dict:
    out = {}
    for b in BASELINES:
        # Hover 4 m ahead of the paper's start: the cube faces are 5.5 to 7.5 m away, the floor nearer.
        start = InitialConditions(leader=DronePose((4.0, 0.0, 2.0), 0.0), follower=DronePose((4.0, -b, 2.0), 0.0),
                                  position_noise=0.0, yaw_noise=0.0)
        sc = flexrig_env.builtin_scenario("hover").replace(baseline=b, path=PathSpec(speed=0.0, amplitude=0.0),
                                                           initial=start)
        env = flexrig_env.parallel_env(scenario=sc, perception=None)
        env.reset(seed=0)
        im = env.camera_images()
        pl = env.camera_pose("leader")
        res = reconstruct_pair(im["leader"], im["follower"], env.intrinsics, env.distortion, b, pl)
        if not res.ok:
            out[str(b)] = {"ok": False, "reason": res.reason}
            continue
        depth = (res.points - pl.position) @ pl.rotation[:, 2]
        err = env.world.distance_to_surface(res.points)
        bins = {}
        for lo, hi in zip(DEPTH_BINS[:-1], DEPTH_BINS[1:]):
            sel = (depth >= lo) & (depth < hi)
            if sel.sum() >= 5:
                bins[f"{lo:g}-{hi:g}"] = {"depth": float(np.median(depth[sel])),
                                          "median_error": float(np.median(err[sel])), "points": int(sel.sum())}
        out[str(b)] = {"ok": True, "points": len(res.points), "bins": bins}
    return out


def plot(study: dict, f: float, path: str) -> float | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from flexrig_env.runs import save_figure

    ref = study.get("1.0", {})
    pairs = [(v["depth"], v["median_error"]) for v in ref.get("bins", {}).values()]
    if not pairs:
        return None
    z, e = np.array(pairs).T
    sigma_d = float(np.median(e * f * 1.0 / z**2))  # fit sigma_d (px) at b = 1 m
    fig, ax = plt.subplots(figsize=(7, 4.5))
    zz = np.linspace(1.5, 14, 100)
    for k, b in enumerate(BASELINES):
        colour = f"C{k}"
        entry = study.get(str(b), {})
        if entry.get("ok"):
            pts = np.array([(v["depth"], v["median_error"]) for v in entry["bins"].values()])
            if len(pts):
                ax.plot(pts[:, 0], 100 * pts[:, 1], "o", color=colour, label=f"b = {b:g} m (measured)")
        ax.plot(zz, 100 * zz**2 * sigma_d / (f * b), "-", color=colour, lw=1, alpha=0.7)
    ax.set_xlabel("depth z (m)")
    ax.set_ylabel("median point error (cm)")
    ax.set_yscale("log")
    ax.set_title(f"Depth error vs baseline; lines: z² σd / (f b), σd = {sigma_d:.2f} px fitted at 1 m")
    ax.legend(fontsize=8)
    save_figure(fig, path)
    plt.close(fig)
    return sigma_d


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--duration", type=float, default=40.0)
    parser.add_argument("--out", default="benchmarks/results/reconstruction.json")
    args = parser.parse_args()
    core = pin_to_one_core()
    flight = paper_flight(args.duration)
    study = baseline_study()
    f = float(flexrig_env.parallel_env().intrinsics[0, 0])
    sigma_d = plot(study, f, os.path.join(os.path.dirname(args.out), "depth_error_vs_baseline.png"))
    m = flight["map_within_10m"]
    targets = {
        "median_point_error_m": {"target": 0.02, "measured": flight["map_all"]["median"]},
        "precision_5cm_within_10m": {"target": 0.9, "measured": m["precision_5cm"]},
        "median_rotation_error_deg": {"target": 0.2, "measured": flight["relative_rotation_error_deg"]["median"]},
        "median_translation_direction_error_deg": {"target": 1.0,
                                                   "measured": flight["translation_direction_error_deg"]["median"]},
        "ms_per_frame_between_keyframes": {"target": 25.0,
                                           "measured": flight["ms_per_frame_between_keyframes"]["mean"]},
        "ms_per_keyframe": {"target": 150.0, "measured": flight["ms_per_keyframe"]["mean"]},
        "completeness_of_seen_cells": {"target": 0.5, "measured": flight["completeness_of_seen_cells"]},
    }
    for name, t in targets.items():
        higher_is_better = name.startswith(("precision", "completeness"))
        t["met"] = bool(t["measured"] is not None and (t["measured"] >= t["target"] if higher_is_better
                                                       else t["measured"] <= t["target"]))
        print(f"{name:42s} {t['measured']!s:>24s}  target {t['target']}  {'met' if t['met'] else 'NOT met'}")
    payload = {"benchmark": "reconstruction", "machine": machine(), "pinned_core": core, "flight": flight,
               "baseline_study": study, "sigma_d_px_fitted_at_1m": sigma_d, "targets": targets}
    print("wrote", write_json(args.out, payload))


if __name__ == "__main__":
    main()
