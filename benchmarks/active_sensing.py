"""Choosing the baseline against fixing it, measured on the real SfM map (issue 18, section 4).

    python benchmarks/active_sensing.py [--worlds 7 8 9] [--policies fixed_0.6 fixed_1 fixed_2 adaptive ppo]

The survey (``FlexRig/Survey-v0``'s task: a 60 s lawnmower before the column world, both drones
on the MPC) is flown with the real SfM pipeline on the rendered images (``SurveyEnv(real_sfm=True)``),
the prediction beside it, once per world and baseline chooser, all deciding at the task's 4 Hz:

- ``fixed_<b>``: the baseline ``b`` m from the start (the follower starts in its slot); the
  issue's 0.5 m rig is flown at 0.6 m, the closest the validation allows (rotor discs: 0.5 m);
- ``adaptive``: :class:`~flexrig_env.controllers.AdaptiveBaseline` on the task's scene depth;
- ``ppo``: the shipped ``baselines/checkpoints/ppo_survey.zip`` on the task's observation.

Worlds: 7 (the paper's), 8 and 9 by default: none was used to train the policy (worlds 20-29) or
to fit the prediction (``benchmarks/fit_predicted_map.py``'s). Per flight, against the ground truth:
the map's median distance to the true surfaces, precision at 5 cm, points, the 25 cm cells holding a
point within 5 cm (completeness of the cells both cameras of some keyframe saw, of those either
camera saw, and of the world's *common* cells: those any flight of that world saw with either
camera, the one denominator that compares choosers), crashes; and the predicted figures beside.
Writes ``benchmarks/results/active_sensing.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np
from _common import machine, write_json

import flexrig_env
from flexrig_env.controllers import AdaptiveBaseline
from flexrig_env.envs.survey import SurveyEnv
from flexrig_env.perception.evaluation import held_cells, map_accuracy, seen_cells, stereo_seen_cells, surface_cells

ROOT = Path(__file__).resolve().parent.parent
CHECKPOINT = ROOT / "baselines" / "checkpoints" / "ppo_survey.zip"
GOAL = 0.10  # the chooser's measured completeness beats the best fixed baseline's by 10%...
PRECISION = 0.9  # ...at a precision at 5 cm of at least this


def survey(world: int, baseline: float | None = None) -> flexrig_env.Scenario:
    """The survey over ``world``; with ``baseline`` the rig starts at it, the follower in its slot."""
    sc = flexrig_env.builtin_scenario("survey")
    sc = sc.replace(world=dataclasses.replace(sc.world, seed=world))
    if baseline is None:
        return sc
    leader = np.asarray(sc.initial.leader.position)
    follower = dataclasses.replace(sc.initial.follower, position=tuple((leader + baseline * sc.lateral_direction)
                                                                       .tolist()))
    return sc.replace(baseline=baseline, initial=dataclasses.replace(sc.initial, follower=follower))


def chooser(name: str, env: SurveyEnv):
    """``(scenario baseline or None, obs, info -> action)`` for the chooser ``name``."""
    encode = env.parallel_env.baseline_command.encode
    if name.startswith("fixed_"):
        b = float(name.split("_", 1)[1])
        return b, lambda obs, info: np.array([encode(b)], np.float32)
    if name == "adaptive":
        rule = AdaptiveBaseline(env)
        return None, lambda obs, info: np.array([encode(rule(obs, info["leader"]))], np.float32)
    if name == "ppo":
        from stable_baselines3 import PPO

        model = PPO.load(str(CHECKPOINT), device="cpu")
        return None, lambda obs, info: model.predict(obs, deterministic=True)[0]
    raise ValueError(f"unknown chooser {name!r}: fixed_<metres>, adaptive or ppo")


def fly(world: int, name: str, duration: float | None, seed: int) -> dict:
    probe = SurveyEnv(scenario=survey(world))
    baseline, _ = chooser(name, probe)
    probe.close()
    scenario = survey(world, baseline)
    if duration is not None:
        scenario = scenario.replace(duration=duration)
    env = SurveyEnv(scenario=scenario, real_sfm=True)
    _, act = chooser(name, env)
    obs, info = env.reset(seed=seed)
    par = env.parallel_env
    pairs, baselines, wall = [], [], time.perf_counter()
    if par.sfm.keyframes:  # the survey starts in formation: the reset's camera tick keyframes
        pairs.append((par.camera_pose("leader"), par.camera_pose("follower")))
    while True:
        obs, _, terminated, truncated, info = env.step(act(obs, info))
        baselines.append(float(info["leader"]["baseline"]))
        if par.sfm.keyframes > len(pairs):  # the true camera poses of each keyframe (the evaluation's views)
            pairs.append((par.camera_pose("leader"), par.camera_pose("follower")))
        if terminated or truncated:
            break
    wall = time.perf_counter() - wall
    cells = surface_cells(par.world)
    cam = par.scenario.camera
    view = (par.intrinsics, cam.width, cam.height)
    stereo = stereo_seen_cells(par.model, par.data, cells, pairs, *view)
    either = seen_cells(par.model, par.data, cells, [p for pair in pairs for p in pair], *view)
    points = par.sfm.map.points
    held = held_cells(points, par.world, cells)
    predicted = par.predicted.summary()
    out = {"world": world, "chooser": name, "crashed": bool(terminated), "sim_s": float(info["leader"]["time"]),
           "wall_s": wall, "keyframes": len(pairs), "baseline_mean": float(np.mean(baselines)),
           "baseline_min": float(np.min(baselines)), "baseline_max": float(np.max(baselines)),
           **{k: v for k, v in map_accuracy(points, par.world).items() if k in ("points", "median", "precision_5cm")},
           "cells_held": int(held.sum()), "cells_stereo_seen": int(stereo.sum()), "cells_seen": int(either.sum()),
           "completeness_stereo_seen": float((held & stereo).sum() / max(1, stereo.sum())),
           "completeness_seen": float((held & either).sum() / max(1, either.sum())),
           "predicted": {"completeness_stereo_seen": predicted["of_stereo_seen_cells"],
                         "median": predicted["median_error"], "cells_covered": predicted["cells_covered"],
                         "cells_stereo_seen": predicted["cells_stereo_seen"]},
           "_held": held, "_seen": either}
    env.close()
    print(f"world {world} {name:10s} kf {len(pairs):3d} pts {out['points']:6d} median "
          f"{(out['median'] or float('nan')) * 100:4.1f} cm p5 {out['precision_5cm'] or 0:.2f} held "
          f"{out['cells_held']:5d} stereo {out['completeness_stereo_seen']:.2f} (pred "
          f"{predicted['of_stereo_seen_cells'] or 0:.2f}) {wall:.0f} s", flush=True)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--worlds", type=int, nargs="+", default=[7, 8, 9])
    parser.add_argument("--policies", nargs="+", default=["fixed_0.6", "fixed_1", "fixed_2", "adaptive", "ppo"])
    parser.add_argument("--duration", type=float, help="seconds of the survey (default: its 60)")
    parser.add_argument("--seed", type=int, default=100)
    parser.add_argument("--out", default="benchmarks/results/active_sensing.json")
    args = parser.parse_args()
    names = [n for n in args.policies if n != "ppo" or CHECKPOINT.is_file()]
    if len(names) < len(args.policies):
        print(f"no {CHECKPOINT.relative_to(ROOT)}: the PPO chooser is left out")
    flights, verdicts = [], {}
    for world in args.worlds:
        runs = [fly(world, name, args.duration, args.seed) for name in names]
        common = np.logical_or.reduce([r.pop("_seen") for r in runs])  # every cell any flight here saw
        for r in runs:
            r["completeness_common"] = float((r.pop("_held") & common).sum() / max(1, common.sum()))
            r["cells_common"] = int(common.sum())
        flights += runs
        fixed = [r for r in runs if r["chooser"].startswith("fixed_") and not r["crashed"]]
        best = max(fixed, key=lambda r: r["completeness_common"]) if fixed else None
        verdicts[str(world)] = {"best_fixed": best and best["chooser"], "best_fixed_completeness":
                                best and best["completeness_common"], "choosers": {
            r["chooser"]: {"completeness_common": r["completeness_common"],
                           "gain_over_best_fixed": (r["completeness_common"] / best["completeness_common"] - 1)
                           if best and best["completeness_common"] else None,
                           "met": bool(best and not r["crashed"] and (r["precision_5cm"] or 0) >= PRECISION
                                       and r["completeness_common"] >= (1 + GOAL) * best["completeness_common"])}
            for r in runs if not r["chooser"].startswith("fixed_")}}
    goal = {name: all(v["choosers"].get(name, {}).get("met", False) for v in verdicts.values())
            for name in names if not name.startswith("fixed_")}
    payload = {"benchmark": "active_sensing", "machine": machine(), "worlds": args.worlds, "choosers": names,
               "duration_s": args.duration or flexrig_env.builtin_scenario("survey").duration, "seed": args.seed,
               "flights": flights, "per_world": verdicts,
               "goal": {"text": f"beats the best fixed baseline's completeness of the common cells by {GOAL:.0%} "
                                f"at precision at 5 cm >= {PRECISION} on every world", "met": goal}}
    print("goal met:", goal)
    print("wrote", write_json(args.out, payload))


if __name__ == "__main__":
    main()
