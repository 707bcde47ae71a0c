"""Train an SB3 baseline from a config file.

    python baselines/train.py --config baselines/configs/ppo_follower.toml [--timesteps N] [--out runs/train/ppo]

``policy`` (default ``"MlpPolicy"``) names the SB3 policy; ``"MultiInputPolicy"`` with
``obs_type = "state_rgb"`` puts a CNN on the camera image beside an MLP on the state. A config with
``env_id`` a Gymnasium id (``FlexRig/Follower-v0``) trains one agent in that view; one
with ``shared_policy = true`` (and ``env_id = "flexrig_formation_v0"``) trains one policy that flies
both drones of the parallel env (:class:`~flexrig_env.envs.shared_vec.SharedPolicyVecEnv`; each
drone is a sub-environment, so ``total_timesteps`` counts drone-steps). ``vec_env = "subproc"``
steps the ``n_envs`` copies in worker processes (one per core) instead of in turn in this one.

Writes into ``--out``: the final model (``<config name>.zip``, e.g. ``ppo_follower.zip``), periodic
checkpoints (each zip with the training env's description inside: :mod:`flexrig_env.checkpoint`),
the config used, SB3's progress log (``progress.csv``; TensorBoard event files too when tensorboard
is installed) and ``evaluation.json`` (the trained policy flown on held-out seeds by
``flexrig_env.policies.rollout``; with an ``[evaluation]`` table, in its scenario beside its
leader). ``stop_at`` ends a run early while its rate schedule still spans ``total_timesteps`` (a
periodic checkpoint of a longer run, reproduced); ``init_from`` starts from a checkpoint's weights,
``[shaping]`` shapes the follower's reward (:mod:`flexrig_env.envs.shaping`). ``--describe ZIP``
writes the config's description into a checkpoint trained before they carried one.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
from pathlib import Path

import numpy as np

import train_options as options

import flexrig_env  # registers the FlexRig/ Gymnasium ids
from flexrig_env import checkpoint
from flexrig_env.runs import atomic_write_text, write_json
from flexrig_env.scenario import Scenario, dump_toml, resolve_scenario, tomllib

SURVEY_EVAL_WORLDS = (7, 8, 9)  # the survey's held-out worlds (the paper's and two more; training draws 20-29)


def load_config(path: str | Path) -> dict:
    cfg = tomllib.loads(Path(path).read_text())
    for key in ("algorithm", "env_id", "total_timesteps"):
        if key not in cfg:
            raise ValueError(f"{path}: missing key {key!r}")
    return cfg


def _merge(base: dict, changes: dict) -> dict:
    out = dict(base)
    for key, value in changes.items():
        out[key] = _merge(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


def env_kwargs(cfg: dict) -> dict:
    """The env's keyword arguments: ``[env]``, with ``[scenario]`` (a partial scenario table, e.g.
    ``[scenario.camera] width = 64``) applied on top of ``[env] scenario`` (a built-in name)."""
    kwargs = dict(cfg.get("env", {}))
    if kwargs.get("perception") == "none":
        kwargs["perception"] = None
    if cfg.get("scenario"):
        base = resolve_scenario(kwargs.get("scenario"))
        kwargs["scenario"] = Scenario.from_dict(_merge(base.to_dict(), cfg["scenario"]))
    return kwargs


def config_env(cfg: dict):
    """The env ``cfg`` trains in, as a checkpoint describes it, and the learner's label: the
    parallel env and ``"both"`` for one policy flying every drone, else the Gymnasium view and
    the follower it flies (``"follower"``; a rig's ``"follower_k"``) or ``"survey"``."""
    import gymnasium

    kwargs = env_kwargs(cfg)
    if cfg.get("shared_policy", False):
        return flexrig_env.parallel_env(**kwargs), "both"
    env = gymnasium.make(cfg["env_id"], **kwargs).unwrapped
    if type(env).__name__ == "FollowerEnv":
        return env, env.agent
    return env, {"PairEnv": "both", "SurveyEnv": "survey"}.get(type(env).__name__, type(env).__name__)


def describe_config(cfg: dict) -> dict:
    """The description (:func:`flexrig_env.checkpoint.describe`) of the env that ``cfg`` trains in,
    for the checkpoints it writes."""
    env, label = config_env(cfg)
    try:
        return checkpoint.describe(env, label, env_id=cfg["env_id"], algorithm=cfg["algorithm"])
    finally:
        env.close()


def describe_checkpoint(cfg: dict, path: str) -> int:
    """``--describe``: write ``cfg``'s description into the checkpoint at ``path`` once its spaces
    are the config env's (a wrong config would mislabel it)."""
    import stable_baselines3 as sb3

    env, label = config_env(cfg)
    try:
        description = checkpoint.describe(env, label, env_id=cfg["env_id"], algorithm=cfg["algorithm"])
        model = getattr(sb3, cfg["algorithm"].upper()).load(path, device="cpu")
        found = checkpoint.problems(description, model, env, "leader" if label == "both" else
                                    getattr(env, "agent", "follower"))
    finally:
        env.close()
    if found:
        print(f"error: {path} was not trained with this config: " + "; ".join(found), file=sys.stderr)
        return 2
    checkpoint.write(path, description)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--config", required=True)
    parser.add_argument("--describe", metavar="ZIP", help="write the config's env description into the SB3 "
                        "checkpoint ZIP (one trained with this config before checkpoints carried it) and exit")
    parser.add_argument("--evaluate", metavar="ZIP", help="fly the trained checkpoint ZIP where the config "
                        "says it is judged, write evaluation.json into --out and exit")
    parser.add_argument("--timesteps", type=int, help="override total_timesteps (e.g. a smoke test)")
    parser.add_argument("--out", default=None)
    parser.add_argument("--eval-episodes", type=int, default=None,
                        help="held-out episodes of the evaluation (default: all of its seeds)")
    args = parser.parse_args(argv)
    if args.eval_episodes is not None and args.eval_episodes < 1:
        parser.error("--eval-episodes must be >= 1")
    if args.timesteps is not None and args.timesteps < 1:
        parser.error("--timesteps must be >= 1")

    import stable_baselines3 as sb3
    from stable_baselines3.common.callbacks import CheckpointCallback
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.logger import configure

    cfg = load_config(args.config)
    total = args.timesteps or int(cfg["total_timesteps"])
    options.check(cfg, int(cfg["total_timesteps"]), args.config)
    if args.describe:
        code = describe_checkpoint(cfg, args.describe)
        if code == 0:
            print(f"wrote the env description of {args.config} into {args.describe}")
        return code
    if args.evaluate:
        if cfg["env_id"] == "FlexRig/Survey-v0":
            parser.error("--evaluate flies a follower or a shared policy; the survey's chooser is judged when it "
                         "is trained")
        model = getattr(sb3, cfg["algorithm"].upper()).load(args.evaluate, device="cpu")
        out = Path(args.out or Path(args.evaluate).parent)
        summary = evaluate(model, cfg, env_kwargs(cfg), args.eval_episodes, out / "evaluation.json",
                           int(model.num_timesteps), checkpoint_path=args.evaluate)
        print(f"{args.evaluate}: held-out mean {summary}; wrote {out / 'evaluation.json'}")
        return 0
    out = Path(args.out or f"runs/train/{Path(args.config).stem}")
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "config.toml", dump_toml({**cfg, "total_timesteps": total}))

    kwargs = env_kwargs(cfg)
    shared = bool(cfg.get("shared_policy", False))
    if shared:
        from flexrig_env.envs.shared_vec import SharedPolicyVecEnv

        venv = SharedPolicyVecEnv(int(cfg.get("n_envs", 1)), **kwargs)
        venv.seed(int(cfg.get("seed", 0)))
    else:
        vec = cfg.get("vec_env", "dummy")
        if vec not in ("dummy", "subproc"):
            raise ValueError(f"{args.config}: vec_env must be 'dummy' or 'subproc', not {vec!r}")
        from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

        wrapper, wrapper_kwargs = options.shaping_wrapper(cfg)
        venv = make_vec_env(cfg["env_id"], n_envs=int(cfg.get("n_envs", 1)), seed=int(cfg.get("seed", 0)),
                            env_kwargs=kwargs, vec_env_cls=SubprocVecEnv if vec == "subproc" else DummyVecEnv,
                            wrapper_class=wrapper, wrapper_kwargs=wrapper_kwargs)
    algo = getattr(sb3, cfg["algorithm"].upper())
    model = algo(cfg.get("policy", "MlpPolicy"), venv, seed=int(cfg.get("seed", 0)), device="cpu", verbose=0,
                 **options.algorithm_kwargs(cfg))
    if cfg.get("init_from"):
        options.warm_start(model, algo, cfg, args.config)
    formats = ["csv"] + (["tensorboard"] if importlib.util.find_spec("tensorboard") else [])
    model.set_logger(configure(str(out), formats))
    every = max(total // (5 * venv.num_envs), 1)  # callback calls count vector-env steps
    name = Path(args.config).stem  # e.g. ppo_follower: SB3Policy.load reads the algorithm from it
    description = describe_config(cfg)

    class DescribedCheckpoints(CheckpointCallback):
        """SB3's periodic checkpoints, each with the training env's description inside."""

        def _on_step(self) -> bool:
            go_on = super()._on_step()
            if self.n_calls % self.save_freq == 0:
                checkpoint.write(self._checkpoint_path(extension="zip"), description)
            return go_on

    callbacks = [DescribedCheckpoints(every, str(out / "checkpoints"), name_prefix=name)]
    stop_at = None if args.timesteps else cfg.get("stop_at")  # --timesteps sets the run's length itself
    if stop_at is not None:
        callbacks.append(options.stop_at_callback(stop_at))
    model.learn(total_timesteps=total, callback=callbacks)
    model.save(str(out / name))
    checkpoint.write(out / f"{name}.zip", description)
    trained = model.num_timesteps  # stop_at may end the run before total

    if cfg["env_id"] == "FlexRig/Survey-v0":
        episodes = survey_evaluation(model, kwargs, args.eval_episodes or len(SURVEY_EVAL_WORLDS))
        summary = {k: float(np.mean([e[k] for e in episodes])) for k in ("return", "predicted_completeness",
                                                                          "predicted_cells_covered", "baseline_mean")}
        write_json(out / "evaluation.json", {"timesteps": trained, "episodes": episodes, "mean": summary})
        print(f"trained {cfg['algorithm']} for {trained} steps; held-out mean: {summary}; wrote {out}/")
        venv.close()
        return 0

    summary = evaluate(model, cfg, kwargs, args.eval_episodes, out / "evaluation.json", trained)
    print(f"trained {cfg['algorithm']} for {trained} steps; held-out mean: {summary}; wrote {out}/")
    venv.close()
    return 0


def evaluate(model, cfg: dict, kwargs: dict, episodes: int | None, path: Path, timesteps: int,
             checkpoint_path: str | None = None) -> dict:
    """The trained policy flown through the common policy interface on held-out seeds
    (:func:`~train_options.evaluation_setup`); the episodes and their means written to ``path``. A
    ``checkpoint_path`` is loaded through ``SB3Policy.load``, checked against the env it flies."""
    import gymnasium

    from flexrig_env.policies import SB3Policy, rollout

    evaluation = options.evaluation_setup(cfg, kwargs, episodes)
    shared = cfg.get("shared_policy", False)  # the one policy flies both drones
    view = None if shared else gymnasium.make(cfg["env_id"], **evaluation["env"]).unwrapped
    par = flexrig_env.parallel_env(**evaluation["env"]) if shared else view.parallel_env
    agent = "leader" if shared else getattr(view, "agent", "follower")  # a rig's follower_k
    learned = SB3Policy.load(checkpoint_path, env=par, agent=agent) if checkpoint_path else SB3Policy(model)
    policies = ({"leader": learned, "follower": learned} if shared
                else {a: learned if a == agent else evaluation["controller"](par, a) for a in par.possible_agents})
    results = rollout(par, policies, evaluation["seeds"])
    summary = {k: float(np.mean([r[k] for r in results if r.get(k) is not None]))
               if any(r.get(k) is not None for r in results) else None
               for k in ("baseline_rmse", "roll_mad", "pitch_mad", "yaw_mad", "leader_path_rmse", "steps",
                         "time_to_formation")}
    summary["crashes"] = sum(r["outcome"] == "crashed" for r in results)
    write_json(path, {"timesteps": timesteps, "scenario": par.scenario.name,
                      "leader": "the policy" if shared else evaluation["leader_name"],
                      "randomize": evaluation["env"].get("randomize"), "episodes": results, "mean": summary})
    return summary


def survey_evaluation(model, kwargs: dict, episodes: int) -> list[dict]:
    """The trained chooser on the survey over held-out worlds (:data:`SURVEY_EVAL_WORLDS`, seed 1000):
    each episode's return, predicted completeness and covered cells, its mean commanded baseline."""
    import dataclasses

    from flexrig_env.envs.survey import SURVEY_OBS, SurveyEnv

    kwargs = {k: v for k, v in kwargs.items() if k != "world_seeds"}
    base = resolve_scenario(kwargs.pop("scenario", "survey"))
    out = []
    for world in SURVEY_EVAL_WORLDS[:episodes]:
        env = SurveyEnv(scenario=base.replace(world=dataclasses.replace(base.world, seed=world)), **kwargs)
        obs, _ = env.reset(seed=1000)
        total, baselines, done = 0.0, [], False
        while not done:
            obs, reward, terminated, truncated, info = env.step(model.predict(obs, deterministic=True)[0])
            total += reward
            baselines.append(float(obs[SURVEY_OBS.index("baseline_command")]))
            done = terminated or truncated
        m = info["leader"]["map"]
        out.append({"world": world, "return": total, "crashed": bool(terminated),
                    "predicted_completeness": m["predicted_completeness"],
                    "predicted_cells_covered": m["predicted_cells_covered"],
                    "baseline_mean": float(np.mean(baselines))})
        env.close()
    return out


if __name__ == "__main__":
    sys.exit(main())
