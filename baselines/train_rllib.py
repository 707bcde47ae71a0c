"""Train RLlib's PPO on the PettingZoo parallel env: the leader and the follower as two policies, or one shared.

    python baselines/train_rllib.py --config baselines/configs/rllib_ppo_pair.toml [--iterations N] [--out DIR]

Needs the ``[rllib]`` extra (RLlib pins its own gymnasium; the README says how to keep it beside the
rest). RLlib trains on the env through its own PettingZoo wrapper (:func:`flexrig_env.rllib.make_env`),
on RLlib's new API stack; ``policies = "per_agent"`` gives each drone its own RLModule,
``"shared"`` one module that flies both. ``num_env_runners`` env runners sample (each a Ray
actor of one CPU; 0 samples in this process) while the learner updates here.

Writes into ``--out`` (default ``runs/train/<config name>``): the config used, ``progress.csv``
(one row per iteration: steps sampled, wall time, mean episode return and length, each agent's
mean return), algorithm checkpoints (``checkpoints/iter_NNNN``, every ``checkpoint_every``
iterations and the last one, each with ``flexrig_env.json``: agent -> module and the env each was
trained for) and ``evaluation.json``: the trained modules flown through
:class:`flexrig_env.rllib.RLlibPolicy` on held-out seeds (1000-1009 unless ``[evaluation] seeds``),
which no training episode used (RLlib seeds its training envs from ``seed``). ``--evaluate CKPT``
only writes the evaluation of a checkpoint.
"""

from __future__ import annotations

import argparse
import csv
import io
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from flexrig_env.runs import atomic_write_text, write_json
from flexrig_env.scenario import dump_toml, tomllib

KEYS = {"algorithm", "env_id", "policies", "iterations", "seed", "num_env_runners", "num_envs_per_env_runner",
        "checkpoint_every", "policy_output_scale", "init_from", "env", "training", "model", "evaluation"}
ROOT = Path(__file__).resolve().parent.parent
POLICIES = ("per_agent", "shared")
EVAL_SEEDS = list(range(1000, 1010))  # the benchmark's in-formation seeds; training seeds start at `seed`
SHARED_MODULE = "shared"
SUMMARY = ("baseline_rmse", "roll_mad", "pitch_mad", "yaw_mad", "leader_path_rmse", "steps")


def _whole(value: Any, low: int) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= low


def load_config(path: str | Path) -> dict:
    """The config at ``path``, every key checked before anything is built (a typo fails naming its key)."""
    path = Path(path)
    try:
        cfg = tomllib.loads(path.read_text())
    except OSError as exc:
        raise ValueError(f"{path}: cannot read the config ({exc.strerror})") from None
    unknown = set(cfg) - KEYS
    if unknown:
        raise ValueError(f"{path}: unknown key(s) {sorted(unknown)}; expected some of {sorted(KEYS)}")
    if cfg.get("algorithm", "PPO").upper() != "PPO":
        raise ValueError(f"{path}: algorithm = {cfg['algorithm']!r}; train_rllib.py trains 'PPO'")
    if cfg.get("env_id", "flexrig_formation_v0") != "flexrig_formation_v0":
        raise ValueError(f"{path}: env_id = {cfg['env_id']!r}; RLlib trains the parallel env 'flexrig_formation_v0'")
    if cfg.get("policies", "per_agent") not in POLICIES:
        raise ValueError(f"{path}: policies = {cfg['policies']!r}; expected one of {list(POLICIES)}")
    for key, low in (("iterations", 1), ("seed", 0), ("num_env_runners", 0), ("num_envs_per_env_runner", 1),
                     ("checkpoint_every", 1)):
        if key in cfg and not _whole(cfg[key], low):
            raise ValueError(f"{path}: {key} = {cfg[key]!r}; expected a whole number >= {low}")
    if "init_from" in cfg:
        init_checkpoint(cfg["init_from"], path)  # exists, and is an RLlib algorithm checkpoint
    scale = cfg.get("policy_output_scale", 1.0)
    if not (isinstance(scale, (int, float)) and not isinstance(scale, bool) and 0 < scale <= 1):
        raise ValueError(f"{path}: policy_output_scale = {scale!r}; expected a number in (0, 1]")
    for key in ("env", "training", "model", "evaluation"):
        if not isinstance(cfg.get(key, {}), dict):
            raise ValueError(f"{path}: [{key}] must be a table")
    seeds = cfg.get("evaluation", {}).get("seeds", EVAL_SEEDS)
    if not (isinstance(seeds, list) and seeds and all(_whole(s, 0) for s in seeds)):
        raise ValueError(f"{path}: [evaluation] seeds must be a non-empty list of whole numbers >= 0")
    unknown = set(cfg.get("evaluation", {})) - {"seeds"}
    if unknown:
        raise ValueError(f"{path}: [evaluation] unknown key(s) {sorted(unknown)}; expected seeds")
    for table, known in (("training", _training_keys()), ("model", _model_keys())):
        unknown = set(cfg.get(table, {})) - known
        if unknown:
            raise ValueError(f"{path}: [{table}] unknown key(s) {sorted(unknown)} (not RLlib's "
                             f"{'PPOConfig.training' if table == 'training' else 'DefaultModelConfig'} options)")
    return cfg


def init_checkpoint(name: Any, where: Any) -> Path:
    """``init_from``'s algorithm checkpoint: the path from the working directory, else from the
    clone's root (a shipped checkpoint, or an earlier run under ``runs/train/``)."""
    from flexrig_env import rllib

    if not isinstance(name, str):
        raise ValueError(f"{where}: init_from = {name!r}; expected the path of an RLlib checkpoint directory")
    path = Path(name)
    if not path.is_absolute() and not path.exists():
        path = ROOT / path
    if not rllib.is_checkpoint(str(path)):
        raise ValueError(f"{where}: init_from: no RLlib checkpoint at {name!r} (nor under {ROOT}); the run it "
                         "starts from must be trained first")
    return path


def warm_start(algo, cfg: dict, agent_module: dict[str, str]) -> None:
    """Each module starts from ``init_from``'s module for the same agents (a shared checkpoint's one
    module for every drone's module), optimiser afresh; the env runners get the weights."""
    from ray.rllib.core.rl_module.rl_module import RLModule

    from flexrig_env import rllib

    source = init_checkpoint(cfg["init_from"], "init_from")
    mapping = (rllib.read_description(source) or {}).get("policy_mapping", {})
    states = {}
    for agent, module_id in agent_module.items():
        from_id = mapping.get(agent, module_id)
        folder = source.joinpath(*rllib.MODULES, from_id).resolve()
        if not folder.is_dir():
            raise ValueError(f"init_from {cfg['init_from']!r} has no module {from_id!r} for agent {agent!r}")
        states[module_id] = RLModule.from_checkpoint(folder).get_state()

    def load(learner) -> None:
        for module_id, state in states.items():
            learner.module[module_id].set_state(state)

    algo.learner_group.foreach_learner(load)
    algo.env_runner_group.sync_weights(from_worker_or_learner_group=algo.learner_group, inference_only=True)


def _training_keys() -> set[str]:
    """PPOConfig.training's keyword arguments (and its base classes'); learner_class and
    learner_connector are ours."""
    import inspect

    from ray.rllib.algorithms.algorithm_config import AlgorithmConfig
    from ray.rllib.algorithms.ppo import PPOConfig

    keys = set()
    for method in (PPOConfig.training, AlgorithmConfig.training):
        keys |= {p.name for p in inspect.signature(method).parameters.values() if p.kind == p.KEYWORD_ONLY}
    return keys - {"learner_class", "learner_connector"}


def _model_keys() -> set[str]:
    import dataclasses

    from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig

    return {f.name for f in dataclasses.fields(DefaultModelConfig)}


def env_kwargs(cfg: dict) -> dict:
    kwargs = dict(cfg.get("env", {}))
    if kwargs.get("perception") == "none":
        kwargs["perception"] = None
    return kwargs


def mapping(cfg: dict, agents: list[str]) -> dict[str, str]:
    """Agent -> RLModule id."""
    shared = cfg.get("policies", "per_agent") == "shared"
    return {a: SHARED_MODULE if shared else a for a in agents}


def build(cfg: dict):
    """The PPO algorithm of ``cfg`` (Ray started beforehand) and the agent -> module mapping."""
    import flexrig_env
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig
    from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec

    from flexrig_env import rllib
    from flexrig_env.rllib_connectors import OrderedPPOTorchLearner

    kwargs = env_kwargs(cfg)
    probe = flexrig_env.parallel_env(**kwargs)  # the agents, and a bad [env] key fails here, naming it
    agents = list(probe.possible_agents)
    probe.close()
    agent_module = mapping(cfg, agents)
    modules = sorted(set(agent_module.values()))  # a fixed order: each module's initial weights follow it
    name = rllib.register()
    config = (
        PPOConfig()
        .environment(name, env_config=kwargs)
        .framework("torch")
        .env_runners(num_env_runners=int(cfg.get("num_env_runners", 1)),
                     num_envs_per_env_runner=int(cfg.get("num_envs_per_env_runner", 1)),
                     num_cpus_per_env_runner=1)
        .multi_agent(policies=modules, policy_mapping_fn=lambda agent_id, *args, **kw: agent_module[agent_id])
        .rl_module(rl_module_spec=MultiRLModuleSpec(rl_module_specs={m: RLModuleSpec() for m in modules}),
                   model_config=DefaultModelConfig(**cfg.get("model", {})))
        .training(learner_class=OrderedPPOTorchLearner, **cfg.get("training", {}))
        .debugging(seed=int(cfg.get("seed", 0)))
    )
    algo = config.build_algo()
    if cfg.get("init_from"):
        warm_start(algo, cfg, agent_module)
    else:
        scale_policy_output(algo, float(cfg.get("policy_output_scale", 1.0)))
    return algo, agent_module, config


def scale_policy_output(algo, scale: float) -> None:
    """Scale the weights of each module's last policy layer by ``scale`` and zero its bias, then send
    the weights to the env runners: the first actions start near zero (SB3 initializes that layer
    with an orthogonal gain of 0.01, RLlib with torch's default, whose first actions fly off)."""
    if scale == 1.0:
        return
    import torch

    def shrink(learner) -> None:
        for module_id in learner.module.keys():
            last = [m for m in learner.module[module_id].pi.modules() if isinstance(m, torch.nn.Linear)][-1]
            with torch.no_grad():
                last.weight.mul_(scale)
                last.bias.zero_()

    algo.learner_group.foreach_learner(shrink)
    algo.env_runner_group.sync_weights(from_worker_or_learner_group=algo.learner_group, inference_only=True)


def _pick(result: dict, *keys: str) -> Any:
    for key in keys:
        node: Any = result
        for part in key.split("/"):
            node = node.get(part) if isinstance(node, dict) else None
        if node is not None:
            return node
    return None


def progress_row(iteration: int, result: dict, wall: float, agents: list[str]) -> dict[str, Any]:
    """One row of ``progress.csv`` from an RLlib training result."""
    runners = result.get("env_runners", {})
    agent_steps = _pick(result, "num_agent_steps_sampled_lifetime", "env_runners/num_agent_steps_sampled_lifetime")
    returns = runners.get("agent_episode_returns_mean", {}) or {}
    row = {"iteration": iteration, "wall_s": round(wall, 2),
           "env_steps": _pick(result, "num_env_steps_sampled_lifetime", "env_runners/num_env_steps_sampled_lifetime"),
           "agent_steps": sum(agent_steps.values()) if isinstance(agent_steps, dict) else agent_steps,
           "episodes": _pick(result, "env_runners/num_episodes_lifetime"),
           "episode_return_mean": runners.get("episode_return_mean"),
           "episode_len_mean": runners.get("episode_len_mean"),
           "sample_s": _pick(result, "timers/env_runner_sampling_timer"),
           "learn_s": _pick(result, "timers/learner_update_timer")}
    for agent in agents:
        value = returns.get(agent)
        row[f"{agent}_return_mean"] = sum(value.values()) / len(value) if isinstance(value, dict) else value
    return row


def write_progress(path: Path, rows: list[dict]) -> None:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: ("" if v is None or (isinstance(v, float) and math.isnan(v)) else v)
                         for k, v in row.items()})
    atomic_write_text(path, buf.getvalue())


def save(algo, config, cfg: dict, agent_module: dict[str, str], folder: Path) -> Path:
    """An algorithm checkpoint with the env description of every agent beside RLlib's files."""
    import flexrig_env
    from flexrig_env import checkpoint, rllib

    import shutil

    # written beside its place and moved there whole: an interrupted save leaves no half checkpoint
    partial = folder.with_name(f".{folder.name}.saving").resolve()  # pyarrow, under RLlib: absolute paths only
    shutil.rmtree(partial, ignore_errors=True)
    algo.save_to_path(str(partial))
    env = flexrig_env.parallel_env(**env_kwargs(cfg))
    try:
        descriptions = {a: checkpoint.describe(env, a, env_id="flexrig_formation_v0", algorithm="PPO")
                        for a in agent_module}
    finally:
        env.close()
    rllib.write_description(partial, agent_module, descriptions, normalize_actions=bool(config.normalize_actions),
                            clip_actions=bool(config.clip_actions))
    shutil.rmtree(folder, ignore_errors=True)
    os.replace(partial, folder)
    return folder


def evaluate(cfg: dict, path: Path, out: Path, episodes: int | None = None) -> dict:
    """The checkpoint's modules flying both drones on the held-out seeds; ``evaluation.json`` in ``out``."""
    import flexrig_env
    from flexrig_env.policies import RLlibPolicy, rollout

    env = flexrig_env.parallel_env(**env_kwargs(cfg))
    seeds = [int(s) for s in cfg.get("evaluation", {}).get("seeds", EVAL_SEEDS)][:episodes]
    try:
        policies = {a: RLlibPolicy.load(path, a, env=env) for a in env.possible_agents}
        results = rollout(env, policies, seeds)
    finally:
        env.close()
    summary: dict[str, Any] = {}
    for key in SUMMARY:
        values = [r[key] for r in results if r.get(key) is not None]
        summary[key] = float(np.mean(values)) if values else None
    summary["crashes"] = sum(r["outcome"] == "crashed" for r in results)
    write_json(out / "evaluation.json", {"checkpoint": str(path), "scenario": env.scenario.name, "seeds": seeds,
                                         "policies": cfg.get("policies", "per_agent"), "episodes": results,
                                         "mean": summary})
    return summary


def start_ray(cfg: dict) -> None:
    """A local Ray for this run: one CPU per env runner beside the learner's, the env set up in each."""
    import ray

    from flexrig_env.workers import ray_env_vars

    env_vars = {**ray_env_vars(), "OMP_NUM_THREADS": "1", "PYTHONHASHSEED": "0"}
    ray.init(address="local", num_cpus=int(cfg.get("num_env_runners", 1)) + 1, include_dashboard=False,
             log_to_driver=False, configure_logging=False, runtime_env={"env_vars": env_vars})


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--config", required=True)
    parser.add_argument("--iterations", type=int, help="override the config's iterations (e.g. a smoke test)")
    parser.add_argument("--out", default=None)
    parser.add_argument("--evaluate", metavar="CKPT", help="fly checkpoint CKPT on the held-out seeds, write "
                        "evaluation.json into --out (default: beside the checkpoints) and exit")
    parser.add_argument("--eval-episodes", type=int, default=None, help="held-out episodes (default: every seed)")
    args = parser.parse_args(argv)
    for name in ("iterations", "eval_episodes"):
        if getattr(args, name) is not None and getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1")
    try:
        from ray.rllib.algorithms.ppo import PPOConfig  # noqa: F401
    except ImportError:
        print("error: train_rllib.py needs RLlib: pip install 'flexrig-env[rllib]'", file=sys.stderr)
        return 2
    try:
        cfg = load_config(args.config)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out or f"runs/train/{Path(args.config).stem}")
    if args.evaluate:
        summary = evaluate(cfg, Path(args.evaluate), Path(args.out) if args.out else Path(args.evaluate).parent.parent,
                           args.eval_episodes)
        print(f"{args.evaluate}: held-out mean {summary}")
        return 0
    iterations = args.iterations or int(cfg.get("iterations", 100))
    every = int(cfg.get("checkpoint_every", max(iterations // 5, 1)))
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "config.toml", dump_toml({**cfg, "iterations": iterations}))

    import ray
    from tqdm import tqdm

    start_ray(cfg)
    try:
        algo, agent_module, config = build(cfg)
        rows, start, last = [], time.perf_counter(), None
        with tqdm(total=iterations, unit="iter") as bar:
            for i in range(1, iterations + 1):
                result = algo.train()
                rows.append(progress_row(i, result, time.perf_counter() - start, list(agent_module)))
                write_progress(out / "progress.csv", rows)
                bar.update(1)
                bar.set_postfix_str(f"return {rows[-1]['episode_return_mean'] or float('nan'):.1f}, "
                                    f"steps {rows[-1]['env_steps']}")
                if i % every == 0 or i == iterations:
                    last = save(algo, config, cfg, agent_module, out / "checkpoints" / f"iter_{i:04d}")
        algo.stop()
    finally:
        ray.shutdown()
    summary = evaluate(cfg, last, out, args.eval_episodes)
    print(f"trained RLlib PPO for {iterations} iterations ({rows[-1]['env_steps']} env steps, "
          f"{rows[-1]['wall_s']:.0f} s); held-out mean {summary}; wrote {out}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
