"""The env's keyword arguments as one frozen, validated record (:class:`EnvConfig`).

Checked the way scenarios are (:mod:`flexrig_env.validation`): NumPy numbers count as numbers,
``bool`` does not, floats must be finite, and every problem of one call is reported at once with
the argument's name. The relations to the scenario (the control period against the physics step
and the camera rate, the episode length against the control period) are checked here too, so that
a bad value is named where the user set it (a scenario's ``duration``, not ``max_cycles``).
"""

from __future__ import annotations

import typing
from dataclasses import dataclass, field
from typing import Literal

from flexrig_env.disturbances.randomize import RANDOMIZATIONS, Randomization
from flexrig_env.envs.actuation import ACTION_TYPES
from flexrig_env.envs.rewards import RewardWeights
from flexrig_env.params import PHYSICS_DT
from flexrig_env.rig import with_baseline
from flexrig_env.scenario import Scenario
from flexrig_env.validation import Problem, Rule, validate

OBS_TYPES = ("state", "rgb", "state_rgb")
PERCEPTION_MODES = (None, "geometric", "sfm", "predicted")
STEP_KERNELS = ("auto", "c", "python")
RENDER_MODES = ("rgb_array",)
MAX_CONTROL_RATE = 10_000.0  # Hz
MAX_OVERLAP_RAYS = 200  # per image axis
MAX_PHYSICS_DT = 0.02  # s


@dataclass(frozen=True)
class EnvConfig:
    """Everything :class:`~flexrig_env.envs.formation_v0.FlexRigParallelEnv` is configured with
    besides its scenario (whose docstring documents each argument). ``max_cycles`` and
    ``odometry_noise`` None take the scenario's duration and noise; :meth:`resolved` fills them."""

    scenario: Scenario
    obs_type: Literal["state", "rgb", "state_rgb"] = "state"
    action_type: Literal["thrust_torque", "rotor_speeds", "thrust_rates"] = "thrust_torque"
    control_rate: float = 100.0
    physics_dt: float = PHYSICS_DT
    max_cycles: int | None = None
    render_mode: Literal["rgb_array"] | None = None
    reward_weights: RewardWeights = field(default_factory=RewardWeights)
    safe_distance: float = 0.4
    perception: Literal["geometric", "sfm", "predicted"] | None = "geometric"
    odometry_noise: float | None = None
    overlap_grid: tuple[int, int] = (12, 9)
    step_kernel: Literal["auto", "c", "python"] = "auto"
    baseline_control: bool = False
    randomize: Randomization | None = None

    _RULES: typing.ClassVar[dict[str, Rule]] = {
        "obs_type": (None, f"one of {list(OBS_TYPES)}"),
        "action_type": (None, f"one of {list(ACTION_TYPES)}"),
        "control_rate": (lambda v: 0 < v <= MAX_CONTROL_RATE, f"a rate in (0, {MAX_CONTROL_RATE:g}] Hz"),
        "physics_dt": (lambda v: 0 < v <= MAX_PHYSICS_DT, f"a time step in (0, {MAX_PHYSICS_DT}] s"),
        "max_cycles": (lambda v: v is None or v >= 1, "None or an integer >= 1 (steps)"),
        "render_mode": (None, f"None or one of {list(RENDER_MODES)}"),
        "reward_weights": (None, "a RewardWeights or a dict of its fields (formation, attitude, overlap, safety, "
                                 "coverage, match_overlap)"),
        "safe_distance": (lambda v: v >= 0, "a finite distance >= 0 (m)"),
        "perception": (None, f"one of {list(PERCEPTION_MODES)}"),
        "odometry_noise": (lambda v: v is None or v >= 0, "None or a finite standard deviation >= 0 (m)"),
        "overlap_grid": (lambda g: all(1 <= n <= MAX_OVERLAP_RAYS for n in g),
                         f"(columns, rows): 2 integers in [1, {MAX_OVERLAP_RAYS}]"),
        "step_kernel": (None, f"one of {list(STEP_KERNELS)}"),
        "baseline_control": (None, "True or False"),
        "randomize": (None, f"None, one of {sorted(RANDOMIZATIONS)} or a Randomization"),
    }

    def __post_init__(self) -> None:
        validate(self, self._RULES, "", self._relations)

    def _relations(self) -> list[Problem]:
        problems = []
        sc = self.scenario
        substeps = (1.0 / self.control_rate) / self.physics_dt
        if abs(substeps - round(substeps)) > 1e-6 or round(substeps) < 1:
            problems.append(Problem("physics_dt", self.physics_dt,
                                    f"a time step that divides the control period 1/{self.control_rate:g} s"))
        camera_period = self.control_rate / sc.camera.rate
        if abs(camera_period - round(camera_period)) > 1e-6 or round(camera_period) < 1:
            problems.append(Problem("control_rate", self.control_rate,
                                    f"a multiple of the camera rate {sc.camera.rate:g} Hz"))
        if self.max_cycles is None and round(sc.duration * self.control_rate) < 1:
            problems.append(Problem("duration", sc.duration, (
                f"a scenario duration of at least one control period ({1.0 / self.control_rate:g} s at "
                f"control_rate = {self.control_rate:g} Hz)")))
        if self.baseline_control:
            problems += _commanded_baseline_problems(sc)
        return problems

    @classmethod
    def default_episode_steps(cls) -> int:
        """Steps of the default scenario at the default control rate (the Gymnasium registration's
        ``max_episode_steps``)."""
        return int(round(Scenario().duration * cls.__dataclass_fields__["control_rate"].default))

    @property
    def substeps(self) -> int:
        return int(round((1.0 / self.control_rate) / self.physics_dt))

    @property
    def camera_period(self) -> int:
        """Control steps per camera frame."""
        return int(round(self.control_rate / self.scenario.camera.rate))

    @property
    def episode_steps(self) -> int:
        """``max_cycles``, or the scenario's duration in control steps."""
        if self.max_cycles is not None:
            return self.max_cycles
        return int(round(self.scenario.duration * self.control_rate))

    @property
    def odometry_sigma(self) -> float:
        """``odometry_noise``, or the scenario's."""
        return float(self.scenario.sensors.baseline_noise if self.odometry_noise is None else self.odometry_noise)



def _commanded_baseline_problems(sc: Scenario) -> list[Problem]:
    """With ``baseline_control``: the episode starts inside ``baseline_range``, no schedule competes
    with the leader's command, and the slot stays in the flight volume at either end of the range
    (the slot is linear in the baseline, the volume a box: the ends bound every baseline between)."""
    from flexrig_env.validation import ConfigError

    lo, hi = sc.baseline_range
    problems = []
    if not lo <= sc.baseline <= hi:
        problems.append(Problem("baseline", sc.baseline, f"a start inside baseline_range {list(sc.baseline_range)} "
                                                          "(baseline_control=True)"))
    if sc.baseline_schedule:
        problems.append(Problem("baseline_schedule", sc.baseline_schedule, (
            "no schedule with baseline_control=True (the leader's action commands the baseline)")))
    for end in (lo, hi):
        try:
            with_baseline(sc, end).replace(baseline_schedule=())
        except ConfigError as exc:
            problems.append(Problem("baseline_range", sc.baseline_range, (
                f"a range the {'follower' if sc.followers == 1 else 'followers'} can fly at either end: at {end:g} m, "
                + "; ".join(
                    str(p) for p in exc.problems))))
    return problems

