"""The map with realistic sensors (issue 16, section 2): the paper's experiment under ``Sensors.typical()``.

    python benchmarks/sensor_targets.py [--seeds 0 1 2]

Both drones on the NMPC, ``perception="sfm"``, the scenario's ``[sensors]`` table set to the
issue's (a VIO odometry drifting 0.01 m and 0.05 deg per sqrt(s), biased 0.5 deg; 5% of the frames
lost; 2 grey levels of noise; a 10 ms exposure), beside the same flight with exact sensors. Per
flight: the map's median distance to the true surfaces and precision at 5 cm as built (world frame)
and after one rigid alignment of the keyframe poses, the odometry's accumulated drift, the frames
skipped. Targets (the issue's): aligned median <= 2 cm and precision at 5 cm >= 0.9. Two more
runs take the typical VIO apart: its position drift alone (no attitude walk or bias) and its
attitude drift alone (no position walk). Writes ``benchmarks/results/sensor_targets.json``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from _common import machine, write_json

import flexrig_env
from flexrig_env.controllers import MPCPolicy
from flexrig_env.policies import episode
from flexrig_env.sensors import Sensors

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "benchmarks" / "results" / "sensor_targets.json"
TARGETS = {"aligned_median": 0.02, "aligned_precision_5cm": 0.9}
RUNS = {"exact": Sensors(), "typical": Sensors.typical(),
        "position_drift_only": Sensors.typical(attitude_random_walk=0.0, attitude_bias=0.0),
        "attitude_drift_only": Sensors.typical(position_random_walk=0.0)}


def fly(sensors: Sensors, seed: int) -> dict:
    sc = flexrig_env.builtin_scenario("paper_sinusoid").replace(sensors=sensors)
    env = flexrig_env.parallel_env(scenario=sc, perception="sfm")
    policies = {a: MPCPolicy(env, a) for a in env.possible_agents}
    start = time.perf_counter()
    for _ in episode(env, policies, seed):
        pass
    r = env.map_report()
    env.close()
    return {"seed": seed, "wall_s": time.perf_counter() - start,
            **{f"{frame}_{k}": r[frame][k] for frame in ("world_frame", "aligned")
               for k in ("points", "median", "precision_5cm")},
            "alignment": r["alignment"], "drift": r["odometry"]["drift"], "skipped_frames": r["skipped_frames"],
            "baseline_error_median": r["odometry"]["baseline_error_median"],
            "frames": r["frames"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    runs = {}
    for name, sensors in RUNS.items():
        runs[name] = []
        for seed in args.seeds:
            f = fly(sensors, seed)
            runs[name].append(f)
            print(f"{name} seed {seed}: aligned median {f['aligned_median']:.4f} m, precision "
                  f"{f['aligned_precision_5cm']:.3f}; world {f['world_frame_median']:.4f} m", flush=True)
    typical = runs["typical"]
    median = float(np.median([f["aligned_median"] for f in typical]))
    precision = float(np.median([f["aligned_precision_5cm"] for f in typical]))
    summary = {name: {k: float(np.median([f[k] for f in fs])) for k in
                      ("world_frame_median", "world_frame_precision_5cm", "aligned_median", "aligned_precision_5cm")}
               for name, fs in runs.items()}
    summary["typical"]["position_drift_m"] = float(np.median([max(d["position"] for d in f["drift"].values())
                                                              for f in typical]))
    summary["typical"]["baseline_error_median"] = float(np.median([f["baseline_error_median"] for f in typical]))
    summary["typical"]["attitude_error_deg"] = float(np.median([max(d["attitude"] for d in f["drift"].values())
                                                                for f in typical]))
    result = {"machine": machine(), "seeds": args.seeds, "sensors": {k: v.__dict__ for k, v in RUNS.items()},
              "runs": runs,
              "summary": summary,
              "targets": {"aligned_median": {"target": TARGETS["aligned_median"], "measured": median,
                                             "met": median <= TARGETS["aligned_median"]},
                          "aligned_precision_5cm": {"target": TARGETS["aligned_precision_5cm"], "measured": precision,
                                                    "met": precision >= TARGETS["aligned_precision_5cm"]}}}
    write_json(args.out, result)
    print("wrote", args.out)


if __name__ == "__main__":
    main()
