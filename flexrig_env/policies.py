"""One policy interface for every agent, the one episode loop (:func:`episode`), and ``rollout`` to compare policies.

A policy has ``reset(seed=None)`` and ``act(observation, info) -> action``. Implementations:
:class:`~flexrig_env.controllers.MPCPolicy` (the reference policy),
:class:`~flexrig_env.controllers.ReferenceController` (geometric tracking), :class:`RandomPolicy`,
:class:`SB3Policy` (a trained Stable-Baselines3 model) and :class:`~flexrig_env.rllib.RLlibPolicy`
(a module of an RLlib checkpoint). Any agent can be flown by any of them
in the same loop. A policy is built from the env's public description (``env.description``: agents,
action type, control rate, the drone's parameters, the path, the formation, the plan board) or its
action space, and acts on ``(observation, info)`` alone.

:func:`episode` is the loop every flight runs (``rollout``, ``flexrig fly``, the examples, the
tests): reset the env and the policies with one seed, then ask each agent's policy for its action
and step, yielding each :class:`EpisodeStep`.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from flexrig_env import checkpoint
from flexrig_env.controllers import MPCPolicy, ReferenceController
from flexrig_env.metrics import FlightRecorder, formation_metrics
from flexrig_env.rllib import RLlibPolicy

__all__ = ["EpisodeStep", "MPCPolicy", "Policy", "RLlibPolicy", "RandomPolicy", "ReferenceController", "SB3Policy",
           "episode", "rollout"]


class Policy(Protocol):
    def reset(self, seed: int | None = None) -> None: ...

    def act(self, observation: Any, info: dict[str, Any]) -> np.ndarray: ...


class RandomPolicy:
    """Uniform random actions from the agent's action space, seeded by ``reset(seed)``."""

    def __init__(self, env: Any, agent: str) -> None:
        self.space = env.action_space(agent)
        self.space.seed(None)

    def reset(self, seed: int | None = None) -> None:
        self.space.seed(seed)

    def act(self, observation: Any, info: dict[str, Any]) -> np.ndarray:
        return self.space.sample()


class SB3Policy:
    """A trained Stable-Baselines3 model as a policy (deterministic actions by default).

    SB3 model files are zip archives holding pickles: loading one runs code from it. Load only
    files you trust (your own training runs, the checkpoints shipped in ``baselines/``).
    """

    def __init__(self, model: Any, deterministic: bool = True, description: dict[str, Any] | None = None) -> None:
        self.model = model
        self.deterministic = deterministic
        self.description = description  # the training env's (flexrig_env.checkpoint), None when unknown

    @classmethod
    def load(cls, path: str | Path, algorithm: str | None = None, deterministic: bool = True, *, env: Any = None,
             agent: str | None = None) -> SB3Policy:
        """Load ``path`` (a ``.zip`` saved by SB3); ``algorithm`` ("PPO", "SAC", ...) is read from
        the file name when omitted (``ppo_follower.zip``).

        With ``env`` (the parallel env, with the ``agent`` to fly, or a Gymnasium view) the
        checkpoint's description of its training env (:mod:`flexrig_env.checkpoint`) is checked
        against it: a mismatch (action type, observation type or layout, baseline control, control
        rate, the agent, the spaces) raises ``ValueError`` naming the field. A checkpoint saved
        without a description loads with a warning saying what could not be checked."""
        path = Path(path)
        if not path.is_file():
            what = "is a directory, not a file" if path.is_dir() else "does not exist"
            raise ValueError(f"SB3 checkpoint {str(path)!r} {what}")
        try:
            import stable_baselines3 as sb3
        except ImportError:
            raise ValueError("SB3Policy needs stable-baselines3: pip install 'flexrig-env[rl]'") from None
        name = (algorithm or path.stem.split("_")[0]).upper()
        if not hasattr(sb3, name):
            raise ValueError(f"unknown SB3 algorithm {name!r} for {path.name}; pass algorithm='PPO' or 'SAC'")
        if env is not None:
            env = getattr(env, "unwrapped", env)  # a gymnasium.make wrapper: the view inside
        if env is not None and agent is None and not hasattr(env, "parallel_env"):
            raise ValueError("SB3Policy.load(env=...) of the parallel env needs agent= (the drone it flies)")
        description = checkpoint.read(path)
        model = getattr(sb3, name).load(str(path), device="cpu")
        if env is not None:
            if description is None:
                warnings.warn(f"{path.name} carries no description of its training env (saved before flexrig_env "
                              "recorded one): its action type, observation type and layout, baseline control and "
                              "control rate could not be checked, only its spaces", UserWarning, stacklevel=2)
            found = checkpoint.problems(description, model, env, agent)
            if found:
                raise ValueError(f"{path.name} does not fit this env: " + "; ".join(found))
        return cls(model, deterministic, description)

    def reset(self, seed: int | None = None) -> None:
        """Stateless (no recurrent policies here)."""

    def act(self, observation: Any, info: dict[str, Any]) -> np.ndarray:
        action, _ = self.model.predict(observation, deterministic=self.deterministic)
        return np.asarray(action, dtype=np.float32)


@dataclass
class EpisodeStep:
    """One point of an episode: after the reset (``index`` 0, ``rewards`` and ``actions`` None) or
    after the ``index``-th step. ``compute_s``: the seconds each agent's policy took to choose its action."""

    index: int
    observations: dict[str, Any]
    infos: dict[str, dict[str, Any]]
    rewards: dict[str, float] | None = None
    terminations: dict[str, bool] | None = None
    truncations: dict[str, bool] | None = None
    actions: dict[str, np.ndarray] | None = None
    compute_s: dict[str, float] = field(default_factory=dict)


def episode(env: Any, policies: dict[str, Any], seed: int | None, max_steps: int | None = None
            ) -> Iterator[EpisodeStep]:
    """Fly one episode of the parallel ``env`` with ``policies`` (agent -> policy), seeded by ``seed``.

    Resets the env, then every policy, with ``seed``; yields the start, then each step until every
    agent is done or ``max_steps`` steps were flown. Each agent still flying is asked for its action
    with its own observation and info. Raises ``ValueError`` at once when an agent has no policy.
    """
    missing = [a for a in env.possible_agents if a not in policies]
    if missing:
        raise ValueError(f"no policy for agent(s) {missing}")
    return _episode(env, policies, seed, max_steps)


def _episode(env: Any, policies: dict[str, Any], seed: int | None, max_steps: int | None) -> Iterator[EpisodeStep]:
    obs, infos = env.reset(seed=seed)
    for p in policies.values():
        p.reset(seed)
    yield EpisodeStep(0, obs, infos)
    steps = 0
    while env.agents and (max_steps is None or steps < max_steps):
        actions, compute = {}, {}
        for a in env.agents:
            start = time.perf_counter()
            actions[a] = policies[a].act(obs[a], infos[a])
            compute[a] = time.perf_counter() - start
        obs, rewards, terminations, truncations, infos = env.step(actions)
        steps += 1
        yield EpisodeStep(steps, obs, infos, rewards, terminations, truncations, actions, compute)


def rollout(env: Any, policies: dict[str, Any], seeds: Any, max_steps: int | None = None) -> list[dict[str, Any]]:
    """Fly one episode per seed with ``policies`` (agent -> policy); per-episode metrics.

    Each entry: ``seed``, ``steps``, ``return`` and ``reward_terms`` (summed per agent), the formation
    metrics of :func:`~flexrig_env.metrics.formation_metrics` (baseline RMSE, roll/pitch/yaw mean
    absolute differences, overlap min/mean, ...), the ``termination_reason`` (the leader's, as the
    env gives it: ``"partner_terminated"`` when the follower failed) and ``truncated``; ``failures``
    (agent -> that drone's own failure reason or None), ``ended_by`` (the drones whose failure ended
    the episode, [] when none) and ``outcome``: ``"crashed"`` (a drone failed), ``"completed"`` (the
    episode ran to its end) or ``"stopped"`` (``max_steps`` reached first); with
    ``perception="sfm"`` the map's size and accuracy (``map``), and the mean compute time per step of
    each agent's policy.
    """
    missing = [a for a in env.possible_agents if a not in policies]
    if missing:
        raise ValueError(f"no policy for agent(s) {missing}")
    results = []
    for seed in seeds:
        rec = FlightRecorder()
        returns = {a: 0.0 for a in env.possible_agents}
        terms = {a: {} for a in env.possible_agents}
        compute = {a: 0.0 for a in env.possible_agents}
        steps, truncated = 0, False
        for step in episode(env, policies, int(seed), max_steps):
            infos = step.infos
            rec.record(infos, step.rewards)
            if step.index == 0:
                continue
            steps = step.index
            for a, seconds in step.compute_s.items():
                compute[a] += seconds
            for a in env.possible_agents:
                returns[a] += step.rewards[a]
                for k, v in infos[a]["reward_terms"].items():
                    terms[a][k] = terms[a].get(k, 0.0) + v
            truncated = any(step.truncations.values())
        failures = dict(infos["leader"].get("failures") or dict.fromkeys(env.possible_agents))
        ended_by = [a for a, r in failures.items() if r]
        outcome = "crashed" if ended_by else ("stopped" if env.agents else "completed")
        entry = {"seed": int(seed), "steps": steps, "return": returns, "reward_terms": terms,
                 "termination_reason": infos["leader"]["termination_reason"], "truncated": truncated,
                 "failures": failures, "ended_by": ended_by, "outcome": outcome,
                 "compute_ms_per_step": {a: 1e3 * compute[a] / max(steps, 1) for a in compute},
                 **formation_metrics(rec.arrays())}
        sfm = getattr(env, "sfm", None)
        if sfm is not None:  # perception on: the map's size and its accuracy against ground truth
            from flexrig_env.perception.evaluation import map_report

            entry["map"] = map_report(sfm.map, env.world, sfm.keyframes)
        results.append(entry)
    return results
