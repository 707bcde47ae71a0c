"""Scale-out, measured: a 16-cell sweep on 1 and 2 Ray workers, the cost of Ray per cell, RLlib sampling rates.

Targets (the Ray issue, on this 2-core machine): 2 workers fly at least 1.7x the cells/min of 1,
and Ray's overhead is under 5% of a cell's time.

- The sweep (``flexrig sweep``'s machinery, :func:`flexrig_env.sweep.run_sweep`): 16 cells of the
  paper's experiment without cameras (``perception = "none"``, seeds 0-15), flown in this process
  one after another (``--workers 1``, no Ray), as Ray tasks on 1 worker and on 2.
- ``--repeats`` rounds (5), each with the three runs back to back, Ray's 1 worker in the middle,
  beside both runs it is compared with, and the order reversed every other round; the ratio of
  2 workers to 1 is the median of the rounds' ratios, every other figure the median over the
  rounds. A shared VM's speed drifts within a minute (the table's range column shows by how
  much), so runs minutes apart, or one run of each, measure the drift as much as the workers.
- Ray's overhead per cell: the sweep's wall time on 1 Ray worker, less what it pays once (measured
  on its own: Ray started as a sweep starts it, its worker's import of the package, Ray's
  shutdown), over 16 cells, against the in-process cell's time (``flexrig fly``'s own work,
  measured the same way with no Ray), per round, then the median.
- RLlib (only with the ``[rllib]`` extra): the sampled env steps/s of ``rllib_ppo_pair.toml``'s PPO
  with 1 and 2 env runners (the sampling time RLlib reports, median over the iterations after the first).

    python benchmarks/scaling.py [--duration 8] [--cells 16] [--repeats 5] [--rllib-iterations 4]

Writes ``benchmarks/results/scaling.json`` and ``scaling.md`` (the README's table; ``python
benchmarks/readme_tables.py`` copies it in). Run it on an otherwise idle machine: both cores are
what it measures.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, os.path.dirname(__file__))
os.environ.setdefault("MUJOCO_GL", "egl")

from _common import machine, write_json

from flexrig_env.runs import atomic_write_text
import flexrig_env.cli  # noqa: F401  (imported before the first round, as ray_fixed_s's worker imports it)
from flexrig_env.sweep import SweepRun, run_sweep
from flexrig_env.sweep_file import read_sweep
from flexrig_env.workers import remote_task, start_ray

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"
TARGET_RATIO, TARGET_OVERHEAD = 1.7, 0.05


def sweep_text(cells: int, duration: float) -> str:
    return (f'scenario = "paper_sinusoid"\n[run]\nduration = {duration}\nperception = "none"\n'
            f"[axes]\nseed = {list(range(cells))}\n")


def _import_fly() -> None:
    from flexrig_env.cli import fly  # noqa: F401  (what a worker imports for its first cell)


def ray_fixed_s() -> float:
    """What a sweep on 1 Ray worker pays once, not per cell: Ray started as a sweep starts it
    (:func:`flexrig_env.workers.start_ray`), the worker's import of the package's flight (a fresh
    process; this one imported it before the first round), and Ray's shutdown."""
    import ray

    start = time.perf_counter()
    start_ray(1, None)
    ray.get(remote_task(_import_fly, 1, None, 0)())
    ray.shutdown()
    return time.perf_counter() - start


def timed_sweep(path: Path, out: Path, workers: int, ray: bool) -> dict:
    """The sweep at ``path`` flown into ``out``: in this process (``flexrig sweep --workers 1``), or
    as Ray tasks on ``workers`` workers (Ray even for one, which ``flexrig sweep`` does not start)."""
    start = time.perf_counter()
    if ray:
        runner = SweepRun(read_sweep(path), out)
        runner.out.mkdir(parents=True, exist_ok=True)
        code = runner.run_ray(runner.pending(), workers, None, lambda run: None)
        payload = runner.write()
    else:
        code, payload = run_sweep(path, out, workers=1, quiet=True)
    wall = time.perf_counter() - start
    statuses = [c["status"] for c in payload["cells"]]
    if code != 0 or any(s not in ("completed", "crashed") for s in statuses):
        raise SystemExit(f"the sweep on {workers} worker(s) did not fly every cell: {statuses}")
    return {"workers": workers, "ray": ray, "cells": len(statuses), "wall_s": wall,
            "cells_per_min": 60 * len(statuses) / wall, "trajectories": {c["cell"]: (out / c["cell"] /
                                                                                  "trajectory.csv").read_bytes()
                                                                     for c in payload["cells"]}}


def rllib_sampling(runners: int, iterations: int) -> dict:
    """Env steps/s sampled by RLlib's PPO on the pair config with ``runners`` env runners."""
    sys.path.insert(0, str(ROOT / "baselines"))
    import ray
    import train_rllib

    cfg = train_rllib.load_config(ROOT / "baselines/configs/rllib_ppo_pair.toml")
    cfg["num_env_runners"] = runners
    train_rllib.start_ray(cfg)
    try:
        algo, _, _ = train_rllib.build(cfg)
        rates, walls = [], []
        for _ in range(iterations):
            result = algo.train()
            steps = result["env_runners"]["num_env_steps_sampled"]
            rates.append(steps / result["timers"]["env_runner_sampling_timer"])
            walls.append(steps / result["time_this_iter_s"])
        algo.stop()
    finally:
        ray.shutdown()
    return {"env_runners": runners, "envs_per_runner": cfg["num_envs_per_env_runner"],
            "sampled_env_steps_per_s": statistics.median(rates[1:]),
            "trained_env_steps_per_s": statistics.median(walls[1:]), "iterations": iterations}


def table(d: dict) -> str:
    s = d["sweep"]
    lines = [f"A sweep of {s['cells']} cells (`paper_sinusoid`, {s['duration_s']:g} s flights without cameras, "
             f"seeds 0-{s['cells'] - 1}), `python benchmarks/scaling.py`; medians over {s['repeats']} rounds of the "
             "three runs back to back:", "",
             "| run | cells/min | wall (s), median | wall (s), range | vs 1 Ray worker (median of rounds) |",
             "|---|---|---|---|---|"]
    for key, label in (("in_process", "in process (`--workers 1`, no Ray)"), ("ray_1", "Ray, 1 worker"),
                       ("ray_2", "Ray, 2 workers")):
        r = s["runs"][key]
        lines.append(f"| {label} | {r['cells_per_min']:.1f} | {r['wall_s']:.1f} | {min(r['walls_s']):.1f}-"
                     f"{max(r['walls_s']):.1f} | {r['vs_ray_1']:.2f}x |")
    o = s["overhead"]
    rounds = ", ".join(f"{x:.2f}x" for x in s["round_ratios"])
    lines += ["", f"2 workers: {s['ratio']:.2f}x the cells/min of 1, the median of the rounds' {rounds} (target >= "
              f"{TARGET_RATIO}x: {'met' if s['ratio'] >= TARGET_RATIO else 'not met'}). Ray's overhead per "
              f"cell: {o['per_cell_s']:.3f} s, {100 * o['fraction']:.1f}% of a cell's {o['cell_s']:.2f} s in process "
              f"(target < {100 * TARGET_OVERHEAD:.0f}%: {'met' if o['fraction'] < TARGET_OVERHEAD else 'not met'}), "
              f"beside {o['ray_fixed_s']:.1f} s once per sweep (Ray's start, its worker's import of the package, "
              "Ray's shutdown). Trajectories byte-identical across "
              f"every run: {'yes' if s['identical'] else 'NO'}."]
    r = d.get("rllib")
    if isinstance(r, dict) and "runs" in r:
        one = r["runs"][0]["sampled_env_steps_per_s"]
        lines += ["", "| RLlib PPO (`rllib_ppo_pair.toml`) | sampled env steps/s | trained env steps/s | vs 1 runner |",
                  "|---|---|---|---|"]
        for run in r["runs"]:
            lines.append(f"| {run['env_runners']} env runner(s) x {run['envs_per_runner']} envs | "
                         f"{run['sampled_env_steps_per_s']:.0f} | {run['trained_env_steps_per_s']:.0f} | "
                         f"{run['sampled_env_steps_per_s'] / one:.2f}x |")
    elif r is not None:
        lines += ["", f"RLlib: {r}"]
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--cells", type=int, default=16)
    parser.add_argument("--duration", type=float, default=8.0, help="seconds of flight per cell")
    parser.add_argument("--repeats", type=int, default=5, help="rounds of the three sweeps (medians over them)")
    parser.add_argument("--rllib-iterations", type=int, default=4)
    parser.add_argument("--out", default=str(RESULTS / "scaling.json"))
    args = parser.parse_args()
    if importlib.util.find_spec("ray") is None:
        print("error: the scaling benchmark needs Ray: pip install 'flexrig-env[ray]'", file=sys.stderr)
        return 2
    if args.repeats < 1:
        parser.error(f"--repeats {args.repeats}: expected at least 1")
    modes = {"in_process": (1, False), "ray_1": (1, True), "ray_2": (2, True)}
    rounds: list[dict] = []
    trajectories = []
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "scaling.toml"
        path.write_text(sweep_text(args.cells, args.duration))
        for i in range(args.repeats):
            order = list(modes) if i % 2 == 0 else list(modes)[::-1]  # Ray's 1 worker beside both others
            runs = {key: timed_sweep(path, Path(tmp) / f"{key}-{i}", *modes[key]) for key in order}
            runs["ray_fixed_s"] = ray_fixed_s()
            trajectories += [runs[key].pop("trajectories") for key in modes]
            rounds.append(runs)
    median = statistics.median
    cell_s = [r["in_process"]["wall_s"] / args.cells for r in rounds]
    per_cell = [(r["ray_1"]["wall_s"] - r["ray_fixed_s"]) / args.cells - c for r, c in zip(rounds, cell_s)]
    round_ratios = [r["ray_1"]["wall_s"] / r["ray_2"]["wall_s"] for r in rounds]
    runs = {}
    for key, (workers, ray) in modes.items():
        walls = [r[key]["wall_s"] for r in rounds]
        runs[key] = {"workers": workers, "ray": ray, "cells": args.cells, "wall_s": median(walls), "walls_s": walls,
                     "cells_per_min": 60 * args.cells / median(walls),
                     "vs_ray_1": median(r["ray_1"]["wall_s"] / r[key]["wall_s"] for r in rounds)}
    result = {
        "machine": machine(),
        "sweep": {"cells": args.cells, "duration_s": args.duration, "repeats": args.repeats, "runs": runs,
                  "ratio": median(round_ratios), "round_ratios": round_ratios,
                  "identical": all(t == trajectories[0] for t in trajectories),
                  "overhead": {"ray_fixed_s": median(r["ray_fixed_s"] for r in rounds), "cell_s": median(cell_s),
                               "per_cell_s": median(per_cell),
                               "fraction": median(per_cell) / median(cell_s)}},
        "targets": {"ratio": TARGET_RATIO, "overhead_fraction": TARGET_OVERHEAD},
    }
    if importlib.util.find_spec("tree") is not None:  # RLlib's own dependency: the [rllib] extra is here
        result["rllib"] = {"runs": [rllib_sampling(n, args.rllib_iterations) for n in (1, 2)]}
    else:
        result["rllib"] = "not measured: RLlib is not installed here (the [rllib] extra, in its own environment)"
    write_json(args.out, result)
    atomic_write_text(Path(args.out).with_suffix(".md"), table(result) + "\n")
    print(table(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
