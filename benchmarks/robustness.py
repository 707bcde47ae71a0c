"""How each disturbance and sensor error costs the rig, controller by controller (issue 16, section 4).

    python benchmarks/robustness.py [--seeds 10] [--map-seeds 4] [--workers 2] [--axes wind ...] [--quick]

One axis at a time from the undisturbed flight, every other at zero:

- flight axes, over ``--seeds`` seeds each: mean wind from the side (toward +y) 0 / 1 / 3 / 5 m/s;
  Dryden turbulence 0 / 0.5 / 1 m/s; one follower rotor's efficiency 1 / 0.9 / 0.8;
- sensor axes, with the real SfM map on the rendered images, over ``--map-seeds`` seeds each (an
  SfM flight costs about 40 times a flight without cameras): the VIO odometry's drift 0 / the
  ``[sensors]`` table's (:meth:`Sensors.typical`'s drift and bias) / 3x it; frame drop 0 / 5 / 20%.

Controllers: the offset-free NMPC (``MPCConfig.for_disturbances()``), the reference controller
with its integral action, and the shipped PPO follower (``baselines/checkpoints/ppo_follower.zip``)
beside the offset-free NMPC leader. All fly ``paper_in_formation`` (the paper's 40 s sinusoid,
both drones starting in formation): the PPO follower was trained there and does not take off
(issue 17); the take-off under disturbances is ``benchmarks/disturbance_targets.py``'s. The map
axes are flown by the NMPC only (the map depends on the sensors, not on who flies the formation).

Per flight, from the simulator's true states: crash, formation held (no crash, and the formation
reached: within its tolerance for 1 s), baseline RMSE, the largest mean absolute attitude
difference; on the sensor axes the map's median distance to the true surfaces and precision at
5 cm, as built (world frame: what the rig believes) and after one rigid alignment. Writes
``benchmarks/results/robustness.json`` and ``benchmarks/results/robustness.png`` (``--quick``: 2
seeds of 10 s, one map seed, into ``runs/``; ``--axes``: only those axes).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import _flights
import numpy as np
from flexrig_env.workers import map_tasks
from _common import machine, write_json

ROOT = Path(__file__).resolve().parent.parent
HERE = Path(__file__).resolve().parent  # on the Ray workers' path: _flights, _common
OUT = ROOT / "benchmarks" / "results" / "robustness.json"
CONTROLLERS = ("mpc", "reference", "ppo_follower")
BASE = "paper_in_formation"


def _typical_drift(scale: float) -> dict:
    from flexrig_env.sensors import Sensors

    t = Sensors.typical()
    if scale == 0:
        return {}
    return {"odometry": "vio", "position_random_walk": scale * t.position_random_walk,
            "attitude_random_walk": scale * t.attitude_random_walk, "attitude_bias": scale * t.attitude_bias}


# axis: (unit, levels, level -> scenario tables, map axis)
AXES = {
    "wind": ("m/s", (0.0, 1.0, 3.0, 5.0), lambda v: {"disturbances": {"wind": (0.0, v, 0.0)}}, False),
    "turbulence": ("m/s", (0.0, 0.5, 1.0), lambda v: {"disturbances": {"turbulence": v}}, False),
    "rotor_efficiency": ("thrust fraction", (1.0, 0.9, 0.8),
                         lambda v: {"disturbances": {"rotor_efficiency": {"follower": (1.0, 1.0, 1.0, v)}}}, False),
    "odometry_drift": ("x the table's", (0.0, 1.0, 3.0), lambda v: {"sensors": _typical_drift(v)}, True),
    "frame_drop": ("probability", (0.0, 0.05, 0.2), lambda v: {"sensors": {"frame_drop": v}}, True),
}


def fly(job: tuple) -> dict:
    axis, level, controller, seed, steps = job
    tables = AXES[axis][2](level)
    perception = "sfm" if AXES[axis][3] else None
    return {**_flights.fly(controller, tables, seed, steps, perception=perception, base=BASE),
            "axis": axis, "level": level}


def jobs(seeds: int, map_seeds: int, steps: int, axes: tuple[str, ...] = tuple(AXES)) -> list[tuple]:
    """Every (axis, level, controller, seed, steps) to fly on ``axes``; the undisturbed level (each
    axis' first) is flown once for the flight axes and once for the sensor axes, and shared."""
    out = []
    for axis, (_, levels, _, map_axis) in AXES.items():
        if axis not in axes:
            continue
        shared = _first_axis(map_axis, axes)
        for level in levels if axis == shared else levels[1:]:
            for controller in (("mpc",) if map_axis else CONTROLLERS):
                out += [(axis, level, controller, s, steps) for s in range(map_seeds if map_axis else seeds)]
    return out


def _first_axis(map_axis: bool, axes: tuple[str, ...]) -> str | None:
    """The axis of its kind (flight or sensor) among ``axes`` that flies the undisturbed level."""
    return next((a for a, spec in AXES.items() if spec[3] == map_axis and a in axes), None)


def _with_shared(flights: list[dict], axes: tuple[str, ...] = tuple(AXES)) -> list[dict]:
    """The undisturbed flights listed under every axis of their kind (each axis starts from them)."""
    out = list(flights)
    for axis, (_, levels, _, map_axis) in AXES.items():
        shared = _first_axis(map_axis, axes)
        if axis in axes and axis != shared:
            out += [{**f, "axis": axis, "level": levels[0]} for f in flights
                    if f["axis"] == shared and f["level"] == AXES[shared][1][0]]
    return out


def summarise(flights: list[dict]) -> dict:
    out: dict = {}
    for axis, (unit, levels, _, map_axis) in AXES.items():
        if not any(f["axis"] == axis for f in flights):
            continue
        out[axis] = {"unit": unit, "levels": list(levels), "controllers": {}}
        for controller in CONTROLLERS:
            rows = []
            for level in levels:
                fs = [f for f in flights if f["axis"] == axis and f["level"] == level and f["controller"] == controller]
                if not fs:
                    continue
                held = [f for f in fs if not f["crashed"] and f["time_to_formation"] is not None]
                row = {"level": level, "flights": len(fs), "no_crash": sum(not f["crashed"] for f in fs) / len(fs),
                       "formation_held": len(held) / len(fs),
                       "baseline_rmse_median": float(np.median([f["baseline_rmse"] for f in held])) if held else None,
                       "attitude_mad_max": float(max(max(f["roll_mad"], f["pitch_mad"], f["yaw_mad"]) for f in held))
                       if held else None}
                if map_axis:
                    for frame in ("world_frame", "aligned"):
                        med = [f["map"][frame]["median"] for f in fs if f["map"][frame]["median"] is not None]
                        prec = [f["map"][frame]["precision_5cm"] for f in fs
                                if f["map"][frame]["precision_5cm"] is not None]
                        row[f"map_{frame}_median"] = float(np.median(med)) if med else None
                        row[f"map_{frame}_precision_5cm"] = float(np.median(prec)) if prec else None
                rows.append(row)
            if rows:
                out[axis]["controllers"][controller] = rows
    return out


LABELS = {"mpc": "offset-free NMPC", "reference": "reference + integral", "ppo_follower": "PPO follower (NMPC leader)"}


def figure(summary: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from flexrig_env.runs import save_figure

    axes_names = list(summary)
    fig, grid = plt.subplots(3, len(axes_names), figsize=(3.2 * len(axes_names), 8.0), squeeze=False)
    for j, axis in enumerate(axes_names):
        s = summary[axis]
        for controller, rows in s["controllers"].items():
            x = [r["level"] for r in rows]
            rmse = [np.nan if r["baseline_rmse_median"] is None else 1000 * r["baseline_rmse_median"] for r in rows]
            grid[0, j].plot(x, rmse, "o-", label=LABELS[controller])
            grid[1, j].plot(x, [100 * r["formation_held"] for r in rows], "o-", label=LABELS[controller])
            if "map_aligned_median" in rows[0]:
                for frame, style in (("aligned", "o-"), ("world_frame", "s--")):
                    med = [np.nan if r[f"map_{frame}_median"] is None else 100 * r[f"map_{frame}_median"] for r in rows]
                    grid[2, j].plot(x, med, style, label=f"{frame.replace('_', ' ')}")
                grid[2, j].set_ylim(bottom=0)  # the error's size, not its wiggle
        grid[0, j].set_title(axis.replace("_", " "))
        grid[2, j].set_xlabel(s["unit"])
        grid[0, j].set_yscale("log")
        grid[1, j].set_ylim(-5, 105)
        if s["levels"][0] > s["levels"][-1]:  # a fraction that falls as the fault grows
            for i in range(3):
                grid[i, j].invert_xaxis()
        if not any("map_aligned_median" in rows[0] for rows in s["controllers"].values()):
            grid[2, j].text(0.5, 0.5, "no map on this axis\n(flights without cameras)", ha="center", va="center",
                            transform=grid[2, j].transAxes, fontsize=8, color="0.4")
            grid[2, j].set_xticks([])
            grid[2, j].set_yticks([])
    grid[0, 0].set_ylabel("baseline RMSE (mm, median)")
    grid[1, 0].set_ylabel("formation held (% of flights)")
    grid[2, 0].set_ylabel("map median error (cm)")
    grid[0, 0].legend(fontsize=7)
    for j in range(len(axes_names)):
        if grid[2, j].lines:
            grid[2, j].legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=None, help="seeds per level on the flight axes (10; --quick: 2)")
    ap.add_argument("--map-seeds", type=int, default=None,
                    help="seeds per level on the sensor (SfM) axes (4; --quick: 1)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--address", default=None, help="a running Ray cluster (ray start --head; or auto): the flights "
                    "as Ray tasks there (default: a local Ray of --workers CPUs; --workers 1: none, in turn here)")
    ap.add_argument("--axes", nargs="+", choices=list(AXES), default=list(AXES), help="the axes to fly (default: all)")
    ap.add_argument("--quick", action="store_true",
                    help="flights of 10 s, 2 seeds, one map seed (a smoke test, into runs/)")
    ap.add_argument("--out", type=Path, default=None,
                    help="the JSON (the figure beside it); default: benchmarks/results/robustness.json for the full "
                         "grid with the default seeds, runs/robustness_quick.json or runs/robustness_partial.json "
                         "otherwise")
    args = ap.parse_args()
    seeds = args.seeds if args.seeds is not None else (2 if args.quick else 10)
    map_seeds = args.map_seeds if args.map_seeds is not None else (1 if args.quick else 4)
    steps = 1000 if args.quick else 4000
    if min(seeds, map_seeds, args.workers) < 1:
        raise SystemExit("--seeds, --map-seeds and --workers must be >= 1")
    axes = tuple(a for a in AXES if a in args.axes)
    if args.out is None:
        full = not args.quick and axes == tuple(AXES) and (seeds, map_seeds) == (10, 4)
        args.out = OUT if full else ROOT / "runs" / f"robustness_{'quick' if args.quick else 'partial'}.json"
    todo = jobs(seeds, map_seeds, steps, axes)
    todo.sort(key=lambda j: not AXES[j[0]][3])  # the long SfM flights first, so that the pool ends together
    start = time.perf_counter()
    flights = []
    for k, f in enumerate(map_tasks(fly, todo, args.workers, args.address, paths=[HERE]), 1):
        flights.append(f)
        extra = "" if "map" not in f else f", map aligned median {f['map']['aligned']['median']}"
        print(f"[{k}/{len(todo)}] {f['axis']}={f['level']} {f['controller']} seed {f['seed']}: "
              f"{'crash' if f['crashed'] else 'ok'}, baseline RMSE {f['baseline_rmse']}{extra}", flush=True)
    summary = summarise(_with_shared(flights, axes))
    out = args.out
    result = {"machine": machine(), "scenario": BASE, "axes": list(axes), "seeds": seeds, "map_seeds": map_seeds,
              "duration_s": steps / 100.0, "wall_s": time.perf_counter() - start, "summary": summary,
              "flights": flights}
    write_json(out, result)
    figure(summary, out.with_suffix(".png"))
    print("wrote", out, "and", out.with_suffix(".png"))


if __name__ == "__main__":
    main()
