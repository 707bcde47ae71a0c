"""The rig of a scenario: how many drones, their names, their slots and where they start.

Two drones are ``"leader"`` and ``"follower"``, the follower's slot ``baseline`` m to the leader's
right. A rig of more drones (``followers = k``, k >= 2) names them ``"leader"``, ``"follower_1"`` ..
``"follower_k"`` and takes its slots from the scenario's ``[formation]`` table (:class:`FormationSpec`):
offsets from the leader in the path's frame (x ahead, y left, z up), in metres. ``baseline`` is then the
rig's longest baseline, the distance from the leader to the farthest slot: a baseline schedule or a
commanded baseline stretches every slot in proportion (:class:`~flexrig_env.formation.Formation`).
"""

from __future__ import annotations

import math
import typing
from dataclasses import dataclass

import numpy as np

from flexrig_env.validation import Problem, Rule, validate

if typing.TYPE_CHECKING:
    from flexrig_env.scenario import DronePose, Scenario

MAX_FOLLOWERS = 7  # eight drones: every consumer loops over them in Python
MAX_OFFSET = 50.0  # m: a slot farther from the leader is a unit mistake
SPAN_TOLERANCE = 1e-9  # relative: baseline against the farthest slot's distance


def agent_names(followers: int) -> tuple[str, ...]:
    """The agents of a rig with ``followers`` followers, leader first."""
    if followers == 1:
        return ("leader", "follower")
    return ("leader", *(f"follower_{k}" for k in range(1, followers + 1)))


@dataclass(frozen=True)
class FormationSpec:
    """The ``[formation]`` table: each follower's slot relative to the leader, in the path's frame
    (x along the heading, y to its left, z up; m). Needed with ``followers`` >= 2, one slot per
    follower; with one follower the slot is ``[0, -baseline, 0]`` and this table stays empty."""

    offsets: tuple[tuple[float, float, float], ...] = ()

    _RULES: typing.ClassVar[dict[str, Rule]] = {
        "offsets": (lambda os: all(all(abs(v) <= MAX_OFFSET for v in o) for o in os),
                    f"(x ahead, y left, z up) offsets from the leader: 3 finite numbers each, within {MAX_OFFSET:g} m"),
    }

    def __post_init__(self) -> None:
        validate(self, self._RULES, "formation")


def path_frame(heading: float) -> np.ndarray:
    """The rotation (3, 3) from the path's frame (x ahead, y left, z up) to the world's."""
    c, s = math.cos(heading), math.sin(heading)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def span(offsets: typing.Sequence[typing.Sequence[float]]) -> float:
    """The distance from the leader to the farthest of ``offsets`` (m)."""
    return max(math.sqrt(sum(v * v for v in o)) for o in offsets)


def slot_offsets(sc: Scenario) -> np.ndarray:
    """Each follower's slot minus the leader's position at the scenario's ``baseline``: (k, 3), world frame."""
    if sc.followers == 1:
        return sc.baseline * sc.lateral_direction[None, :]
    return np.asarray(sc.formation.offsets, dtype=float) @ path_frame(sc.path.heading).T


def slot_directions(sc: Scenario) -> np.ndarray:
    """The slots per metre of baseline (k, 3): ``baseline(t)`` times row k is follower k's offset at ``t``
    (one follower: the unit vector to its right, exactly :attr:`Scenario.lateral_direction`)."""
    if sc.followers == 1:
        return sc.lateral_direction[None, :]
    return slot_offsets(sc) / sc.baseline


def follower_starts(sc: Scenario) -> tuple[DronePose, ...]:
    """Where each follower starts: ``initial.follower`` for one; for more, ``initial.followers`` or,
    when that is empty, ``initial.follower`` moved by each slot's offset from the first slot's (the
    rig's shape, kept from the start)."""
    from flexrig_env.scenario import DronePose

    init = sc.initial
    if sc.followers == 1:
        return (init.follower,)
    if init.followers:
        return init.followers
    offsets = slot_offsets(sc)
    first = np.asarray(init.follower.position, dtype=float)
    return tuple(DronePose(tuple((first + o - offsets[0]).tolist()), init.follower.yaw) for o in offsets)


def with_baseline(sc: Scenario, baseline: float) -> Scenario:
    """``sc`` flown at ``baseline``: for more than one follower every slot stretched in proportion."""
    if sc.followers == 1:
        return sc.replace(baseline=baseline)
    scale = baseline / sc.baseline
    offsets = tuple(tuple(scale * v for v in o) for o in sc.formation.offsets)
    return sc.replace(baseline=baseline, formation=FormationSpec(offsets))


def rig_problems(sc: Scenario) -> list[Problem]:
    """What is wrong with the rig's shape: the count, the slots, the baseline as the longest slot,
    the followers' starts given; the slots' distances from each other against ``min_gap`` (m)."""
    k, offsets = sc.followers, sc.formation.offsets
    if not 1 <= k <= MAX_FOLLOWERS:
        return [Problem("followers", k, f"an integer in [1, {MAX_FOLLOWERS}]")]
    problems = []
    if k == 1:
        if offsets and [list(o) for o in offsets] != [[0.0, -sc.baseline, 0.0]]:
            problems.append(Problem("formation.offsets", offsets, (
                f"no slots with one follower (its slot is [0, -baseline, 0] = [0, {-sc.baseline:g}, 0]: set "
                "baseline), or followers = the number of slots")))
        if sc.initial.followers:
            problems.append(Problem("initial.followers", sc.initial.followers,
                                    "no list with one follower (its start is initial.follower)"))
        return problems
    if len(offsets) != k:
        return [Problem("formation.offsets", offsets, f"{k} slots, one per follower (followers = {k})")]
    if sc.initial.followers and len(sc.initial.followers) != k:
        problems.append(Problem("initial.followers", sc.initial.followers,
                                f"{k} starts, one per follower, or none (the rig's shape behind initial.follower)"))
    far = span(offsets)
    if not math.isclose(sc.baseline, far, rel_tol=SPAN_TOLERANCE):
        problems.append(Problem("baseline", sc.baseline, (
            f"{far:g} m, the distance from the leader to the farthest slot: with more than one follower, baseline "
            "is the rig's longest baseline (a scenario file that leaves it out gets it from [formation])")))
    return problems


def slot_gap_problems(sc: Scenario, min_gap: float, what: str) -> list[Problem]:
    """The closest two drones of the rig in formation (the leader and every slot, at the smallest
    baseline the scenario schedules) against ``min_gap`` (m, to be exceeded); ``what`` says why that gap."""
    if sc.followers == 1:
        return []
    smallest = min([sc.baseline, *(dy for _, dy in sc.baseline_schedule)])
    points = np.vstack([np.zeros(3), slot_offsets(sc) * (smallest / sc.baseline)])
    names = ["the leader", *(f"slot {j + 1}" for j in range(sc.followers))]
    for a in range(len(points)):
        for b in range(a + 1, len(points)):
            gap = float(np.linalg.norm(points[a] - points[b]))
            if gap <= min_gap:
                return [Problem("formation.offsets", sc.formation.offsets, "", text=(
                    f"formation.offsets: {names[a]} and {names[b]} are {gap:.3g} m apart at baseline {smallest:g} m: "
                    f"expected more than {min_gap:g} m ({what})"))]
    return []


def baseline_from_slots(data: typing.Any) -> typing.Any:
    """A table of more than one follower without ``baseline`` gets it from its slots (the longest)."""
    if not isinstance(data, dict) or "baseline" in data or not isinstance(data.get("formation"), dict):
        return data
    offsets, followers = data["formation"].get("offsets"), data.get("followers", 1)
    try:
        if isinstance(followers, int) and followers > 1 and offsets:
            return {**data, "baseline": span([[float(v) for v in o] for o in offsets])}
    except (TypeError, ValueError):  # not numbers: the table's own checks name them
        pass
    return data
