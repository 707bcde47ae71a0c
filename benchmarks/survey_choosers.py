"""The survey task's own reward for each baseline chooser, on held-out worlds (the learner's yardstick).

    python benchmarks/survey_choosers.py [--worlds 7 8 9] [--seed 1000]

``FlexRig/Survey-v0`` as trained (the predicted map's reward, no images), flown once per world and
chooser of :func:`active_sensing.chooser` (fixed 0.6 / 1 / 2 m, the adaptive rule, the shipped PPO
policy) from the seed that ``baselines/train.py`` evaluates with. Per flight: the return, the
predicted completeness and covered cells, the mean commanded baseline, a crash. Writes
``benchmarks/results/survey_choosers.json``; ``benchmarks/active_sensing.py`` measures the same
choosers on the real SfM map.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from _common import machine, write_json
from active_sensing import CHECKPOINT, chooser, survey

from flexrig_env.envs.survey import SURVEY_OBS, SurveyEnv


def fly(world: int, name: str, seed: int) -> dict:
    probe = SurveyEnv(scenario=survey(world))
    baseline, _ = chooser(name, probe)
    probe.close()
    env = SurveyEnv(scenario=survey(world, baseline))
    _, act = chooser(name, env)
    obs, info = env.reset(seed=seed)
    total, commands, wall = 0.0, [], time.perf_counter()
    while True:
        obs, reward, terminated, truncated, info = env.step(act(obs, info))
        total += reward
        commands.append(float(obs[SURVEY_OBS.index("baseline_command")]))
        if terminated or truncated:
            break
    m = info["leader"]["map"]
    env.close()
    out = {"world": world, "chooser": name, "return": total, "crashed": bool(terminated),
           "predicted_completeness": m["predicted_completeness"],
           "predicted_cells_covered": m["predicted_cells_covered"],
           "baseline_mean": float(np.mean(commands)), "wall_s": time.perf_counter() - wall}
    print(f"world {world} {name:10s} return {total:7.2f} completeness {out['predicted_completeness']:.3f} "
          f"baseline {out['baseline_mean']:.2f} m", flush=True)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--worlds", type=int, nargs="+", default=[7, 8, 9])
    parser.add_argument("--policies", nargs="+", default=["fixed_0.6", "fixed_1", "fixed_2", "adaptive", "ppo"])
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument("--out", default="benchmarks/results/survey_choosers.json")
    args = parser.parse_args()
    names = [n for n in args.policies if n != "ppo" or CHECKPOINT.is_file()]
    flights = [fly(w, n, args.seed) for w in args.worlds for n in names]
    print("wrote", write_json(args.out, {"benchmark": "survey_choosers", "machine": machine(), "seed": args.seed,
                                         "worlds": args.worlds, "choosers": names, "flights": flights}))


if __name__ == "__main__":
    main()
