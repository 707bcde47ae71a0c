"""Train an SB3 baseline from a config file.

    python baselines/train.py --config baselines/configs/ppo_follower.toml [--timesteps N] [--out runs/train/ppo]

Writes into ``--out``: the final model (``<config name>.zip``, e.g. ``ppo_follower.zip``), periodic
checkpoints, the config used, SB3's progress log (``progress.csv``; TensorBoard event files too
when tensorboard is installed) and ``evaluation.json`` (the trained policy flown on held-out seeds
by ``flexrig_env.policies.rollout``).
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
from pathlib import Path

import numpy as np

import flexrig_env  # noqa: F401  (registers the FlexRig/ Gymnasium ids)
from flexrig_env.runs import atomic_write_text, write_json
from flexrig_env.scenario import dump_toml, tomllib

EVAL_SEEDS = range(1000, 1003)  # never used in training (training seeds start at the config's seed)


def load_config(path: str | Path) -> dict:
    cfg = tomllib.loads(Path(path).read_text())
    for key in ("algorithm", "env_id", "total_timesteps"):
        if key not in cfg:
            raise ValueError(f"{path}: missing key {key!r}")
    return cfg


def env_kwargs(cfg: dict) -> dict:
    kwargs = dict(cfg.get("env", {}))
    if kwargs.get("perception") == "none":
        kwargs["perception"] = None
    return kwargs


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--config", required=True)
    parser.add_argument("--timesteps", type=int, help="override total_timesteps (e.g. a smoke test)")
    parser.add_argument("--out", default=None)
    parser.add_argument("--eval-episodes", type=int, default=len(EVAL_SEEDS))
    args = parser.parse_args(argv)

    import gymnasium
    import stable_baselines3 as sb3
    from stable_baselines3.common.callbacks import CheckpointCallback
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.logger import configure

    cfg = load_config(args.config)
    total = args.timesteps or int(cfg["total_timesteps"])
    out = Path(args.out or f"runs/train/{Path(args.config).stem}")
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "config.toml", dump_toml({**cfg, "total_timesteps": total}))

    kwargs = env_kwargs(cfg)
    venv = make_vec_env(cfg["env_id"], n_envs=int(cfg.get("n_envs", 1)), seed=int(cfg.get("seed", 0)),
                        env_kwargs=kwargs)
    algo = getattr(sb3, cfg["algorithm"].upper())
    model = algo("MlpPolicy", venv, seed=int(cfg.get("seed", 0)), device="cpu", verbose=0,
                 **cfg.get("algorithm_kwargs", {}))
    formats = ["csv"] + (["tensorboard"] if importlib.util.find_spec("tensorboard") else [])
    model.set_logger(configure(str(out), formats))
    every = max(total // (5 * int(cfg.get("n_envs", 1))), 1)  # callback calls count vector-env steps
    name = Path(args.config).stem  # e.g. ppo_follower: SB3Policy.load reads the algorithm from it
    model.learn(total_timesteps=total, callback=CheckpointCallback(every, str(out / "checkpoints"), name_prefix=name))
    model.save(str(out / name))

    # Held-out evaluation through the common policy interface, beside the built-in leader.
    from flexrig_env.policies import ReferenceController, SB3Policy, rollout

    gym_env = gymnasium.make(cfg["env_id"], **kwargs).unwrapped
    par = gym_env.parallel_env
    policies = {"leader": ReferenceController(par, "leader"), "follower": SB3Policy(model)}
    results = rollout(par, policies, list(EVAL_SEEDS)[: args.eval_episodes])
    summary = {k: float(np.mean([r[k] for r in results if r.get(k) is not None]))
               if any(r.get(k) is not None for r in results) else None
               for k in ("baseline_rmse", "roll_mad", "pitch_mad", "yaw_mad", "steps")}
    write_json(out / "evaluation.json", {"timesteps": total, "episodes": results, "mean": summary})
    print(f"trained {cfg['algorithm']} for {total} steps; held-out mean: {summary}; wrote {out}/")
    venv.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
