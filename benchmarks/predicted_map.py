"""The predicted map against the real SfM pipeline, per flight: completeness and median error.

Each configuration (baselines 0.6-4 m: 0.6 is the shortest the rotors allow; altitudes 1.5-3.5 m;
sinusoid, circle, lawnmower, waypoint and hover paths; world seeds 7, 8, 9 for validation, the
paper's flight among them, and 11, 12, 13 for the fit) flies the reference controllers with
``perception="sfm"`` for a short formation flight. After every camera tick the prediction
(:class:`~flexrig_env.envs.predicted_task.PredictedTask`) runs on ``env.sim`` with the SfM's gate.
Measured: ``flexrig fly``'s figures, the map's median distance to the true surfaces and its
completeness over the cells seen by both cameras of some keyframe
(:func:`~flexrig_env.provenance.map_completeness`). Each flight's record (the gated camera poses,
the keyframes, a sample of each keyframe's block-matched points and the cells the map holds) is
kept, so that the fit (``benchmarks/fit_predicted_map.py``) and this report replay the prediction
from it; replaying equals the live prediction with the same parameters.

    python benchmarks/predicted_map.py record [--cache /tmp/flexrig_predicted_map]   # flies (~35 min)
    python benchmarks/fit_predicted_map.py [--cache ...]                             # fits on 11-13
    python benchmarks/predicted_map.py report [--cache ...]                           # JSON and plot
    python benchmarks/predicted_map.py speed                                          # us per camera tick

Targets (issue 18): Pearson r >= 0.9 for completeness over the validation flights, and the
predicted completeness within 0.1 of the measured on at least 80% of them. ``speed`` times the
prediction's camera ticks on a flying env beside its ``perception=None`` steps (the records'
``tick_us`` were taken beside the rendering and are not the figure to quote).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(__file__))
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
from _common import machine, write_json

import flexrig_env
from flexrig_env.controllers import ReferenceController
from flexrig_env.envs.predicted_task import PredictedTask, formation_gate
from flexrig_env.perception.camera import CameraPose
from flexrig_env.perception.evaluation import map_accuracy
from flexrig_env.perception.predicted import PredictedMap
from flexrig_env.scenario import DronePose, InitialConditions, PathSpec

FIT_WORLDS, VALIDATION_WORLDS = (11, 12, 13), (7, 8, 9)
DURATION = 10.0  # s: the drones start in formation; the gate opens after about 2 s
POINTS_PER_KEYFRAME = 1500  # block-matched points kept per keyframe for the per-point fit
# (baseline m, altitude m, start x m, path)
CONFIGS = (
    (1.0, 2.0, 0.0, {"kind": "sinusoid"}),  # the paper's path
    (0.6, 2.0, 3.0, {"kind": "sinusoid", "speed": 0.3}),
    (2.0, 2.0, 3.0, {"kind": "circle", "radius": 1.5, "speed": 0.4}),
    (4.0, 2.5, 4.0, {"kind": "sinusoid", "speed": 0.0, "amplitude": 0.0}),  # hover
    (3.0, 3.0, 2.0, {"kind": "lawnmower", "lanes": 2, "lane_length": 3.0, "lane_spacing": 1.0, "speed": 0.4}),
    (1.5, 1.5, 1.0, {"kind": "waypoints", "waypoints": ((3.0, 0.0, 0.0), (3.0, 1.0, 0.5)), "speed": 0.4}),
    (0.8, 3.5, 3.0, {"kind": "sinusoid", "axis": "vertical", "amplitude": 0.5, "speed": 0.3}),
    (2.5, 2.0, 0.0, {"kind": "sinusoid", "speed": 0.5}),
    (1.2, 2.5, 4.0, {"kind": "circle", "radius": 2.0, "speed": 0.3}),
    (3.5, 1.8, 2.0, {"kind": "sinusoid", "speed": 0.25}),
)
FIT_CONFIGS = {11: (1, 2, 4), 12: (3, 5, 7), 13: (0, 6, 9)}


def flights() -> list[dict]:
    """Every flight: name, world seed, role, scenario (the paper's own flight, join included, first)."""
    out = [{"name": "paper_w7", "seed": 7, "role": "validation",
            "scenario": flexrig_env.builtin_scenario("paper_sinusoid").replace(duration=24.0)}]
    for seed in FIT_WORLDS + VALIDATION_WORLDS:
        chosen = FIT_CONFIGS[seed] if seed in FIT_CONFIGS else range(len(CONFIGS))
        for k in chosen:
            b, alt, x0, path = CONFIGS[k]
            base = flexrig_env.builtin_scenario("paper_in_formation")
            sc = base.replace(name=f"predicted_c{k}_w{seed}", duration=DURATION, baseline=b,
                              world=dataclasses.replace(base.world, seed=seed), path=PathSpec(**path),
                              initial=InitialConditions(leader=DronePose((x0, 0.0, alt)),
                                                        follower=DronePose((x0, -b, alt))))
            out.append({"name": f"c{k}_w{seed}", "seed": seed, "role": "fit" if seed in FIT_WORLDS else "validation",
                        "scenario": sc, "config": {"baseline": b, "altitude": alt, "start_x": x0, "path": path}})
    return out


def _pose_row(pose: CameraPose) -> np.ndarray:
    return np.concatenate([pose.rotation.ravel(), pose.position])


def _pose(row: np.ndarray) -> CameraPose:
    return CameraPose(row[:9].reshape(3, 3), row[9:12])


def held_cells(points: np.ndarray, world, centres: np.ndarray, size: float = 0.25, tau: float = 0.05) -> np.ndarray:
    """Cells holding a point within ``tau`` of the surface (evaluation.completeness's rule)."""
    from scipy.spatial import cKDTree

    held = np.zeros(len(centres), dtype=bool)
    near = points[world.distance_to_surface(points) <= tau] if len(points) else points
    if len(near):
        dist, idx = cKDTree(centres).query(near)
        held[idx[dist <= size / 2 * np.sqrt(2) + tau]] = True
    return held


def point_samples(env, points: np.ndarray, left: CameraPose, right: CameraPose, rng) -> np.ndarray:
    """Per block-matched point: (range_left, range_right, parallax, cos_incidence, distance to the
    surface, range error along the left ray), the geometry taken at the true surface point along the
    point's left ray."""
    import mujoco

    from flexrig_env.perception.predicted import cell_normals

    if len(points) > POINTS_PER_KEYFRAME:
        points = points[rng.choice(len(points), POINTS_PER_KEYFRAME, replace=False)]
    delta = points - left.position
    dirs = np.ascontiguousarray(delta / np.linalg.norm(delta, axis=1, keepdims=True))
    group = np.zeros(mujoco.mjNGROUP, dtype=np.uint8)
    group[0] = 1
    gid, dist = np.zeros(len(dirs), np.int32), np.zeros(len(dirs))
    mujoco.mj_multiRay(env.model, env.data, left.position, dirs.ravel(), group, 1, -1, gid, dist, None, len(dirs),
                       mujoco.mjMAXVAL)
    ok = gid >= 0
    surface = left.position + dirs[ok] * dist[ok, None]
    normals = cell_normals(env.world, surface)
    dr = surface - right.position
    r_r = np.linalg.norm(dr, axis=1)
    parallax = np.arccos(np.clip((dirs[ok] * dr).sum(axis=1) / r_r, -1, 1))
    cos_l = np.abs((dirs[ok] * normals).sum(axis=1))
    along = np.linalg.norm(delta[ok], axis=1) - dist[ok]
    return np.column_stack([dist[ok], r_r, parallax, cos_l, env.world.distance_to_surface(points[ok]), along])


def fly(flight: dict, cache: str) -> dict:
    """Fly one configuration with the real pipeline and the live prediction; write its record."""
    from flexrig_env.provenance import map_completeness

    start = time.perf_counter()
    env = flexrig_env.parallel_env(scenario=flight["scenario"], perception="sfm")
    task = PredictedTask(env.sim)
    policies = {a: ReferenceController(env, a) for a in env.possible_agents}
    obs, infos = env.reset(seed=0)
    task.reset()
    rng = np.random.default_rng(0)
    gated, keyframes, samples, steps, failed, tick_s = [], [], [], 0, 0, []
    last_dense = None
    while env.agents:
        obs, _, _, _, infos = env.step({a: policies[a].act(obs[a], infos[a]) for a in env.agents})
        steps += 1
        if steps % env.camera_period:
            continue
        gate = formation_gate(env.sim, env.formation.offset(env.sim.time))
        t0 = time.perf_counter()
        task.camera_tick(env.sim, gate)
        tick_s.append(time.perf_counter() - t0)
        left, right = env.camera_pose("leader"), env.camera_pose("follower")
        if gate:
            gated.append(np.concatenate([_pose_row(left), _pose_row(right)]))
        m = infos["leader"]["map"]
        if m["keyframes"] > len(keyframes):
            keyframes.append(np.concatenate([_pose_row(left), _pose_row(right)]))
            dense = env.sfm._last_dense  # this keyframe's block-matched cloud, for the per-point fit
            if dense is not None and dense is not last_dense and len(dense):
                s = point_samples(env, dense.points, left, right, rng)
                samples.append(np.column_stack([s, np.full(len(s), len(keyframes) - 1)]))
            last_dense = dense
        elif gate and m.get("last_reason") not in (None, "waiting for formation"):
            failed += 1
    points = env.sfm.map.points
    pairs = [(_pose(k[:12]), _pose(k[12:])) for k in keyframes]
    measured = {"completeness": map_completeness(env, pairs)["of_stereo_seen_cells"] if pairs else None,
                "median_error": map_accuracy(points, env.world)["median"], "keyframes": env.sfm.keyframes,
                "failed_keyframes": failed, "points": len(points)}
    held = held_cells(points, env.world, task.map.cells)
    record = {"name": flight["name"], "seed": flight["seed"], "role": flight["role"],
              "config": flight.get("config", {"paper": True}), "measured": measured, "live": task.summary(),
              "tick_us": {"median": 1e6 * float(np.median(tick_s)), "mean": 1e6 * float(np.mean(tick_s))},
              "wall_s": time.perf_counter() - start}
    np.savez_compressed(os.path.join(cache, flight["name"] + ".npz"), gated=np.array(gated).reshape(-1, 24),
                        keyframes=np.array(keyframes).reshape(-1, 24), held=held,
                        samples=np.vstack(samples) if samples else np.zeros((0, 7)))
    with open(os.path.join(cache, flight["name"] + ".json"), "w") as f:
        json.dump(record, f)
    env.close()
    return record


def load(cache: str, name: str) -> tuple[dict, dict]:
    with open(os.path.join(cache, name + ".json")) as f:
        record = json.load(f)
    return record, dict(np.load(os.path.join(cache, name + ".npz")))


_ENVS: dict[int, object] = {}


def world_env(seed: int):
    """An env of world ``seed`` (no perception), reset: its model and data to cast rays in."""
    if seed not in _ENVS:
        base = flexrig_env.builtin_scenario("paper_in_formation")
        env = flexrig_env.parallel_env(scenario=base.replace(world=dataclasses.replace(base.world, seed=seed)),
                                       perception=None)
        env.reset(seed=0)
        _ENVS[seed] = env
    return _ENVS[seed]


def replay(seed: int, gated: np.ndarray, params=None) -> PredictedMap:
    """The prediction of a recorded flight: every gated camera tick's poses through the model."""
    env = world_env(seed)
    kwargs = {} if params is None else {"params": params}
    pm = PredictedMap(env.model, env.sim.camera_model, env.world, **kwargs)
    for row in gated:
        pm.tick(env.data, _pose(row[:12]), _pose(row[12:]))
    return pm


def pearson(a: np.ndarray, b: np.ndarray) -> float | None:
    return float(np.corrcoef(a, b)[0, 1]) if len(a) > 2 and np.std(a) > 0 and np.std(b) > 0 else None


def report(cache: str, out: str, figure: str) -> dict:
    rows = []
    for flight in flights():
        if not os.path.exists(os.path.join(cache, flight["name"] + ".json")):
            print("missing", flight["name"])
            continue
        record, arrays = load(cache, flight["name"])
        pm = replay(flight["seed"], arrays["gated"])
        rows.append({"name": flight["name"], "seed": flight["seed"], "role": flight["role"], "config": record["config"],
                     "measured": record["measured"],
                     "predicted": {"completeness": pm.completeness(), "median_error": pm.median_error(),
                                   "keyframes": pm.keyframes, "failed_keyframes": pm.failed_keyframes,
                                   "cells_stereo_seen": int(pm.seen.sum()), "cells_covered": int(pm.covered.sum())},
                     "tick_us": record["tick_us"]})
        r = rows[-1]
        print(f"{r['name']:10s} {r['role']:10s} completeness measured {r['measured']['completeness']!s:.6} "
              f"predicted {r['predicted']['completeness']!s:.6}  median error measured "
              f"{r['measured']['median_error']!s:.6} predicted {r['predicted']['median_error']!s:.6}", flush=True)
    summary = {}
    for role in ("fit", "validation"):
        sel = [r for r in rows if r["role"] == role and r["measured"]["completeness"] is not None
               and r["predicted"]["completeness"] is not None]
        mc = np.array([r["measured"]["completeness"] for r in sel])
        pc = np.array([r["predicted"]["completeness"] for r in sel])
        me = np.array([r["measured"]["median_error"] or np.nan for r in sel], dtype=float)
        pe = np.array([r["predicted"]["median_error"] or np.nan for r in sel], dtype=float)
        ok = np.isfinite(me) & np.isfinite(pe)
        summary[role] = {"flights": len(sel), "completeness_pearson_r": pearson(pc, mc),
                         "fraction_within_0.1": float(np.mean(np.abs(pc - mc) <= 0.1)) if len(sel) else None,
                         "completeness_mean_abs_diff": float(np.mean(np.abs(pc - mc))) if len(sel) else None,
                         "median_error_pearson_r": pearson(pe[ok], me[ok]),
                         "median_error_mean_abs_diff_m": float(np.mean(np.abs(pe[ok] - me[ok]))) if ok.any() else None}
    v = summary["validation"]
    targets = {"completeness_pearson_r": {"target": 0.9, "measured": v["completeness_pearson_r"]},
               "fraction_within_0.1": {"target": 0.8, "measured": v["fraction_within_0.1"]}}
    for t in targets.values():
        t["met"] = bool(t["measured"] is not None and t["measured"] >= t["target"])
    for name, t in targets.items():
        print(f"{name:28s} {t['measured']}  target {t['target']}  {'met' if t['met'] else 'NOT met'}")
    plot(rows, figure)
    payload = {"benchmark": "predicted_map", "machine": machine(), "fit_worlds": FIT_WORLDS,
               "validation_worlds": VALIDATION_WORLDS, "summary": summary, "targets": targets,
               "speed": speed(), "flights": rows}
    print("wrote", write_json(out, payload))
    return payload


def plot(rows: list[dict], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from flexrig_env.runs import save_figure

    fig, axes = plt.subplots(1, 2, figsize=(10, 4.5))
    for role, marker in (("fit", "s"), ("validation", "o")):
        sel = [r for r in rows if r["role"] == role and r["measured"]["completeness"] is not None
               and r["predicted"]["completeness"] is not None]
        axes[0].plot([r["measured"]["completeness"] for r in sel], [r["predicted"]["completeness"] for r in sel],
                     marker, label=f"{role} ({len(sel)} flights)", alpha=0.8)
        err = [(r["measured"]["median_error"], r["predicted"]["median_error"]) for r in sel
               if r["measured"]["median_error"] and r["predicted"]["median_error"]]
        if err:
            e = 100 * np.array(err)
            axes[1].plot(e[:, 0], e[:, 1], marker, label=role, alpha=0.8)
    axes[0].plot([0, 1], [0, 1], "k-", lw=0.8)
    axes[0].fill_between([0, 1], [-0.1, 0.9], [0.1, 1.1], color="0.9", label="within 0.1")
    axes[0].set(xlim=(0, 1), ylim=(0, 1), xlabel="measured completeness (stereo-seen cells)",
                ylabel="predicted completeness")
    hi = max([1.0] + [max(line.get_xdata().max(), line.get_ydata().max()) for line in axes[1].lines])
    axes[1].plot([0, hi], [0, hi], "k-", lw=0.8)
    axes[1].set(xlabel="measured median error (cm)", ylabel="predicted median error (cm)")
    for ax in axes:
        ax.legend(fontsize=8)
    fig.suptitle("perception='predicted' against the SfM pipeline, per flight")
    save_figure(fig, path)
    plt.close(fig)


def speed(seconds: float = 20.0) -> dict:
    """Microseconds per camera tick of the prediction on a flying env (the paper's path, in
    formation, the reference controllers), beside the same env's ``perception=None`` step."""
    sc = flexrig_env.builtin_scenario("paper_in_formation").replace(duration=seconds)
    env = flexrig_env.parallel_env(scenario=sc, perception=None)
    task = PredictedTask(env.sim)
    policies = {a: ReferenceController(env, a) for a in env.possible_agents}
    obs, infos = env.reset(seed=0)
    step_s, tick_s, keyframe_s, steps = 0.0, [], [], 0
    while env.agents:
        actions = {a: policies[a].act(obs[a], infos[a]) for a in env.agents}
        t0 = time.perf_counter()
        obs, _, _, _, infos = env.step(actions)
        step_s += time.perf_counter() - t0
        steps += 1
        if steps % env.camera_period == 0:
            gate = formation_gate(env.sim, env.formation.offset(env.sim.time))
            t0 = time.perf_counter()
            task.camera_tick(env.sim, gate)
            (keyframe_s if task.info["keyframe"] else tick_s).append(time.perf_counter() - t0)
    env.close()
    every = np.array(tick_s + keyframe_s)
    step_us, tick_us = 1e6 * step_s / steps, 1e6 * float(every.mean())
    out = {"none_step_us": step_us, "tick_us_mean": tick_us, "tick_us_between_keyframes": 1e6 * float(np.mean(tick_s)),
           "tick_us_keyframe": 1e6 * float(np.mean(keyframe_s)), "keyframes": len(keyframe_s), "ticks": len(every),
           "implied_throughput_ratio": step_us / (step_us + tick_us / env.camera_period)}
    print(out)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("mode", choices=("record", "report", "speed"))
    parser.add_argument("--cache", default="/tmp/flexrig_predicted_map", help="the flights' records")
    parser.add_argument("--only", nargs="*", help="fly only these flights (names)")
    parser.add_argument("--out", default="benchmarks/results/predicted_map.json")
    parser.add_argument("--figure", default="docs/images/predicted_vs_measured.png")
    args = parser.parse_args()
    os.makedirs(args.cache, exist_ok=True)
    if args.mode == "report":
        report(args.cache, args.out, args.figure)
        return
    if args.mode == "speed":
        speed()
        return
    for flight in flights():
        done = os.path.exists(os.path.join(args.cache, flight["name"] + ".json"))
        if (args.only and flight["name"] not in args.only) or (done and not args.only):
            continue
        r = fly(flight, args.cache)
        print(f"{r['name']:10s} measured {r['measured']} live {r['live']['of_stereo_seen_cells']} "
              f"{r['live']['median_error']} {r['tick_us']} {r['wall_s']:.0f} s", flush=True)


if __name__ == "__main__":
    main()
