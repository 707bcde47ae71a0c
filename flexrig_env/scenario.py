"""Scenarios: plain data that say what world is flown, along which path, at which baseline.

A :class:`Scenario` is a tree of frozen dataclasses. It loads from and dumps to TOML
(:meth:`Scenario.from_toml`, :meth:`Scenario.to_toml`); a bad file fails with the key, the value
and what was expected. The built-in scenarios (:func:`builtin_scenario`) start with the paper's:
``"paper_sinusoid"``.

Frame convention (a decision; the paper does not state its frame): world z up, the floor at
z = 0, the drones flying along +x towards the structure, cameras looking along +x. The leader is
the stereo rig's *left* camera (the paper anchors the sensor at the left camera), so the follower
flies at a lateral offset of ``-Dy`` along world y. The paper's initial conditions,
leader ``[0_{1x6}, 1, 0_{1x3}]`` and follower ``[-4, 0, -2, 0_{1x3}, 0.7, 0, 0, 0.7]``, are read as
position, velocity, quaternion (w, x, y, z) relative to the leader's start: the follower starts 4 m
behind and 2 m *below* the leader with yaw pi/2. With the leader hovering 2 m above the floor the
follower sits on the floor, which matches the paper's "initially takes off".
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from flexrig_env.disturbances.table import Disturbances
from flexrig_env.perception.options import SfMOptions
from flexrig_env.sensors.table import Sensors
from flexrig_env.formation import piecewise, value_at
from flexrig_env.params import MAX_SPEED, CameraParams, QuadrotorParams
from flexrig_env.paths import PathEvaluator
from flexrig_env.rig import FormationSpec, agent_names, baseline_from_slots, slot_offsets
from flexrig_env.toml_io import dump_toml, read_toml, tomllib
from flexrig_env.validation import ConfigError, Problem, Rule, from_plain, to_plain, validate

__all__ = ["DronePose", "FlightVolume", "FormationSpec", "InitialConditions", "PathEvaluator", "PathSpec",
           "Scenario", "WorldSpec", "builtin_scenario", "dump_toml", "read_toml", "resolve_scenario", "tomllib"]

MAX_DURATION = 86400.0  # s: a day of flight; more is a unit mistake
MAX_COLUMN_HEIGHT = 100  # cubes
MAX_GRID = 100  # rows or columns of the generated world
MAX_POSITION_NOISE = 1.0  # m: a start noise beyond it scatters the drones across the world
MAX_COORDINATE = 10_000.0  # m: positions, extents and path sizes (beyond: a unit mistake, and float32 observations)
MAX_SIZE = 100.0  # m: a cube, the grid spacing, the floor texture's tile


def _positive(v: float) -> bool:
    return v > 0


def _non_negative(v: float) -> bool:
    return v >= 0


def _within(values: tuple[float, ...]) -> bool:
    return all(abs(v) <= MAX_COORDINATE for v in values)


@dataclass(frozen=True)
class WorldSpec:
    """The paper's world: columns of 1 m cubes of different heights on a textured floor.

    Columns come either from ``columns`` (explicit ``(x, y, height)`` triples, height in cubes) or,
    when that is empty, from a ``rows`` x ``cols`` grid starting at ``origin`` with ``spacing``,
    each column's height drawn from ``seed`` in ``[min_height, max_height]`` and kept with
    probability ``fill``. Textures are generated from ``seed`` too, so one spec is one world.
    """

    seed: int = 7
    columns: tuple[tuple[float, float, int], ...] = ()
    origin: tuple[float, float] = (10.0, -3.0)
    rows: int = 2
    cols: int = 5
    spacing: float = 1.5
    min_height: int = 1
    max_height: int = 4
    fill: float = 1.0
    cube_size: float = 1.0
    floor_half_size: float = 30.0
    texture_size: int = 256
    floor_texture_tile: float = 2.0

    _RULES: typing.ClassVar[dict[str, Rule]] = {
        "seed": (_non_negative, "an integer >= 0 (NumPy's seeds are)"),
        "columns": (lambda cs: all(1 <= c[2] <= MAX_COLUMN_HEIGHT and _within(c[:2]) for c in cs),
                    f"(x, y, height) triples: x, y within {MAX_COORDINATE:g} m, an integer height in "
                    f"[1, {MAX_COLUMN_HEIGHT}] cubes"),
        "origin": (_within, f"2 finite numbers within {MAX_COORDINATE:g} m"),
        "rows": (lambda v: 0 <= v <= MAX_GRID, f"an integer in [0, {MAX_GRID}]"),
        "cols": (lambda v: 0 <= v <= MAX_GRID, f"an integer in [0, {MAX_GRID}]"),
        "spacing": (lambda v: 0 < v <= MAX_SIZE, f"a number in (0, {MAX_SIZE:g}] (m)"),
        "min_height": (lambda v: 1 <= v <= MAX_COLUMN_HEIGHT, f"an integer in [1, {MAX_COLUMN_HEIGHT}]"),
        "max_height": (lambda v: 1 <= v <= MAX_COLUMN_HEIGHT, f"an integer in [1, {MAX_COLUMN_HEIGHT}]"),
        "fill": (lambda v: 0.0 <= v <= 1.0, "a probability in [0, 1]"),
        "cube_size": (lambda v: 0 < v <= MAX_SIZE, f"a number in (0, {MAX_SIZE:g}] (m)"),
        "floor_half_size": (lambda v: 0 < v <= MAX_COORDINATE, f"a number in (0, {MAX_COORDINATE:g}] (m)"),
        "texture_size": (lambda v: 16 <= v <= 2048, "an integer in [16, 2048]"),
        "floor_texture_tile": (lambda v: 0 < v <= MAX_SIZE, f"a number in (0, {MAX_SIZE:g}] (m)"),
    }

    def __post_init__(self) -> None:
        validate(self, self._RULES, "world", self._relations)

    def _relations(self) -> list[Problem]:
        if self.min_height > self.max_height:
            return [Problem("world.min_height", self.min_height, f"<= world.max_height = {self.max_height}")]
        return []

    def column_layout(self) -> list[tuple[float, float, int]]:
        """The columns as ``(x, y, height_in_cubes)``, explicit or generated from the seed."""
        if self.columns:
            return [(float(x), float(y), int(h)) for x, y, h in self.columns]
        rng = np.random.default_rng(self.seed)
        out = []
        for i in range(self.rows):
            for j in range(self.cols):
                h = int(rng.integers(self.min_height, self.max_height + 1))
                keep = rng.random() < self.fill
                if keep:
                    out.append((self.origin[0] + i * self.spacing, self.origin[1] + j * self.spacing, h))
        return out

    def column_boxes(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """Each column as an axis-aligned box ``(lower corner, upper corner)`` (m), floor to top."""
        half = self.cube_size / 2.0
        return [(np.array([x - half, y - half, 0.0]), np.array([x + half, y + half, h * self.cube_size]))
                for x, y, h in self.column_layout()]


@dataclass(frozen=True)
class PathSpec:
    """The leader's reference path.

    All paths start at the leader's initial position and keep the reference yaw ``heading``, so the
    cameras keep looking at the structure; ``speed`` (m/s) is the speed along the path.

    - ``"sinusoid"`` (the paper's): advance along the heading while oscillating with ``amplitude``
      and ``period`` along ``axis`` (``"lateral"``: perpendicular to the heading; ``"vertical"``).
    - ``"circle"``: a horizontal circle of ``radius`` whose centre lies to the leader's left.
    - ``"waypoints"``: straight segments through ``waypoints`` (offsets from the start, m), then hold.
    - ``"lawnmower"``: ``lanes`` back-and-forth lanes of ``lane_length`` along the heading,
      ``lane_spacing`` apart, stepping to the right.
    """

    kind: Literal["sinusoid", "circle", "waypoints", "lawnmower"] = "sinusoid"
    speed: float = 0.15
    amplitude: float = 1.0
    period: float = 20.0
    axis: Literal["lateral", "vertical"] = "lateral"
    heading: float = 0.0
    radius: float = 2.0
    waypoints: tuple[tuple[float, float, float], ...] = ()
    lanes: int = 3
    lane_length: float = 4.0
    lane_spacing: float = 1.0

    _RULES: typing.ClassVar[dict[str, Rule]] = {
        "speed": (lambda v: 0 <= v <= MAX_SPEED, f"a speed in [0, {MAX_SPEED:g}] m/s"),
        "amplitude": (lambda v: 0 <= v <= MAX_COORDINATE, f"a number in [0, {MAX_COORDINATE:g}] (m)"),
        "period": (_positive, "a finite number > 0 (s)"),
        "heading": (None, "a finite angle in radians"),
        "radius": (lambda v: 0 < v <= MAX_COORDINATE, f"a number in (0, {MAX_COORDINATE:g}] (m)"),
        "waypoints": (lambda ws: all(_within(w) for w in ws),
                      f"(x, y, z) offsets from the start: 3 finite numbers each, within {MAX_COORDINATE:g} m"),
        "lanes": (lambda v: 1 <= v <= 1000, "an integer in [1, 1000]"),
        "lane_length": (lambda v: 0 < v <= MAX_COORDINATE, f"a number in (0, {MAX_COORDINATE:g}] (m)"),
        "lane_spacing": (lambda v: 0 <= v <= MAX_COORDINATE, f"a number in [0, {MAX_COORDINATE:g}] (m)"),
    }

    def __post_init__(self) -> None:
        validate(self, self._RULES, "path", self._relations)

    def _relations(self) -> list[Problem]:
        if self.kind == "waypoints" and not self.waypoints:
            return [Problem("path.waypoints", self.waypoints, "at least one (x, y, z) offset for kind 'waypoints'")]
        return []


@dataclass(frozen=True)
class DronePose:
    """An initial pose: position (m) and yaw (rad)."""

    position: tuple[float, float, float]
    yaw: float = 0.0

    _RULES: typing.ClassVar[dict[str, Rule]] = {
        "position": (_within, f"3 finite numbers within {MAX_COORDINATE:g} m"),
        "yaw": (None, "a finite angle in radians"),
    }

    def __post_init__(self) -> None:
        validate(self, self._RULES)


@dataclass(frozen=True)
class InitialConditions:
    """Where the drones start. Defaults are the paper's (see the module docstring for the frame).

    ``position_noise`` (m, standard deviation per axis) and ``yaw_noise`` (rad) perturb both drones
    at every reset, drawn from the reset seed; a drone on the floor is only moved horizontally.
    A rig of more than two drones takes each follower's start from ``followers`` (one pose per
    follower, in order), or, when that is empty, from ``follower`` moved by each slot's offset from
    the first slot's (:func:`flexrig_env.rig.follower_starts`).
    """

    leader: DronePose = DronePose((0.0, 0.0, 2.0), 0.0)
    follower: DronePose = DronePose((-4.0, 0.0, 0.0), math.pi / 2)
    followers: tuple[DronePose, ...] = ()
    position_noise: float = 0.02
    yaw_noise: float = 0.02

    _RULES: typing.ClassVar[dict[str, Rule]] = {
        "position_noise": (lambda v: 0 <= v <= MAX_POSITION_NOISE,
                           f"a standard deviation in [0, {MAX_POSITION_NOISE}] m"),
        "yaw_noise": (lambda v: 0 <= v <= math.pi, "a standard deviation in [0, pi] rad"),
    }

    def __post_init__(self) -> None:
        validate(self, self._RULES, "initial")


@dataclass(frozen=True)
class FlightVolume:
    """Axis-aligned box the drones must stay inside (m); leaving it terminates the episode."""

    lower: tuple[float, float, float] = (-8.0, -6.0, -0.05)
    upper: tuple[float, float, float] = (14.0, 6.0, 8.0)

    _RULES: typing.ClassVar[dict[str, Rule]] = {
        "lower": (_within, f"3 finite numbers within {MAX_COORDINATE:g} m: the observation space's bounds "
                           "derive from them"),
        "upper": (_within, f"3 finite numbers within {MAX_COORDINATE:g} m: the observation space's bounds "
                           "derive from them"),
    }

    def __post_init__(self) -> None:
        validate(self, self._RULES, "flight_volume", self._relations)

    def _relations(self) -> list[Problem]:
        if all(lo < hi for lo, hi in zip(self.lower, self.upper)):
            return []
        return [Problem("flight_volume", (self.lower, self.upper), "lower < upper on every axis")]

    def contains(self, p: np.ndarray) -> bool:
        return bool(np.all(p >= self.lower) and np.all(p <= self.upper))


@dataclass(frozen=True)
class Scenario:
    """A complete mission: world, drones, cameras, path, baseline, start, duration.

    ``baseline`` is the paper's Dy (m): the follower's desired lateral offset from the leader.
    ``baseline_schedule`` optionally changes it during flight: ``((t0, dy0), (t1, dy1), ...)`` holds
    ``dy_k`` from ``t_k`` on (piecewise constant), ``baseline`` before the first entry.
    ``baseline_range`` (m) and ``baseline_rate`` (m/s) bound a baseline that the leader commands
    during the flight (the env's ``baseline_control``): the action's fifth component maps [-1, 1]
    onto the range, and the slot moves toward it at most at the rate.
    ``disturbances`` (:class:`~flexrig_env.disturbances.Disturbances`, the ``[disturbances]``
    table; ``docs/scenarios.md``): wind, turbulence, gusts, motor lag, damaged rotors, a delayed or
    lossy plan link; all off by default. ``sensors`` (:class:`~flexrig_env.sensors.Sensors`, the
    ``[sensors]`` table): the odometry the structure-from-motion pipeline takes its poses and scale
    from (the paper's external source: exact, or a drifting VIO), lost frames, image noise and
    blur; off by default. ``sfm`` (:class:`~flexrig_env.perception.options.SfMOptions`, the
    ``[sfm]`` table): how the structure-from-motion pipeline maps (the voxels' fusion, where the
    keyframe pairs' relative pose comes from, the block matcher's filters, the farthest point
    mapped). ``followers`` (default 1) and ``formation``
    (:class:`~flexrig_env.rig.FormationSpec`, the ``[formation]`` table of slot offsets in the path's
    frame) make a rig of more than two drones, ``baseline`` then being its longest baseline
    (:mod:`flexrig_env.rig`). The old top-level ``odometry_noise`` key is read as
    ``sensors.baseline_noise`` (with a ``FutureWarning`` that says so).

    Construction refuses what cannot be flown (:mod:`flexrig_env.scenario_checks`): a baseline at
    which the rotors touch, a start outside the flight volume, inside a cube or on the partner, a
    reference path or formation slot that leaves the volume, a path faster than the observations
    represent or more agile than the thrust allows; and warns once of a path through a cube.
    """

    name: str = "paper_sinusoid"
    duration: float = 40.0
    baseline: float = 1.0
    baseline_schedule: tuple[tuple[float, float], ...] = ()
    baseline_range: tuple[float, float] = (0.6, 4.0)
    baseline_rate: float = 0.5
    followers: int = 1
    world: WorldSpec = field(default_factory=WorldSpec)
    path: PathSpec = field(default_factory=PathSpec)
    formation: FormationSpec = field(default_factory=FormationSpec)
    initial: InitialConditions = field(default_factory=InitialConditions)
    flight_volume: FlightVolume = field(default_factory=FlightVolume)
    quadrotor: QuadrotorParams = field(default_factory=QuadrotorParams)
    camera: CameraParams = field(default_factory=CameraParams)
    disturbances: Disturbances = field(default_factory=Disturbances)
    sensors: Sensors = field(default_factory=Sensors)
    sfm: SfMOptions = field(default_factory=SfMOptions)

    _RULES: typing.ClassVar[dict[str, Rule]] = {
        "name": (lambda v: 0 < len(v) <= 200 and v.isprintable(), "a non-empty printable string"),
        "duration": (lambda v: 0 < v <= MAX_DURATION, f"a finite duration in (0, {MAX_DURATION:g}] seconds"),
        "baseline": (_positive, "a finite number > 0 metres"),
        "baseline_schedule": (lambda s: all(dy > 0 and t >= 0 for t, dy in s),
                              "(time >= 0 s, baseline > 0 m) pairs of finite numbers"),
        "baseline_range": (lambda r: 0 < r[0] < r[1], "(lowest, highest): 2 finite numbers, 0 < lowest < highest (m)"),
        "baseline_rate": (lambda v: 0 < v <= MAX_SPEED, f"a finite rate in (0, {MAX_SPEED:g}] m/s"),
        "followers": (None, "an integer >= 1"),
    }

    def __post_init__(self) -> None:
        from flexrig_env.scenario_checks import scenario_problems, warn_of_hazards

        validate(self, self._RULES, "", lambda: scenario_problems(self))
        warn_of_hazards(self)

    @property
    def odometry_noise(self) -> float:
        """The old name of ``sensors.baseline_noise`` (m), read only."""
        import warnings

        warnings.warn("Scenario.odometry_noise is now Scenario.sensors.baseline_noise", FutureWarning, stacklevel=2)
        return self.sensors.baseline_noise

    # -- mission geometry -------------------------------------------------------------------------
    def baseline_at(self, t: float) -> float:
        """Desired baseline Dy (m) at time ``t``."""
        return value_at(t, self.baseline, self.baseline_schedule)

    def baselines_at(self, times: np.ndarray) -> np.ndarray:
        """:meth:`baseline_at` of every entry of ``times`` (an array of any shape)."""
        return piecewise(times, self.baseline, tuple(t for t, _ in self.baseline_schedule),
                         tuple(dy for _, dy in self.baseline_schedule))

    @property
    def lateral_direction(self) -> np.ndarray:
        """Unit vector from the leader to the follower's slot: the heading turned by -90 degrees
        (the follower flies on the leader's right)."""
        h = self.path.heading
        return np.array([math.sin(h), -math.cos(h), 0.0])

    @property
    def agents(self) -> tuple[str, ...]:
        """The drones' names, leader first: ``("leader", "follower")``, or ``"follower_1"`` .. for more."""
        return agent_names(self.followers)

    @property
    def slot_offsets(self) -> np.ndarray:
        """Each follower's slot minus the leader's position (k, 3), world frame, at ``baseline``."""
        return slot_offsets(self)

    def formation_offset(self, t: float, follower: int = 0) -> np.ndarray:
        """Desired position of follower ``follower`` (0: the first) minus the leader's (world frame, m)
        at time ``t``, as the scenario schedules it (a flight's :class:`~flexrig_env.formation.Formation`
        starts there)."""
        if self.followers == 1:
            return self.baseline_at(t) * self.lateral_direction
        return self.baseline_at(t) / self.baseline * self.slot_offsets[follower]

    def reference(self, t: float | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """The leader's reference at time(s) ``t``: position, velocity, acceleration (world, SI), yaw.

        With an array of N times the three vectors have shape (N, 3); with a scalar, (3,).
        """
        return PathEvaluator(self)(t)

    # -- serialisation ----------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return to_plain(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Scenario:
        """Build a scenario from nested dicts; keys missing take their defaults (a drone's pose
        given in part keeps the rest of its default pose).

        Raises:
            ConfigError: a ``ValueError`` naming, for every problem of the table at once, the key,
                the value and what was expected: an unknown key, a value of the wrong type, a value
                out of range, a scenario that cannot be flown.
        """
        return from_plain(cls, baseline_from_slots(_renamed_keys(data)), "")

    @classmethod
    def from_toml(cls, path: str | Path) -> Scenario:
        """Read a scenario TOML file (a run folder's ``config.toml`` too: its ``[run]`` table is the
        CLI's and is left out). Raises ``ValueError`` naming the file for every problem."""
        data = read_toml(path, "scenario file")
        data.pop("run", None)
        try:
            return cls.from_dict(data)
        except ConfigError as exc:
            raise ConfigError(exc.problems, f"scenario file {str(path)!r}") from None

    def to_toml(self) -> str:
        return dump_toml(self.to_dict())

    def replace(self, **changes: Any) -> Scenario:
        return dataclasses.replace(self, **changes)


def _renamed_keys(data: Any) -> Any:
    """``data`` with the keys that moved read at their new place (a warning names each)."""
    if not isinstance(data, dict) or "odometry_noise" not in data:
        return data
    import warnings

    data = dict(data)
    noise = data.pop("odometry_noise")
    sensors = data.get("sensors", {})
    if not isinstance(sensors, dict):  # not a table: from_plain names it
        return data
    sensors = dict(sensors)
    if "baseline_noise" in sensors and sensors["baseline_noise"] != noise:
        raise ConfigError([Problem("odometry_noise", noise, "", text=(
            f"odometry_noise = {noise!r} and sensors.baseline_noise = {sensors['baseline_noise']!r}: odometry_noise "
            "is the old name of sensors.baseline_noise; give one"))])
    warnings.warn("the scenario key 'odometry_noise' is now 'sensors.baseline_noise' (read as that)", FutureWarning,
                  stacklevel=3)
    data["sensors"] = {**sensors, "baseline_noise": noise}
    return data


# -- built-in scenarios (flexrig_env.missions) --------------------------------------------------
def builtin_scenario(name: str) -> Scenario:
    """A built-in scenario by name (see :data:`flexrig_env.missions.BUILTIN_SCENARIOS`)."""
    from flexrig_env.missions import BUILTIN_SCENARIOS

    try:
        return BUILTIN_SCENARIOS[name][0]()
    except KeyError:
        raise ValueError(f"unknown scenario {name!r}; built-in scenarios: {sorted(BUILTIN_SCENARIOS)}") from None


def resolve_scenario(scenario: Scenario | str | Path | None) -> Scenario:
    """Accept a Scenario, a built-in name, a TOML path, or None (the paper's scenario)."""
    from flexrig_env.missions import BUILTIN_SCENARIOS

    if scenario is None:
        return Scenario()
    if isinstance(scenario, Scenario):
        return scenario
    if isinstance(scenario, (str, Path)):
        text = str(scenario)
        if text in BUILTIN_SCENARIOS:
            return builtin_scenario(text)
        if text.endswith(".toml"):
            return Scenario.from_toml(text)
        raise ValueError(f"scenario {text!r} is neither a built-in name {sorted(BUILTIN_SCENARIOS)} nor a .toml file")
    raise ValueError(f"scenario must be a Scenario, a name or a .toml path, got {type(scenario).__name__}")


def __getattr__(name: str) -> Any:
    if name == "BUILTIN_SCENARIOS":  # kept importable from here; defined with the missions
        from flexrig_env.missions import BUILTIN_SCENARIOS

        return BUILTIN_SCENARIOS
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
