"""PettingZoo parallel environment: camera drones (two, or a leader and k followers) forming a flexible stereo rig.

The class docstring is the specification. The plumbing lives beside it: the arguments
(``config.py``), the accessors and step binding (``base.py``), the layouts (``layout.py``), the
simulation (``core.py``), the actions
(``actions.py``), the step's arithmetic compiled (``kernel.py``) and in Python (``python_step.py``),
the map terms (``sfm_task.py``) and the packing of the returned dicts (``returns.py``).
"""

from __future__ import annotations

import functools
from typing import Any, Literal

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from pettingzoo import ParallelEnv
from pettingzoo.utils.conversions import parallel_to_aec

from flexrig_env.envs.actions import ACTION_SIZE
from flexrig_env.envs.actuation import ActionType, Actuation
from flexrig_env.envs.baseline_command import LEADER_ACTION_SIZE, BaselineCommand
from flexrig_env.envs.base import RigEnvBase
from flexrig_env.envs.config import EnvConfig
from flexrig_env.envs.core import FlexRigSim
from flexrig_env.disturbances.randomize import Randomization, resolve_randomization
from flexrig_env.envs.conditions import EpisodeConditions
from flexrig_env.envs.description import EnvDescription, PlanBoard
from flexrig_env.envs.kernel import CompiledStep
from flexrig_env.envs.layout import BASELINE_OBS_FIELDS, STATE_SIZE, observation_layout, state_bounds
from flexrig_env.envs.returns import InfoViews, package
from flexrig_env.envs.rewards import RewardWeights
from flexrig_env.envs.perception import Perception
from flexrig_env.formation import Formation
from flexrig_env.params import PHYSICS_DT
from flexrig_env.paths import PathEvaluator
from flexrig_env.scenario import Scenario, resolve_scenario

ObsType = Literal["state", "rgb", "state_rgb"]


class FlexRigParallelEnv(RigEnvBase, ParallelEnv):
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

    A scenario with ``followers = k >= 2`` (and a ``[formation]`` table of slots,
    :mod:`flexrig_env.rig`) flies a rig of ``k + 1`` drones: ``["leader", "follower_1", ...,
    "follower_k"]``, every one acting every step, the episode ending for all when one fails. What
    differs from two drones is said under each heading below ("A rig"); two drones are unchanged.

    ## Action Space

    ``Box(-1, 1, (4,), float32)`` for each agent. Finite actions outside the box are clipped.

    | action_type | index 0 | index 1..3 |
    |---|---|---|
    | ``"thrust_torque"`` (default) | u1, total thrust, [0, 4 b Omega_max^2] = [0, 20.5] N | u2, u3, u4: body torques within Eq. 11 (with the arm length): +-0.87, +-0.87, +-0.39 N m |
    | ``"rotor_speeds"`` | Omega_0 of rotor ``motor0`` (+x) | Omega_1..3 of ``motor1`` (+y), ``motor2`` (-x), ``motor3`` (-y); each in [0, Omega_max] |
    | ``"thrust_rates"`` | u1 as above | body rates p, q, r in +-``max_body_rate`` (2 pi rad/s), tracked by an inner rate loop at the physics rate |

    Mapping ``a -> lo + (a + 1) / 2 (hi - lo)``. Rotor thrusts that the inverse mixer asks beyond
    [0, b Omega_max^2] are clipped rotor by rotor (inputs in Eq. 11's box can still saturate).

    With ``baseline_control=True`` the leader's action is ``Box(-1, 1, (5,), float32)``: index 4
    commands the baseline, mapped the same way onto the scenario's ``baseline_range`` (default
    [0.6, 4] m); from the step's start the follower's slot moves toward it at most at
    ``baseline_rate`` (default 0.5 m/s). See Formation below.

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

    With ``baseline_control=True`` both drones' observations gain two entries (``(36,)``; the 34
    above are unchanged): 34 ``baseline_command``, the baseline the leader commands, and 35
    ``baseline_reference``, the slot's baseline now (m, both within ``baseline_range``).

    A rig: ``Box((41,), float32)`` (:data:`~flexrig_env.envs.layout.RIG_OBS_FIELDS`), the partner's
    relative pose replaced by two: 13:16 ``leader_relative_position`` and 16:20
    ``leader_relative_quaternion`` (the leader's own: zeros and (1, 0, 0, 0)), 20:23
    ``neighbour_relative_position`` and 23:27 ``neighbour_relative_quaternion`` (the nearest other
    drone, the first of equally near ones), then the reference (27:41) as above; with
    ``baseline_control=True`` the two baseline entries at 41 and 42.

    The bounds are finite: positions within the flight volume plus 1 m, speeds within 30 m/s,
    body rates within 50 rad/s, relative positions within the volume's extent; values beyond are
    clipped (a drone that far out has already ended the episode).

    The leader's reference is the scenario's path. The follower's is its slot in the formation:
    ``p_leader(t) + (path(t + h) - path(t)) + offset(t + h)`` with the offset ``Dy`` to the
    leader's right (in a rig, each follower's own slot); its reference velocity is the leader's
    velocity and its reference yaw the leader's yaw. ``obs_type="rgb"``: the agent's onboard image, ``Box(0, 255, (480, 640, 3),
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
      ``safe_distance`` (a rig: ``d`` to the drone's nearest neighbour).
    - a rig's ``overlap``: each follower's with the leader's camera; the leader's the largest of them.
    - with ``perception="sfm"`` also ``coverage`` (new map voxels at a keyframe / 1000, at most 1;
      0 between keyframes) and ``match_overlap`` (RANSAC-verified matches between the two images at
      the last keyframe / detected features, in [0, 1]). A rig's: the new voxels of every pair's
      pipeline (each follower paired with the leader; points seen by three or more cameras
      triangulated from all, :mod:`flexrig_env.perception.multibaseline`), the first pair's matches.
    - with ``perception="predicted"`` instead ``predicted_coverage`` (the predicted map's newly
      covered 25 cm cells at an emulated keyframe / 100, at most 1) and ``predicted_error`` (the
      keyframe's mean predicted error / 5 cm, at most 1: a penalty, weighted -0.5), both 0 between
      keyframes (:mod:`flexrig_env.envs.predicted_task`).

    Default weights: formation 1, attitude 0.5, overlap 0.5, safety 10, coverage and match_overlap
    0.5, predicted_coverage 1, predicted_error -0.5.

    ## Starting State

    The scenario's initial conditions (the paper's by default: the leader hovering at (0, 0, 2) m,
    the follower on the floor at (-4, 0) with yaw pi/2), at rest, with rotors stopped, perturbed by
    Gaussian noise (``scenario.initial.position_noise`` per axis, ``yaw_noise``) drawn from the
    reset seed.

    ## Episode End

    Termination (for every agent) when a drone touches a cube or another drone, hits the floor
    faster than 0.75 m/s or tilted more than 30 degrees, leaves ``scenario.flight_volume``, or the
    simulation diverges (non-finite state or a MuJoCo warning; MuJoCo's auto-reset is disabled).
    ``infos[agent]["termination_reason"]`` says which (``"partner_terminated"`` for the other
    drone), and ``infos[agent]["failures"]`` gives every drone's own failure (``{"leader": None,
    "follower": "crash_on_floor"}``: the follower ended the episode; both when both failed in the
    same step; in a rig, two drones that touched both say ``"collision_with_partner"``, the others
    ``"partner_terminated"``). Truncation after ``max_cycles`` steps (default: the scenario's duration).

    ## Formation

    ``env.formation`` (:class:`~flexrig_env.formation.Formation`) is where the follower's slot is
    defined: the baseline Dy to the leader's right. Every episode starts from the scenario's
    ``baseline`` and ``baseline_schedule`` (steps); ``env.formation.set_baseline(dy, start=None)``
    flies ``dy`` from ``start`` (default: now) on, replacing what was scheduled from then, for a
    policy, a rule or a script. With ``baseline_control=True`` the leader's fifth action entry
    commands it at every step (``Formation.command_baseline``: a ramp at ``baseline_rate`` from
    where the baseline is; the scenario must start inside ``baseline_range``, without a schedule,
    and the slot must stay in the flight volume at both ends of the range). The MPC policies and
    the reference controller append that entry from a baseline rule (``baseline=``: a rule, a
    number, or None for the scenario's baseline; :mod:`flexrig_env.controllers.baseline_rules`). The follower's reference observations, its formation
    reward, the SfM gate and the MPC all read it; ``infos[agent]["baseline_reference"]`` is Dy now.
    The follower is *in formation* within 0.1 m of its slot (the MPC's vision constraints switch on;
    the SfM gate also wants the attitudes within 0.05 rad); the metrics count the formation as
    *reached* once it stays within 0.05 m and 0.05 rad of yaw for 1 s. Both are defined once, in
    :mod:`flexrig_env.formation`. A rig: ``env.formation.offset(t, k)`` is follower ``k``'s slot
    (0: ``follower_1``), ``offsets(t)`` all of them; the baseline is the rig's longest (the leader to
    the farthest slot), and setting or commanding it stretches every slot in proportion.

    Policies are built from ``env.description`` (:class:`~flexrig_env.envs.description.EnvDescription`:
    agents, action type, control rate, drone parameters, path, formation, the plan board the leader's
    MPC shares its plan on) and act on ``(observation, info)``; ``env.applied_inputs(agent)`` gives
    the (u1, u2, u3, u4) the rotors applied in the last physics step.

    ## Info

    ``position`` (3,), ``quaternion`` (4,) (w, x, y, z), ``velocity`` (3,), ``angular_velocity``
    (3,), ``euler`` (roll, pitch, yaw), ``reference`` (dict: position, velocity, acceleration,
    yaw), ``partner`` (dict: the other drone's position, quaternion, velocity, angular_velocity), ``reward_terms``, ``termination_reason`` (None while flying), ``failures`` (agent -> its own failure or None), ``overlap``, ``baseline``
    (the actual distance between the drones, m), ``baseline_reference`` (Dy now), ``time`` (s). In a
    rig, ``partner`` is the leader's state (the leader's: its nearest follower's) with its
    ``agent`` name, ``baseline`` the follower's distance to the leader and ``baseline_reference``
    its slot's (the leader's: the largest of them), and the leader's info also holds
    ``followers`` (agent -> position, quaternion, velocity, angular_velocity);
    with ``baseline_control=True`` also ``baseline_command`` (the commanded baseline, m). With
    ``perception="sfm"`` or ``"predicted"``: ``map`` (the SfM's summary, the prediction's under
    ``map["predicted"]``; with ``"predicted"`` the prediction's: ``predicted_completeness``,
    ``predicted_median_error``, ``predicted_cells_covered``, ``predicted_cells_seen``,
    ``keyframes``); with a map and ``baseline_control=True`` also ``scene_depth`` (``near``,
    ``median``, ``far``: the 10th, 50th, 90th percentile depth in m of what the leader's camera
    sees through 6 x 4 rays, 12 m when nothing; ``seen``, the fraction of rays that hit),
    refreshed at the camera rate: the depth a baseline is chosen on.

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
      keyframes (``SfMPipeline``; the scenario's ``[sfm]`` table chooses its map fusion, where
      the relative pose comes from, the block matcher's filters and the mapped depth). The first
      10 keyframes are merged
      provisionally and re-merged once that estimate settles, so ``coverage`` can be 0 at the
      keyframe that triggers the re-merge. With ``"sfm"`` the prediction runs beside the pipeline
      (``infos[agent]["map"]["predicted"]``, ``env.predicted``); ``"predicted"`` runs it alone: the
      SfM's outcome predicted at each camera tick without rendering, by ray casting against the
      ground truth and a stereo error model calibrated on real SfM flights
      (:mod:`flexrig_env.perception.predicted`), its map terms in the reward. Neither ``None`` nor
      ``"predicted"`` computes the geometric overlap (its term is 0). A rig of more than two drones:
      the map's gate opens when every follower is in formation; ``"sfm"`` runs a pipeline per
      leader-follower pair (``env._sfm.pipelines``), every one keyframing on the leader's images and
      merging into one map (``env.sfm.map``; ``coverage`` counts every pair's new voxels), and
      ``"predicted"`` predicts each keyframe for every pair.
    - ``odometry_noise`` (m; default: the scenario's, 0): standard deviation of the noise on the
      baseline length that the SfM pipeline takes from odometry as its scale.
    - ``overlap_grid``: (columns, rows) of the rays used for the overlap (12, 9).
    - ``baseline_control`` (False): the leader's action commands the baseline (above).
    - ``randomize`` (None): domain randomization, ``"default"`` or a
      :class:`~flexrig_env.disturbances.randomize.Randomization`: every reset draws the episode's
      ``[disturbances]`` and ``[sensors]`` tables from documented ranges (from the reset seed), in
      place of the scenario's; ``env.conditions.episode_scenario`` is what the episode flies.
    - ``step_kernel``: ``"auto"`` (default), ``"c"`` or ``"python"``. The step's arithmetic (thrusts,
      observations, rewards, infos, failure checks) runs in a small C library compiled with the
      system's C compiler on first use and cached (``envs/step_kernel.c``; 2.5-4.5x faster per
      step), or in pure Python. ``"auto"`` falls back to Python when there is no compiler;
      ``"c"`` raises instead. Both agree to rounding, not bit for bit (qpos within 1e-11 m over 500 steps; tested);
      a rig of more than two drones has its own library, one per size; ``env.step_kernel`` and
      ``env.step_kernel_status`` say which runs and why.

    ## Version History

    - v0: initial release. Since added, the defaults unchanged bit for bit: ``baseline_control``,
      ``perception="predicted"``, the prediction beside ``"sfm"``, ``infos[agent]["scene_depth"]``
      (changed since: only with a map and ``baseline_control=True``, where a baseline is decided on it),
      rigs of more than two drones (``followers`` in the scenario).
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
        physics_dt: float = PHYSICS_DT,
        max_cycles: int | None = None,
        render_mode: str | None = None,
        reward_weights: RewardWeights | dict[str, float] | None = None,
        safe_distance: float = 0.4,
        perception: Literal["geometric", "sfm", "predicted"] | None = "geometric",
        odometry_noise: float | None = None,
        overlap_grid: tuple[int, int] = (12, 9),
        step_kernel: Literal["auto", "c", "python"] = "auto",
        baseline_control: bool = False,
        randomize: str | Randomization | None = None,
    ) -> None:
        self.config = cfg = EnvConfig(
            scenario=resolve_scenario(scenario), obs_type=obs_type, action_type=action_type, control_rate=control_rate,
            physics_dt=physics_dt, max_cycles=max_cycles, render_mode=render_mode,
            reward_weights=RewardWeights() if reward_weights is None else reward_weights, safe_distance=safe_distance,
            perception=perception, odometry_noise=odometry_noise, overlap_grid=overlap_grid, step_kernel=step_kernel,
            baseline_control=baseline_control, randomize=resolve_randomization(randomize))
        self.scenario = cfg.scenario
        self.obs_type, self.action_type, self.perception = cfg.obs_type, cfg.action_type, cfg.perception
        self.control_rate = cfg.control_rate
        self.control_dt = 1.0 / self.control_rate
        self.substeps, self.camera_period, self.max_cycles = cfg.substeps, cfg.camera_period, cfg.episode_steps
        self.render_mode = cfg.render_mode
        self.reward_weights, self.safe_distance = cfg.reward_weights, cfg.safe_distance  # replaceable mid-episode
        self.odometry_noise = cfg.odometry_sigma
        self.metadata = {**self.metadata, "render_fps": int(round(self.control_rate))}

        self.conditions = EpisodeConditions(self.scenario, cfg.randomize)
        self.sim = FlexRigSim(self.conditions.model_scenario(), physics_dt=cfg.physics_dt, control_dt=self.control_dt)
        self.actuation = Actuation(self.scenario.quadrotor, cfg.action_type)
        self._perception = Perception(self.sim, cfg.perception, cfg.overlap_grid, scene_depth=cfg.baseline_control)
        self.overlap, self._sfm, self._predicted = self._perception.overlap, self._perception.sfm, \
            self._perception.predicted
        self.possible_agents = list(self.scenario.agents)
        n = len(self.possible_agents)
        self.obs_layout = observation_layout(cfg.baseline_control, n)
        self.agents: list[str] = []
        self._views = InfoViews(self.scenario.agents)
        self._obs_low, self._obs_high = state_bounds(self.scenario.flight_volume, n)
        self._observation_spaces = {a: self._make_observation_space() for a in self.possible_agents}
        sizes = {a: LEADER_ACTION_SIZE if cfg.baseline_control and a == "leader" else ACTION_SIZE
                 for a in self.possible_agents}
        self._action_spaces = {a: spaces.Box(-1.0, 1.0, (sizes[a],), np.float32) for a in self.possible_agents}
        self.state_space = spaces.Box(-np.inf, np.inf, (13 * n,), np.float32)
        self._np_random: np.random.Generator | None = None
        self._np_random_seed: int | None = None
        self._steps = 0
        self._started = False
        self._failures: dict[str, str | None] = dict.fromkeys(self.possible_agents)
        self._images: dict[str, np.ndarray] = {}
        self._image_tick = -1
        self._path = PathEvaluator(self.scenario)
        self.formation = Formation.of(self.scenario, clock=functools.partial(getattr, self.sim, "time"))
        self.baseline_command = BaselineCommand(self.formation, self.scenario.baseline_range,
                                                self.scenario.baseline_rate) if cfg.baseline_control else None
        self._description = EnvDescription(tuple(self.possible_agents), cfg.action_type, self.control_rate,
                                           self.scenario.quadrotor, self._path, self.formation, PlanBoard(
                                               self.scenario.disturbances.plan_delay, self.scenario.disturbances.plan_loss),
                                           self.scenario.camera, self.baseline_command)
        self._step_kernel_request = cfg.step_kernel
        self._bind_step()

    # -- spaces -----------------------------------------------------------------------------------
    def _make_observation_space(self) -> spaces.Space:
        low, high = self._obs_low, self._obs_high
        if self.config.baseline_control:
            extra = len(BASELINE_OBS_FIELDS)
            low = np.concatenate([low, np.full(extra, self.scenario.baseline_range[0], np.float32)])
            high = np.concatenate([high, np.full(extra, self.scenario.baseline_range[1], np.float32)])
        state = spaces.Box(low, high, dtype=np.float32)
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

    # -- episode ----------------------------------------------------------------------------------
    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        """Start an episode. ``options`` is accepted for API compatibility and not used."""
        if seed is not None or self._np_random is None:
            self._np_random, self._np_random_seed = seeding.np_random(seed)
        board = self._description.plans
        self.conditions.reset(self._np_random, self.sim, board, self._perception)  # randomize: this episode's
        self.sim.reset(self._np_random)  # a lossy link draws from its own generator, seeded from this episode's
        board.reset(np.random.default_rng(int(self._np_random.integers(2**63))) if board.loss > 0 else None)
        self.formation.reset()
        if self.baseline_command is not None:
            self.baseline_command.reset()
        self.agents = list(self.possible_agents)
        self._steps = 0
        self._started = True
        self._failures = dict.fromkeys(self.possible_agents)
        if isinstance(self._stepper, CompiledStep):
            self._stepper.reset(self.reward_weights, self.safe_distance)
        self._perception.reset(self._np_random)
        self._camera_tick()
        obs_array, info, _ = self._compute()
        obs, _, infos = self._package(obs_array, info, dict.fromkeys(self.possible_agents))
        return obs, infos

    def step(self, actions: dict[str, Any]):
        if not self._started:
            raise RuntimeError("step() called before reset(); call env.reset() first")
        if not self.agents:
            raise RuntimeError("step() called after the episode ended (every agent is done); call env.reset()")
        if self.baseline_command is not None:  # the leader's fifth entry: checked, then commanded
            actions, target = self.baseline_command.split(actions, self.agents)
            if target is not None:
                self.baseline_command.command(target, self.sim.time)
        self._stepper.advance(actions, self.agents)  # raises before anything changes
        self._steps += 1
        if self._steps % self.camera_period == 0:
            self._camera_tick()

        obs_array, info, flags = self._compute()
        sim = self.sim
        failed = False
        if flags or sim.data.ncon:
            rows = info[self._views.positions].reshape(len(self.possible_agents), STATE_SIZE)
            failures = sim.classify(flags, rows[:, :7], rows[:, 7:])  # qpos (position, quaternion), qvel
            failed = any(r is not None for r in failures.values())
        if failed:
            reasons = {a: failures[a] or "partner_terminated" for a in self.possible_agents}
            self._failures = dict(failures)
        else:
            reasons = dict.fromkeys(self.possible_agents)
        obs, rewards, infos = self._package(obs_array, info, reasons)
        terminations = {a: failed for a in self.possible_agents}
        truncated = (not failed) and self._steps >= self.max_cycles
        truncations = {a: truncated for a in self.possible_agents}
        if failed or truncated:
            self.agents = []
        return obs, rewards, terminations, truncations, infos

    def _compute(self) -> tuple[np.ndarray, np.ndarray, int]:
        """The state observations (2, 34) float32, the info vector (``layout.INFO_LAYOUT``) and the
        failure flags, all fresh, by the compiled kernel or by the same arithmetic in Python."""
        p = self._perception  # the pair's overlap term, or each drone's of a rig
        overlap = p.overlap_value if p.rig_overlaps is None else p.rig_overlaps
        return self._stepper.observe(overlap, self.reward_weights, self.safe_distance)

    def _package(self, state_obs: np.ndarray, info: np.ndarray, reasons: dict[str, str | None]):
        command = self.baseline_command
        terms, map_info = self._perception.returns()
        if command is not None:  # every drone observes the command and the slot's baseline after its state
            wide = np.empty((state_obs.shape[0], state_obs.shape[1] + 2), dtype=np.float32)
            wide[:, :-2] = state_obs
            wide[:, -2:] = command.observed(self.sim.time)
            state_obs = wide
        obs, rewards, infos = package(state_obs, info, reasons, self._failures, obs_type=self.obs_type, images=self._images,
                       heading=self._path.heading, overlap=self._perception.overlaps, weights=self.reward_weights,
                       map_terms=terms, map_info=map_info, time=self.sim.time, views=self._views)
        if command is not None:
            for agent in infos:
                infos[agent]["baseline_command"] = command.target
        self._perception.add_infos(infos)
        return obs, rewards, infos

    # -- cameras ----------------------------------------------------------------------------------
    def _camera_tick(self) -> None:
        tick = self._steps // self.camera_period
        if self.obs_type != "state" or self._perception.needs_images:
            self._render_images(tick)
        t = self.sim.time  # the slot (a rig: every follower's) the map's gate reads
        offset = self.formation.offset(t) if self.formation.followers == 1 else self.formation.offsets(t)
        self._perception.camera_tick(self.sim, self._kernel, offset, self._images, self._np_random,
                                     self.odometry_noise)


def parallel_env(**kwargs: Any) -> FlexRigParallelEnv:
    """The parallel env; keyword arguments as :class:`FlexRigParallelEnv`."""
    return FlexRigParallelEnv(**kwargs)


def env(**kwargs: Any):
    """The AEC version (PettingZoo's ``parallel_to_aec`` of :func:`parallel_env`)."""
    return parallel_to_aec(parallel_env(**kwargs))
