"""What makes a well-typed scenario unflyable (refused) or dangerous (a warning), checked at construction.

Every field of a :class:`~flexrig_env.scenario.Scenario` is checked on its own where it is declared;
these are the relations between fields: the drones' size against the baseline and the starts, the
path against the flight volume, the cubes and what the drones can do. The reference path and the
follower's slot are sampled over the whole duration (the path's own evaluator, so that the check
sees exactly what the env will ask the drones to fly).
"""

from __future__ import annotations

import math
import warnings
from typing import TYPE_CHECKING

import numpy as np

from flexrig_env.formation import SAFE_DISTANCE
from flexrig_env.params import GRAVITY, MAX_SPEED
from flexrig_env.rig import follower_starts, rig_problems, slot_directions, slot_gap_problems
from flexrig_env.validation import Problem, show

if TYPE_CHECKING:
    from flexrig_env.scenario import Scenario

SAMPLE_DT = 0.05  # s: the path is sampled this finely (and at least 20 times per period)
MAX_SAMPLES = 100_000


def scenario_problems(sc: Scenario) -> list[Problem]:
    """Everything about ``sc`` that cannot be flown, each with its key and reason."""
    problems = rig_problems(sc)
    if problems:  # the rest reads the slots and the starts
        return problems
    problems = _baseline_problems(sc)
    problems += slot_gap_problems(sc, max(SAFE_DISTANCE, 2.0 * sc.quadrotor.footprint_radius),
                                  "the env's default safe distance and the span at which two drones' rotor discs touch")
    problems += _start_problems(sc)
    if not problems:
        problems += _path_problems(sc)
    return problems


def _baseline_problems(sc: Scenario) -> list[Problem]:
    span = 2.0 * sc.quadrotor.footprint_radius
    expected = (f"more than {span:g} m: two drones' rotor discs (arm_length + rotor_radius = "
                f"{sc.quadrotor.footprint_radius:g} m each) touch at that distance")
    problems = [] if sc.baseline > span else [Problem("baseline", sc.baseline, expected)]
    last = -math.inf
    for i, (t, dy) in enumerate(sc.baseline_schedule):
        if t <= last:
            problems.append(Problem(f"baseline_schedule[{i}]", (t, dy), "strictly increasing times"))
        if dy <= span:
            problems.append(Problem(f"baseline_schedule[{i}]", (t, dy), f"a baseline {expected}"))
        last = t
    lowest = sc.baseline_range[0]
    if lowest <= span:
        problems.append(Problem("baseline_range", sc.baseline_range, f"a lowest baseline {expected}"))
    return problems


def _start_problems(sc: Scenario) -> list[Problem]:
    problems = []
    vol, init = sc.flight_volume, sc.initial
    radius = sc.quadrotor.footprint_radius
    poses = (init.leader, *follower_starts(sc))
    starts = {agent: np.asarray(pose.position, dtype=float) for agent, pose in zip(sc.agents, poses)}
    keys = _start_keys(sc)
    for agent, p in starts.items():
        key = keys[agent]
        if not vol.contains(p):
            problems.append(Problem(key, tuple(p.tolist()), f"a start inside the flight volume {vol.lower} .. "
                                                            f"{vol.upper}"))
        elif p[2] < 0.0:
            problems.append(Problem(key, tuple(p.tolist()), "a start at or above the floor (z >= 0)"))
        else:
            hit = _first_cube(sc, p[None, :], radius)
            if hit is not None:
                problems.append(Problem(key, tuple(p.tolist()), f"a start clear of the cubes: the drone "
                                                                f"(radius {radius:g} m) overlaps {hit}"))
    names = list(starts)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            gap = float(np.linalg.norm(starts[a] - starts[b]))
            if gap <= 2 * radius:
                other = "the leader's" if a == "leader" else f"{a}'s"
                problems.append(Problem(keys[b], tuple(starts[b].tolist()), (
                    f"a start more than {2 * radius:g} m from {other} (it is {gap:.3g} m away: the drones would "
                    "start inside each other)")))
    return problems


def _start_keys(sc: Scenario) -> dict[str, str]:
    """The key that sets each agent's start (a rig without ``initial.followers`` derives them from
    ``initial.follower``)."""
    keys = {"leader": "initial.leader.position"}
    for j, agent in enumerate(sc.agents[1:]):
        keys[agent] = f"initial.followers[{j}].position" if sc.initial.followers else "initial.follower.position"
    return keys


def _path_problems(sc: Scenario) -> list[Problem]:
    p, q = sc.path, sc.quadrotor
    if p.kind == "sinusoid":
        w = 2.0 * math.pi / p.period
        speed, accel = math.hypot(p.speed, p.amplitude * w), p.amplitude * w * w
    elif p.kind == "circle":
        speed, accel = p.speed, p.speed * p.speed / p.radius
    else:
        speed, accel = p.speed, 0.0
    problems = []
    if speed > MAX_SPEED:
        problems.append(Problem("path", p.kind, "", text=(
            f"path: its peak reference speed is {speed:.3g} m/s (speed {p.speed:g}, amplitude {p.amplitude:g}, "
            f"period {p.period:g}, radius {p.radius:g}): expected at most {MAX_SPEED:g} m/s, the speed bound of "
            "the observations")))
    agility = q.max_thrust / q.mass - GRAVITY
    if accel > agility:
        problems.append(Problem("path", p.kind, "", text=(
            f"path: its peak reference acceleration is {accel:.3g} m/s^2: expected at most {agility:.3g} m/s^2, "
            "what the drone's maximum thrust leaves beyond gravity")))
    if problems:
        return problems
    t, leader, slots = _sampled(sc)
    vol = sc.flight_volume
    lo, hi = np.asarray(vol.lower), np.asarray(vol.upper)
    for what, key, pts in (("the leader's reference path", "path", leader),
                           *((f"the {a}'s formation slot", "baseline", s) for a, s in zip(sc.agents[1:], slots))):
        out = np.flatnonzero(np.any((pts < lo) | (pts > hi), axis=1))
        if len(out):  # the slot follows the path: when the path leaves, it is the one to blame
            k = int(out[0])
            value = sc.baseline if key == "baseline" else p.kind
            problems.append(Problem(key, value, "", text=(
                f"{key} = {show(value)}: {what} leaves the flight volume {vol.lower} .. {vol.upper} at "
                f"t = {t[k]:.2f} s, at {show(tuple(np.round(pts[k], 3).tolist()))}")))
            return problems
    return problems


_WARNED: set[str] = set()


def warn_of_hazards(sc: Scenario) -> None:
    """Warn (once per message and process: a scenario is rebuilt by every ``replace``) when the
    reference path or the formation slot passes through a cube: legal, but the drone that follows
    it crashes; and when the SfM holds its translation at a drifting VIO's positions."""
    if sc.sfm.relative_pose == "odometry_position" and sc.sensors.odometry == "vio":
        _warn_once(f"scenario {sc.name!r}: sfm.relative_pose = 'odometry_position' holds each keyframe pair's "
                   "translation at the VIO's relative position, which drifts; 'estimated' takes it from the images")
    if rig_problems(sc):  # a table being refused (its problems are reported together): no slots to sample
        return
    t, leader, slots = _sampled(sc)
    radius = sc.quadrotor.footprint_radius
    for agent, pts in zip(sc.agents, (leader, *slots)):
        for k, box in _cube_hits(sc, pts, radius)[:1]:
            _warn_once(f"scenario {sc.name!r}: the {agent}'s reference passes through {box} at t = {t[k]:.2f} s; "
                       "a drone that follows it crashes")


def _warn_once(message: str) -> None:
    if message not in _WARNED:
        _WARNED.add(message)
        warnings.warn(message, UserWarning, stacklevel=5)


def _sampled(sc: Scenario) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """Times over the duration and, at each, the leader's reference and every follower's slot."""
    from flexrig_env.paths import PathEvaluator

    dt = min(SAMPLE_DT, sc.path.period / 20.0) if sc.path.kind == "sinusoid" else SAMPLE_DT
    n = min(MAX_SAMPLES, int(math.ceil(sc.duration / dt)) + 1)
    t = np.linspace(0.0, sc.duration, n)
    leader = PathEvaluator(sc)(t)[0]
    dys = sc.baselines_at(t)[:, None]
    return t, leader, [leader + dys * d for d in slot_directions(sc)]


def _cube_hits(sc: Scenario, points: np.ndarray, radius: float) -> list[tuple[int, str]]:
    """(first sample index, column description) for every column that a sphere of ``radius`` at
    some of ``points`` overlaps."""
    boxes = sc.world.column_boxes()
    if not boxes:
        return []
    lo, hi = (np.array([b[i] for b in boxes]) for i in (0, 1))  # (B, 3) each
    p = points[:, None, :]
    gap = np.maximum(np.maximum(lo - p, p - hi), 0.0)  # (N, B, 3): distance outside each box per axis
    close = np.einsum("nbk,nbk->nb", gap, gap) < radius * radius
    hits = []
    for c in np.flatnonzero(close.any(axis=0)):
        centre = (lo[c] + hi[c]) / 2
        hits.append((int(np.argmax(close[:, c])), f"cube column {c} at ({centre[0]:g}, {centre[1]:g}), "
                                                  f"{hi[c][2]:g} m high"))
    return hits


def _first_cube(sc: Scenario, points: np.ndarray, radius: float) -> str | None:
    hits = _cube_hits(sc, points, radius)
    return hits[0][1] if hits else None
