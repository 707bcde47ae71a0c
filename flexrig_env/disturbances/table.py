"""The scenario's ``[disturbances]`` table: what the air and the hardware do to the rig, all off by default.

Each field is one of the paper's "disturbances" (its closing line), applied in one place each:

- ``wind``, ``turbulence``, ``gusts``: the air (:mod:`.wind`), acting through rotor drag on the
  air-relative velocity inside the physics step (:mod:`.air`).
- ``motor_time_constant``, ``rotor_efficiency``: the rotors, as MuJoCo actuator dynamics (a
  first-order filter on each rotor's thrust) and actuator gains (a damaged propeller's thrust
  fraction) in the compiled model (:func:`flexrig_env.assets.drone.build_drone`).
- ``plan_delay``, ``plan_loss``: the link that carries the leader's plan to the follower
  (:class:`~flexrig_env.envs.description.PlanBoard`).

With every field at its default the simulation is the still-air, ideal-rotor one of the paper,
bit for bit as before the table existed.
"""

from __future__ import annotations

import typing
from dataclasses import dataclass, field

from flexrig_env.disturbances.wind import MAX_AIR_SPEED, Gust
from flexrig_env.validation import Problem, Rule, validate

MAX_MOTOR_TIME_CONSTANT = 1.0  # s: a rotor slower than this cannot fly a 0.5 kg drone
MAX_PLAN_DELAY = 10.0  # s: ten horizons' worth; more is a unit mistake
MAX_GUSTS = 1000

_FRACTIONS: Rule = (lambda v: all(0.0 <= e <= 1.0 for e in v),
                    "4 thrust fractions in [0, 1], rotors 0-3 (1: intact, 0: lost)")


@dataclass(frozen=True)
class RotorEfficiency:
    """Each drone's rotors' thrust fractions (rotor order as :attr:`QuadrotorParams.rotor_positions`)."""

    leader: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    follower: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)

    _RULES: typing.ClassVar[dict[str, Rule]] = {"leader": _FRACTIONS, "follower": _FRACTIONS}

    def __post_init__(self) -> None:
        validate(self, self._RULES)

    def of(self, agent: str) -> tuple[float, float, float, float]:
        """The agent's fractions; every follower of a larger rig (``follower_1`` ..) has ``follower``'s."""
        return self.leader if agent == "leader" else self.follower

    @property
    def ideal(self) -> bool:
        return all(e == 1.0 for e in self.leader + self.follower)


@dataclass(frozen=True)
class Disturbances:
    """What the air and the hardware do to the rig (the scenario's ``[disturbances]`` table).

    Attributes:
        wind: the mean wind (m/s, world frame, the direction the air moves toward).
        turbulence: sigma of the Dryden turbulence's horizontal components (m/s, MIL-F-8785C's
            low-altitude form; :class:`~flexrig_env.disturbances.wind.WindField`).
        gusts: 1-cosine discrete gusts (:class:`~flexrig_env.disturbances.wind.Gust`).
        motor_time_constant: first-order lag of each rotor's thrust (s; 0: instantaneous, as in
            the paper's model).
        rotor_efficiency: each rotor's thrust fraction per drone (a damaged propeller).
        plan_delay: latency of the leader's plan reaching the follower (s).
        plan_loss: probability that one plan message is lost.
    """

    wind: tuple[float, float, float] = (0.0, 0.0, 0.0)
    turbulence: float = 0.0
    gusts: tuple[Gust, ...] = ()
    motor_time_constant: float = 0.0
    rotor_efficiency: RotorEfficiency = field(default_factory=RotorEfficiency)
    plan_delay: float = 0.0
    plan_loss: float = 0.0

    _RULES: typing.ClassVar[dict[str, Rule]] = {
        "wind": (lambda v: all(abs(c) <= MAX_AIR_SPEED for c in v),
                 f"3 finite numbers within {MAX_AIR_SPEED:g} m/s (world frame)"),
        "turbulence": (lambda v: 0 <= v <= MAX_AIR_SPEED, f"an intensity in [0, {MAX_AIR_SPEED:g}] m/s"),
        "motor_time_constant": (lambda v: 0 <= v <= MAX_MOTOR_TIME_CONSTANT,
                                f"a time constant in [0, {MAX_MOTOR_TIME_CONSTANT:g}] s"),
        "plan_delay": (lambda v: 0 <= v <= MAX_PLAN_DELAY, f"a latency in [0, {MAX_PLAN_DELAY:g}] s"),
        "plan_loss": (lambda v: 0 <= v <= 1, "a probability in [0, 1]"),
    }

    def __post_init__(self) -> None:
        # no rule on gusts: each gust's own problems name it (disturbances.gusts[0].start)
        validate(self, self._RULES, "disturbances", self._relations)

    def _relations(self) -> list[Problem]:
        if len(self.gusts) > MAX_GUSTS:
            return [Problem("disturbances.gusts", f"{len(self.gusts)} gusts", f"at most {MAX_GUSTS}")]
        return []

    @property
    def air(self) -> bool:
        """Whether the air moves (wind, turbulence or a gust)."""
        return any(c != 0.0 for c in self.wind) or self.turbulence > 0 or bool(self.gusts)

    @property
    def link(self) -> bool:
        """Whether the plan's link delays or loses messages."""
        return self.plan_delay > 0 or self.plan_loss > 0

    @property
    def active(self) -> bool:
        """Whether anything differs from still air, ideal rotors and a perfect link."""
        return self.air or self.link or self.motor_time_constant > 0 or not self.rotor_efficiency.ideal
