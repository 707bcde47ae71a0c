"""Processing time of the on-line map (issue 16, section 3): each stage against its budget, and the
whole flight against rendering its frames alone.

    python benchmarks/processing_time.py [--seed 0] [--duration 40]

Flies the paper's experiment (both drones on the NMPC, ``perception="sfm"``: the pipeline on the
rendered images from the formation on), with the per-stage clock of
:class:`~flexrig_env.perception.timing.StageTimes`: rendering and tracking against the camera
period (50 ms), the keyframe's stages (matching, two-view geometry, block matching, bundle
adjustment, the map merge) against the median interval between keyframes. Then renders the same
frames alone (both cameras at every camera tick, the flight's states replayed), in the same
process: the whole flight's wall time against that is the cost of everything beside rendering.
Target (the issue's): the whole flight within 1.15x the rendering alone. Writes
``benchmarks/results/processing_time.json``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import mujoco
import numpy as np
from _common import machine, write_json

import flexrig_env
from flexrig_env.assets.world import AGENTS
from flexrig_env.controllers import MPCPolicy

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "benchmarks" / "results" / "processing_time.json"
TARGET = 1.15


def fly(seed: int, steps: int) -> tuple[dict, float, list[np.ndarray], dict]:
    env = flexrig_env.parallel_env(scenario="paper_sinusoid", perception="sfm", max_cycles=steps)
    policies = {a: MPCPolicy(env, a) for a in env.possible_agents}
    states = []
    start = time.perf_counter()
    obs, infos = env.reset(seed=seed)
    states.append(env.data.qpos.copy())
    while env.agents:
        obs, _, _, _, infos = env.step({a: policies[a].act(obs[a], infos[a]) for a in env.agents})
        if env.step_count % env.camera_period == 0:
            states.append(env.data.qpos.copy())
    wall = time.perf_counter() - start
    summary = env.sfm.times.summary(1.0 / env.scenario.camera.rate)
    report = env.map_report()
    env.close()
    return summary, wall, states, {"keyframes": report["alignment"]["keyframes"],
                                   "median": report["world_frame"]["median"]}


def render_alone(states: list[np.ndarray]) -> float:
    env = flexrig_env.parallel_env(scenario="paper_sinusoid", perception=None)
    env.reset(seed=0)
    sim = env.sim
    start = time.perf_counter()
    for q in states:
        sim.data.qpos[:] = q
        mujoco.mj_forward(sim.model, sim.data)
        for a in AGENTS:
            sim.render_camera(a)
    wall = time.perf_counter() - start
    env.close()
    return wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--duration", type=float, default=40.0, help="seconds of the flight (the paper's: 40)")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    if not args.duration > 0:
        raise SystemExit("--duration must be > 0")
    steps = int(round(args.duration * 100))
    summary, wall, states, map_figures = fly(args.seed, steps)
    render = render_alone(states)
    ratio = wall / render
    result = {"machine": machine(), "seed": args.seed, "duration_s": args.duration, "frames": 2 * len(states),
              "flight_wall_s": wall, "render_alone_s": render, "ratio": ratio,
              "target": {"ratio": TARGET, "met": bool(ratio <= TARGET)}, "map": map_figures, **summary}
    write_json(args.out, result)
    print(f"flight {wall:.1f} s, rendering the same {2 * len(states)} frames alone {render:.1f} s: {ratio:.2f}x "
          f"(target {TARGET}x); wrote {args.out}")


if __name__ == "__main__":
    main()
