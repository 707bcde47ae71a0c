"""What a third camera adds, by the predicted map (issue 20): the three-drone line rig against pairs.

The paper's path flown from formation for the scenario's 40 s by the reference controllers, with
``perception="predicted"`` (no rendering: the map the SfM is predicted to make, per 25 cm surface
cell; :mod:`flexrig_env.perception.predicted`): the line rig of ``paper_three_drones`` (0.6 m and
1.4 m, 2 m end to end), every keyframe predicted for both of its leader-follower pairs, against the
pairs at 0.6 m (its short pair alone), 1 m (the paper's) and 2 m (its long pair alone). Seed 0.

    python benchmarks/rig_prediction.py [--out benchmarks/results/rig_prediction.json]

This is the prediction, calibrated on two-camera SfM flights; the measured comparison waits for
the SfM pipeline with N cameras.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(__file__))
os.environ.setdefault("MUJOCO_GL", "egl")

from _common import machine, write_json

import flexrig_env
from flexrig_env.controllers import ReferenceController
from flexrig_env.missions import THREE_DRONE_LINE
from flexrig_env.scenario import DronePose, builtin_scenario

KEYS = ("cells_stereo_seen", "cells_covered", "expected_cells_covered", "of_stereo_seen_cells", "median_error",
        "keyframes", "failed_keyframes")


def cases(duration: float = 40.0) -> dict:
    """The rig and the pairs, all starting in formation on the paper's path (also the measured
    comparison's, ``rig_reconstruction.py``)."""
    pair = builtin_scenario("paper_in_formation").replace(duration=duration)

    def at(dy: float):
        return pair.replace(baseline=dy, initial=pair.initial.__class__(follower=DronePose((0.0, -dy, 2.0), 0.0)))

    rig = builtin_scenario("paper_three_drones").replace(duration=duration)
    first = THREE_DRONE_LINE[0]
    rig = rig.replace(initial=rig.initial.__class__(follower=DronePose((first[0], first[1], 2.0), 0.0)))
    return {"three_drones_0.6+1.4": rig, "pair_0.6": at(0.6), "pair_1.0": at(1.0), "pair_2.0": at(2.0)}


def fly(scenario, seed: int) -> dict:
    env = flexrig_env.parallel_env(scenario=scenario, perception="predicted")
    policies = {a: ReferenceController(env, a) for a in env.possible_agents}
    obs, infos = env.reset(seed=seed)
    start, steps = time.perf_counter(), 0
    while env.agents:
        obs, _, _, _, infos = env.step({a: policies[a].act(obs[a], infos[a]) for a in env.agents})
        steps += 1
    summary = env.predicted.summary()
    return {"agents": list(env.possible_agents), "steps": steps, "steps_per_s": steps / (time.perf_counter() - start),
            "crashed": any(i["termination_reason"] for i in infos.values()), **{k: summary[k] for k in KEYS}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="benchmarks/results/rig_prediction.json")
    args = parser.parse_args()
    results = {}
    for name, scenario in cases().items():
        results[name] = fly(scenario, args.seed)
        r = results[name]
        print(f"{name:22s} expected covered cells {r['expected_cells_covered']:7.1f} of {r['cells_stereo_seen']} seen, "
              f"median error {100 * r['median_error']:.2f} cm, {r['keyframes']} keyframes")
    print("wrote", write_json(args.out, {"benchmark": "rig_prediction", "machine": machine(), "seed": args.seed,
                                         "results": results}))


if __name__ == "__main__":
    main()
