"""Single-agent Gymnasium views of the parallel env, for Stable-Baselines3 and friends.

- ``FlexRig/Follower-v0`` (:class:`FollowerEnv`): the learner flies the follower; the leader is
  flown by a built-in policy (the reference controller unless ``leader_policy`` is given).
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


class FollowerEnv(_View):
    """The follower's view: observation, action and reward of ``"follower"`` in
    :class:`~flexrig_env.envs.formation_v0.FlexRigParallelEnv` (whose docstring specifies them),
    with the leader flown by ``leader_policy``.

    ## Arguments

    ``leader_policy``: an object with ``reset(seed)`` and ``act(observation, info)``, built as
    ``leader_policy(parallel_env, "leader")`` when a class or factory is passed; default
    :class:`~flexrig_env.controllers.reference.ReferenceController`. Every other keyword goes to
    the parallel env.

    ## Episode End

    As the parallel env: terminated when either drone fails, truncated at ``max_cycles`` (and by
    the registration's ``max_episode_steps``). ``info`` is the follower's info plus
    ``"leader_info"``.
    """

    def __init__(self, leader_policy: Any = None, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        par = self.parallel_env
        if len(par.possible_agents) != 2:
            raise ValueError(f"FollowerEnv flies the follower of two drones; this scenario's rig has "
                             f"{len(par.possible_agents)} ({par.possible_agents}): use PairEnv or the parallel env")
        if leader_policy is None:
            leader_policy = ReferenceController
        if isinstance(leader_policy, type) or not hasattr(leader_policy, "act"):
            leader_policy = leader_policy(par, "leader")  # a class or factory
        self.leader_policy = leader_policy
        self.observation_space = par.observation_space("follower")
        self.action_space = par.action_space("follower")
        self._leader_obs: Any = None
        self._leader_info: dict[str, Any] = {}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        obs, infos = self.parallel_env.reset(seed=seed, options=options)
        self.leader_policy.reset(seed=seed)
        self._leader_obs, self._leader_info = obs["leader"], infos["leader"]
        return obs["follower"], {**infos["follower"], "leader_info": infos["leader"]}

    def step(self, action: Any):
        self._check_can_step()  # before the leader's policy reads an info that does not exist yet
        leader_action = self.leader_policy.act(self._leader_obs, self._leader_info)
        obs, rewards, terms, truncs, infos = self.parallel_env.step({"leader": leader_action, "follower": action})
        self._leader_obs, self._leader_info = obs["leader"], infos["leader"]
        return (obs["follower"], float(rewards["follower"]), bool(terms["follower"]), bool(truncs["follower"]),
                {**infos["follower"], "leader_info": infos["leader"]})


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
