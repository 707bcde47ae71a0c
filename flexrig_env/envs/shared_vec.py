"""Both drones under one shared policy: the parallel env as a Stable-Baselines3 ``VecEnv``.

Each drone of each parallel env is one sub-environment, so ``n_envs`` parallel envs give
``2 * n_envs`` sub-environments (leader of env 0, follower of env 0, leader of env 1, ...) and a
single SB3 model learns to fly both roles. Leader and follower observations share one layout (own
state, partner, reference ahead, reference velocity and yaw; see
:class:`~flexrig_env.envs.formation_v0.FlexRigParallelEnv`), so the role is in the observation.

This is what SuperSuit's ``pettingzoo_env_to_vec_env_v1`` + ``concat_vec_envs_v1`` do; SuperSuit
3.11's SB3 wrapper cannot be used with SB3 2.x (``ConcatVecEnv`` has no ``seed``, which SB3 calls
on construction), so this module does the same mapping directly. Needs ``flexrig-env[rl]``.

Seeding: as SB3 does, ``seed(s)`` gives sub-environment ``i`` the seed ``s + i`` for the next reset;
a parallel env takes its leader's (env ``j`` is reset with ``s + 2 j``), later episodes continue
each env's generator.

Episodes: both drones of a parallel env end together (the env terminates or truncates every agent
at once); the env is then reset, the terminal observation is in ``infos[i]["terminal_observation"]``
and ``infos[i]["TimeLimit.truncated"]`` tells truncation from termination, as SB3 expects.
``infos[i]["episode"]`` (``r``, ``l``, ``t``: the agent's return, length, wall time) is set at
episode end by SB3's own ``VecMonitor``, which :class:`SharedPolicyVecEnv` is, so that SB3 logs
``rollout/ep_rew_mean``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from stable_baselines3.common.vec_env import VecMonitor
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

from flexrig_env.envs.formation_v0 import FlexRigParallelEnv


class SharedPolicyVecEnv(VecMonitor):
    """``n_envs`` :class:`FlexRigParallelEnv` with ``obs_type="state"``, their drones as sub-environments,
    with SB3's episode statistics; keyword arguments go to each parallel env."""

    def __init__(self, n_envs: int = 1, **env_kwargs: Any) -> None:
        super().__init__(DroneVecEnv(n_envs, **env_kwargs))


class DroneVecEnv(VecEnv):
    """The drones of ``n_envs`` :class:`FlexRigParallelEnv` as one ``VecEnv`` (no episode statistics:
    :class:`SharedPolicyVecEnv` adds them)."""

    def __init__(self, n_envs: int = 1, **env_kwargs: Any) -> None:
        if not (isinstance(n_envs, int) and n_envs >= 1):
            raise ValueError(f"n_envs must be a positive integer, got {n_envs!r}")
        if env_kwargs.get("obs_type", "state") != "state":
            raise ValueError(f"the shared policy learns on state observations; got obs_type={env_kwargs['obs_type']!r}")
        self.envs = [FlexRigParallelEnv(**env_kwargs) for _ in range(n_envs)]
        self.agents = list(self.envs[0].possible_agents)
        first = self.envs[0]
        spaces_ = [first.observation_space(a) for a in self.agents]
        if any(s != spaces_[0] for s in spaces_) or any(first.action_space(a) != first.action_space(self.agents[0])
                                                        for a in self.agents):
            raise ValueError("a shared policy needs every agent to have the same observation and action spaces")
        super().__init__(n_envs * len(self.agents), spaces_[0], first.action_space(self.agents[0]))
        self._actions: np.ndarray | None = None

    # sub-environment i is agent i % n_agents of parallel env i // n_agents
    def _slot(self, j: int, k: int) -> int:
        return j * len(self.agents) + k

    def _reset_one(self, j: int) -> tuple[np.ndarray, dict]:
        seed = self._seeds[self._slot(j, 0)]
        return self.envs[j].reset(seed=seed, options=self._options[self._slot(j, 0)] or None)

    def reset(self) -> np.ndarray:
        out = np.zeros((self.num_envs, *self.observation_space.shape), dtype=np.float32)
        for j in range(len(self.envs)):
            obs, infos = self._reset_one(j)
            for k, agent in enumerate(self.agents):
                out[self._slot(j, k)] = obs[agent]
                self.reset_infos[self._slot(j, k)] = infos[agent]
        self._reset_seeds()  # seeds apply to the first reset only; later episodes continue each env's RNG
        self._reset_options()
        return out

    def step_async(self, actions: np.ndarray) -> None:
        actions = np.asarray(actions)
        if actions.shape != (self.num_envs, *self.action_space.shape):
            expected = (self.num_envs, *self.action_space.shape)
            raise ValueError(f"actions have shape {actions.shape}; expected {expected}")
        self._actions = actions

    def step_wait(self):
        if self._actions is None:
            raise RuntimeError("step_wait() called without step_async()")
        obs_out = np.zeros((self.num_envs, *self.observation_space.shape), dtype=np.float32)
        rewards = np.zeros(self.num_envs, dtype=np.float32)
        dones = np.zeros(self.num_envs, dtype=bool)
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        for j, env in enumerate(self.envs):
            acts = {agent: self._actions[self._slot(j, k)] for k, agent in enumerate(self.agents)}
            obs, rew, terms, truncs, inf = env.step(acts)
            done = not env.agents
            for k, agent in enumerate(self.agents):
                i = self._slot(j, k)
                obs_out[i] = obs[agent]
                rewards[i] = rew[agent]
                infos[i] = dict(inf[agent])
                dones[i] = done
                if done:
                    infos[i]["terminal_observation"] = obs[agent]
                    infos[i]["TimeLimit.truncated"] = bool(truncs[agent] and not terms[agent])
            if done:
                new_obs, _ = self._reset_one(j)
                for k, agent in enumerate(self.agents):
                    obs_out[self._slot(j, k)] = new_obs[agent]
        self._actions = None
        return obs_out, rewards, dones, infos

    def close(self) -> None:
        for env in self.envs:
            env.close()

    def _targets(self, indices) -> list[int]:
        if indices is None:
            return list(range(self.num_envs))
        if isinstance(indices, int):
            return [indices]
        return list(indices)

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        return [getattr(self.envs[i // len(self.agents)], attr_name) for i in self._targets(indices)]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        for j in {i // len(self.agents) for i in self._targets(indices)}:
            setattr(self.envs[j], attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list[Any]:
        """Calls the method once per parallel env (both its drones are one env), one result per index."""
        results: dict[int, Any] = {}
        for j in dict.fromkeys(i // len(self.agents) for i in self._targets(indices)):
            results[j] = getattr(self.envs[j], method_name)(*method_args, **method_kwargs)
        return [results[i // len(self.agents)] for i in self._targets(indices)]

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False for _ in self._targets(indices)]
