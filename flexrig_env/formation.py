"""The formation as state: where the follower should be relative to the leader, settable during a flight.

For two drones the slot is the baseline Dy along the path's lateral direction (the follower on the
leader's right). A scenario's ``baseline`` and ``baseline_schedule`` (steps) start every episode;
:meth:`Formation.set_baseline` steps it from a given time on (now, by default), and
:meth:`Formation.command_baseline` moves it toward a target at a limited rate (the env's
``baseline_control``), from a policy, a rule or a script. Everything that needs the slot asks
this one object: the reference observations and rewards (both step implementations), the map's
gate (:func:`formation_gate`), the MPC's predicted slots; its :attr:`version` tells cached tables
(the compiled kernel's reference rows) when to refresh.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Callable
from typing import Any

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
_COS_HALF_ANGLE = math.cos(IN_FORMATION_ANGLE / 2)
SAFE_DISTANCE = 0.4  # m: the env's default safe_distance, and the closest two slots of a rig may be


def formation_gate(sim, offset: np.ndarray) -> bool:
    """Whether the follower of ``sim`` (a :class:`~flexrig_env.envs.core.FlexRigSim`) is in formation
    for the map (the paper activates the sensor then; the SfM and the predicted map's gate): within
    ``IN_FORMATION_DISTANCE`` of its slot (``offset`` from the leader, world frame), the two
    attitudes within ``IN_FORMATION_ANGLE``. A rig of more than two drones: ``offset`` (k, 3), every
    follower in formation so."""
    if len(sim.agents) > 2:
        return _rig_gate(sim, offset)
    (lx, ly, lz, *ql), (fx, fy, fz, *qf) = sim.data.qpos[sim.qpos_index].tolist()  # at every tick: no copies
    if abs(sum(a * b for a, b in zip(ql, qf))) <= _COS_HALF_ANGLE:
        return False
    ox, oy, oz = offset.tolist()
    return math.sqrt((fx - lx - ox) ** 2 + (fy - ly - oy) ** 2 + (fz - lz - oz) ** 2) <= IN_FORMATION_DISTANCE


def _rig_gate(sim, offsets: np.ndarray) -> bool:
    (lx, ly, lz, *ql), *followers = sim.data.qpos[sim.qpos_index].tolist()
    for (fx, fy, fz, *qf), (ox, oy, oz) in zip(followers, np.asarray(offsets).tolist()):
        if abs(sum(a * b for a, b in zip(ql, qf))) <= _COS_HALF_ANGLE:
            return False
        if math.sqrt((fx - lx - ox) ** 2 + (fy - ly - oy) ** 2 + (fz - lz - oz) ** 2) > IN_FORMATION_DISTANCE:
            return False
    return True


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


def ramp(start_value: float, target: float, rate: float, elapsed: float) -> float:
    """The value ``elapsed`` s after ``start_value`` began moving toward ``target`` at ``rate``
    (units/s; ``inf``: at the target at once)."""
    if elapsed <= 0.0 or rate == math.inf:
        return target if rate == math.inf else start_value
    step = rate * elapsed
    return min(target, start_value + step) if target >= start_value else max(target, start_value - step)


class Formation:
    """The follower's slot relative to the leader over time (world frame, m).

    The baseline is a sequence of segments: before the first, ``base``; from each segment's start
    on, a move toward its target, at once (a scheduled step, :meth:`set_baseline`) or at a rate (a
    commanded ramp, :meth:`command_baseline`).

    Args:
        baseline: Dy before the first scheduled change (m).
        schedule: ``((t0, dy0), (t1, dy1), ...)``: ``dy_k`` from ``t_k`` on, strictly increasing times.
        lateral: unit vector from the leader to the slot (world frame).
        min_baseline: the smallest baseline that can be flown (m): below it the rotors touch.
        clock: the simulation time now (for :meth:`set_baseline` without ``start``).
        slots: a rig of several followers: each one's offset per metre of baseline (k, 3; world
            frame; :func:`flexrig_env.rig.slot_directions`); default ``lateral``, one follower.
            The baseline is then the rig's longest, and every slot moves with it in proportion.
    """

    def __init__(self, baseline: float, schedule: tuple[tuple[float, float], ...], lateral: np.ndarray,
                 min_baseline: float, clock: Callable[[], float], slots: np.ndarray | None = None) -> None:
        self.lateral = np.asarray(lateral, dtype=float)
        self._lateral_list = self.lateral.tolist()
        self.slots = self.lateral[None, :].copy() if slots is None else np.array(slots, dtype=float).reshape(-1, 3)
        self.followers = len(self.slots)
        self.min_baseline = float(min_baseline)
        self._initial = (float(baseline), tuple((float(t), float(dy), math.inf) for t, dy in schedule))
        self._clock = clock
        self.version = 0
        self.reset()

    @classmethod
    def of(cls, scenario, clock: Callable[[], float] = lambda: 0.0) -> Formation:
        """The formation a scenario starts with."""
        from flexrig_env.rig import slot_directions

        touch = 2.0 * scenario.quadrotor.footprint_radius
        slots = None
        if scenario.followers > 1:  # the baseline at which the closest two drones' rotors touch
            slots = slot_directions(scenario)
            points = np.vstack([np.zeros(3), slots])
            gaps = np.linalg.norm(points[:, None, :] - points[None, :, :], axis=2)[np.triu_indices(len(points), 1)]
            touch /= float(gaps.min())
        return cls(scenario.baseline, scenario.baseline_schedule, scenario.lateral_direction, touch, clock, slots)

    def reset(self) -> None:
        """Back to the scenario's baseline and schedule (every episode starts there)."""
        base, segments = self._initial
        self._set(base, segments)

    def _set(self, base: float, segments: tuple[tuple[float, float, float], ...]) -> None:
        """``segments``: (start, target, rate) with strictly increasing starts; rate inf for a step."""
        self.base = base
        self._segments = segments
        self._starts = tuple(t for t, _, _ in segments)
        self._values = tuple(dy for _, dy, _ in segments)
        self._ramps = any(r != math.inf for _, _, r in segments)
        # the value each segment starts from: where the one before had got to by then
        begins, value, prev = [], base, None
        for t, dy, r in segments:
            if prev is not None:
                value = ramp(value, prev[1], prev[2], t - prev[0])
            begins.append(value)
            prev = (t, dy, r)
        self._begins = tuple(begins)
        self._pairs = tuple(zip(self._starts, self._values))
        self._arrays = None  # the segments as arrays, for baselines_at (made on first use)
        self.version += 1

    @property
    def schedule(self) -> tuple[tuple[float, float], ...]:
        """``((t_k, target_k), ...)``: each segment's start and target."""
        return self._pairs

    @property
    def changes(self) -> bool:
        """Whether the baseline changes at all (else every query is ``base``)."""
        return bool(self._segments)

    def _check_baseline(self, baseline: Any) -> float:
        if not (_is_number(baseline) and math.isfinite(baseline) and baseline > self.min_baseline):
            raise ValueError(f"baseline = {baseline!r}: expected a finite number more than {self.min_baseline:g} m "
                             "(closer, the rotor discs touch)")
        return float(baseline)

    def _check_start(self, start: Any) -> float:
        now = float(self._clock())
        start = now if start is None else start
        if not (_is_number(start) and math.isfinite(start) and start >= now):
            raise ValueError(f"start = {start!r}: expected a time at or after now ({now:g} s)")
        return float(start)

    def set_baseline(self, baseline: float, start: float | None = None) -> None:
        """Fly at ``baseline`` (m) from ``start`` (s, simulation time; default now) on, replacing
        whatever was scheduled from then. Raises ``ValueError`` for a baseline that is not finite or
        at which the rotors touch, or a start in the past."""
        baseline, start = self._check_baseline(baseline), self._check_start(start)
        kept = tuple(s for s in self._segments if s[0] < start)
        if not kept and start <= 0.0:
            self._set(baseline, ())
        else:
            self._set(self.base, (*kept, (start, baseline, math.inf)))

    def command_baseline(self, baseline: float, rate: float, start: float | None = None) -> None:
        """Move toward ``baseline`` (m) at ``rate`` (m/s) from ``start`` (default now) on, from
        wherever the baseline is then, replacing whatever was scheduled from then; a command equal
        to the one in force changes nothing. Segments over before ``start`` are forgotten: queries
        of earlier times get the value the oldest segment kept started from."""
        start = self._check_start(start)
        segments = self._segments
        if (type(baseline) is float and type(rate) is float and math.isfinite(rate) and segments
                and segments[-1][1] == baseline and segments[-1][2] == rate and segments[-1][0] <= start):
            return  # the command in force, again (every step of a held command): checked when first given
        baseline = self._check_baseline(baseline)
        if not (_is_number(rate) and rate > 0 and math.isfinite(rate)):
            raise ValueError(f"rate = {rate!r}: expected a finite rate > 0 (m/s)")
        rate = float(rate)
        k = bisect.bisect_right(self._starts, start) - 1  # the segment in force at start
        if k >= 0 and k == len(segments) - 1 and segments[k][1:] == (baseline, rate):
            return
        if k < 0:
            self._set(self.base, ((start, baseline, rate),))
            return
        t_k, dy_k, r_k = segments[k]
        kept = ((t_k, dy_k, r_k),) if t_k < start else ()
        self._set(self._begins[k], (*kept, (start, baseline, rate)))

    def target_at(self, t: float) -> float:
        """The baseline the segment in force at ``t`` moves toward (m)."""
        k = bisect.bisect_right(self._starts, t) - 1
        return self.base if k < 0 else self._values[k]

    def baseline_at(self, t: float) -> float:
        """Dy (m) at time ``t``."""
        if not self._ramps:
            return value_at(t, self.base, self._pairs)
        k = bisect.bisect_right(self._starts, t) - 1
        if k < 0:
            return self.base
        t_k, dy_k, r_k = self._segments[k]
        return ramp(self._begins[k], dy_k, r_k, t - t_k)

    def baselines_at(self, times: np.ndarray) -> np.ndarray:
        """:meth:`baseline_at` of every entry of ``times`` (an array of any shape)."""
        if not self._ramps:
            return piecewise(times, self.base, self._starts, self._values)
        times = np.asarray(times, dtype=float)
        if self._arrays is None:
            self._arrays = tuple(np.array(v, dtype=float) for v in (
                self._starts, self._values, [r for _, _, r in self._segments], self._begins))
        starts, targets, rates, begins = self._arrays
        k = np.searchsorted(starts, times, side="right") - 1
        i = np.maximum(k, 0)
        s0, target, rate = begins[i], targets[i], rates[i]
        with np.errstate(invalid="ignore"):  # inf * 0 at a step's own start: replaced below
            step = rate * (times - starts[i])
            moved = np.where(target >= s0, np.minimum(target, s0 + step), np.maximum(target, s0 - step))
        return np.where(k < 0, self.base, np.where(rate == np.inf, target, moved))

    def offset(self, t: float, follower: int = 0) -> np.ndarray:
        """Follower ``follower``'s slot (0: the first, the only one of two drones) minus the leader's
        position (world frame, m) at time ``t``."""
        if follower == 0 and self.followers == 1:
            return self.baseline_at(t) * self.lateral
        return self.baseline_at(t) * self.slots[follower]

    def offsets(self, t: float) -> np.ndarray:
        """Every follower's slot minus the leader's position (k, 3) at time ``t``."""
        return self.baseline_at(t) * self.slots


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)
