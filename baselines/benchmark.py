"""MPC vs RL: every follower policy on the same seeds and scenario, beside the same leader.

    python baselines/benchmark.py [--episodes 10] [--map-episodes 1] [--out baselines/results]

The main table is the paper's whole experiment (``paper_sinusoid``: the follower takes off from the
floor 4 m behind the leader, yaw pi/2, joins its slot and holds it over the 40 s sinusoid) beside
the NMPC leader: the NMPC, the paper's cascade, the reference controller, the take-off PPO follower
(``ppo_follower_takeoff.zip``), the robust one (``ppo_follower_robust.zip``, trained with domain
randomization) when shipped, and random actions, each on held-out seeds 5000+: crashes, time to
formation (within 5 cm and 0.05 rad for 1 s), its ratio to the NMPC's, the formation figures after
it, compute per step; the SfM map's accuracy (median distance to the true surfaces after one rigid
alignment, and as built) on the first ``--map-episodes`` seeds, the rendered images through the
real pipeline. Then the same followers under the robustness benchmark's disturbances: 3 m/s side
wind with 1 m/s turbulence, and one follower rotor at 80%, beside the offset-free NMPC leader, with
the NMPC and the reference controller in their offset-free forms (``MPCConfig.for_disturbances``,
the integral gain). Every follower flies the ``thrust_rates`` interface that the learned ones were
trained for.

The tables after them hold the formation from its start (``paper_in_formation``). The follower is
flown by the MPC, the reference controller, random actions and each SB3
checkpoint found in ``baselines/checkpoints/`` (``ppo_follower.zip``, ``sac_follower.zip``); the
leader by the reference controller (as in ``FlexRig/Follower-v0``, where the RL followers were
trained). Scenario ``paper_in_formation`` (the paper's path, starting in formation), action type
``thrust_rates``, held-out seeds 1000+. Writes ``benchmark.md`` (a Markdown table), ``benchmark.json``
and ``benchmark.png`` (box plots of the metrics per policy), plus ``learning_curves.png`` for the
checkpoints whose ``progress.csv`` lies beside them.

A second table flies both drones with one kind of policy (MPC + MPC, reference + reference, the
shared PPO policy of ``ppo_shared.zip`` on both, and, where RLlib is installed (the ``[rllib]``
extra), the RLlib pair of ``checkpoints/rllib_ppo_pair/``: a module for each drone), on the same
seeds, and adds the leader's path-tracking RMSE.
"""

from __future__ import annotations

import argparse
import csv
import importlib.util
import os
import sys
import time
from pathlib import Path

import numpy as np

import flexrig_env
from flexrig_env.policies import MPCPolicy, RandomPolicy, ReferenceController, RLlibPolicy, SB3Policy, rollout
from flexrig_env.runs import atomic_write_text, save_figure, write_json
from flexrig_env.workers import map_tasks

HERE = Path(__file__).resolve().parent
SEEDS_FROM = 1000
PAPER_SEEDS_FROM = 5000  # the take-off rows': seeds no training run, checkpoint choice or tuning has seen
METRICS = ("baseline_rmse", "roll_mad", "pitch_mad", "yaw_mad", "follower_position_rmse", "overlap_min")
PAPER_METRICS = ("time_to_formation", "map_aligned_median", "map_world_median")
DISTURBED = {  # levels of the robustness benchmark (benchmarks/robustness.py): the wind case, a weak rotor
    "wind 3 m/s + turbulence 1 m/s": {"wind": [0.0, 3.0, 0.0], "turbulence": 1.0},
    "follower rotor at 80%": {"rotor_efficiency": {"follower": [1.0, 1.0, 1.0, 0.8]}},
}


def followers(env) -> dict:
    out = {"mpc": lambda: MPCPolicy(env, "follower"), "reference": lambda: ReferenceController(env, "follower"),
           "random": lambda: RandomPolicy(env, "follower")}
    for name in ("ppo", "sac"):
        ckpt = HERE / "checkpoints" / f"{name}_follower.zip"
        if ckpt.exists():
            out[name] = lambda ckpt=ckpt: SB3Policy.load(ckpt, env=env, agent="follower")  # checked against env
    return out


def paper_followers(env, disturbed: bool = False) -> dict:
    """The followers of the paper's experiment; ``disturbed``: the NMPC offset-free and the reference
    controller with its integral action (what holds a formation in wind)."""
    from flexrig_env.controllers import CascadeMPCPolicy, MPCConfig
    from flexrig_env.controllers.reference import DISTURBANCE_INTEGRAL_GAIN

    config = MPCConfig.for_disturbances() if disturbed else None
    gain = DISTURBANCE_INTEGRAL_GAIN if disturbed else 0.0
    out = {"mpc": lambda: MPCPolicy(env, "follower", config=config),
           "cascade": lambda: CascadeMPCPolicy(env, "follower"),
           "reference": lambda: ReferenceController(env, "follower", integral_gain=gain)}
    for name in ("ppo_takeoff", "ppo_robust"):
        ckpt = HERE / "checkpoints" / f"ppo_follower_{name[4:]}.zip"
        if ckpt.exists():
            out[name] = lambda ckpt=ckpt: SB3Policy.load(ckpt, env=env, agent="follower")
    out["random"] = lambda: RandomPolicy(env, "follower")
    return out


def paper_flights(name: str, seeds: list[int], disturbances: dict | None, duration: float | None,
                  perception: str) -> list[dict]:
    """Follower ``name`` of :func:`paper_followers` beside the NMPC leader on ``paper_sinusoid``
    (with ``disturbances``): one episode per seed; with ``perception="sfm"`` each episode carries
    the map's medians two ways (after one rigid alignment, and as built). A Ray task's job."""
    from flexrig_env.controllers import MPCConfig, MPCPolicy
    from flexrig_env.scenario import Scenario

    base = flexrig_env.builtin_scenario("paper_sinusoid")
    base = base.replace(duration=duration) if duration else base
    scenario = Scenario.from_dict({**base.to_dict(), "disturbances": disturbances}) if disturbances else base
    config = MPCConfig.for_disturbances() if disturbances else None
    env = flexrig_env.parallel_env(scenario=scenario, action_type="thrust_rates", perception=perception)
    pair = {"leader": MPCPolicy(env, "leader", config=config),
            "follower": paper_followers(env, disturbed=bool(disturbances))[name]()}
    episodes = []
    for seed in seeds:
        episode, = rollout(env, pair, [seed])
        if perception == "sfm":  # the same flight again, rendered: only its map is kept, and what it flew
            report = env.map_report()
            episode = {"seed": seed, "map_aligned_median": report["aligned"]["median"],
                       "map_world_median": report["world_frame"]["median"],
                       "map_flight": {"outcome": episode["outcome"], "steps": episode["steps"]}}
        episodes.append(episode)
    env.close()
    return episodes


def _paper_job(job: tuple) -> list[dict]:
    return paper_flights(*job)


def paper_experiment(seeds: list[int], map_seeds: list[int], duration: float | None, workers: int,
                     address: str | None = None) -> dict:
    """Every follower of :func:`paper_followers` in still air and under each of :data:`DISTURBED`,
    the flights spread over ``workers`` Ray workers (or the cluster at ``address``): per condition,
    the episodes and summary rows of each follower; the still-air episodes of ``map_seeds`` with the
    SfM map's medians."""
    conditions = {"still air": None, **DISTURBED}
    names = list(paper_followers(None))
    jobs = [("still air", name, "sfm") for name in names if map_seeds]  # the longest first
    jobs += [(label, name, "geometric") for label in conditions for name in names]
    done = list(map_tasks(_paper_job, [(name, map_seeds if perception == "sfm" else seeds, conditions[label],
                                        duration, perception) for label, name, perception in jobs],
                          workers, address, paths=[HERE]))
    out = {label: {"episodes": {}, "summary": {}} for label in conditions}
    for (label, name, perception), episodes in zip(jobs, done):
        if perception == "geometric":
            out[label]["episodes"][name] = episodes
    for (label, name, perception), episodes in zip(jobs, done):
        if perception == "sfm":
            for mapped in episodes:
                flown = next(e for e in out[label]["episodes"][name] if e["seed"] == mapped["seed"])
                if mapped["map_flight"] != {"outcome": flown["outcome"], "steps": flown["steps"]}:
                    print(f"warning: {name} seed {mapped['seed']} flew otherwise with cameras: {mapped['map_flight']}",
                          flush=True)  # perception does not act on the physics: this would be a bug
                flown.update(mapped)
    for label, result in out.items():
        rows = result["summary"]
        for name, episodes in result["episodes"].items():
            rows[name] = summarise(episodes, metrics=(*METRICS, *PAPER_METRICS))
            r = rows[name]
            print(f"{label:30s} {name:12s} crashes {r['crashes']}/{r['episodes']}, formation reached "
                  f"{r['time_to_formation_n']} (median {r['time_to_formation']} s), baseline RMSE {r['baseline_rmse']}",
                  flush=True)
    return out


def pairs(env) -> dict:
    """Both drones flown by one kind of policy."""
    out = {"mpc": lambda: {a: MPCPolicy(env, a) for a in env.possible_agents},
           "reference": lambda: {a: ReferenceController(env, a) for a in env.possible_agents}}
    ckpt = HERE / "checkpoints" / "ppo_shared.zip"
    if ckpt.exists():
        def shared():
            policy = SB3Policy.load(ckpt, env=env, agent="leader")  # one network for both drones
            return {a: policy for a in env.possible_agents}
        out["ppo_shared"] = shared
    rllib_ckpt = HERE / "checkpoints" / "rllib_ppo_pair"
    if rllib_ckpt.exists() and importlib.util.find_spec("tree") is not None:  # RLlib's own dependency
        out["rllib_pair"] = lambda: {a: RLlibPolicy.load(rllib_ckpt, a, env=env) for a in env.possible_agents}
    elif rllib_ckpt.exists():
        print("the RLlib pair is not flown: RLlib is not installed here (pip install 'flexrig-env[rllib]', in its "
              "own environment)", file=sys.stderr)
    return out


def summarise(results: list[dict], agents: tuple[str, ...] = ("follower",), metrics: tuple[str, ...] = METRICS
              ) -> dict:
    """Medians of ``metrics`` over the episodes that have them (with their count, ``<metric>_n``),
    the crashes, the mean return and compute per step."""
    row = {"episodes": len(results), "crashes": sum(r["termination_reason"] is not None for r in results),
           "return": float(np.mean([sum(r["return"][a] for a in agents) for r in results])),
           "compute_ms": float(np.mean([sum(r["compute_ms_per_step"][a] for a in agents) for r in results]))}
    for m in (*metrics, "leader_path_rmse"):
        vals = [r[m] for r in results if r.get(m) is not None]
        row[m] = float(np.median(vals)) if vals else None
        row[f"{m}_n"] = len(vals)
    return row


def f(v, fmt="{:.4f}") -> str:
    """A table cell: ``v`` formatted, ``n/a`` for a figure that does not exist."""
    return "n/a" if v is None else fmt.format(v)


def table(rows: dict[str, dict], first: str = "follower", leader_column: bool = False) -> str:
    head = (f"| {first} | episodes | crashes | mean return | baseline RMSE (m) | roll MAD | pitch MAD | yaw MAD (rad) "
            "| overlap min | compute (ms/step) | baseline RMSE / MPC's |"
            + (" leader path RMSE (m) |" if leader_column else ""))
    lines = [head, "|" + "---|" * (12 if leader_column else 11)]
    ref = rows.get("mpc", {}).get("baseline_rmse")

    for name, r in rows.items():
        ratio = None if (r["baseline_rmse"] is None or not ref) else r["baseline_rmse"] / ref
        lines.append(f"| {name} | {r['episodes']} | {r['crashes']} | {r['return']:.1f} | {f(r['baseline_rmse'])} | "
                     f"{f(r['roll_mad'])} | {f(r['pitch_mad'])} | {f(r['yaw_mad'])} | "
                     f"{f(r['overlap_min'], '{:.2f}')} | {r['compute_ms']:.2f} | {f(ratio, '{:.1f}x')} |"
                     + (f" {f(r['leader_path_rmse'])} |" if leader_column else ""))
    return "\n".join(lines) + "\n"


def paper_table(rows: dict[str, dict], maps: bool) -> str:
    """The paper experiment's table: time to formation and its ratio to the NMPC's beside the
    formation figures (medians over the episodes that reached it), and the map's when flown."""
    head = ("| follower | episodes | crashes | formation reached | time to formation (s) | / MPC's | baseline RMSE (m) "
            "| roll MAD | pitch MAD | yaw MAD (rad) | overlap min | compute (ms/step) |"
            + (" map median aligned / as built (m) |" if maps else ""))
    lines = [head, "|" + "---|" * (13 if maps else 12)]
    ref = rows.get("mpc", {}).get("time_to_formation")

    for name, r in rows.items():
        t = r["time_to_formation"]
        ratio = None if (t is None or not ref) else t / ref
        lines.append(f"| {name} | {r['episodes']} | {r['crashes']} | {r['time_to_formation_n']} | {f(t, '{:.2f}')} | "
                     f"{f(ratio, '{:.1f}x')} | {f(r['baseline_rmse'])} | {f(r['roll_mad'])} | {f(r['pitch_mad'])} | "
                     f"{f(r['yaw_mad'])} | {f(r['overlap_min'], '{:.2f}')} | {r['compute_ms']:.2f} |"
                     + (f" {f(r['map_aligned_median'], '{:.3f}')} / {f(r['map_world_median'], '{:.3f}')} |"
                        if maps else ""))
    return "\n".join(lines) + "\n"


def plots(out: Path, per_policy: dict[str, list[dict]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 4))
    for ax, metric, label in zip(axes, ("baseline_rmse", "yaw_mad", "follower_position_rmse"),
                                 ("baseline RMSE (m)", "yaw MAD (rad)", "follower position RMSE (m)")):
        names = [n for n, rs in per_policy.items() if any(r.get(metric) is not None for r in rs)]
        data = [[r[metric] for r in per_policy[n] if r.get(metric) is not None] for n in names]
        if data:
            ax.boxplot(data, tick_labels=names)
        ax.set_yscale("log")
        ax.set_title(label)
    save_figure(fig, out / "benchmark.png")
    plt.close(fig)
    curves = [(n, HERE / "checkpoints" / f"{n}_progress.csv")
              for n in ("ppo_follower", "sac_follower", "ppo_shared", "ppo_follower_takeoff", "ppo_follower_robust")]
    curves = [(n, p) for n, p in curves if p.exists()]
    if curves:
        fig, ax = plt.subplots(figsize=(7, 4))
        for name, path in curves:
            with open(path, newline="") as fh:
                rows = [r for r in csv.DictReader(fh) if r.get("rollout/ep_rew_mean")]
            ax.plot([float(r["time/total_timesteps"]) for r in rows], [float(r["rollout/ep_rew_mean"]) for r in rows],
                    label=name)
        ax.set_xlabel("environment steps (drone-steps for ppo_shared)")
        ax.set_ylabel("mean episode return")
        ax.legend()
        save_figure(fig, out / "learning_curves.png")
        plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--duration", type=float, default=None, help="seconds per episode (default: the scenario's)")
    parser.add_argument("--map-episodes", type=int, default=1,
                        help="seeds of the paper's experiment flown again with the SfM map (0: none)")
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1),
                        help="Ray workers flying the paper experiment's flights (default: 2, one per core here; 1: "
                        "no Ray, in turn here)")
    parser.add_argument("--address", default=None, help="a running Ray cluster (ray start --head; or auto) to fly "
                        "the paper experiment's flights on")
    parser.add_argument("--out", default=str(HERE / "results"))
    args = parser.parse_args(argv)
    if args.episodes < 1 or not 0 <= args.map_episodes <= args.episodes or args.workers < 1:
        parser.error("--episodes and --workers must be >= 1, --map-episodes in [0, --episodes]")
    scenario = flexrig_env.builtin_scenario("paper_in_formation")
    if args.duration:
        scenario = scenario.replace(duration=args.duration)
    env = flexrig_env.parallel_env(scenario=scenario, action_type="thrust_rates", perception="geometric")
    seeds = list(range(SEEDS_FROM, SEEDS_FROM + args.episodes))
    start = time.perf_counter()
    paper_seeds = list(range(PAPER_SEEDS_FROM, PAPER_SEEDS_FROM + args.episodes))
    paper = paper_experiment(paper_seeds, paper_seeds[:args.map_episodes], args.duration, args.workers, args.address)
    per_policy, rows = {}, {}
    for name, make in followers(env).items():
        pol = {"leader": ReferenceController(env, "leader"), "follower": make()}
        per_policy[name] = rollout(env, pol, seeds)
        rows[name] = summarise(per_policy[name])
        print(f"{name:10s} {rows[name]}")
    per_pair, pair_rows = {}, {}
    for name, make in pairs(env).items():
        per_pair[name] = rollout(env, make(), seeds)
        pair_rows[name] = summarise(per_pair[name], agents=tuple(env.possible_agents))
        print(f"both {name:10s} {pair_rows[name]}")
    out = Path(args.out)
    md = ("The paper's experiment (`paper_sinusoid`: take-off, join, hold) beside the NMPC leader:\n\n"
          + paper_table(paper["still air"]["summary"], maps=args.map_episodes > 0))
    for label in DISTURBED:
        md += (f"\nThe same, {label} (beside the offset-free NMPC leader):\n\n"
               + paper_table(paper[label]["summary"], False))
    md += ("\nHolding the formation from its start (`paper_in_formation`), beside the reference leader:\n\n"
           + table(rows)
           + "\nBoth drones flown by the same kind of policy (return and compute summed over the two):\n\n"
          + table(pair_rows, first="both drones", leader_column=True))
    atomic_write_text(out / "benchmark.md", md)
    write_json(out / "benchmark.json", {"paper_seeds": paper_seeds,
                                        "paper_experiment": {label: {"disturbances": DISTURBED.get(label), **result}
                                                             for label, result in paper.items()},
                                        "scenario": scenario.name, "seeds": seeds, "summary": rows,
                                        "episodes": per_policy, "pairs_summary": pair_rows, "pairs_episodes": per_pair,
                                        "wall_s": time.perf_counter() - start})
    plots(out, per_policy)
    print(md)
    print(f"wrote {out}/ in {time.perf_counter() - start:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
