"""``FlexRig/Survey-v0``: the active-sensing task. A learner chooses the rig's baseline; the built-in MPC flies.

The parallel env runs with ``perception="predicted"`` and ``baseline_control=True``; both drones
are flown by :class:`~flexrig_env.controllers.MPCPolicy`, the leader's fifth action entry being
the learner's latest choice. The learner decides at ``decision_rate`` (2-5 Hz).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from flexrig_env.controllers.mpc_policy import MPCPolicy
from flexrig_env.envs.formation_v0 import FlexRigParallelEnv
from flexrig_env.perception.scene_depth import MAX_DEPTH
from flexrig_env.scenario import resolve_scenario

DECISION_RATES = (2.0, 5.0)  # Hz: the task's range
# The observation, in order (one source for the docstring's table, the bounds and the tests).
SURVEY_OBS = ("x", "y", "z", "vx", "vy", "vz", "baseline_command", "baseline_reference", "baseline",
              "depth_near", "depth_median", "depth_far", "depth_seen", "completeness", "time_fraction",
              "ahead_0.5s_x", "ahead_0.5s_y", "ahead_0.5s_z", "ahead_1s_x", "ahead_1s_y", "ahead_1s_z")


class _LearnerChoice:
    """The baseline rule that hands the leader's MPC the learner's latest choice."""

    def __init__(self) -> None:
        self.baseline = 1.0

    def reset(self) -> None:
        """The env sets the choice at its reset."""

    def __call__(self, observation: Any, info: dict[str, Any]) -> float:
        return self.baseline


class SurveyEnv(gymnasium.Env):
    """The survey task: map the column world; the learner's one decision is the stereo baseline.

    ## Action Space

    ``Box(-1, 1, (1,), float32)``: the commanded baseline, mapped onto the scenario's
    ``baseline_range`` (``lo + (a + 1) / 2 (hi - lo)``; default [0.6, 4] m); the follower's slot
    moves toward it at most at ``baseline_rate`` (0.5 m/s). Held for ``1 / decision_rate`` s.

    ## Observation Space

    ``Box((21,), float32)`` (:data:`SURVEY_OBS`), world frame: the leader's position and velocity;
    the commanded baseline, the slot's baseline now and the drones' distance (m); the scene depth
    the leader's camera sees (10th, 50th and 90th percentile, m, 12 when nothing; the fraction of
    rays that hit); the predicted completeness so far (0 before the first keyframe); the fraction of
    the episode flown; the leader's reference path 0.5 s and 1 s ahead, relative to its position.

    ## Rewards

    Per decision, the sum over its control steps of the leader's predicted map terms, weighted as
    the parallel env weights them: ``predicted_coverage`` (weight 1: newly covered 25 cm cells at
    an emulated keyframe / 100) and ``predicted_error`` (weight -0.5: the keyframe's mean
    predicted error / 5 cm); minus ``safety`` weight (10) when a drone fails.

    ## Episode End

    Termination when a drone fails (the parallel env's failures); truncation at the scenario's
    duration (60 s: 240 decisions at 4 Hz).

    ## Info

    ``infos`` of the parallel env's last step (``"leader"``, ``"follower"``) and ``"decision_steps"``.

    Args:
        scenario: the scenario (default ``"survey"``: a lawnmower before the column world).
        decision_rate: decisions per simulated second (Hz, 2-5; default 4).
        world_seeds: world seeds (``scenario.world.seed``) to draw one from at each reset, with the
            reset's generator (training over several worlds); None flies the scenario's world.
        real_sfm: run the real SfM pipeline on rendered images beside the prediction (``perception="sfm"``,
            about real time: for evaluation); the observations and rewards stay the prediction's.
        mpc_config: the drones' :class:`~flexrig_env.controllers.mpc.MPCConfig` (default MPC's).
        **kwargs: further :class:`~flexrig_env.envs.formation_v0.FlexRigParallelEnv` arguments
            (``perception`` and ``baseline_control`` are the task's).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, scenario: Any = "survey", decision_rate: float = 4.0, mpc_config: Any = None,
                 world_seeds: Any = None, real_sfm: bool = False, **kwargs: Any) -> None:
        for key in ("perception", "baseline_control"):
            if key in kwargs:
                raise ValueError(f"{key} is the survey task's own (perception='predicted', baseline_control=True)")
        if not (isinstance(decision_rate, (int, float)) and DECISION_RATES[0] <= decision_rate <= DECISION_RATES[1]):
            raise ValueError(f"decision_rate = {decision_rate!r}: expected a rate in [2, 5] Hz")
        self.world_seeds = None if world_seeds is None else tuple(int(s) for s in world_seeds)
        if self.world_seeds is not None and (not self.world_seeds or min(self.world_seeds) < 0):
            raise ValueError(f"world_seeds = {world_seeds!r}: expected None or a non-empty list of seeds >= 0")
        self._kwargs, self._mpc_config = kwargs, mpc_config
        self._perception = "sfm" if real_sfm else "predicted"
        self._choice = _LearnerChoice()
        par = self._build(resolve_scenario(scenario))
        period = par.control_rate / decision_rate
        if abs(period - round(period)) > 1e-9:
            raise ValueError(f"decision_rate = {decision_rate!r}: expected a divisor of the control rate "
                             f"{par.control_rate:g} Hz")
        self.decision_steps = int(round(period))
        self.render_mode = par.render_mode
        self.metadata = {**self.metadata, "render_fps": decision_rate}
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.observation_space = self._observation_space()
        self._obs: dict[str, Any] = {}
        self._infos: dict[str, Any] = {}

    def _build(self, scenario) -> FlexRigParallelEnv:
        """The parallel env of ``scenario`` and the MPC policies flying it."""
        par = FlexRigParallelEnv(scenario=scenario, perception=self._perception, baseline_control=True, **self._kwargs)
        self.parallel_env = par
        self._policies = {"leader": MPCPolicy(par, "leader", self._mpc_config, baseline=self._choice),
                          "follower": MPCPolicy(par, "follower", self._mpc_config)}
        return par

    @property
    def description(self):
        return self.parallel_env.description

    def _observation_space(self) -> spaces.Box:
        par = self.parallel_env
        vol = par.scenario.flight_volume
        lo, hi = par.scenario.baseline_range
        span = np.asarray(vol.upper) - np.asarray(vol.lower)
        low = [*vol.lower, -30.0, -30.0, -30.0, lo, lo, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, *-span, *-span]
        high = [*vol.upper, 30.0, 30.0, 30.0, hi, hi, float(np.linalg.norm(span)), MAX_DEPTH, MAX_DEPTH, MAX_DEPTH,
                1.0, 1.0, 1.0, *span, *span]
        return spaces.Box(np.array(low, np.float32), np.array(high, np.float32), dtype=np.float32)

    def _observe(self) -> np.ndarray:
        par, obs, info = self.parallel_env, self._obs["leader"], self._infos["leader"]
        layout = par.obs_layout
        depth = info["scene_depth"]
        completeness = info["map"].get("predicted", info["map"])["predicted_completeness"]
        ahead = obs[layout["reference_relative_position"]][3:9]
        values = [*obs[layout["position"]], *obs[layout["velocity"]], *obs[layout["baseline_command"]],
                  *obs[layout["baseline_reference"]], info["baseline"], depth["near"], depth["median"],
                  depth["far"], depth["seen"], 0.0 if completeness is None else completeness,
                  min(1.0, info["time"] / par.scenario.duration), *ahead]
        space = self.observation_space
        return np.clip(np.asarray(values, np.float32), space.low, space.high)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if self.world_seeds is not None:  # the world from the reset's generator: an episode repeats from its seed
            world = self.world_seeds[int(self.np_random.integers(len(self.world_seeds)))]
            scenario = self.parallel_env.scenario
            if world != scenario.world.seed:
                self.parallel_env.close()
                self._build(scenario.replace(world=dataclasses.replace(scenario.world, seed=world)))
        self._obs, self._infos = self.parallel_env.reset(seed=int(self.np_random.integers(2**31)))
        self._choice.baseline = self.parallel_env.scenario.baseline
        for policy in self._policies.values():
            policy.reset(seed)
        return self._observe(), dict(self._infos)

    def step(self, action: Any):
        par = self.parallel_env
        if not par._started or not par.agents:
            raise gymnasium.error.ResetNeeded("step() called before reset() or after the episode ended")
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (1,) or not np.isfinite(a).all():
            raise ValueError(f"action {np.asarray(action).tolist()!r}: expected one finite number in [-1, 1]")
        self._choice.baseline = par.baseline_command.decode(a[0])
        weights, reward = par.reward_weights, 0.0
        terminated = truncated = False
        for _ in range(self.decision_steps):
            actions = {agent: self._policies[agent].act(self._obs[agent], self._infos[agent]) for agent in par.agents}
            self._obs, _, terms, truncs, self._infos = par.step(actions)
            t = self._predicted_terms()
            reward += weights.predicted_coverage * t["predicted_coverage"] + weights.predicted_error * t[
                "predicted_error"]
            terminated, truncated = any(terms.values()), any(truncs.values())
            if terminated or truncated:
                break
        if terminated:
            reward -= weights.safety
        return self._observe(), float(reward), terminated, truncated, {**self._infos,
                                                                          "decision_steps": self.decision_steps}

    def _predicted_terms(self) -> dict[str, float]:
        return self.parallel_env.predicted.terms  # the prediction's, with or without the real SfM beside

    def render(self):
        return self.parallel_env.render()

    def close(self) -> None:
        self.parallel_env.close()
