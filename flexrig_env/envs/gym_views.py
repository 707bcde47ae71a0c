"""Single-agent Gymnasium views of the parallel env, for Stable-Baselines3 and friends.

- ``FlexRig/Follower-v0`` (:class:`FollowerEnv`): the learner flies a follower; the leader (and a
  rig's other followers) are flown by built-in policies (the reference controller unless
  ``leader_policy`` and ``follower_policy`` are given).
- ``FlexRig/Pair-v0`` (:class:`PairEnv`): the learner flies both drones with one joint action.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from flexrig_env.controllers.reference import ReferenceController
from flexrig_env.envs.formation_v0 import FlexRigParallelEnv


class _View(gymnasium.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 100}

    def __init__(self, **kwargs: Any) -> None:
        self.parallel_env = FlexRigParallelEnv(**kwargs)
        self.render_mode = self.parallel_env.render_mode
        self.metadata = {**self.metadata, "render_fps": self.parallel_env.metadata["render_fps"]}

    @property
    def description(self):
        """The parallel env's :class:`~flexrig_env.envs.description.EnvDescription` (what policies are built from)."""
        return self.parallel_env.description

    def render(self):
        return self.parallel_env.render()

    def _check_can_step(self) -> None:
        """Gymnasium's own error for a step before reset or after the episode's end (what
        ``gymnasium.make``'s order enforcing raises), also for a view built directly."""
        par = self.parallel_env
        if not par._started:
            raise gymnasium.error.ResetNeeded("step() called before reset(); call env.reset() first")
        if not par.agents:
            raise gymnasium.error.ResetNeeded("step() called after the episode ended; call env.reset()")

    def close(self) -> None:
        self.parallel_env.close()


def _built(policy: Any, par: FlexRigParallelEnv, agent: str) -> Any:
    """``policy`` itself when it acts, else ``policy(par, agent)`` (a class or factory)."""
    return policy(par, agent) if isinstance(policy, type) or not hasattr(policy, "act") else policy


class FollowerEnv(_View):
    """One follower's view: observation, action and reward of ``agent`` in
    :class:`~flexrig_env.envs.formation_v0.FlexRigParallelEnv` (whose docstring specifies them),
    with every other drone flown by a built-in policy.

    ## Arguments

    ``leader_policy``: an object with ``reset(seed)`` and ``act(observation, info)``, built as
    ``leader_policy(parallel_env, "leader")`` when a class or factory is passed; default
    :class:`~flexrig_env.controllers.reference.ReferenceController`.

    ``agent``: the follower the learner flies: ``"follower"`` of two drones (the default), one of
    ``"follower_1"`` .. ``"follower_k"`` of a rig (default ``"follower_1"``).

    ``follower_policy``: in a rig, what flies the other followers: a class or factory, built as
    ``follower_policy(parallel_env, name)`` for each (an object that acts when there is only one);
    default :class:`~flexrig_env.controllers.reference.ReferenceController`. Every other keyword
    goes to the parallel env.

    ## Observation and Action Spaces

    ``agent``'s, as the parallel env has them (a rig's follower: the 41-float state).

    ## Episode End

    As the parallel env: terminated when any drone fails, truncated at ``max_cycles`` (and by the
    registration's ``max_episode_steps``). ``info`` is the learner's info plus ``"leader_info"``
    and, in a rig, ``"followers_info"`` (the other followers' infos by name).
    """

    def __init__(self, leader_policy: Any = None, agent: str | None = None, follower_policy: Any = None,
                 **kwargs: Any) -> None:
        super().__init__(**kwargs)
        par = self.parallel_env
        followers = list(par.possible_agents[1:])
        agent = followers[0] if agent is None else agent
        if agent not in followers:
            raise ValueError(f"FollowerEnv: agent must be one of this rig's followers {followers}, got {agent!r}")
        self.agent = agent
        others = [a for a in followers if a != agent]
        if follower_policy is not None and not others:
            raise ValueError("FollowerEnv: follower_policy flies a rig's other followers; this rig has none "
                             f"besides {agent!r}")
        if hasattr(follower_policy, "act") and not isinstance(follower_policy, type) and len(others) > 1:
            raise ValueError(f"FollowerEnv: one policy object cannot fly the {len(others)} other followers "
                             f"{others}; pass a class or factory (built once for each)")
        self.leader_policy = _built(ReferenceController if leader_policy is None else leader_policy, par, "leader")
        self.follower_policies = {a: _built(follower_policy or ReferenceController, par, a) for a in others}
        self.observation_space = par.observation_space(agent)
        self.action_space = par.action_space(agent)
        self._obs: dict[str, Any] = {}
        self._infos: dict[str, dict[str, Any]] = {}

    def _own(self, obs: dict[str, Any], infos: dict[str, dict[str, Any]]) -> tuple[Any, dict[str, Any]]:
        """The learner's observation and info (the others' kept for their policies' next act)."""
        self._obs, self._infos = obs, infos
        info = {**infos[self.agent], "leader_info": infos["leader"]}
        if self.follower_policies:
            info["followers_info"] = {a: infos[a] for a in self.follower_policies}
        return obs[self.agent], info

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        obs, infos = self.parallel_env.reset(seed=seed, options=options)
        for policy in (self.leader_policy, *self.follower_policies.values()):
            policy.reset(seed=seed)
        return self._own(obs, infos)

    def step(self, action: Any):
        self._check_can_step()  # before the others' policies read an info that does not exist yet
        actions = {"leader": self.leader_policy.act(self._obs["leader"], self._infos["leader"]),
                   **{a: p.act(self._obs[a], self._infos[a]) for a, p in self.follower_policies.items()},
                   self.agent: action}
        obs, rewards, terms, truncs, infos = self.parallel_env.step(actions)
        a = self.agent
        own_obs, info = self._own(obs, infos)
        return own_obs, float(rewards[a]), bool(terms[a]), bool(truncs[a]), info


class PairEnv(_View):
    """Both drones (every drone of a rig) under one learner.

    ## Action Space

    ``Box(-1, 1, (8,), float32)``: the leader's four action entries, then the follower's (each as in
    the parallel env); ``(9,)`` with ``baseline_control=True`` (the leader's five, then the follower's four).
    A rig: four per drone, in ``possible_agents`` order.

    ## Observation Space

    With ``obs_type="state"``: ``Box((68,), float32)``, the leader's observation then the
    follower's (a rig: every drone's 41, in order). Otherwise a ``Dict`` keyed by agent.

    ## Rewards

    The sum of the agents' rewards. ``info`` holds each agent's info under its name.
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        par = self.parallel_env
        self._agents = par.possible_agents
        subspaces = [par.observation_space(a) for a in self._agents]
        if par.obs_type == "state":
            self.observation_space = spaces.Box(np.concatenate([s.low for s in subspaces]),
                                                np.concatenate([s.high for s in subspaces]), dtype=np.float32)
        else:
            self.observation_space = spaces.Dict(dict(zip(self._agents, subspaces)))
        sizes = [par.action_space(a).shape[0] for a in self._agents]
        self._action_slices = [slice(sum(sizes[:k]), sum(sizes[:k + 1])) for k in range(len(sizes))]
        self.action_space = spaces.Box(-1.0, 1.0, (sum(sizes),), np.float32)

    def _join(self, obs: dict[str, Any]) -> Any:
        if self.parallel_env.obs_type == "state":
            return np.concatenate([obs[a] for a in self._agents])
        return {a: obs[a] for a in self._agents}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        obs, infos = self.parallel_env.reset(seed=seed, options=options)
        return self._join(obs), dict(infos)

    def step(self, action: Any):
        self._check_can_step()
        a = np.asarray(action)
        if a.shape != self.action_space.shape:
            raise ValueError(f"action has shape {a.shape}; expected {self.action_space.shape}")
        actions = {agent: a[s] for agent, s in zip(self._agents, self._action_slices)}
        obs, rewards, terms, truncs, infos = self.parallel_env.step(actions)
        return (self._join(obs), float(sum(rewards.values())), bool(any(terms.values())),
                bool(any(truncs.values())), dict(infos))
