"""MPC solve times per solver and horizon, and the paper's experiment's real-time factor on MPC.

Protocol: the paper's experiment is flown once in closed loop by the default MPC (both drones);
the follower's states and references along that flight are recorded. Every configuration then
solves that same sequence of problems (warm-started from its own previous solution, as in closed
loop), so that short horizons are timed on realistic problems even where they could not fly the
join manoeuvre themselves. The closed-loop solve times of both drones during the flight are
reported too, over the whole flight and after the formation is reached. Targets (issue
"formation NMPC"): median <= 2 ms and p99 <= 10 ms at the default horizon (the issue says
code-generated; the generated HPIPM solver is a little faster but failed solves the interpreted one
solved, which stays the default, so both are reported); the experiment without cameras >= 5x real
time.

    python benchmarks/mpc_solve.py [--duration 20] [--out benchmarks/results/mpc_solve.json]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(__file__))

import numpy as np
from _common import machine, pin_to_one_core, write_json

import flexrig_env
from flexrig_env.controllers import CascadeMPCPolicy, MPCConfig, MPCPolicy, MPCProblem

DEFAULT = MPCConfig()
FORMATION_TIME = 2.0  # s: when the default MPC reaches the formation in this flight (examples/paper_sinusoid.py)
CASCADE_FORMATION_TIME = 8.16  # s: the same for the cascade (examples/paper_sinusoid.py --controller cascade)


def fly(duration: float, perception, record: bool, policy=MPCPolicy):
    scenario = flexrig_env.builtin_scenario("paper_sinusoid").replace(duration=duration)
    env = flexrig_env.parallel_env(scenario=scenario, perception=perception)
    policies = {a: policy(env, a) for a in env.possible_agents}
    obs, infos = env.reset(seed=0)
    problems, solves = [], []  # solves: (time, agent, seconds)
    counts = {a: 0 for a in env.possible_agents}
    start = time.perf_counter()
    while env.agents:
        actions = {a: policies[a].act(obs[a], infos[a]) for a in env.agents}
        for a, policy in policies.items():
            if policy.solves != counts[a]:  # a new solve: keep its time (and the follower's inputs)
                counts[a] = policy.solves
                solves.append((infos[a]["time"], a, policy.last_info["solve_time"]
                               + policy.last_info.get("outer_solve_time", 0.0)))
                if record and a == "follower":
                    problems.append(policy.last_problem)
        obs, _, _, _, infos = env.step(actions)
    wall = time.perf_counter() - start
    return duration / wall, problems, infos["leader"]["termination_reason"], solves


def closed_loop_stats(solves, t_formation: float) -> dict:
    def stats(ts):
        t = 1e3 * np.array(ts)
        return {"median_ms": float(np.median(t)), "p99_ms": float(np.percentile(t, 99)), "max_ms": float(t.max()),
                "solves": len(t)}
    return {"whole_flight": stats([s for _, _, s in solves]),
            "after_formation": stats([s for t, _, s in solves if t >= t_formation]),
            "formation_time_s": t_formation}


def time_config(problems, config: MPCConfig):
    params = flexrig_env.builtin_scenario("paper_sinusoid").quadrotor
    build = time.perf_counter()
    prob = MPCProblem(params, config)
    build = time.perf_counter() - build
    times, failures, guess = [], 0, None
    for x0, ref_p, ref_v, ref_q, f_prev, w_att, mask in problems:
        n = config.horizon
        # Resample the recorded references (default horizon and stage) for this configuration.
        t_rec = DEFAULT.dt * np.arange(1, len(ref_p) + 1)
        t_new = config.dt * np.arange(1, n + 1)
        rp = np.column_stack([np.interp(t_new, t_rec, ref_p[:, k]) for k in range(3)])
        rv = np.column_stack([np.interp(t_new, t_rec, ref_v[:, k]) for k in range(3)])
        rq = np.repeat(ref_q[:1], n, axis=0) if len(ref_q) else ref_q
        p = prob.pack(x0, rp, rv, rq, f_prev, w_att, mask)
        g = prob.initial_guess(x0) if guess is None else guess
        g[: len(x0)] = x0
        res = prob.solve(p, g)
        times.append(res.solve_time)
        failures += not res.success
        if np.isfinite(res.states).all():
            guess = prob.warm_start(res)
    t = np.array(times) * 1e3
    return {"median_ms": float(np.median(t)), "p99_ms": float(np.percentile(t, 99)), "mean_ms": float(t.mean()),
            "solves": len(t), "failed": failures, "build_s": build, "codegen": prob.codegen_status}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--duration", type=float, default=20.0)
    parser.add_argument("--out", default="benchmarks/results/mpc_solve.json")
    args = parser.parse_args()
    core = pin_to_one_core()

    rtf_geometric, problems, reason, _ = fly(args.duration, "geometric", record=True)
    rtf_none, _, _, solves = fly(args.duration, None, record=False)
    closed = closed_loop_stats(solves, FORMATION_TIME)
    rtf_cascade, _, reason_cascade, solves_cascade = fly(args.duration, None, record=False, policy=CascadeMPCPolicy)
    cascade = {"real_time_factor": rtf_cascade, "end": reason_cascade,
               "closed_loop": closed_loop_stats(solves_cascade, CASCADE_FORMATION_TIME),
               "note": "the paper's structure: outer QP (Np = 4 x 0.1 s) + inner NMPC (Np = 4 x 0.025 s); "
                       "solve time = inner solve + the outer QP when one ran in the same step"}
    print(f"cascade (the paper's loops): {rtf_cascade:.2f}x real time, closed-loop median "
          f"{cascade['closed_loop']['whole_flight']['median_ms']:.2f} ms, p99 "
          f"{cascade['closed_loop']['whole_flight']['p99_ms']:.2f} ms; end: {reason_cascade}")
    print(f"paper experiment on MPC: {rtf_geometric:.2f}x real time (geometric overlap), "
          f"{rtf_none:.2f}x (perception=None); end: {reason}")

    w = closed["whole_flight"]
    print(f"closed loop (both drones): median {w['median_ms']:.2f} ms, p99 {w['p99_ms']:.2f} ms; after formation "
          f"p99 {closed['after_formation']['p99_ms']:.2f} ms")

    results = {}
    for solver, qp, codegen in (("sqp", "hpipm", False), ("sqp", "hpipm", True), ("sqp", "qrqp", False),
                                ("sqp", "qrqp", True), ("ipopt", None, False)):
        for horizon, dt in ((4, 0.05), (10, 0.05), (DEFAULT.horizon, DEFAULT.dt), (20, 0.05)):
            name = f"{solver}{'_' + qp if qp else ''}{'_codegen' if codegen else ''}_N{horizon}"
            extra = {"qp_solver": qp} if qp else {"max_iter": 100}
            results[name] = time_config(problems, MPCConfig(horizon=horizon, dt=dt, solver=solver, codegen=codegen,
                                                            **extra))
            r = results[name]
            print(f"{name:26s} median {r['median_ms']:7.2f} ms  p99 {r['p99_ms']:7.2f} ms  failed {r['failed']}")
    default = results[f"sqp_{DEFAULT.qp_solver}_N{DEFAULT.horizon}"]
    generated = results[f"sqp_{DEFAULT.qp_solver}_codegen_N{DEFAULT.horizon}"]
    payload = {
        "benchmark": "mpc_solve", "machine": machine(), "pinned_core": core, "duration_s": args.duration,
        "protocol": "replay of the follower's problems from a closed-loop flight of the default MPC",
        "default": {"solver": DEFAULT.solver, "qp_solver": DEFAULT.qp_solver, "horizon": DEFAULT.horizon,
                    "dt": DEFAULT.dt, "max_iter": DEFAULT.max_iter, "codegen": DEFAULT.codegen},
        "real_time_factor": {"geometric_overlap": rtf_geometric, "perception_none": rtf_none},
        "closed_loop": closed,
        "cascade": cascade,
        "results": results,
        "targets": {
            "median_ms_default": {"target": 2.0, "measured": default["median_ms"], "met": default["median_ms"] <= 2.0,
                                  "code_generated": generated["median_ms"]},
            "p99_ms_default": {"target": 10.0, "measured": default["p99_ms"], "met": default["p99_ms"] <= 10.0,
                               "code_generated": generated["p99_ms"]},
            "real_time_factor": {"target": 5.0, "measured": rtf_none, "met": rtf_none >= 5.0},
        },
    }
    print("wrote", write_json(args.out, payload))


if __name__ == "__main__":
    main()
