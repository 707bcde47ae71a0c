"""RLlib's side of the env: the multi-agent env RLlib trains on, and a trained RLlib module as a policy.

RLlib (``pip install 'flexrig-env[rllib]'``; it pins its own gymnasium, see the README) trains on
the parallel env through its own PettingZoo wrapper,
``ray.rllib.env.wrappers.pettingzoo_env.ParallelPettingZooEnv``: :func:`make_env` builds it from
the env's keyword arguments, and :data:`ENV_NAME` is the name :func:`register` gives it in Ray's
registry. ``baselines/train_rllib.py`` writes ``flexrig_env.json`` into each algorithm checkpoint
it saves: for every agent, the RLModule that flies it and the description of the env it was
trained for (:mod:`flexrig_env.checkpoint`), so that :meth:`RLlibPolicy.load` checks a checkpoint
against the env it is asked to fly, as ``SB3Policy.load`` does.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from flexrig_env import checkpoint

ENV_NAME = "flexrig_formation_v0"
MEMBER = "flexrig_env.json"  # beside RLlib's own files at the checkpoint's root
MODULES = ("learner_group", "learner", "rl_module")  # where an algorithm checkpoint keeps its RLModules


def make_env(config: dict[str, Any] | None = None) -> Any:
    """The parallel env built from ``config`` (``flexrig_env.parallel_env``'s keyword arguments), as
    RLlib's ``MultiAgentEnv``; RLlib's ``EnvContext`` is such a dict."""
    import flexrig_env
    from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv

    kwargs = dict(config or {})
    env = ParallelPettingZooEnv(flexrig_env.parallel_env(**kwargs))
    # The wrapper lists the agents from a set, in an order that changes with each process's string
    # hashing; RLlib samples the agents' actions in this order, so a seed must fix it.
    env.agents, env.possible_agents = list(env.par_env.agents), list(env.par_env.possible_agents)
    return env


def register() -> str:
    """Register :func:`make_env` in Ray's env registry (in this process; RLlib ships it to its
    env runners) and return its name."""
    from ray.tune.registry import register_env

    register_env(ENV_NAME, make_env)
    return ENV_NAME


def write_description(path: str | Path, mapping: dict[str, str], descriptions: dict[str, dict[str, Any]],
                      *, normalize_actions: bool, clip_actions: bool) -> None:
    """``flexrig_env.json`` in the algorithm checkpoint ``path``: agent -> module id (``mapping``),
    each agent's env description, and how RLlib turned module outputs into actions."""
    from flexrig_env.runs import write_json

    write_json(Path(path) / MEMBER, {"format": checkpoint.FORMAT, "policy_mapping": mapping,
                                     "agents": descriptions, "normalize_actions": normalize_actions,
                                     "clip_actions": clip_actions})


def is_checkpoint(spec: Any) -> bool:
    """``spec`` names an RLlib algorithm checkpoint directory (RLlib's ``rllib_checkpoint.json`` in it)."""
    return isinstance(spec, str) and (Path(spec) / "rllib_checkpoint.json").is_file()


def action_type(path: str | Path) -> str | None:
    """The action type the checkpoint's modules were trained for; None when it does not say."""
    info = read_description(path) or {}
    kinds = {d.get("action_type") for d in info.get("agents", {}).values() if isinstance(d, dict)}
    return kinds.pop() if len(kinds) == 1 else None


def read_description(path: str | Path) -> dict[str, Any] | None:
    """The ``flexrig_env.json`` of the algorithm checkpoint ``path``; None when it has none."""
    file = Path(path) / MEMBER
    if not file.is_file():
        return None
    try:
        data = json.loads(file.read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f"{str(file)!r} is not readable JSON ({exc})") from None
    if not isinstance(data, dict) or not isinstance(data.get("policy_mapping"), dict):
        raise ValueError(f"{str(file)!r} holds no policy_mapping: not written by baselines/train_rllib.py")
    return data


class RLlibPolicy:
    """One module of an RLlib (new API stack) checkpoint as a policy: the action its distribution
    gives the observation (its mean with ``deterministic``, else a sample), turned into the env's
    action as RLlib's env runners do (unsquashed from [-1, 1] to the action bounds, or clipped)."""

    def __init__(self, module: Any, agent: str, *, normalize_actions: bool = True, clip_actions: bool = False,
                 deterministic: bool = True, description: dict[str, Any] | None = None) -> None:
        self.module, self.agent = module, agent
        self.normalize_actions, self.clip_actions = normalize_actions, clip_actions
        self.deterministic = deterministic
        self.description = description  # the training env's, None when unknown
        self._dist = module.get_inference_action_dist_cls()
        if not deterministic and self._dist.__name__ != "TorchDiagGaussian":
            raise ValueError(f"a stochastic RLlibPolicy samples a diagonal Gaussian; this module's actions follow "
                             f"{self._dist.__name__} (use deterministic=True)")
        self._generator = None

    @classmethod
    def load(cls, path: str | Path, agent: str, deterministic: bool = True, *, env: Any = None,
             module_id: str | None = None) -> RLlibPolicy:
        """The module flying ``agent`` in the algorithm checkpoint directory ``path`` (one saved by
        ``Algorithm.save_to_path``, e.g. ``runs/train/rllib_ppo_pair/checkpoints/iter_0100``).

        The module is the one the checkpoint's ``flexrig_env.json`` maps ``agent`` to (or
        ``module_id``). With ``env`` (the parallel env) the checkpoint's description of its training
        env is checked against ``agent`` of it: a mismatch raises ``ValueError`` naming the field.
        Like every RLlib checkpoint, loading one unpickles code from it: load only runs you trust."""
        path = Path(path)
        if not path.is_dir():
            what = "is a file, not a checkpoint directory" if path.is_file() else "does not exist"
            raise ValueError(f"RLlib checkpoint {str(path)!r} {what}")
        try:
            import torch  # noqa: F401
            from ray.rllib.core.rl_module.rl_module import RLModule
        except ImportError:
            raise ValueError("RLlibPolicy needs RLlib and torch: pip install 'flexrig-env[rllib]'") from None
        info = read_description(path)
        modules = path.joinpath(*MODULES)
        if not modules.is_dir():
            raise ValueError(f"{str(path)!r} holds no {'/'.join(MODULES)}: not an RLlib algorithm checkpoint")
        found = sorted(p.name for p in modules.iterdir() if p.is_dir())
        if module_id is None:
            if info is not None:
                if agent not in info["policy_mapping"]:
                    raise ValueError(f"{path.name} flies agents {sorted(info['policy_mapping'])}, not {agent!r}")
                module_id = info["policy_mapping"][agent]
            elif agent in found:
                module_id = agent
            else:
                raise ValueError(f"{path.name} has no flexrig_env.json naming the module of {agent!r}; "
                                 f"pass module_id= (one of {found})")
        if module_id not in found:
            raise ValueError(f"{path.name} has no module {module_id!r}; it has {found}")
        module = RLModule.from_checkpoint((modules / module_id).resolve())  # pyarrow: absolute paths only
        module.eval()
        description = (info or {}).get("agents", {}).get(agent)
        if env is not None:
            if description is None:
                warnings.warn(f"{path.name} carries no description of its training env: its action type, "
                              "observation type and layout, baseline control and control rate could not be "
                              "checked, only its spaces", UserWarning, stacklevel=2)
            problems = checkpoint.problems(description, module, env, agent)
            if problems:
                raise ValueError(f"{path.name} does not fit this env: " + "; ".join(problems))
        return cls(module, agent, normalize_actions=(info or {}).get("normalize_actions", True),
                   clip_actions=(info or {}).get("clip_actions", False), deterministic=deterministic,
                   description=description)

    def reset(self, seed: int | None = None) -> None:
        """Seeds the sampling of a stochastic policy (torch's generator); stateless otherwise."""
        if not self.deterministic:
            import torch

            self._generator = torch.Generator().manual_seed(0 if seed is None else int(seed))

    def act(self, observation: Any, info: dict[str, Any]) -> np.ndarray:
        import torch
        from ray.rllib.core.columns import Columns
        from ray.rllib.utils.spaces.space_utils import clip_action, unsquash_action

        with torch.no_grad():
            obs = torch.as_tensor(np.asarray(observation, dtype=np.float32)[None])
            out = self.module.forward_inference({Columns.OBS: obs})
            dist = self._dist.from_logits(out[Columns.ACTION_DIST_INPUTS])
            if self.deterministic:
                action = dist.to_deterministic().sample()
            else:
                mean, log_std = out[Columns.ACTION_DIST_INPUTS].chunk(2, dim=-1)
                noise = torch.randn(mean.shape, generator=self._generator)
                action = mean + noise * log_std.exp()
        action = action[0].numpy()
        space = self.module.action_space
        if self.normalize_actions:
            action = unsquash_action(action, space)
        elif self.clip_actions:
            action = clip_action(action, space)
        return np.asarray(action, dtype=np.float32)
