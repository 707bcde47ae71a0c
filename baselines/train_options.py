"""The training config's options beyond SB3's own keyword arguments, each checked before anything is
built (:func:`check`), so that a typo fails in one line naming its key rather than inside a worker:

- ``learning_rate = "lin_3e-4"`` (RL Baselines3 Zoo's spelling): a rate decaying linearly to 0;
- ``init_from`` (a checkpoint) and ``init_log_std``: a warm start;
- ``stop_at``: the run ends early while its rate schedule still spans ``total_timesteps``;
- ``[shaping]``: :class:`~flexrig_env.envs.shaping.FormationShaping` on the follower's reward;
- ``[evaluation]``: where the trained follower is judged (scenario, leader, seeds).
"""

from __future__ import annotations

import math
from pathlib import Path

from flexrig_env.scenario import resolve_scenario

ROOT = Path(__file__).resolve().parent.parent
EVAL_SEEDS = range(1000, 1003)  # never used in training (training seeds start at the config's seed)
SHAPING_KEYS = ("position", "attitude", "max_distance", "precision", "precision_scale")
EVALUATION_LEADERS = ("reference", "mpc")


def _number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _rate_start(rate: str) -> float | None:
    try:
        start = float(rate.removeprefix("lin_")) if rate.startswith("lin_") else None
    except ValueError:
        return None
    return start if start is not None and math.isfinite(start) and start > 0 else None


def check(cfg: dict, total: int, where: str) -> None:
    """Refuse a bad option of ``cfg`` (a config of ``total`` steps, read from ``where``), naming it."""
    rate = cfg.get("algorithm_kwargs", {}).get("learning_rate")
    if isinstance(rate, str) and _rate_start(rate) is None:
        raise ValueError(f"{where}: algorithm_kwargs.learning_rate must be a number or 'lin_<start>' "
                         f"(e.g. 'lin_3e-4'), not {rate!r}")
    stop_at = cfg.get("stop_at")
    if stop_at is not None and not (isinstance(stop_at, int) and not isinstance(stop_at, bool)
                                    and 0 < stop_at < total):
        raise ValueError(f"{where}: stop_at must be a whole number of steps in (0, total_timesteps={total}), "
                         f"not {stop_at!r}")
    if "init_log_std" in cfg and not (cfg.get("init_from") and _number(cfg["init_log_std"])):
        raise ValueError(f"{where}: init_log_std must be a finite number, and needs init_from")
    if cfg.get("init_from"):
        init_path(cfg["init_from"], where, must_exist=False)
    shaping = cfg.get("shaping")
    if shaping is not None:
        if cfg["env_id"] != "FlexRig/Follower-v0" or cfg.get("shared_policy"):
            raise ValueError(f"{where}: [shaping] shapes the follower's reward of FlexRig/Follower-v0, not "
                             f"{cfg['env_id']!r}{' with a shared policy' if cfg.get('shared_policy') else ''}")
        for key, value in shaping.items():
            if key not in SHAPING_KEYS:
                raise ValueError(f"{where}: [shaping] {key!r} is not one of {list(SHAPING_KEYS)} (the discount is "
                                 "the learner's algorithm_kwargs.gamma)")
            if not _number(value):
                raise ValueError(f"{where}: [shaping] {key} must be a finite number, not {value!r}")
    table = cfg.get("evaluation", {})
    unknown = set(table) - {"scenario", "leader", "seeds"}
    if unknown:
        raise ValueError(f"{where}: [evaluation] unknown key(s) {sorted(unknown)}; expected scenario, leader, seeds")
    if table.get("leader", "reference") not in EVALUATION_LEADERS:
        raise ValueError(f"{where}: [evaluation] leader must be one of {list(EVALUATION_LEADERS)}, "
                         f"not {table['leader']!r}")
    seeds = table.get("seeds", list(EVAL_SEEDS))
    if not (isinstance(seeds, list) and seeds and all(isinstance(s, int) and not isinstance(s, bool) and s >= 0
                                                      for s in seeds)):
        raise ValueError(f"{where}: [evaluation] seeds must be a non-empty list of whole numbers >= 0, not {seeds!r}")


def algorithm_kwargs(cfg: dict) -> dict:
    """``[algorithm_kwargs]`` for SB3, a ``"lin_<start>"`` rate as SB3's picklable ``LinearSchedule``."""
    kwargs = dict(cfg.get("algorithm_kwargs", {}))
    rate = kwargs.get("learning_rate")
    if isinstance(rate, str):
        start = _rate_start(rate)
        if start is None:
            raise ValueError(f"algorithm_kwargs.learning_rate: a number or 'lin_<start>' (e.g. 'lin_3e-4'), "
                             f"not {rate!r}")
        from stable_baselines3.common.utils import LinearSchedule  # a class: a saved model unpickles it anywhere

        kwargs["learning_rate"] = LinearSchedule(start, 0.0, 1.0)
    return kwargs


def shaping_wrapper(cfg: dict):
    """The ``[shaping]`` table as ``make_vec_env``'s wrapper: :class:`~flexrig_env.envs.shaping.FormationShaping`
    with the table's weights and the learner's discount (``algorithm_kwargs.gamma``, SB3's 0.99 if
    unset); ``(None, None)`` without the table."""
    if not cfg.get("shaping"):
        return None, None
    from flexrig_env.envs.shaping import FormationShaping

    gamma = float(cfg.get("algorithm_kwargs", {}).get("gamma", 0.99))
    return FormationShaping, {"gamma": gamma, **cfg["shaping"]}


def stop_at_callback(stop_at: int):
    """A callback that ends training once ``stop_at`` steps are collected, while the rate schedules
    still span ``total_timesteps``. SB3 stops in the middle of a rollout, so the model holds the
    weights after the last whole iteration: those of the periodic checkpoint that the longer run
    writes at ``stop_at`` (when ``stop_at`` is one of its checkpoint steps), bit for bit."""
    from stable_baselines3.common.callbacks import BaseCallback

    class _StopAt(BaseCallback):
        def _on_step(self) -> bool:
            return self.num_timesteps < stop_at

    return _StopAt()


def init_path(name: str, where: str, must_exist: bool = True) -> Path:
    """``init_from``'s checkpoint: the path from the working directory, else from the clone's root
    (a shipped checkpoint, or an earlier stage's model under ``runs/train/``)."""
    path = Path(name)
    if not path.is_absolute() and not path.exists():
        path = ROOT / path
    if must_exist and not path.is_file():
        raise ValueError(f"{where}: init_from: no checkpoint at {name!r} (nor under {ROOT}); an earlier stage's "
                         "model must be trained first")
    return path


def warm_start(model, algo, cfg: dict, where: str = "config") -> None:
    """Start from ``init_from``'s network weights (same architecture; the optimiser starts afresh),
    with the policy's log standard deviation reset to ``init_log_std`` when given: a policy that
    has converged explores too little for a new task."""
    import torch

    source = algo.load(init_path(cfg["init_from"], where), device="cpu")
    try:
        model.policy.load_state_dict(source.policy.state_dict())
    except RuntimeError as err:
        raise ValueError(f"{where}: init_from {cfg['init_from']!r} has another network than this config's "
                         f"(policy_kwargs): {str(err).splitlines()[0]}") from None
    if "init_log_std" in cfg:
        if not hasattr(model.policy, "log_std"):
            raise ValueError(f"{where}: init_log_std: this policy has no state-independent log_std")
        with torch.no_grad():
            model.policy.log_std.fill_(float(cfg["init_log_std"]))


def evaluation_setup(cfg: dict, kwargs: dict, episodes: int | None) -> dict:
    """Where the trained follower is judged: the training env, or the ``[evaluation]`` table's
    ``scenario`` (a built-in name, flown as it is: the training's ``max_cycles``, ``[scenario]``
    changes and ``randomize`` dropped) beside its ``leader`` (``"reference"``, the default, or
    ``"mpc"``; a rig's other followers are flown by the same controller), on ``seeds`` (default
    :data:`EVAL_SEEDS`; never the training's), the first ``episodes`` of them (all: None)."""
    from flexrig_env.policies import MPCPolicy, ReferenceController

    table = cfg.get("evaluation", {})
    env = dict(kwargs)
    if "scenario" in table:
        env = {k: v for k, v in env.items() if k not in ("max_cycles", "randomize")}
        env["scenario"] = resolve_scenario(table["scenario"])
    leaders = {"reference": ReferenceController, "mpc": MPCPolicy}
    name = table.get("leader", "reference")
    seeds = [int(s) for s in table.get("seeds", EVAL_SEEDS)]
    return {"env": env, "controller": lambda par, agent: leaders[name](par, agent), "leader_name": name,
            "seeds": seeds[:episodes]}
