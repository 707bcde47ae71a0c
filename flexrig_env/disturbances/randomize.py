"""Domain randomization: the disturbance and sensor tables drawn per episode from documented ranges.

``flexrig_env.parallel_env(randomize="default")`` (or a :class:`Randomization`) draws, at every
reset and from the reset seed, a :class:`~flexrig_env.disturbances.Disturbances` and a
:class:`~flexrig_env.sensors.Sensors` that replace the scenario's for that episode
(``env.conditions.episode_scenario`` is what was flown), for training policies that survive the conditions
of :mod:`flexrig_env.disturbances` (Tobin et al., "Domain randomization for transferring deep
neural networks from simulation to the real world", IROS 2017; Peng et al., ICRA 2018 for
dynamics). Each range is ``(low, high)``, drawn uniformly; the defaults span still air and an
ideal rig up to the issue's targets (3 m/s of wind, 1 m/s of turbulence, a rotor at 80%, a plan
0.1 s late and 20% lost) and its sensor table, the motor lag up to the 10 ms the NMPC flies:

- the mean wind's speed in ``wind`` m/s toward a uniformly drawn horizontal direction;
  ``turbulence`` m/s of Dryden turbulence;
- each rotor's efficiency in ``rotor_efficiency`` (a propeller's spread), and with probability
  ``damaged_rotor`` one rotor of one drone in ``damaged_efficiency``;
- a motor lag in ``motor_time_constant`` s (the compiled model then carries the lag's state);
- the plan link's ``plan_delay`` s and ``plan_loss``;
- with ``sensors``: a VIO odometry drifting ``position_random_walk`` m/sqrt(s) and
  ``attitude_random_walk`` deg/sqrt(s), biased ``attitude_bias`` deg, ``frame_drop``,
  ``image_noise`` grey levels and ``exposure_time`` s (they act on the SfM pipeline only).
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass

import numpy as np

from flexrig_env.disturbances.table import MAX_MOTOR_TIME_CONSTANT, MAX_PLAN_DELAY, Disturbances, RotorEfficiency
from flexrig_env.disturbances.wind import MAX_AIR_SPEED
from flexrig_env.sensors.table import Sensors
from flexrig_env.validation import Problem, Rule, validate

Range = tuple[float, float]


def _range(upper: float, unit: str, low: float = 0.0) -> Rule:
    return (lambda r: low <= r[0] <= r[1] <= upper, f"(low, high) with {low:g} <= low <= high <= {upper:g} {unit}")


@dataclass(frozen=True)
class Randomization:
    """The ranges the conditions of each episode are drawn from (the module docstring says how)."""

    wind: Range = (0.0, 3.0)
    turbulence: Range = (0.0, 1.0)
    rotor_efficiency: Range = (0.95, 1.0)
    damaged_rotor: float = 0.2
    damaged_efficiency: Range = (0.8, 0.95)
    motor_time_constant: Range = (0.0, 0.01)
    plan_delay: Range = (0.0, 0.1)
    plan_loss: Range = (0.0, 0.2)
    sensors: bool = True
    position_random_walk: Range = (0.0, 0.01)
    attitude_random_walk: Range = (0.0, 0.05)
    attitude_bias: Range = (0.0, 0.5)
    frame_drop: Range = (0.0, 0.05)
    image_noise: Range = (0.0, 2.0)
    exposure_time: Range = (0.0, 0.01)

    _RULES: typing.ClassVar[dict[str, Rule]] = {
        "wind": _range(MAX_AIR_SPEED, "m/s"), "turbulence": _range(MAX_AIR_SPEED, "m/s"),
        "rotor_efficiency": _range(1.0, ""), "damaged_rotor": (lambda v: 0 <= v <= 1, "a probability in [0, 1]"),
        "damaged_efficiency": _range(1.0, ""), "motor_time_constant": _range(MAX_MOTOR_TIME_CONSTANT, "s"),
        "plan_delay": _range(MAX_PLAN_DELAY, "s"), "plan_loss": _range(1.0, ""),
        "position_random_walk": _range(10.0, "m/sqrt(s)"), "attitude_random_walk": _range(10.0, "deg/sqrt(s)"),
        "attitude_bias": _range(45.0, "deg"), "frame_drop": (lambda r: 0 <= r[0] <= r[1] < 1,
                                                              "(low, high) with 0 <= low <= high < 1"),
        "image_noise": _range(128.0, "grey levels"), "exposure_time": _range(0.05, "s"),
    }

    def __post_init__(self) -> None:
        validate(self, self._RULES, "randomize", lambda: [])

    @property
    def lagged(self) -> bool:
        """Whether some episode may have a motor lag (the model must carry its state)."""
        return self.motor_time_constant[1] > 0

    def draw(self, rng: np.random.Generator, base: Disturbances | None = None,
             base_sensors: Sensors | None = None) -> tuple[Disturbances, Sensors]:
        """One episode's conditions, every draw from ``rng`` in a fixed order: ``base``'s and
        ``base_sensors``' (the scenario's tables) with the randomized fields drawn; what is not
        randomized (gusts, the baseline's noise; the sensors when ``sensors`` is False) is kept."""
        base, base_sensors = base or Disturbances(), base_sensors or Sensors()
        u = rng.uniform
        heading = u(0.0, 2.0 * math.pi)
        speed = u(*self.wind)
        wind = (speed * math.cos(heading), speed * math.sin(heading), 0.0)
        rotors = {a: [float(u(*self.rotor_efficiency)) for _ in range(4)] for a in ("leader", "follower")}
        damaged = rng.random() < self.damaged_rotor
        agent, rotor, efficiency = ("follower" if rng.random() < 0.5 else "leader"), int(rng.integers(4)), \
            float(u(*self.damaged_efficiency))
        if damaged:
            rotors[agent][rotor] = efficiency
        disturbances = dataclasses.replace(
            base, wind=wind, turbulence=float(u(*self.turbulence)),
            motor_time_constant=float(u(*self.motor_time_constant)),
            rotor_efficiency=RotorEfficiency(**{a: tuple(r) for a, r in rotors.items()}),
            plan_delay=float(u(*self.plan_delay)), plan_loss=float(u(*self.plan_loss)))
        draws = {k: float(u(*getattr(self, k))) for k in ("position_random_walk", "attitude_random_walk",
                                                          "attitude_bias", "frame_drop", "image_noise",
                                                          "exposure_time")}
        sensors = dataclasses.replace(base_sensors, odometry="vio", **draws) if self.sensors else base_sensors
        return disturbances, sensors


RANDOMIZATIONS = {"default": Randomization}


def resolve_randomization(value) -> Randomization | None:
    """None, a preset's name (``"default"``) or a :class:`Randomization`."""
    if value is None or isinstance(value, Randomization):
        return value
    if isinstance(value, str) and value in RANDOMIZATIONS:
        return RANDOMIZATIONS[value]()
    from flexrig_env.validation import ConfigError

    raise ConfigError([Problem("randomize", value, f"None, one of {sorted(RANDOMIZATIONS)} or a Randomization")])
