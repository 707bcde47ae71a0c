"""Structure-from-motion against ground truth on the paper's experiment, and depth error vs baseline.

Part 1: the paper's experiment (1 m baseline, both drones on the reference controller, which
flies the same formation as the MPC to a millimetre and is faster), the SfM pipeline on both
camera streams at 20 Hz once in formation, recorded once and replayed through seven pipeline
configurations (the default, which fuses the images' relative rotation with odometry's, whose
bias the leader camera's own motion between keyframes measures, and adds each keyframe pair's
block-matched points; features only; the paper's as written, images alone plus ICP; each change
alone; plain ORB without the keypoint grid; the bias measured by the images' two-view rotation
instead). Odometry: the leader's camera pose exact (the map's anchor,
the paper's motion capture), the follower's attitude with a constant 0.5 degree bias and 0.02
degrees of white noise per frame (``--odometry-bias-deg``, ``--odometry-noise-deg``), both
positions exact. Reports map accuracy (distance of every map point to the true surfaces:
median, mean, p90), precision at 5 and 10 cm (every voxel, and the confirmed map: voxels
seen by two or more keyframes; all points, and points within 10 m of the leader camera at some
keyframe), completeness (of the 25 cm surface cells seen by both cameras of some keyframe, and
of those seen by either), relative-pose errors per keyframe pair against the true camera poses
(and the images' own two-view rotation beside the fused one), and timing per frame pair
(between keyframes) and per keyframe. Writes the default map as PLY and a figure. The default,
features only, the bias from the images, the paper's configuration and plain ORB then fly two other worlds of
the same statistics (``--worlds 8 9``): one world's figures can flatter or wrong a choice.

Part 2: the flexible-baseline study the paper argues for: both drones hovering side by side at
baselines 0.25, 0.5, 1, 2 and 4 m facing the cubes; five pairs (hover positions) per baseline; depth
error binned by depth, beside the stereo model sigma_z = z^2 sigma_d / (f b) with sigma_d fitted
to the 1 m baseline. Writes a plot.

Targets (issue "structure from motion"): median point error <= 2 cm, precision at 5 cm >= 0.9
within 10 m, completeness >= 0.5 of the seen cells, median relative rotation error <= 0.2 degrees
and translation direction <= 1 degree, <= 25 ms per frame pair between keyframes and <= 150 ms
per keyframe.

    python benchmarks/reconstruction.py [--duration 40] [--out benchmarks/results/reconstruction.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys

sys.path.insert(0, os.path.dirname(__file__))

import mujoco
import numpy as np
from _common import machine, pin_to_one_core, write_json

import flexrig_env
from flexrig_env.controllers import ReferenceController
from flexrig_env.perception.evaluation import (
    completeness,
    map_accuracy,
    relative_pose_error,
    seen_cells,
    stereo_seen_cells,
    surface_cells,
)
from flexrig_env.perception.bundle import rotation_matrix
from flexrig_env.perception.camera import CameraPose
from flexrig_env.perception.pipeline import SfMPipeline
from flexrig_env.perception.stereo import reconstruct_pair
from flexrig_env.scenario import DronePose, InitialConditions, PathSpec

BASELINES = (0.25, 0.5, 1.0, 2.0, 4.0)
DEPTH_BINS = (2.0, 4.0, 6.0, 8.0, 10.0, 14.0)


def record_flight(duration: float, world_seed: int | None = None) -> tuple:
    """The paper's experiment at 20 Hz once in formation: frames and true camera poses
    (``world_seed``: another world of the same layout statistics: column heights and textures)."""
    scenario = flexrig_env.builtin_scenario("paper_sinusoid").replace(duration=duration)
    if world_seed is not None:
        scenario = scenario.replace(world=dataclasses.replace(scenario.world, seed=world_seed))
    env = flexrig_env.parallel_env(scenario=scenario, perception=None)
    pol = {a: ReferenceController(env, a) for a in env.possible_agents}
    obs, infos = env.reset(seed=0)
    frames = []
    while env.agents:
        obs, _, _, _, infos = env.step({a: pol[a].act(obs[a], infos[a]) for a in env.agents})
        if env._steps % env.camera_period or infos["follower"]["time"] < 4.0:
            continue  # camera ticks only, once the formation is reached (3.3 s)
        im = env.camera_images()
        frames.append((im["leader"], im["follower"], env.camera_pose("leader"), env.camera_pose("follower")))
    return env, frames


def recordings_parser(doc: str, name: str) -> argparse.ArgumentParser:
    """The command line of the benchmarks that replay :func:`record_flight`'s recordings (world
    seeds, duration) into ``benchmarks/results/<name>.json``."""
    parser = argparse.ArgumentParser(description=doc.split("\n")[0])
    parser.add_argument("--duration", type=float, default=40.0)
    parser.add_argument("--worlds", type=int, nargs="+", default=[7, 8, 9], help="world seeds (7: the paper's)")
    parser.add_argument("--out", default=f"benchmarks/results/{name}.json")
    return parser


def recordings(duration: float, worlds: list[int]):
    """``(seed, env, frames)`` of :func:`record_flight` for each world seed in turn, each env closed
    once the next is asked for (one recording in memory at a time)."""
    for seed in worlds:
        env, frames = record_flight(duration, seed)
        yield seed, env, frames
        env.close()


def follower_odometry(frames: list, bias_deg: float, noise_deg: float, seed: int = 0) -> list[CameraPose]:
    """The follower's camera pose as its odometry reports it: the true pose with a constant attitude
    bias of ``bias_deg`` (a random axis) and white attitude noise of ``noise_deg`` per frame. The
    leader's pose, the map's anchor, is the paper's external reference (motion capture): exact."""
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    bias = rotation_matrix(np.radians(bias_deg) * axis / np.linalg.norm(axis))
    out = []
    for _, _, _, pf in frames:
        noise = rotation_matrix(rng.normal(0.0, np.radians(noise_deg) / np.sqrt(3), 3))
        out.append(CameraPose(pf.rotation @ bias @ noise, pf.position))
    return out


def paper_flight(env, frames: list, odometry: list[CameraPose], intrinsics: np.ndarray | None = None,
                 **pipeline_kwargs) -> dict:
    """The recorded ``frames`` through one pipeline (``intrinsics``: the pipeline's K, by default the
    env's), scored against the truth."""
    pipe = SfMPipeline(env.intrinsics if intrinsics is None else intrinsics, env.distortion, **pipeline_kwargs)
    frame_s, key_s, failures, latest = [], [], [], {}
    for (left, right, pl, pf), odo in zip(frames, odometry):
        res = pipe.process(left, right, pl, float(np.linalg.norm(pf.position - pl.position)), right_pose=odo)
        if res.keyframe:
            key_s.append(res.seconds)
            latest.update({rec.frame: rec for rec in res.merged})  # provisional keyframes are merged again
        elif res.reason is None:
            frame_s.append(res.seconds)
        else:
            key_s.append(res.seconds)
            failures.append(res.reason)
    rot_err, dir_err, two_view_err, centres, kf_pairs = [], [], [], [], []
    for k in sorted(latest):
        rec = latest[k]
        _, _, pl, pf = frames[k]
        true_R, true_t = pf.rotation.T @ pl.rotation, pf.rotation.T @ (pl.position - pf.position)
        r, d = relative_pose_error(rec.R, rec.t, true_R, true_t)
        rot_err.append(r)
        dir_err.append(d)
        two_view = rec.two_view_R if rec.two_view_R is not None else rec.R
        two_view_err.append(relative_pose_error(two_view, rec.t, true_R, true_t)[0])
        centres.append(pl.position)
        kf_pairs.append((pl, pf))
    points = pipe.map.points
    confirmed = pipe.map.confirmed(2)
    cells = surface_cells(env.world)
    cam = env.scenario.camera
    view = (env.intrinsics, cam.width, cam.height)
    seen = seen_cells(env.model, env.data, cells, [p for pair in kf_pairs for p in pair], *view)
    # Seen by both cameras of a keyframe: what two-view triangulation can place at all.
    stereo_seen = stereo_seen_cells(env.model, env.data, cells, kf_pairs, *view)
    near = np.zeros(len(points), dtype=bool)
    for c in centres:
        near |= np.linalg.norm(points - c, axis=1) <= 10.0

    def stats(values: list) -> dict:
        return {"median": float(np.median(values)), "max": float(np.max(values))} if values else {}

    return {
        "pipeline": {k: v for k, v in pipeline_kwargs.items()},
        "keyframes": pipe.keyframes, "failed_keyframes": len(failures), "failure_reasons": sorted(set(failures)),
        "keyframes_from_odometry": int(sum(latest[k].from_odometry for k in latest)),
        "map_all": map_accuracy(points, env.world), "map_within_10m": map_accuracy(points[near], env.world),
        "map_confirmed": map_accuracy(points[confirmed], env.world),
        "map_confirmed_within_10m": map_accuracy(points[confirmed & near], env.world),
        "completeness_of_seen_cells": completeness(points, env.world, cells, seen),
        "completeness_of_seen_cells_confirmed": completeness(points[confirmed], env.world, cells, seen),
        "cells_seen": int(seen.sum()),
        "completeness_of_stereo_seen_cells": completeness(points, env.world, cells, stereo_seen),
        "completeness_of_stereo_seen_cells_confirmed": completeness(points[confirmed], env.world, cells, stereo_seen),
        "cells_stereo_seen": int(stereo_seen.sum()),
        "relative_rotation_error_deg": stats(rot_err),
        "two_view_rotation_error_deg": stats(two_view_err),
        "translation_direction_error_deg": stats(dir_err),
        "ms_per_frame_between_keyframes": {"mean": 1e3 * float(np.mean(frame_s)),
                                           "median": 1e3 * float(np.median(frame_s))},
        "ms_per_keyframe": {"mean": 1e3 * float(np.mean(key_s)), "median": 1e3 * float(np.median(key_s))},
        "_map": pipe.map, "_cells": cells, "_stereo_seen": stereo_seen,
    }


STUDY_POSITIONS = (3.0, 3.5, 4.0, 4.5, 5.0)  # m along x: five independent pairs per baseline


def baseline_study() -> dict:
    """Depth error per baseline, pooled over five hover positions (one pair's error is dominated by
    that pair's relative-rotation error, which varies from pair to pair)."""
    out = {}
    for b in BASELINES:
        depth_all, err_all, failures = [], [], []
        for x in STUDY_POSITIONS:
            # Hover facing the cubes: their faces are 4.5 to 8.5 m away, the floor nearer. The
            # scenario flies at 1 m; the follower is then put at b for the images only (a rig
            # shorter than 0.5 m cannot be flown, its rotors touch, but its cameras can be rendered).
            start = InitialConditions(leader=DronePose((x, 0.0, 2.0), 0.0), follower=DronePose((x, -1.0, 2.0), 0.0),
                                      position_noise=0.0, yaw_noise=0.0)
            sc = flexrig_env.builtin_scenario("hover").replace(baseline=1.0, path=PathSpec(speed=0.0, amplitude=0.0),
                                                               initial=start)
            env = flexrig_env.parallel_env(scenario=sc, perception=None)
            env.reset(seed=0)
            env.data.qpos[env.sim.handles["follower"].qpos][:3] = (x, -b, 2.0)
            mujoco.mj_forward(env.model, env.data)
            im = env.camera_images()
            pl = env.camera_pose("leader")
            res = reconstruct_pair(im["leader"], im["follower"], env.intrinsics, env.distortion, b, pl)
            if not res.ok:
                failures.append(f"x = {x:g} m: {res.reason}")
                continue
            depth_all.append((res.points - pl.position) @ pl.rotation[:, 2])
            err_all.append(env.world.distance_to_surface(res.points))
        entry = {"ok": bool(depth_all), "pairs": len(depth_all), "failures": failures}
        if depth_all:
            depth, err = np.concatenate(depth_all), np.concatenate(err_all)
            bins = {}
            for lo, hi in zip(DEPTH_BINS[:-1], DEPTH_BINS[1:]):
                sel = (depth >= lo) & (depth < hi)
                if sel.sum() >= 5:
                    bins[f"{lo:g}-{hi:g}"] = {"depth": float(np.median(depth[sel])),
                                              "median_error": float(np.median(err[sel])), "points": int(sel.sum())}
            entry.update(points=int(len(depth)), bins=bins)
        out[str(b)] = entry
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


CONFIGS = {
    # The default pipeline: the images' rotation fused with odometry's over 40 keyframes, no ICP,
    # ORB keypoints spread over a 16 x 12 grid of the image, block-matched points of each keyframe
    # pair beside the features' (within 8 m).
    "default": {},
    # Features only: the sparse map (the default until block matching was added).
    "sparse": {"dense": None},
    # The paper's Algorithm 1-2 as written: each pair's rotation from its images alone, ICP merge,
    # features only.
    "paper": {"rotation_window": 0, "icp": True, "dense": None},
    # Each ingredient alone.
    "images_only_no_icp": {"rotation_window": 0},
    "fused_with_icp": {"icp": True},
    "plain_orb": {"feature_grid": None},  # ORB's strongest 2,000 corners, wherever they crowd
    "bias_from_images": {"bias_from_motion": False},  # the bias measured by the images' two-view rotation
}

WORLD_CONFIGS = ("default", "sparse", "bias_from_images", "paper", "plain_orb")  # flown on the other worlds too


def summary(flight: dict) -> dict:
    """The headline figures of one flight (for the other worlds)."""
    return {"confirmed_median_m": flight["map_confirmed"]["median"],
            "confirmed_precision_5cm": flight["map_confirmed_within_10m"]["precision_5cm"],
            "all_median_m": flight["map_all"]["median"],
            "all_precision_5cm": flight["map_within_10m"]["precision_5cm"],
            "completeness_stereo_seen": flight["completeness_of_stereo_seen_cells"],
            "confirmed_completeness_stereo_seen": flight["completeness_of_stereo_seen_cells_confirmed"],
            "completeness_seen": flight["completeness_of_seen_cells"],
            "rotation_error_deg": flight["relative_rotation_error_deg"].get("median"),
            "translation_direction_error_deg": flight["translation_direction_error_deg"].get("median"),
            "keyframes": flight["keyframes"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--duration", type=float, default=40.0)
    parser.add_argument("--odometry-bias-deg", type=float, default=0.5,
                        help="constant attitude bias of the follower's odometry (degrees)")
    parser.add_argument("--odometry-noise-deg", type=float, default=0.02,
                        help="white attitude noise of the follower's odometry per frame (degrees)")
    parser.add_argument("--worlds", type=int, nargs="*", default=[8, 9],
                        help="seeds of other worlds on which the default and plain ORB also fly")
    parser.add_argument("--out", default="benchmarks/results/reconstruction.json")
    args = parser.parse_args()
    core = pin_to_one_core()
    env, frames = record_flight(args.duration)
    odometry = follower_odometry(frames, args.odometry_bias_deg, args.odometry_noise_deg)
    flights = {}
    for name, kwargs in CONFIGS.items():
        flights[name] = paper_flight(env, frames, odometry, **kwargs)
        f = flights[name]
        print(f"{name:20s} map median {f['map_all']['median']:.4f} m (confirmed {f['map_confirmed']['median']:.4f}), "
              f"rotation {f['relative_rotation_error_deg']['median']:.3f} deg, "
              f"{f['ms_per_keyframe']['mean']:.0f} ms/keyframe", flush=True)
    results = os.path.dirname(args.out)
    best = flights["default"]["_map"]
    for f in flights.values():  # the map and its cells stay out of the JSON
        for key in [k for k in f if k.startswith("_")]:
            del f[key]
    best.write_ply(os.path.join(results, "reconstruction_map.ply"))
    from flexrig_env.viz import save_reconstruction_figure

    save_reconstruction_figure(os.path.join(results, "reconstruction.png"), best.points[best.confirmed(2)], env.world)
    worlds = {str(env.scenario.world.seed): {k: summary(flights[k]) for k in WORLD_CONFIGS}}
    for seed in args.worlds:
        w_env, w_frames = record_flight(args.duration, seed)
        w_odometry = follower_odometry(w_frames, args.odometry_bias_deg, args.odometry_noise_deg)
        worlds[str(seed)] = {k: summary(paper_flight(w_env, w_frames, w_odometry, **CONFIGS[k])) for k in WORLD_CONFIGS}
        print(f"world {seed}: " + ", ".join(f"{k} confirmed median {v['confirmed_median_m']:.4f} m"
                                            for k, v in worlds[str(seed)].items()), flush=True)
    study = baseline_study()
    fx = float(env.intrinsics[0, 0])
    sigma_d = plot(study, fx, os.path.join(results, "depth_error_vs_baseline.png"))
    flight = flights["default"]
    m = flight["map_confirmed_within_10m"]
    targets = {
        "median_point_error_m (confirmed map)": {"target": 0.02, "measured": flight["map_confirmed"]["median"]},
        "precision_5cm_within_10m (confirmed map)": {"target": 0.9, "measured": m["precision_5cm"]},
        "median_point_error_m (every voxel)": {"target": 0.02, "measured": flight["map_all"]["median"]},
        "precision_5cm_within_10m (every voxel)": {"target": 0.9,
                                                   "measured": flight["map_within_10m"]["precision_5cm"]},
        "median_rotation_error_deg": {"target": 0.2, "measured": flight["relative_rotation_error_deg"]["median"]},
        "median_translation_direction_error_deg": {"target": 1.0,
                                                   "measured": flight["translation_direction_error_deg"]["median"]},
        "ms_per_frame_between_keyframes": {"target": 25.0,
                                           "measured": flight["ms_per_frame_between_keyframes"]["mean"]},
        "ms_per_keyframe": {"target": 150.0, "measured": flight["ms_per_keyframe"]["mean"]},
        "completeness_of_seen_cells (every voxel)": {"target": 0.5, "measured": flight["completeness_of_seen_cells"]},
        "completeness_of_stereo_seen_cells (every voxel)": {"target": 0.5,
                                                            "measured": flight["completeness_of_stereo_seen_cells"]},
        "completeness_of_stereo_seen_cells (confirmed map)": {
            "target": 0.5, "measured": flight["completeness_of_stereo_seen_cells_confirmed"]},
    }
    for name, t in targets.items():
        higher_is_better = name.startswith(("precision", "completeness"))
        t["met"] = bool(t["measured"] is not None and (t["measured"] >= t["target"] if higher_is_better
                                                       else t["measured"] <= t["target"]))
        print(f"{name:48s} {t['measured']!s:>24s}  target {t['target']}  {'met' if t['met'] else 'NOT met'}")
    payload = {"benchmark": "reconstruction", "machine": machine(), "pinned_core": core,
               "odometry": {"follower_attitude_bias_deg": args.odometry_bias_deg,
                            "follower_attitude_noise_deg": args.odometry_noise_deg,
                            "leader": "exact (the map's anchor: the paper's external reference)"},
               "flight": flight, "configurations": flights, "worlds": worlds, "baseline_study": study,
               "sigma_d_px_fitted_at_1m": sigma_d, "targets": targets}
    print("wrote", write_json(args.out, payload))


if __name__ == "__main__":
    main()
