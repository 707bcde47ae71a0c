"""The paper's experiment: the leader flies a sinusoid, the follower takes off 4 m behind with yaw
pi/2, joins at the baseline Dy = 1 m and holds the formation with the same attitude.

Writes into ``--out``: ``metrics.json`` (the paper's attitude figures and more, from true states),
``trajectory.csv``, ``figures/`` (3D trajectories as the paper's Fig. 4, attitude differences,
baseline and overlap over time, a chase view and both onboard images at the end).

    python examples/paper_sinusoid.py [--out runs/paper_sinusoid] [--duration 40] [--seed 0]
                                      [--controller mpc|reference] [--solver sqp|ipopt] [--horizon 20]

Both drones are flown by the formation NMPC (``--controller mpc``, the default): the leader
tracks the path, the follower the leader's shared plan at the baseline. ``--controller reference``
flies both with the geometric tracking controller instead, for comparison.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

import flexrig_env
from flexrig_env.controllers import CascadeMPCPolicy, MPCConfig, MPCPolicy, ReferenceController
from flexrig_env.metrics import FlightRecorder, formation_metrics
from flexrig_env.policies import episode
from flexrig_env.runs import save_png, write_csv, write_json
from flexrig_env.viz import save_flight_figures


def save_snapshot(env, folder: Path) -> None:
    """The chase view and both onboard images (leader left, follower right) as PNG files."""
    save_png(folder / "chase_view.png", env.render())
    images = env.camera_images()
    save_png(folder / "onboard_cameras.png", np.concatenate([images["leader"], images["follower"]], axis=1))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", default="runs/paper_sinusoid", help="output folder")
    parser.add_argument("--duration", type=float, default=None, help="seconds (default: the scenario's 40 s)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--baseline", type=float, default=None, help="Dy in metres (default: the paper's 1 m)")
    parser.add_argument("--controller", choices=["mpc", "cascade", "reference"], default="mpc",
                        help="mpc: one NMPC loop (default); cascade: the paper's outer/inner MPC loops, Np = 4 each")
    parser.add_argument("--solver", choices=["sqp", "ipopt"], default="sqp", help="MPC solver")
    parser.add_argument("--horizon", type=int, default=MPCConfig.horizon, help="MPC horizon Np (stages)")
    parser.add_argument("--dt", type=float, default=MPCConfig.dt, help="MPC stage length (s)")
    parser.add_argument("--min-step", type=float, default=MPCConfig.min_step,
                        help="SQP ends when its step's largest component is below this (0: off)")
    parser.add_argument("--snapshot-time", type=float, default=12.0,
                        help="time (s) of the chase view and onboard images saved in figures/")
    args = parser.parse_args()

    scenario = flexrig_env.builtin_scenario("paper_sinusoid")
    if args.duration is not None:
        scenario = scenario.replace(duration=args.duration)
    if args.baseline is not None:
        scenario = scenario.replace(baseline=args.baseline)
    env = flexrig_env.parallel_env(scenario=scenario, render_mode="rgb_array")
    if args.controller == "mpc":
        config = MPCConfig(horizon=args.horizon, dt=args.dt, solver=args.solver, min_step=args.min_step)
        policies = {a: MPCPolicy(env, a, config) for a in env.possible_agents}
        controller = f"MPC ({args.solver}, Np = {args.horizon}, dt = {args.dt} s)"
    elif args.controller == "cascade":
        policies = {a: CascadeMPCPolicy(env, a) for a in env.possible_agents}
        controller = "cascade MPC (the paper's structure: outer Np = 4 x 0.1 s, inner Np = 4 x 0.025 s)"
    else:
        policies = {a: ReferenceController(env, a) for a in env.possible_agents}
        controller = "reference (geometric SE(3) tracking)"
    solve_times, fallbacks, seen = [], 0, {a: 0 for a in policies}

    out = Path(args.out)
    recorder = FlightRecorder()
    wall = time.perf_counter()
    snapshot = False
    for step in episode(env, policies, args.seed):
        infos = step.infos
        recorder.record(infos, step.rewards)
        if step.index == 0:
            continue
        for agent, pol in policies.items():
            diag = getattr(pol, "last_info", None)
            if diag is not None and diag["solve"] != seen[agent]:  # a new solve happened this step
                seen[agent] = diag["solve"]
                solve_times.append(diag["solve_time"])
                fallbacks += diag["fallback"] is not None
        if not snapshot and infos["leader"]["time"] >= args.snapshot_time - 1e-9:
            save_snapshot(env, out / "figures")
            snapshot = True
    wall = time.perf_counter() - wall

    data = recorder.arrays()
    metrics = formation_metrics(data)
    metrics.update({
        "scenario": scenario.name, "baseline_dy": scenario.baseline, "seed": args.seed,
        "controller": controller,
        "termination_reason": infos["leader"]["termination_reason"],
        "wall_time_s": wall, "real_time_factor": metrics["duration"] / wall,
        "paper": {"roll_mad": 0.02, "pitch_mad": 0.02, "yaw_mad": 0.07},
    })
    if solve_times:
        metrics["mpc"] = {"solves": len(solve_times), "failed_solves": fallbacks,
                          "solve_time_median_ms": 1e3 * float(np.median(solve_times)),
                          "solve_time_p99_ms": 1e3 * float(np.percentile(solve_times, 99))}
    write_json(out / "metrics.json", metrics)
    write_csv(out / "trajectory.csv", {k: v for k, v in data.items()})
    save_flight_figures(out / "figures", data, metrics["time_to_formation"], env.world)
    if not snapshot:
        save_snapshot(env, out / "figures")
    env.close()

    def fmt(v):
        return "n/a" if v is None else f"{v:.4f}"

    print(f"flew {metrics['duration']:.1f} s in {wall:.1f} s ({metrics['real_time_factor']:.1f}x real time)")
    print(f"formation reached at t = {fmt(metrics['time_to_formation'])} s")
    print(f"attitude MAD roll/pitch/yaw (rad): {fmt(metrics['roll_mad'])} {fmt(metrics['pitch_mad'])} "
          f"{fmt(metrics['yaw_mad'])}  (paper: 0.02 0.02 0.07)")
    print(f"baseline RMSE {fmt(metrics['baseline_rmse'])} m, overlap min/mean "
          f"{fmt(metrics['overlap_min'])}/{fmt(metrics['overlap_mean'])}")
    print(f"wrote {out}/")


if __name__ == "__main__":
    main()
