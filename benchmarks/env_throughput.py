"""Parallel-env throughput: steps/s with random actions, state only and with both onboard cameras.

Targets (issue "environment core"): state only >= 20,000 parallel steps/s at a 100 Hz control
rate on one core; with both 640x480 cameras at 20 Hz, >= 90% of the frame rate of a bare
``mujoco.Renderer`` on the same scene, measured in the same run. Rigs (issue 20, ``--only-rigs``):
state-only steps/s per drone with 4 drones at least 0.8x that with 2.

    python benchmarks/env_throughput.py [--repeats 5] [--out benchmarks/results/env_throughput.json]
    python benchmarks/env_throughput.py --only-rigs
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(__file__))
os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
from _common import machine, pin_to_one_core, write_json

import flexrig_env


def env_steps_per_second(steps: int, seed: int, **kwargs) -> float:
    env = flexrig_env.parallel_env(**kwargs)
    env.reset(seed=seed)
    for a in env.possible_agents:
        env.action_space(a).seed(seed)
    spaces = {a: env.action_space(a) for a in env.possible_agents}
    # Random actions around hover so that episodes last (resets are not what is measured).
    hover = env.actuation.action_from_inputs([env.scenario.quadrotor.hover_thrust, 0, 0, 0]).astype(np.float32)
    actions = [{a: hover + 0.1 * spaces[a].sample() for a in env.possible_agents} for _ in range(steps)]
    elapsed, done = 0.0, 0
    t0 = time.perf_counter()
    for k in range(steps):
        if not env.agents:
            elapsed += time.perf_counter() - t0
            env.reset()
            t0 = time.perf_counter()
        env.step(actions[k])
        done += 1
    elapsed += time.perf_counter() - t0
    env.close()
    return done / elapsed


def step_floor(steps: int) -> dict:
    """What part of a state-only step no env code can avoid, in microseconds per control step: the
    physics alone (``mj_step`` over the substeps, both drones hovering in the air) and rebuilding
    the step's return values (the five per-agent dicts and infos of the same structure as a real
    step's: fresh arrays, nested dicts) with nothing computed."""
    env = flexrig_env.parallel_env(perception=None)
    obs, infos = env.reset(seed=0)
    hover = env.actuation.action_from_inputs([env.scenario.quadrotor.hover_thrust, 0, 0, 0])
    actions = {a: hover.astype(np.float32) for a in env.possible_agents}
    obs, rewards, terms, truncs, infos = env.step(actions)
    model, data = env.model, mujoco.MjData(env.model)
    data.qpos[:] = env.data.qpos
    for a in env.possible_agents:
        data.qpos[env.sim.handles[a].qpos.start + 2] = 2.0  # in the air: no floor contact
    data.ctrl[:] = env.scenario.quadrotor.hover_thrust / 4
    mujoco.mj_forward(model, data)
    t0 = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(model, data, nstep=env.substeps)
    physics = (time.perf_counter() - t0) / steps

    def rebuild(d: dict) -> dict:  # leaves inline: a call per dict, not per value
        return {k: v.copy() if type(v) is np.ndarray else rebuild(v) if type(v) is dict else v for k, v in d.items()}

    t0 = time.perf_counter()
    for _ in range(steps):
        (rebuild(obs), {a: float(r) for a, r in rewards.items()}, {a: bool(x) for a, x in terms.items()},
         {a: bool(x) for a, x in truncs.items()}, rebuild(infos))
    returns = (time.perf_counter() - t0) / steps
    env.close()
    return {"physics_us": 1e6 * physics, "return_values_us": 1e6 * returns}


def bare_renderer_fps(frames: int) -> float:
    """Frames/s of a plain mujoco.Renderer rendering the two onboard cameras of the same scene."""
    env = flexrig_env.parallel_env()
    env.reset(seed=0)
    cam = env.scenario.camera
    renderer = mujoco.Renderer(env.model, height=cam.height, width=cam.width)
    names = ["leader/camera", "follower/camera"]
    renderer.update_scene(env.data, camera=names[0])
    renderer.render()
    t0 = time.perf_counter()
    for k in range(frames):
        renderer.update_scene(env.data, camera=names[k % 2])
        renderer.render()
    fps = frames / (time.perf_counter() - t0)
    renderer.close()
    env.close()
    return fps


def recorded_flight(scenario: str, seed: int, **kwargs) -> list[dict]:
    """The actions of one whole episode of ``scenario`` flown by the reference controllers (geometric
    overlap; ``kwargs`` for the env, e.g. ``baseline_control``, the leader then commanding the
    scenario's baseline): replayed from the same seed, any perception flies the same states (the
    physics does not read the perception), so the map's gate opens where it did here."""
    from flexrig_env.controllers import ReferenceController
    from flexrig_env.policies import episode

    env = flexrig_env.parallel_env(scenario=scenario, **kwargs)
    policies = {a: ReferenceController(env, a) for a in env.possible_agents}
    return [s.actions for s in episode(env, policies, seed) if s.actions is not None]


def replay_steps_per_second(actions: list[dict], seed: int, **kwargs) -> tuple[float, dict]:
    """Steps/s replaying ``actions`` from ``seed``, and the last infos' map summary (or None)."""
    env = flexrig_env.parallel_env(**kwargs)
    env.reset(seed=seed)
    t0 = time.perf_counter()
    for a in actions:
        out = env.step(a)
    elapsed = time.perf_counter() - t0
    env.close()
    return len(actions) / elapsed, out[4]["leader"].get("map")


# (name, perception, baseline_control): the target's pair, then the same with the baseline an action
# (the survey task's env: the predicted map and the scene depth a baseline is chosen on).
PREDICTED_CASES = (("in_formation_no_perception", None, False), ("in_formation_predicted", "predicted", False),
                   ("baseline_control_no_perception", None, True),
                   ("baseline_control_predicted", "predicted", True))


def predicted_speed(repeats: int) -> dict:
    """``perception="predicted"`` against ``None`` in one run, interleaved, on one recorded in-formation
    flight (the map's gate open, as in a survey): steps/s of each, their ratio and the target's; and
    the same pair with ``baseline_control=True`` (the scene depth computed too), for the record."""
    flights = {bc: recorded_flight("paper_in_formation", seed=0, baseline_control=bc) for bc in (False, True)}
    runs: dict[str, list] = {name: [] for name, _, _ in PREDICTED_CASES}
    for _ in range(repeats):  # interleaved: a slower moment of the machine slows all
        for name, perception, bc in PREDICTED_CASES:
            runs[name].append(replay_steps_per_second(flights[bc], 0, scenario="paper_in_formation",
                                                      perception=perception, baseline_control=bc))
    results = {name: {"steps_per_s_median": statistics.median(r for r, _ in rs), "runs": [r for r, _ in rs],
                      "steps": len(flights[bc]), "map": rs[-1][1]}
               for (name, rs), (_, _, bc) in zip(runs.items(), PREDICTED_CASES)}
    for name, r in results.items():
        print(f"{name:32s} {r['steps_per_s_median']:10.0f} steps/s")

    def ratio_of(a: str, b: str) -> float:
        # the median of the repeats' own ratios: each pair ran back to back, so the machine's slower
        # and faster moments (this one's replays vary 2x between minutes) cancel within a pair
        return statistics.median(x / y for x, y in zip(results[a]["runs"], results[b]["runs"]))

    ratio = ratio_of("in_formation_predicted", "in_formation_no_perception")
    with_depth = ratio_of("baseline_control_predicted", "baseline_control_no_perception")
    print(f"predicted / no perception: {ratio:.3f} (with baseline control and the scene depth: {with_depth:.3f})")
    of_medians = (results["in_formation_predicted"]["steps_per_s_median"]
                  / results["in_formation_no_perception"]["steps_per_s_median"])
    return {"results": results, "ratio": ratio, "ratio_of_medians": of_medians, "ratio_baseline_control": with_depth,
            "target": {"target": 0.4, "measured": ratio, "met": ratio >= 0.4}}


RIG_CASES = (("paper_sinusoid", 2), ("paper_three_drones", 3), ("paper_four_drones", 4))


def rig_speed(repeats: int, steps: int) -> dict:
    """State-only steps/s (``perception=None``, random actions around hover, the default step kernel)
    of the paper's experiment flown by 2, 3 and 4 drones, interleaved repeat by repeat; steps/s per
    drone and, for each rig, the median of the back-to-back repeats' per-drone ratios against two
    drones (the issue's target: at least 0.8x with 4 drones)."""
    runs: dict[int, list[float]] = {n: [] for _, n in RIG_CASES}
    for r in range(repeats):  # interleaved: a slower moment of the machine slows all
        for scenario, n in RIG_CASES:
            runs[n].append(env_steps_per_second(steps, seed=r, scenario=scenario, perception=None))
    out = {"cases": {}, "kernel": {}}
    for scenario, n in RIG_CASES:
        ratios = [(a * n) / (b * 2) for a, b in zip(runs[n], runs[2])]
        out["cases"][str(n)] = {"scenario": scenario, "steps_per_s_median": statistics.median(runs[n]),
                                "drone_steps_per_s_median": n * statistics.median(runs[n]), "runs": runs[n],
                                "per_drone_ratio_to_two": statistics.median(ratios), "steps": steps}
        out["kernel"][str(n)] = flexrig_env.parallel_env(scenario=scenario, perception=None).step_kernel_status
        print(f"{n} drones: {statistics.median(runs[n]):8.0f} steps/s, {n * statistics.median(runs[n]):8.0f} "
              f"drone-steps/s, per drone {statistics.median(ratios):.2f}x two drones'")
    four = out["cases"]["4"]["per_drone_ratio_to_two"]
    out["target"] = {"target": 0.8, "measured": four, "met": four >= 0.8}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--steps", type=int, default=20000, help="steps per state-only repeat")
    parser.add_argument("--camera-steps", type=int, default=500, help="steps per camera repeat")
    parser.add_argument("--out", default="benchmarks/results/env_throughput.json")
    parser.add_argument("--only-predicted", action="store_true", help="only perception='predicted' against None "
                        "(writes benchmarks/results/env_throughput_predicted.json unless --out is given)")
    parser.add_argument("--only-rigs", action="store_true", help="only 2, 3 and 4 drones, state only (writes "
                        "benchmarks/results/env_throughput_rigs.json unless --out is given)")
    args = parser.parse_args()
    core = pin_to_one_core()
    if args.only_rigs:
        out = args.out if args.out != parser.get_default("out") else "benchmarks/results/env_throughput_rigs.json"
        rigs = rig_speed(args.repeats, args.steps)
        print("wrote", write_json(out, {"benchmark": "env_throughput", "machine": machine(), "pinned_core": core,
                                        **rigs}))
        return
    if args.only_predicted:
        out = args.out if args.out != parser.get_default("out") else "benchmarks/results/env_throughput_predicted.json"
        predicted = predicted_speed(args.repeats)
        print("wrote", write_json(out, {"benchmark": "env_throughput", "machine": machine(), "pinned_core": core,
                                        **predicted}))
        return

    results = {}
    for name, kwargs, steps in [
        ("state_geometric_overlap", dict(), args.steps),
        ("state_geometric_overlap_python_step", dict(step_kernel="python"), args.steps),
        ("state_no_perception", dict(perception=None), args.steps),
        ("state_thrust_rates", dict(action_type="thrust_rates"), args.steps),
        ("rgb_both_cameras", dict(obs_type="rgb"), args.camera_steps),
    ]:
        runs = [env_steps_per_second(steps, seed=r, **kwargs) for r in range(args.repeats)]
        results[name] = {"steps_per_s_median": statistics.median(runs), "runs": runs, "steps": steps}
        print(f"{name:28s} {statistics.median(runs):10.0f} steps/s")

    predicted = predicted_speed(args.repeats)
    results.update(predicted["results"])
    predicted_ratio = predicted["ratio"]

    floors = [step_floor(args.steps) for _ in range(args.repeats)]
    floor = {k: statistics.median(f[k] for f in floors) for k in floors[0]}
    state_us = 1e6 / results["state_no_perception"]["steps_per_s_median"]
    floor["state_no_perception_us"] = state_us
    floor["env_computation_us"] = state_us - floor["physics_us"] - floor["return_values_us"]
    print("per step (us): " + ", ".join(f"{k} {v:.1f}" for k, v in floor.items()))
    period = round(100.0 / flexrig_env.parallel_env().scenario.camera.rate)
    env_fps = results["rgb_both_cameras"]["steps_per_s_median"] * 2 / period
    bare = [bare_renderer_fps(2 * args.camera_steps // period) for _ in range(args.repeats)]
    bare_fps = statistics.median(bare)
    ratio = env_fps / bare_fps
    print(f"camera frames/s in env {env_fps:.1f}, bare renderer {bare_fps:.1f}, ratio {ratio:.3f}")
    state = results["state_geometric_overlap"]["steps_per_s_median"]
    probe = flexrig_env.parallel_env()
    payload = {
        "benchmark": "env_throughput",
        "machine": machine(),
        "step_kernel": probe.step_kernel_status,  # the default env's: compiled, or why not
        "pinned_core": core,
        "control_rate_hz": 100.0,
        "results": results,
        # Of a state-only step without perception (default step kernel): the physics, rebuilding the
        # return values, and the rest (actions, thrusts, observations, rewards, failure checks).
        "step_floor": floor,
        "camera": {"env_frames_per_s": env_fps, "bare_renderer_frames_per_s": bare_fps,
                   "bare_runs": bare, "ratio": ratio},
        "targets": {
            "state_steps_per_s": {"target": 20000, "measured": state, "met": state >= 20000},
            "camera_ratio": {"target": 0.9, "measured": ratio, "met": ratio >= 0.9},
            "predicted_over_no_perception": {"target": 0.4, "measured": predicted_ratio,
                                             "met": predicted_ratio >= 0.4},
        },
    }
    print("wrote", write_json(args.out, payload))


if __name__ == "__main__":
    main()
