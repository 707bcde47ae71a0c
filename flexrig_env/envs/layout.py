"""The layouts of the state observation, the step's info vector and the reference row, each defined once.

A layout is an ordered list of named fields with their sizes; the slices, the sizes, the compiled
kernel's offsets (passed to the C compiler as ``-D`` macros, :func:`c_defines`) and the tests'
indices all derive from it, so that a change of one field is a change of one line here.
"""

from __future__ import annotations

import numpy as np

from flexrig_env.params import MAX_SPEED

AGENTS_N = 2
REFERENCE_HORIZONS = (0.0, 0.5, 1.0)  # s: reference positions given ahead in the observation


def _slices(fields: tuple[tuple[str, int], ...]) -> dict[str, slice]:
    out, at = {}, 0
    for name, size in fields:
        out[name] = slice(at, at + size)
        at += size
    return out


# The state observation of one drone (world frame unless noted; the env docstring's table).
OBS_FIELDS = (
    ("position", 3), ("velocity", 3), ("quaternion", 4), ("angular_velocity", 3),
    ("partner_relative_position", 3), ("partner_relative_quaternion", 4),
    ("reference_relative_position", 3 * len(REFERENCE_HORIZONS)), ("reference_velocity", 3), ("reference_yaw", 2),
)
OBS_LAYOUT: dict[str, slice] = _slices(OBS_FIELDS)
OBS_SIZE = OBS_LAYOUT["reference_yaw"].stop
OBS_MARGIN = 1.0  # m beyond the flight volume that position bounds allow
MAX_OBS_SPEED = MAX_SPEED  # m/s (params: reference paths are held below it too)
MAX_OBS_RATE = 50.0  # rad/s


def state_bounds(volume) -> tuple[np.ndarray, np.ndarray]:
    """Finite bounds (OBS_SIZE,) float32 of the state observation in the flight volume ``volume``
    (a :class:`~flexrig_env.scenario.FlightVolume`); observations are clipped into them."""
    lo, hi = np.asarray(volume.lower) - OBS_MARGIN, np.asarray(volume.upper) + OBS_MARGIN
    span = hi - lo
    ahead = np.tile(span, len(REFERENCE_HORIZONS))
    parts = {
        "position": (lo, hi), "velocity": (-MAX_OBS_SPEED, MAX_OBS_SPEED),
        "quaternion": (-1.0, 1.0), "angular_velocity": (-MAX_OBS_RATE, MAX_OBS_RATE),
        "partner_relative_position": (-span, span), "partner_relative_quaternion": (-1.0, 1.0),
        "reference_relative_position": (-ahead, ahead),
        "reference_velocity": (-MAX_OBS_SPEED, MAX_OBS_SPEED), "reference_yaw": (-1.0, 1.0),
    }
    low, high = np.zeros(OBS_SIZE, np.float32), np.zeros(OBS_SIZE, np.float32)
    for name, (a, b) in parts.items():
        low[OBS_LAYOUT[name]], high[OBS_LAYOUT[name]] = a, b
    return low, high

# Appended to both drones' state observation with ``baseline_control=True`` (the layout above is
# unchanged without it): the commanded baseline and the slot's baseline now (m, within baseline_range).
BASELINE_OBS_FIELDS = (("baseline_command", 1), ("baseline_reference", 1))
BASELINE_OBS_LAYOUT: dict[str, slice] = {name: slice(s.start + OBS_SIZE, s.stop + OBS_SIZE)
                                         for name, s in _slices(BASELINE_OBS_FIELDS).items()}


def observation_layout(baseline_control: bool) -> dict[str, slice]:
    """The state observation's layout: :data:`OBS_LAYOUT`, and with ``baseline_control`` the
    :data:`BASELINE_OBS_FIELDS` after it."""
    return {**OBS_LAYOUT, **BASELINE_OBS_LAYOUT} if baseline_control else dict(OBS_LAYOUT)


# One drone's state inside the info vector: qpos (position, quaternion) then qvel.
STATE_FIELDS = (("position", 3), ("quaternion", 4), ("velocity", 3), ("angular_velocity", 3))
STATE_LAYOUT = _slices(STATE_FIELDS)
STATE_SIZE = STATE_LAYOUT["angular_velocity"].stop

# What one step computes for both drones; the env's infos and rewards are views of it.
INFO_FIELDS = (
    ("leader_state", STATE_SIZE), ("follower_state", STATE_SIZE),
    ("leader_euler", 3), ("follower_euler", 3),
    ("leader_reference_position", 3), ("path_velocity", 3),  # the leader's reference: the path
    ("follower_reference_position", 3), ("leader_velocity", 3),  # the follower's: its slot, moving with the leader
    ("path_acceleration", 3),
    ("leader_formation", 1), ("leader_attitude", 1), ("leader_proximity", 1),  # unweighted terms
    ("follower_formation", 1), ("follower_attitude", 1), ("follower_proximity", 1),
    ("leader_reward", 1), ("follower_reward", 1),  # weighted, without the failure and SfM terms
    ("distance", 1), ("leader_yaw", 1), ("baseline", 1),  # between the drones; the reference baseline now
)
INFO_LAYOUT: dict[str, slice] = _slices(INFO_FIELDS)
INFO_SIZE = INFO_LAYOUT["baseline"].stop

# One control step's reference, precomputed for the kernel (envs/kernel.py's ReferenceTable).
REF_FIELDS = (
    ("time", 1), ("path_position", 3 * len(REFERENCE_HORIZONS)), ("path_velocity", 3), ("path_acceleration", 3),
    ("baseline", len(REFERENCE_HORIZONS)),
)
REF_LAYOUT: dict[str, slice] = _slices(REF_FIELDS)
REF_SIZE = REF_LAYOUT["baseline"].stop


def c_defines() -> list[str]:
    """The layouts as C macros (``-DFR_OBS_POSITION=0`` ...): offsets of every field, and sizes."""
    out = [f"-DFR_AGENTS={AGENTS_N}", f"-DFR_HORIZONS={len(REFERENCE_HORIZONS)}", f"-DFR_OBS={OBS_SIZE}",
           f"-DFR_INFO={INFO_SIZE}", f"-DFR_REF_COLS={REF_SIZE}", f"-DFR_STATE={STATE_SIZE}"]
    for prefix, layout in (("OBS", OBS_LAYOUT), ("INFO", INFO_LAYOUT), ("REF", REF_LAYOUT), ("STATE", STATE_LAYOUT)):
        out += [f"-DFR_{prefix}_{name.upper()}={s.start}" for name, s in layout.items()]
    return out
