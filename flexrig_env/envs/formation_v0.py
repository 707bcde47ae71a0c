"""PettingZoo parallel environment: two camera drones forming a flexible stereo rig."""

from __future__ import annotations

import math
from typing import Any, Literal

import gymnasium
import mujoco
import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from pettingzoo import ParallelEnv
from pettingzoo.utils.conversions import parallel_to_aec

from flexrig_env.assets.world import AGENTS
from flexrig_env.envs.actuation import ActionType, Actuation
from flexrig_env.envs.config import EnvConfig
from flexrig_env.envs.core import FlexRigSim
from flexrig_env.envs.kernel import ACCEL, EULER, REFS, STATE, TERMS, ReferenceTable, StepKernel, load_library
from flexrig_env.envs.rewards import (ATTITUDE_SCALE, FORMATION_SCALE, RewardWeights, attitude_term, formation_term,
                                      safety_term)
from flexrig_env.params import MAX_SPEED
from flexrig_env.perception.overlap import GeometricOverlap
from flexrig_env.perception.pipeline import SfMPipeline
from flexrig_env.rotations import euler_from_quat, quat_conj_mul, yaw_quat
from flexrig_env.scenario import PathEvaluator, Scenario, resolve_scenario

ObsType = Literal["state", "rgb", "state_rgb"]
REFERENCE_HORIZONS = (0.0, 0.5, 1.0)  # s: reference positions given ahead in the observation
# New map voxels in one keyframe that earn the full coverage term: on the paper's flight a keyframe
# adds about 480 on average (features and block matching, merged along rays), the first ones
# several thousand.
COVERAGE_VOXELS = 1000
SFM_MAX_SLOT_ERROR = 0.1  # m: the SfM pipeline runs once the follower is this close to its slot
SFM_MAX_ANGLE = 0.05  # rad: and its attitude this close to the leader's

OBS_LAYOUT: dict[str, slice] = {
    "position": slice(0, 3),
    "velocity": slice(3, 6),
    "quaternion": slice(6, 10),
    "angular_velocity": slice(10, 13),
    "partner_relative_position": slice(13, 16),
    "partner_relative_quaternion": slice(16, 20),
    "reference_relative_position": slice(20, 29),
    "reference_velocity": slice(29, 32),
    "reference_yaw": slice(32, 34),
}
OBS_SIZE = 34
# Action dtypes whose cast to float64 cannot overflow (longdouble can): the fast paths take only these.
_FAST_DTYPES = frozenset(np.dtype(t) for t in (np.float64, np.float32, np.float16, np.int64, np.int32, np.int16,
                                                 np.int8, np.uint8, np.uint16, np.uint32, np.uint64))
OBS_MARGIN = 1.0  # m beyond the flight volume that position bounds allow
MAX_OBS_SPEED = MAX_SPEED  # m/s (params: reference paths are held below it too)
MAX_OBS_RATE = 50.0  # rad/s


class FlexRigParallelEnv(ParallelEnv):
    """Two quadrotors whose monocular cameras form one stereo rig with a variable baseline.

    ## Description

    A reproduction, in MuJoCo, of the cooperative aerial perception set-up of Kanellakis,
    Mansouri and Nikolakopoulos, "Dynamic visual sensing based on MPC controlled UAVs" (MED 2017).
    Two AscTec Hummingbird-like quadrotors (``"leader"`` and ``"follower"``) each carry one forward
    camera (640x480, 20 Hz, pitched 5 degrees down). The leader flies a reference path past a
    structure of textured 1 m cubes; the follower keeps a lateral offset Dy (the stereo baseline)
    to the leader's right and the same orientation, so that the two cameras overlap.

    ## Agents

    ``possible_agents = ["leader", "follower"]``. Both act every step (a parallel env). When one
    drone fails, the episode ends for both.

    ## Action Space

    ``Box(-1, 1, (4,), float32)`` for each agent. Finite actions outside the box are clipped.

    | action_type | index 0 | index 1..3 |
    |---|---|---|
    | ``"thrust_torque"`` (default) | u1, total thrust, [0, 4 b Omega_max^2] = [0, 20.5] N | u2, u3, u4: body torques within Eq. 11 (with the arm length): +-0.87, +-0.87, +-0.39 N m |
    | ``"rotor_speeds"`` | Omega_0 of rotor ``motor0`` (+x) | Omega_1..3 of ``motor1`` (+y), ``motor2`` (-x), ``motor3`` (-y); each in [0, Omega_max] |
    | ``"thrust_rates"`` | u1 as above | body rates p, q, r in +-``max_body_rate`` (2 pi rad/s), tracked by an inner rate loop at the physics rate |

    Mapping ``a -> lo + (a + 1) / 2 (hi - lo)``. Rotor thrusts that the inverse mixer asks beyond
    [0, b Omega_max^2] are clipped rotor by rotor (inputs in Eq. 11's box can still saturate).

    ## Observation Space

    ``obs_type="state"`` (default): ``Box((34,), float32)``, world frame unless noted, layout in
    :data:`OBS_LAYOUT` (also ``env.obs_layout``):

    | slice | name | meaning |
    |---|---|---|
    | 0:3 | position | own position (m) |
    | 3:6 | velocity | own linear velocity (m/s) |
    | 6:10 | quaternion | own orientation (w, x, y, z), in [-1, 1] |
    | 10:13 | angular_velocity | own body rates (rad/s, body frame) |
    | 13:16 | partner_relative_position | partner position minus own (m) |
    | 16:20 | partner_relative_quaternion | ``q_own* ⊗ q_partner`` |
    | 20:29 | reference_relative_position | own reference position minus own position at t, t+0.5 s, t+1 s (m) |
    | 29:32 | reference_velocity | own reference velocity (m/s) |
    | 32:34 | reference_yaw | (cos, sin) of the reference yaw |

    The bounds are finite: positions within the flight volume plus 1 m, speeds within 30 m/s,
    body rates within 50 rad/s, relative positions within the volume's extent; values beyond are
    clipped (a drone that far out has already ended the episode).

    The leader's reference is the scenario's path. The follower's is its slot in the formation:
    ``p_leader(t) + (path(t + h) - path(t)) + offset(t + h)`` with the offset ``Dy`` to the
    leader's right; its reference velocity is the leader's velocity and its reference yaw the
    leader's yaw. ``obs_type="rgb"``: the agent's onboard image, ``Box(0, 255, (480, 640, 3),
    uint8)``, refreshed at the camera rate and held in between. ``obs_type="state_rgb"``:
    ``Dict(state=..., rgb=...)``. The onboard images are also available in every obs_type from
    :meth:`camera_image`.

    ## Rewards

    ``reward = sum_k weights[k] * terms[k]`` with the unweighted terms in
    ``infos[agent]["reward_terms"]`` (see :class:`~flexrig_env.envs.rewards.RewardWeights`):

    - ``formation``: ``exp(-(e / 0.5 m)^2)``, e = distance to the agent's reference position now.
    - ``attitude``: ``exp(-(theta / 0.2 rad)^2)``, theta = rotation angle from the reference
      orientation (leader: the path's yaw; follower: the leader's orientation; the paper's Eq. 13).
    - ``overlap``: geometric field-of-view overlap in [0, 1] (the fraction of what the leader camera
      sees that the follower camera sees too, by ray casting against ground truth, updated at the
      camera rate); 0 with ``perception=None``.
    - ``safety``: -1 on failure, minus ``1 - d / safe_distance`` when the drones are closer than
      ``safe_distance``.
    - with ``perception="sfm"`` also ``coverage`` (new map voxels at a keyframe / 1000, at most 1;
      0 between keyframes) and ``match_overlap`` (RANSAC-verified matches between the two images at
      the last keyframe / detected features, in [0, 1]).

    Default weights: formation 1, attitude 0.5, overlap 0.5, safety 10.

    ## Starting State

    The scenario's initial conditions (the paper's by default: the leader hovering at (0, 0, 2) m,
    the follower on the floor at (-4, 0) with yaw pi/2), at rest, with rotors stopped, perturbed by
    Gaussian noise (``scenario.initial.position_noise`` per axis, ``yaw_noise``) drawn from the
    reset seed.

    ## Episode End

    Termination (for both agents) when a drone touches a cube or the other drone, hits the floor
    faster than 0.75 m/s or tilted more than 30 degrees, leaves ``scenario.flight_volume``, or the
    simulation diverges (non-finite state or a MuJoCo warning; MuJoCo's auto-reset is disabled).
    ``infos[agent]["termination_reason"]`` says which (``"partner_terminated"`` for the other
    drone), and ``infos[agent]["failures"]`` gives every drone's own failure (``{"leader": None,
    "follower": "crash_on_floor"}``: the follower ended the episode; both when both failed in the
    same step). Truncation after ``max_cycles`` steps (default: the scenario's duration).

    ## Info

    ``position`` (3,), ``quaternion`` (4,) (w, x, y, z), ``velocity`` (3,), ``angular_velocity``
    (3,), ``euler`` (roll, pitch, yaw), ``reference`` (dict: position, velocity, acceleration,
    yaw), ``partner`` (dict: the other drone's position, quaternion, velocity, angular_velocity), ``reward_terms``, ``termination_reason`` (None while flying), ``failures`` (agent -> its own failure or None), ``overlap``, ``baseline``
    (the actual distance between the drones, m), ``baseline_reference`` (Dy now), ``time`` (s).

    ## Arguments

    Checked at construction, all at once (:class:`~flexrig_env.envs.config.EnvConfig`, kept as
    ``env.config``): a bad value raises ``ValueError`` naming the argument, the value and what was
    expected. NumPy numbers are accepted wherever a number is; ``bool`` is not a number.

    - ``scenario``: a :class:`~flexrig_env.scenario.Scenario`, a built-in name or a TOML path.
    - ``obs_type``: ``"state"``, ``"rgb"`` or ``"state_rgb"``.
    - ``action_type``: ``"thrust_torque"``, ``"rotor_speeds"`` or ``"thrust_rates"``.
    - ``control_rate`` (Hz, 100): steps per simulated second; a multiple of the camera rate.
    - ``physics_dt`` (s, 0.005): MuJoCo time step; must divide the control period.
    - ``max_cycles``: truncation step count.
    - ``render_mode``: None or ``"rgb_array"`` (a chase view of both drones).
    - ``reward_weights``: a RewardWeights or a dict of its fields.
    - ``safe_distance`` (m, 0.4): drone distance under which the safety term turns negative.
    - ``perception``: ``"geometric"`` (default, ground-truth overlap), None (no overlap term,
      fastest) or ``"sfm"`` (the structure-from-motion pipeline runs at the camera rate on both
      onboard images once the drones fly in formation, as in the paper: follower within 0.1 m of its
      slot and 0.05 rad of the leader's attitude; map terms in the reward, ``infos[agent]["map"]``,
      the map in ``env.sfm.map``). Odometry for the pipeline is the true camera poses: the scale,
      the map's anchor, and the relative attitude that the pipeline fuses with the images'
      two-view rotation by default, its bias measured by the leader camera's motion between
      keyframes (``SfMPipeline``). The first 10 keyframes are merged
      provisionally and re-merged once that estimate settles, so ``coverage`` can be 0 at the
      keyframe that triggers the re-merge.
    - ``odometry_noise`` (m; default: the scenario's, 0): standard deviation of the noise on the
      baseline length that the SfM pipeline takes from odometry as its scale.
    - ``overlap_grid``: (columns, rows) of the rays used for the overlap (12, 9).
    - ``step_kernel``: ``"auto"`` (default), ``"c"`` or ``"python"``. The step's arithmetic (thrusts,
      observations, rewards, infos, failure checks) runs in a small C library compiled with the
      system's C compiler on first use and cached (``envs/step_kernel.c``; about 3x faster per
      step), or in pure Python. ``"auto"`` falls back to Python when there is no compiler;
      ``"c"`` raises instead. Both agree to rounding, not bit for bit (qpos within 1e-11 m over 500 steps; tested); ``env.step_kernel`` and
      ``env.step_kernel_status`` say which runs and why.

    ## Version History

    - v0: initial release.
    """

    metadata = {"name": "flexrig_formation_v0", "render_modes": ["rgb_array"], "render_fps": 100,
                "is_parallelizable": True}

    def __init__(
        self,
        scenario: Scenario | str | None = None,
        *,
        obs_type: ObsType = "state",
        action_type: ActionType = "thrust_torque",
        control_rate: float = 100.0,
        physics_dt: float = 0.005,
        max_cycles: int | None = None,
        render_mode: str | None = None,
        reward_weights: RewardWeights | dict[str, float] | None = None,
        safe_distance: float = 0.4,
        perception: Literal["geometric", "sfm"] | None = "geometric",
        odometry_noise: float | None = None,
        overlap_grid: tuple[int, int] = (12, 9),
        step_kernel: Literal["auto", "c", "python"] = "auto",
    ) -> None:
        self.config = EnvConfig(
            scenario=resolve_scenario(scenario), obs_type=obs_type, action_type=action_type, control_rate=control_rate,
            physics_dt=physics_dt, max_cycles=max_cycles, render_mode=render_mode,
            reward_weights=RewardWeights() if reward_weights is None else reward_weights, safe_distance=safe_distance,
            perception=perception, odometry_noise=odometry_noise, overlap_grid=overlap_grid, step_kernel=step_kernel)
        cfg = self.config
        self.scenario = cfg.scenario
        self.obs_type = cfg.obs_type
        self.action_type = cfg.action_type
        self.control_rate = cfg.control_rate
        self.control_dt = 1.0 / self.control_rate
        self.substeps = cfg.substeps
        self.camera_period = cfg.camera_period
        self.max_cycles = cfg.episode_steps
        self.render_mode = cfg.render_mode
        self.reward_weights = cfg.reward_weights
        self.safe_distance = cfg.safe_distance
        self.perception = cfg.perception
        self.metadata = {**self.metadata, "render_fps": int(round(self.control_rate))}

        self.sim = FlexRigSim(self.scenario, physics_dt=cfg.physics_dt)
        self.actuation = Actuation(self.scenario.quadrotor, cfg.action_type)
        self.overlap = GeometricOverlap(self.sim.model, self.sim.camera_model, cfg.overlap_grid) \
            if cfg.perception in ("geometric", "sfm") else None
        self.odometry_noise = cfg.odometry_sigma
        self.sfm: SfMPipeline | None = None
        self._sfm_terms = {"coverage": 0.0, "match_overlap": 0.0}
        self._map_info: dict[str, Any] = {}
        self.obs_layout = dict(OBS_LAYOUT)
        self.possible_agents = list(AGENTS)
        self.agents: list[str] = []
        self._obs_low, self._obs_high = self._state_bounds()
        self._observation_spaces = {a: self._make_observation_space() for a in self.possible_agents}
        self._action_spaces = {a: spaces.Box(-1.0, 1.0, (4,), np.float32) for a in self.possible_agents}
        self.state_space = spaces.Box(-np.inf, np.inf, (26,), np.float32)
        self._np_random: np.random.Generator | None = None
        self._np_random_seed: int | None = None
        self._steps = 0
        self._started = False
        self._failures: dict[str, str | None] = dict.fromkeys(AGENTS)
        self._overlap_value = 0.0
        self._images: dict[str, np.ndarray] = {}
        self._image_tick = -1
        self._path = PathEvaluator(self.scenario)
        self._lateral = self.scenario.lateral_direction
        self._heading_quat = yaw_quat(self._path.heading)
        self._obs_low2 = np.tile(self._obs_low, (len(AGENTS), 1))
        self._obs_high2 = np.tile(self._obs_high, (len(AGENTS), 1))
        self._step_kernel_request = cfg.step_kernel
        self._kernel_rewards: tuple[RewardWeights, float] | None = None
        self._bind_kernel()

    def _bind_kernel(self) -> None:
        """Use the compiled step kernel when asked for (``"c"``) or available (``"auto"``)."""
        self._kernel: StepKernel | None = None
        self._reference_table: ReferenceTable | None = None
        if self._step_kernel_request == "python":
            self.step_kernel, self.step_kernel_status = "python", "python (requested)"
            return
        lib, status = load_library()
        if lib is None:
            if self._step_kernel_request == "c":
                raise RuntimeError(f"step_kernel='c' but the compiled step kernel is {status}")
            self.step_kernel, self.step_kernel_status = "python", f"python (the compiled kernel is {status})"
            return
        self._kernel = StepKernel(lib, self.sim, self.actuation, self._obs_low, self._obs_high, self._path.heading,
                                  self._lateral, (FORMATION_SCALE, ATTITUDE_SCALE))
        self._reference_table = ReferenceTable(self._path, self.scenario, REFERENCE_HORIZONS, self.sim.physics_dt,
                                               self.substeps)
        if self.overlap is not None:
            self._kernel.bind_overlap(self.overlap, *(self.sim.handles[a].camera for a in AGENTS))
        self.step_kernel, self.step_kernel_status = "c", status

    # -- pickling: the kernel holds pointers into this process's MjData ---------------------------
    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_kernel"] = state["_reference_table"] = None
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        if self.step_kernel == "c":
            self._step_kernel_request = "auto"  # a machine without a compiler falls back to Python
            self._bind_kernel()
            if self._kernel is not None and self._started:
                self._configure_kernel()

    # -- spaces -----------------------------------------------------------------------------------
    def _state_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Finite bounds of the state observation; observations are clipped into them."""
        vol = self.scenario.flight_volume
        lo, hi = np.asarray(vol.lower) - OBS_MARGIN, np.asarray(vol.upper) + OBS_MARGIN
        span = hi - lo
        parts = {
            "position": (lo, hi), "velocity": (-MAX_OBS_SPEED, MAX_OBS_SPEED),
            "quaternion": (-1.0, 1.0), "angular_velocity": (-MAX_OBS_RATE, MAX_OBS_RATE),
            "partner_relative_position": (-span, span), "partner_relative_quaternion": (-1.0, 1.0),
            "reference_relative_position": (-np.tile(span, 3), np.tile(span, 3)),
            "reference_velocity": (-MAX_OBS_SPEED, MAX_OBS_SPEED), "reference_yaw": (-1.0, 1.0),
        }
        low, high = np.zeros(OBS_SIZE, np.float32), np.zeros(OBS_SIZE, np.float32)
        for name, (a, b) in parts.items():
            low[OBS_LAYOUT[name]], high[OBS_LAYOUT[name]] = a, b
        return low, high

    def _make_observation_space(self) -> spaces.Space:
        state = spaces.Box(self._obs_low, self._obs_high, dtype=np.float32)
        cam = self.scenario.camera
        rgb = spaces.Box(0, 255, (cam.height, cam.width, 3), np.uint8)
        if self.obs_type == "state":
            return state
        if self.obs_type == "rgb":
            return rgb
        return spaces.Dict({"state": state, "rgb": rgb})

    def observation_space(self, agent: str) -> spaces.Space:
        return self._observation_spaces[self._known(agent)]

    def action_space(self, agent: str) -> spaces.Space:
        return self._action_spaces[self._known(agent)]

    def _known(self, agent: str) -> str:
        if agent not in AGENTS:
            raise ValueError(f"unknown agent {agent!r}; agents are {list(AGENTS)}")
        return agent

    @property
    def model(self):
        """The ``mujoco.MjModel`` being simulated."""
        return self.sim.model

    @property
    def data(self):
        """The ``mujoco.MjData`` being simulated."""
        return self.sim.data

    @property
    def world(self):
        """Ground-truth geometry of the world (:class:`~flexrig_env.assets.world.WorldGeometry`)."""
        return self.sim.world

    @property
    def intrinsics(self) -> np.ndarray:
        """Intrinsic matrix K (3, 3) of both onboard cameras (OpenCV convention)."""
        return self.sim.camera_model.K.copy()

    @property
    def distortion(self) -> np.ndarray:
        """Distortion coefficients d (k1, k2, p1, p2, k3) of both onboard cameras."""
        return self.sim.camera_model.dist.copy()

    @property
    def np_random(self) -> np.random.Generator:
        if self._np_random is None:
            self._np_random, self._np_random_seed = seeding.np_random()
        return self._np_random

    # -- episode ----------------------------------------------------------------------------------
    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        """Start an episode. ``options`` is accepted for API compatibility and not used."""
        if seed is not None or self._np_random is None:
            self._np_random, self._np_random_seed = seeding.np_random(seed)
        self.sim.reset(self._np_random)
        self.agents = list(self.possible_agents)
        self._steps = 0
        self._started = True
        self._failures = dict.fromkeys(self.possible_agents)
        if self._kernel is not None:
            self._configure_kernel()
        if self.perception == "sfm":
            self.sfm = SfMPipeline(self.sim.camera_model.K, self.sim.camera_model.dist)
            self._sfm_terms = {"coverage": 0.0, "match_overlap": 0.0}
            self._map_info = {"points": 0, "keyframes": 0, "last_reason": None, "match_overlap": 0.0}
        self._camera_tick()
        obs_array, info, _ = self._compute()
        obs, _, infos = self._package(obs_array, info, {a: None for a in self.possible_agents})
        return obs, infos

    def _configure_kernel(self) -> None:
        self._configure_rewards()
        self._kernel.sync_warnings()

    def _configure_rewards(self) -> None:
        w = self.reward_weights
        self._kernel.configure((w.formation, w.attitude, w.overlap, w.safety), self.safe_distance)
        self._kernel_rewards = (w, self.safe_distance)  # what the kernel holds (a user may replace them)

    def step(self, actions: dict[str, Any]):
        if not self._started:
            raise RuntimeError("step() called before reset(); call env.reset() first")
        if not self.agents:
            raise RuntimeError("step() called after the episode ended (every agent is done); call env.reset()")
        sim = self.sim
        kernel = self._kernel
        if kernel is not None:
            self._stage(actions, kernel)  # raises before anything changes; writes the thrusts
            if self.actuation.needs_rate_loop:  # the rate loop reads the body rates every substep
                mujoco.mj_step(sim.model, sim.data)
                for _ in range(self.substeps - 1):
                    kernel.actuate()
                    mujoco.mj_step(sim.model, sim.data)
            else:
                mujoco.mj_step(sim.model, sim.data, nstep=self.substeps)
        else:
            actions_array = self._validate(actions)  # raises before anything changes
            if self.actuation.needs_rate_loop:
                for _ in range(self.substeps):
                    rates = sim.data.qvel[sim.qvel_index[:, 3:]]
                    sim.set_all_rotor_thrusts(self.actuation.rotor_thrusts(actions_array, rates))
                    sim.step(1)
            else:
                sim.set_all_rotor_thrusts(self.actuation.rotor_thrusts(actions_array, None))
                sim.step(self.substeps)
        self._steps += 1
        if self._steps % self.camera_period == 0:
            self._camera_tick()

        obs_array, info, flags = self._compute()
        failed = False
        if flags or sim.data.ncon:
            rows = info[:2 * STATE].reshape(2, STATE)
            failures = sim.classify(flags, rows[:, :7], rows[:, 7:])
            failed = any(r is not None for r in failures.values())
        if failed:
            reasons = {a: failures[a] or "partner_terminated" for a in self.possible_agents}
            self._failures = dict(failures)
        else:
            reasons = {a: None for a in self.possible_agents}
        obs, rewards, infos = self._package(obs_array, info, reasons)
        terminations = {a: failed for a in self.possible_agents}
        truncated = (not failed) and self._steps >= self.max_cycles
        truncations = {a: truncated for a in self.possible_agents}
        if failed or truncated:
            self.agents = []
        return obs, rewards, terminations, truncations, infos

    def _stage(self, actions: dict[str, Any], kernel: StepKernel) -> None:
        """Put both actions into the kernel and write the rotor thrusts; raises on bad input (as
        :meth:`_validate`) with nothing written."""
        lead, follow = AGENTS
        if type(actions) is dict and len(actions) == 2:  # fast path: two real-valued (4,) arrays
            a0, a1 = actions.get(lead), actions.get(follow)
            if (type(a0) is np.ndarray and type(a1) is np.ndarray and a0.shape == (4,) and a1.shape == (4,)
                    and a0.dtype in _FAST_DTYPES and a1.dtype in _FAST_DTYPES):
                staged = kernel.actions
                staged[0] = a0
                staged[1] = a1
                if kernel.actuate():
                    return
        kernel.actions[:] = self._validate(actions)  # raises with the reason
        if not kernel.actuate():
            raise RuntimeError("the step kernel refused actions that passed validation")

    def _validate(self, actions: dict[str, Any]) -> np.ndarray:
        """The actions as a (2, 4) float64 array in agent order, clipped to [-1, 1]; raises on bad input."""
        if not isinstance(actions, dict):
            raise ValueError(f"actions must be a dict from agent to action, got {type(actions).__name__}")
        if len(actions) != len(self.agents) or any(a not in actions for a in self.agents):
            unknown = [a for a in actions if a not in self.agents]
            if unknown:
                raise ValueError(f"actions for unknown or finished agent(s) {unknown}; active agents are {self.agents}")
            missing = [a for a in self.agents if a not in actions]
            raise ValueError(f"no action for agent(s) {missing}; every active agent must act each step")
        raw = [actions[a] for a in self.agents]
        ok = all(type(r) is np.ndarray and r.dtype in _FAST_DTYPES for r in raw)
        if ok:  # fast path: arrays whose cast to float64 is exact or rounds (never overflows)
            try:
                stacked = np.array(raw, dtype=np.float64)
                ok = stacked.shape == (len(self.agents), 4) and bool(np.isfinite(stacked).all())
            except ValueError:  # ragged
                ok = False
        if not ok:
            for agent in self.agents:
                self._check_one(agent, actions[agent])
            stacked = np.array([np.asarray(actions[a]) for a in self.agents], dtype=np.float64)
        np.maximum(stacked, -1.0, out=stacked)
        return np.minimum(stacked, 1.0, out=stacked)

    @staticmethod
    def _check_one(agent: str, raw: Any) -> None:
        try:
            a = np.asarray(raw)
        except Exception as exc:  # ragged sequences and the like
            raise ValueError(f"action for {agent!r} is not an array: {exc}") from None
        if a.dtype.kind not in "fiu":
            raise ValueError(f"action for {agent!r} has dtype {a.dtype}; expected a real number array")
        if a.shape != (4,):
            raise ValueError(f"action for {agent!r} has shape {a.shape}; expected (4,)")
        if not np.isfinite(a).all():
            raise ValueError(f"action for {agent!r} contains NaN or Inf: {a.tolist()}")
        with np.errstate(over="ignore"):  # a longdouble beyond float64's range would become inf
            if not np.isfinite(a.astype(np.float64)).all():
                raise ValueError(f"action for {agent!r} holds values beyond float64's range: {a.tolist()}")

    # -- cameras ----------------------------------------------------------------------------------
    def _camera_tick(self) -> None:
        tick = self._steps // self.camera_period
        if self._kernel is not None and self.overlap is not None:
            self._overlap_value = self._kernel.overlap_fraction()
        elif self.overlap is not None:
            self._overlap_value = self.overlap.fraction(self.sim.data, self.sim.camera_pose("leader"),
                                                        self.sim.camera_pose("follower"))
        if self.obs_type != "state" or self.sfm is not None:
            self._render_images(tick)
        if self.sfm is not None:
            self._sfm_step()

    def _sfm_step(self) -> None:
        """Run the SfM pipeline on this camera tick with odometry (the true camera poses; the baseline
        length perturbed by ``odometry_noise``): the paper's external scale source, made explicit."""
        lead, fol = self.sim.state("leader"), self.sim.state("follower")
        slot = lead.position + self.scenario.formation_offset(self.sim.time)
        aligned = abs(float(np.dot(lead.quaternion, fol.quaternion))) > math.cos(SFM_MAX_ANGLE / 2)
        if np.linalg.norm(fol.position - slot) > SFM_MAX_SLOT_ERROR or not aligned:
            # The paper activates the sensor once the drones fly in formation with the same attitude.
            self._sfm_terms = {"coverage": 0.0, "match_overlap": self._map_info["match_overlap"]}
            self._map_info.update({"last_reason": "waiting for formation", "keyframe": False, "new_voxels": 0})
            return
        pl, pf = self.sim.camera_pose("leader"), self.sim.camera_pose("follower")
        baseline = float(np.linalg.norm(pf.position - pl.position))
        if self.odometry_noise > 0:
            baseline = max(1e-3, baseline + float(self._np_random.normal(0.0, self.odometry_noise)))
        res = self.sfm.process(self._images["leader"], self._images["follower"], pl, baseline, right_pose=pf)
        coverage = min(1.0, res.new_voxels / COVERAGE_VOXELS) if res.keyframe else 0.0
        if res.reconstruction is not None:
            detected = max(1, self.sfm.n_features)
            self._map_info["match_overlap"] = min(1.0, res.inliers / detected)
        self._sfm_terms = {"coverage": coverage, "match_overlap": self._map_info["match_overlap"]}
        self._map_info.update({"points": res.map_points, "keyframes": self.sfm.keyframes,
                               "last_reason": res.reason, "keyframe": res.keyframe, "new_voxels": res.new_voxels})

    def _render_images(self, tick: int) -> None:
        self._images = {a: self.sim.render_camera(a) for a in self.possible_agents}
        self._image_tick = tick

    def camera_image(self, agent: str) -> np.ndarray:
        """The agent's onboard image (H, W, 3) uint8 at the latest camera tick (do not modify it)."""
        self._known(agent)
        if not self._started:
            raise RuntimeError("camera_image() called before reset()")
        tick = self._steps // self.camera_period
        if self._image_tick != tick:
            self._render_images(tick)
        return self._images[agent]

    def camera_images(self) -> dict[str, np.ndarray]:
        return {a: self.camera_image(a) for a in self.possible_agents}

    def camera_pose(self, agent: str):
        """The agent's camera pose now (:class:`~flexrig_env.perception.camera.CameraPose`, OpenCV axes)."""
        return self.sim.camera_pose(self._known(agent))

    def render(self):
        if self.render_mode is None:
            gymnasium.logger.warn("render() called with render_mode=None; pass render_mode='rgb_array'")
            return None
        return self.sim.render_chase()

    def close(self) -> None:
        self.sim.close()

    def state(self) -> np.ndarray:
        """Global state: for each drone position, velocity, quaternion, body rates (26,)."""
        parts = []
        for a in self.possible_agents:
            s = self.sim.state(a)
            parts += [s.position, s.velocity, s.quaternion, s.angular_velocity]
        return np.concatenate(parts).astype(np.float32)

    # -- observations, rewards, infos -------------------------------------------------------------
    def _compute(self) -> tuple[np.ndarray, np.ndarray, int]:
        """The state observations (2, 34) float32, the info vector (the kernel's layout, see
        ``envs/kernel.py``) and the failure flags of :meth:`FlexRigSim.failure_flags`, all fresh,
        by the compiled kernel or by the same arithmetic in Python."""
        kernel = self._kernel
        if kernel is None:
            return self._compute_python()
        if self._kernel_rewards[0] is not self.reward_weights or self._kernel_rewards[1] != self.safe_distance:
            self._configure_rewards()
        flags = kernel.observe(self._reference_table.address(self.sim.data.time), self._overlap_value)
        return kernel.obs.copy(), kernel.info.copy(), flags

    def _compute_python(self) -> tuple[np.ndarray, np.ndarray, int]:
        """:meth:`_compute` in Python: the reference the compiled kernel is tested against.

        Small vectors as Python floats (cheaper than NumPy calls on 3-vectors)."""
        qpos, qvel = self.sim.states()
        flags = self.sim.failure_flags(qpos, qvel)
        t = self.sim.time
        sc = self.scenario
        (lx, ly, lz, *ql), (fx, fy, fz, *qf) = qpos.tolist()
        (lvx, lvy, lvz, *lw), (fvx, fvy, fvz, *fw) = qvel.tolist()
        euler = (euler_from_quat(ql), euler_from_quat(qf))
        leader_yaw = euler[0][2]
        heading = self._path.heading

        path, path_vel, path_acc = self._path.sample(t, REFERENCE_HORIZONS)
        px0, py0, pz0 = path[0]
        lat = self._lateral
        dys = [sc.baseline_at(t + h) for h in REFERENCE_HORIZONS] if sc.baseline_schedule \
            else [sc.baseline] * len(REFERENCE_HORIZONS)
        ref_l = path
        ref_f = [[lx + x - px0 + dy * lat[0], ly + y - py0 + dy * lat[1], lz + z - pz0 + dy * lat[2]]
                 for (x, y, z), dy in zip(path, dys)]
        rows = []
        for (x, y, z), q, vel, w, (ox, oy, oz), qo, ref, rvel, ryaw in (
            ((lx, ly, lz), ql, (lvx, lvy, lvz), lw, (fx, fy, fz), qf, ref_l, path_vel, heading),
            ((fx, fy, fz), qf, (fvx, fvy, fvz), fw, (lx, ly, lz), ql, ref_f, (lvx, lvy, lvz), leader_yaw),
        ):
            rel_ref = [c for (rx, ry, rz) in ref for c in (rx - x, ry - y, rz - z)]
            rows.append([x, y, z, *vel, *q, *w, ox - x, oy - y, oz - z, *quat_conj_mul(q, qo), *rel_ref, *rvel,
                         math.cos(ryaw), math.sin(ryaw)])
        state_obs = np.array(rows, dtype=np.float32)
        np.maximum(state_obs, self._obs_low2, out=state_obs)  # two ufuncs: cheaper than np.clip
        np.minimum(state_obs, self._obs_high2, out=state_obs)

        hq = self._heading_quat
        cos_half = (abs(ql[0] * hq[0] + ql[1] * hq[1] + ql[2] * hq[2] + ql[3] * hq[3]),
                    abs(qf[0] * ql[0] + qf[1] * ql[1] + qf[2] * ql[2] + qf[3] * ql[3]))
        errors = (math.dist((lx, ly, lz), ref_l[0]), math.dist((fx, fy, fz), ref_f[0]))
        distance = math.dist((lx, ly, lz), (fx, fy, fz))
        safety = safety_term(False, distance, self.safe_distance)
        scalars = []
        for k in range(len(AGENTS)):
            scalars += [formation_term(errors[k]), attitude_term(2.0 * math.acos(min(1.0, cos_half[k]))), safety]
        weights, overlap = self.reward_weights, self._overlap_value
        rewards = [weights.total({"formation": scalars[3 * k], "attitude": scalars[3 * k + 1], "overlap": overlap,
                                  "safety": safety}) for k in range(len(AGENTS))]
        info = np.array([*qpos[0].tolist(), *qvel[0].tolist(), *qpos[1].tolist(), *qvel[1].tolist(),
                         *euler[0], *euler[1], *ref_l[0], *path_vel, *ref_f[0], lvx, lvy, lvz, *path_acc,
                         *scalars, *rewards, distance, leader_yaw, dys[0]])
        return state_obs, info, flags

    def _package(self, state_obs: np.ndarray, info: np.ndarray, reasons: dict[str, str | None]):
        """The observation, reward and info dicts of both agents from :meth:`_compute`'s arrays.

        The infos hold views of ``info`` (fresh every step, so safe to keep)."""
        f0, a0, s0, f1, a1, s1, r0, r1, distance, leader_yaw, dy = info[TERMS:].tolist()
        base = ((f0, a0, s0, r0), (f1, a1, s1, r1))
        heading = self._path.heading
        overlap = self._overlap_value
        weights = self.reward_weights
        sfm_terms = self._sfm_terms if self.sfm is not None else None
        t = self.sim.time
        accel = info[ACCEL:ACCEL + 3]
        failures = self._failures
        obs, rewards, infos = {}, {}, {}
        for k, agent in enumerate(AGENTS):
            if self.obs_type == "state":
                obs[agent] = state_obs[k]
            elif self.obs_type == "rgb":  # a copy: callers keep what they are given
                obs[agent] = self._images[agent].copy()
            else:
                obs[agent] = {"state": state_obs[k], "rgb": self._images[agent].copy()}
            reason = reasons[agent]
            formation, attitude, safety, reward = base[k]
            terms = {"formation": formation, "attitude": attitude, "overlap": overlap, "safety": safety}
            if reason is not None and reason != "partner_terminated":
                terms["safety"] = safety - 1.0  # safety_term(True, ...)
                reward = None
            if sfm_terms is not None:
                terms.update(sfm_terms)
                reward = None
            rewards[agent] = weights.total(terms) if reward is None else reward
            s, o, r = STATE * k, STATE * (1 - k), REFS + 6 * k
            infos[agent] = {
                "position": info[s:s + 3], "quaternion": info[s + 3:s + 7], "velocity": info[s + 7:s + 10],
                "angular_velocity": info[s + 10:s + 13], "euler": info[EULER + 3 * k:EULER + 3 * k + 3],
                "reference": {"position": info[r:r + 3], "velocity": info[r + 3:r + 6], "acceleration": accel,
                              "yaw": heading if k == 0 else leader_yaw},
                "partner": {"position": info[o:o + 3], "quaternion": info[o + 3:o + 7],
                            "velocity": info[o + 7:o + 10], "angular_velocity": info[o + 10:o + 13]},
                "reward_terms": terms, "termination_reason": reason, "failures": dict(failures),
                "overlap": overlap, "baseline": distance, "baseline_reference": dy, "time": t,
            }
            if sfm_terms is not None:
                infos[agent]["map"] = dict(self._map_info)
        return obs, rewards, infos


def parallel_env(**kwargs: Any) -> FlexRigParallelEnv:
    """The parallel env; keyword arguments as :class:`FlexRigParallelEnv`."""
    return FlexRigParallelEnv(**kwargs)


def env(**kwargs: Any):
    """The AEC version (PettingZoo's ``parallel_to_aec`` of :func:`parallel_env`)."""
    return parallel_to_aec(parallel_env(**kwargs))
