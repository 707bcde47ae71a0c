"""The formation as state: where the follower should be relative to the leader, settable during a flight.

For two drones the slot is the baseline Dy along the path's lateral direction (the follower on the
leader's right), piecewise constant in time. A scenario's ``baseline`` and ``baseline_schedule``
start every episode; :meth:`Formation.set_baseline` changes it from a given time on (now, by
default), from a policy, a rule or a script. Everything that needs the slot asks this one object:
the reference observations and rewards (both step implementations), the SfM gate, the MPC's
predicted slots; its :attr:`version` tells cached tables (the compiled kernel's reference rows)
when to refill.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

# What "in formation" means, defined once (docs/decisions.md, "In formation"). Two questions, two answers:
# - Is the follower in formation now? Within IN_FORMATION_DISTANCE of its slot: the MPC then switches its
#   vision constraints on (the paper's Eq. 13, full attitude weighting), and the SfM gate opens the
#   pipeline once the two attitudes also agree to IN_FORMATION_ANGLE (the paper activates the sensor there).
# - When was the formation reached (the metrics' time_to_formation, from which the paper's attitude
#   figures are taken)? The follower within FORMATION_REACHED_DISTANCE of its reference and the yaws within
#   FORMATION_REACHED_YAW of each other, held for FORMATION_REACHED_HOLD: a stricter, settled test.
IN_FORMATION_DISTANCE = 0.1  # m: follower to its slot
IN_FORMATION_ANGLE = 0.05  # rad: rotation between the leader's and the follower's attitudes (the SfM gate)
FORMATION_REACHED_DISTANCE = 0.05  # m: follower to its reference position
FORMATION_REACHED_YAW = 0.05  # rad: |yaw_leader - yaw_follower|
FORMATION_REACHED_HOLD = 1.0  # s: both must hold this long


def value_at(t: float, base: float, schedule: tuple[tuple[float, float], ...]) -> float:
    """The scheduled value at ``t``: ``dy_k`` from ``t_k`` on, ``base`` before the first entry."""
    value = base
    for t_k, v_k in schedule:
        if t >= t_k:
            value = v_k
    return float(value)


def piecewise(times: np.ndarray, base: float, starts: tuple[float, ...], values: tuple[float, ...]) -> np.ndarray:
    """``values[k]`` from ``starts[k]`` on (strictly increasing starts), ``base`` before the first."""
    times = np.asarray(times, dtype=float)
    if not starts:
        return np.full(times.shape, float(base))
    table = np.array([float(base), *[float(v) for v in values]])
    return table[np.searchsorted(np.asarray(starts, dtype=float), times, side="right")]


class Formation:
    """The follower's slot relative to the leader over time (world frame, m).

    Args:
        baseline: Dy before the first scheduled change (m).
        schedule: ``((t0, dy0), (t1, dy1), ...)``: ``dy_k`` from ``t_k`` on, strictly increasing times.
        lateral: unit vector from the leader to the slot (world frame).
        min_baseline: the smallest baseline that can be flown (m): below it the rotors touch.
        clock: the simulation time now (for :meth:`set_baseline` without ``start``).
    """

    def __init__(self, baseline: float, schedule: tuple[tuple[float, float], ...], lateral: np.ndarray,
                 min_baseline: float, clock: Callable[[], float]) -> None:
        self.lateral = np.asarray(lateral, dtype=float)
        self._lateral_list = self.lateral.tolist()
        self.min_baseline = float(min_baseline)
        self._initial = (float(baseline), tuple((float(t), float(dy)) for t, dy in schedule))
        self._clock = clock
        self.version = 0
        self.reset()

    @classmethod
    def of(cls, scenario, clock: Callable[[], float] = lambda: 0.0) -> Formation:
        """The formation a scenario starts with."""
        return cls(scenario.baseline, scenario.baseline_schedule, scenario.lateral_direction,
                   2.0 * scenario.quadrotor.footprint_radius, clock)

    def reset(self) -> None:
        """Back to the scenario's baseline and schedule (every episode starts there)."""
        base, schedule = self._initial
        self._set(base, schedule)

    def _set(self, base: float, schedule: tuple[tuple[float, float], ...]) -> None:
        self.base = base
        self.schedule = schedule
        self._starts = tuple(t for t, _ in schedule)
        self._values = tuple(dy for _, dy in schedule)
        self.version += 1

    @property
    def changes(self) -> bool:
        """Whether the baseline changes at all (else every query is ``base``)."""
        return bool(self.schedule)

    def set_baseline(self, baseline: float, start: float | None = None) -> None:
        """Fly at ``baseline`` (m) from ``start`` (s, simulation time; default now) on, replacing
        whatever was scheduled from then. Raises ``ValueError`` for a baseline that is not finite or
        at which the rotors touch, or a start in the past."""
        now = float(self._clock())
        start = now if start is None else start
        if not (isinstance(baseline, (int, float, np.integer, np.floating)) and not isinstance(baseline, bool)
                and math.isfinite(baseline) and baseline > self.min_baseline):
            raise ValueError(f"baseline = {baseline!r}: expected a finite number more than {self.min_baseline:g} m "
                             "(closer, the rotor discs touch)")
        if not (isinstance(start, (int, float, np.integer, np.floating)) and math.isfinite(start) and start >= now):
            raise ValueError(f"start = {start!r}: expected a time at or after now ({now:g} s)")
        start, baseline = float(start), float(baseline)
        kept = tuple((t, dy) for t, dy in self.schedule if t < start)
        if not kept and start <= 0.0:
            self._set(baseline, ())
        else:
            self._set(self.base, (*kept, (start, baseline)))

    def baseline_at(self, t: float) -> float:
        """Dy (m) at time ``t``."""
        return value_at(t, self.base, self.schedule)

    def baselines_at(self, times: np.ndarray) -> np.ndarray:
        """:meth:`baseline_at` of every entry of ``times`` (an array of any shape)."""
        return piecewise(times, self.base, self._starts, self._values)

    def offset(self, t: float) -> np.ndarray:
        """The slot minus the leader's position (world frame, m) at time ``t``."""
        return self.baseline_at(t) * self.lateral
