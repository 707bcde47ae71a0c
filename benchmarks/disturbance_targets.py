"""The disturbance targets of issue 16 (section 1), measured on the paper's experiment.

    python benchmarks/disturbance_targets.py [--seeds 10] [--workers 2] [--quick] [--cases CASE ...]

The paper's 40 s flight (the follower takes off from the floor 4 m behind the leader, yaw pi/2,
and joins at Dy = 1 m) under each disturbance of the issue's targets, over seeds 0-9, flown by

- ``mpc``: both drones on the NMPC with :meth:`MPCConfig.for_disturbances` (offset-free: a
  disturbance observer fed back into its model; level near the floor), told the motors' time
  constant where the scenario has a lag;
- ``mpc_still_air``: the default NMPC (the still-air figures' configuration), to show what the
  observer is for;
- ``reference``: the geometric reference controller with its integral action
  (``integral_gain=DISTURBANCE_INTEGRAL_GAIN``).

Cases: still air; 3 m/s of mean wind from the side (toward +y) with 1 m/s of Dryden turbulence;
one follower rotor at 80% thrust; the plan delayed 0.1 s and 20% of its messages lost; and a
20 ms motor lag (not the issue's target; ours: the wind's). Per flight,
from the simulator's true states after the formation is reached: crash, formation reached, baseline
RMSE, mean absolute roll/pitch/yaw differences. Targets (the issue's): no crash in 10 seeds and,
in wind, baseline RMSE <= 5 cm and every attitude difference <= 0.02 rad; with the weak rotor no
crash and baseline RMSE <= 10 cm; with the lossy link no crash; with the motor lag, as in wind. Writes
``benchmarks/results/disturbance_targets.json`` (``--quick``: 2 seeds of 10 s, into ``runs/``).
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
OUT = ROOT / "benchmarks" / "results" / "disturbance_targets.json"

CASES = {
    "still_air": {},
    "wind_3_turbulence_1": {"wind": (0.0, 3.0, 0.0), "turbulence": 1.0},
    "follower_rotor_80": {"rotor_efficiency": {"follower": (1.0, 1.0, 1.0, 0.8)}},
    "plan_delay_0.1_loss_0.2": {"plan_delay": 0.1, "plan_loss": 0.2},
    "motor_lag_20ms": {"motor_time_constant": 0.02},
}
TARGETS = {  # case: (baseline RMSE bound (m) or None, attitude bound (rad) or None); no crash always
    "wind_3_turbulence_1": (0.05, 0.02),
    "follower_rotor_80": (0.10, None),
    "plan_delay_0.1_loss_0.2": (None, None),
    "motor_lag_20ms": (0.05, 0.02),  # ours: the still-air figures, as in wind
}
CONTROLLERS = ("mpc", "mpc_still_air", "reference")


def fly(job: tuple[str, str, int, int]) -> dict:
    controller, case, seed, steps = job
    return {**_flights.fly(controller, {"disturbances": CASES[case]}, seed, steps), "case": case}


def summarise(flights: list[dict]) -> dict:
    out: dict = {}
    for controller in CONTROLLERS:
        for case in CASES:
            rows = [f for f in flights if f["controller"] == controller and f["case"] == case]
            if not rows:
                continue
            formed = [f for f in rows if not f["crashed"] and f["time_to_formation"] is not None]

            def stat(key: str, fn, formed=formed):
                values = [f[key] for f in formed]
                return float(fn(values)) if values else None

            attitude = [max(f["roll_mad"], f["pitch_mad"], f["yaw_mad"]) for f in formed]
            entry = {"flights": len(rows), "crashes": sum(f["crashed"] for f in rows),
                     "formation_reached": len(formed),
                     "baseline_rmse_median": stat("baseline_rmse", np.median),
                     "baseline_rmse_max": stat("baseline_rmse", np.max),
                     "attitude_mad_max": float(max(attitude)) if attitude else None,
                     "time_to_formation_median": stat("time_to_formation", np.median)}
            if case in TARGETS:
                rmse, att = TARGETS[case]
                met = entry["crashes"] == 0
                if rmse is not None or att is not None:
                    met = met and entry["formation_reached"] == len(rows)
                if rmse is not None:
                    met = met and entry["baseline_rmse_max"] is not None and entry["baseline_rmse_max"] <= rmse
                if att is not None:
                    met = met and entry["attitude_mad_max"] is not None and entry["attitude_mad_max"] <= att
                entry["target"] = {"baseline_rmse": rmse, "attitude_mad": att, "no_crash": True, "met": bool(met)}
            out.setdefault(controller, {})[case] = entry
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--workers", type=int, default=2, help="Ray workers, one CPU each (1: no Ray, in turn here)")
    ap.add_argument("--address", default=None, help="a running Ray cluster (ray start --head; or auto): the flights "
                    "as Ray tasks there (default: a local Ray of --workers CPUs; --workers 1: none, in turn here)")
    ap.add_argument("--quick", action="store_true", help="2 seeds of 10 s (a smoke test; not written to results)")
    ap.add_argument("--cases", nargs="+", choices=list(CASES), default=None,
                    help="fly only these cases and replace their flights in the existing results (the others kept)")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    if args.seeds < 1 or args.workers < 1:
        raise SystemExit("--seeds and --workers must be >= 1")
    seeds, steps = (2, 1000) if args.quick else (args.seeds, 4000)
    cases = args.cases or list(CASES)
    jobs = [(c, case, s, steps) for c in CONTROLLERS for case in cases for s in range(seeds)]
    start = time.perf_counter()
    flights = []
    for k, flight in enumerate(map_tasks(fly, jobs, args.workers, args.address, paths=[HERE]), 1):
        flights.append(flight)
        print(f"[{k}/{len(jobs)}] {flight['controller']} {flight['case']} seed {flight['seed']}: "
              f"{'crash ' + str(flight['failure']) if flight['crashed'] else 'ok'}, "
              f"baseline RMSE {flight['baseline_rmse']}", flush=True)
    out = args.out or (ROOT / "runs" / "disturbance_targets_quick.json" if args.quick else OUT)
    wall = time.perf_counter() - start
    runs = [{"cases": cases, "wall_s": wall}]
    if args.cases is not None and out.exists():  # the other cases' flights from the last full run
        import json

        old = json.loads(out.read_text())
        flights = [f for f in old["flights"] if f["case"] not in cases] + flights
        earlier = old.get("runs", [{"cases": [c for c in CASES if c not in cases], "wall_s": old["wall_s"]}])
        # a run whose every case is flown again has no flight left in the results
        runs = [r for r in earlier if not set(r["cases"]) <= set(cases)] + runs
    result = {"machine": machine(), "seeds": list(range(seeds)), "duration_s": steps / 100.0,
              "wall_s": sum(r["wall_s"] for r in runs), "runs": runs, "cases": CASES, "summary": summarise(flights),
              "flights": flights}
    write_json(out, result)
    print("wrote", out)


if __name__ == "__main__":
    main()
