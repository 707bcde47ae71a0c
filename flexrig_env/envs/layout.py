"""The layouts of the state observation, the step's info vector and the reference row, each defined once.

A layout is an ordered list of named fields with their sizes; the slices, the sizes, the compiled
kernel's offsets (passed to the C compiler as ``-D`` macros, :func:`c_defines`) and the tests'
indices all derive from it, so that a change of one field is a change of one line here.
"""

from __future__ import annotations

import numpy as np

from flexrig_env.params import MAX_SPEED
from flexrig_env.rig import agent_names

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
# A rig of more than two drones: the leader's relative pose (the leader's own: zeros and the identity)
# and the nearest other drone's, in place of the partner's.
RIG_OBS_FIELDS = (
    *OBS_FIELDS[:4],
    ("leader_relative_position", 3), ("leader_relative_quaternion", 4),
    ("neighbour_relative_position", 3), ("neighbour_relative_quaternion", 4),
    *OBS_FIELDS[6:],
)
_RELATIVE = {"leader_relative_position": "partner_relative_position",
             "neighbour_relative_position": "partner_relative_position",
             "leader_relative_quaternion": "partner_relative_quaternion",
             "neighbour_relative_quaternion": "partner_relative_quaternion"}
OBS_SIZE = OBS_LAYOUT["reference_yaw"].stop
OBS_MARGIN = 1.0  # m beyond the flight volume that position bounds allow
MAX_OBS_SPEED = MAX_SPEED  # m/s (params: reference paths are held below it too)
MAX_OBS_RATE = 50.0  # rad/s


def obs_fields(n_agents: int) -> tuple[tuple[str, int], ...]:
    """The state observation's fields for a rig of ``n_agents`` drones."""
    return OBS_FIELDS if n_agents == 2 else RIG_OBS_FIELDS


def state_bounds(volume, n_agents: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Finite bounds float32 of the state observation (:func:`obs_fields`) in the flight volume
    ``volume`` (a :class:`~flexrig_env.scenario.FlightVolume`); observations are clipped into them."""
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
    layout = _slices(obs_fields(n_agents))
    size = max(v.stop for v in layout.values())
    low, high = np.zeros(size, np.float32), np.zeros(size, np.float32)
    for name, at in layout.items():
        low[at], high[at] = parts[_RELATIVE.get(name, name)]
    return low, high

# Appended to both drones' state observation with ``baseline_control=True`` (the layout above is
# unchanged without it): the commanded baseline and the slot's baseline now (m, within baseline_range).
BASELINE_OBS_FIELDS = (("baseline_command", 1), ("baseline_reference", 1))
BASELINE_OBS_LAYOUT: dict[str, slice] = {name: slice(s.start + OBS_SIZE, s.stop + OBS_SIZE)
                                         for name, s in _slices(BASELINE_OBS_FIELDS).items()}


def observation_layout(baseline_control: bool, n_agents: int = 2) -> dict[str, slice]:
    """The state observation's layout: :data:`OBS_LAYOUT` (:data:`RIG_OBS_FIELDS` for more than two
    drones), and with ``baseline_control`` the :data:`BASELINE_OBS_FIELDS` after it."""
    layout = _slices(obs_fields(n_agents))
    if not baseline_control:
        return layout
    size = max(v.stop for v in layout.values())
    extra = _slices(BASELINE_OBS_FIELDS)
    return {**layout, **{name: slice(v.start + size, v.stop + size) for name, v in extra.items()}}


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


def info_fields(agents: tuple[str, ...]) -> tuple[tuple[str, int], ...]:
    """:data:`INFO_FIELDS` for the rig ``agents`` (leader first; two drones: exactly INFO_FIELDS):
    every drone's state and angles, the references (each follower's slot), every drone's terms and
    reward, each follower's distance to the leader, the leader's yaw, each follower's slot distance."""
    followers = agents[1:]
    one = len(followers) == 1  # two drones keep their names: "distance", "baseline"
    return (
        *((f"{a}_state", STATE_SIZE) for a in agents), *((f"{a}_euler", 3) for a in agents),
        ("leader_reference_position", 3), ("path_velocity", 3),
        *((f"{f}_reference_position", 3) for f in followers), ("leader_velocity", 3),
        ("path_acceleration", 3),
        *((f"{a}_{term}", 1) for a in agents for term in ("formation", "attitude", "proximity")),
        *((f"{a}_reward", 1) for a in agents),
        *(("distance" if one else f"{f}_distance", 1) for f in followers), ("leader_yaw", 1),
        *(("baseline" if one else f"{f}_baseline", 1) for f in followers),
    )

# One control step's reference, precomputed for the kernel (envs/kernel.py's ReferenceTable).
REF_FIELDS = (
    ("time", 1), ("path_position", 3 * len(REFERENCE_HORIZONS)), ("path_velocity", 3), ("path_acceleration", 3),
    ("baseline", len(REFERENCE_HORIZONS)),
)
REF_LAYOUT: dict[str, slice] = _slices(REF_FIELDS)
REF_SIZE = REF_LAYOUT["baseline"].stop


def c_defines(n_agents: int = AGENTS_N) -> list[str]:
    """The layouts of a rig of ``n_agents`` drones as C macros (``-DFR_OBS_POSITION=0`` ...): offsets
    of every field, and sizes. For two drones every field by name; for more, every observation field
    by name and the info vector's per-drone blocks by where the first drone's begins (each block's
    drones lie side by side: :func:`info_fields`)."""
    obs = _slices(obs_fields(n_agents))
    agents = agent_names(n_agents - 1)
    info = _slices(info_fields(agents))
    info_size = max(v.stop for v in info.values())
    out = [f"-DFR_AGENTS={n_agents}", f"-DFR_HORIZONS={len(REFERENCE_HORIZONS)}",
           f"-DFR_OBS={max(v.stop for v in obs.values())}", f"-DFR_INFO={info_size}", f"-DFR_REF_COLS={REF_SIZE}",
           f"-DFR_STATE={STATE_SIZE}"]
    if n_agents == 2:
        named = info
    else:
        first = agents[1]
        named = {"states": info["leader_state"], "eulers": info["leader_euler"],
                 "references": info[f"{first}_reference_position"], "terms": info["leader_formation"],
                 "rewards": info["leader_reward"], "distances": info[f"{first}_distance"],
                 "slots": info[f"{first}_baseline"],
                 **{name: info[name] for name in ("leader_reference_position", "path_velocity", "leader_velocity",
                                                  "path_acceleration", "leader_yaw")}}
    for prefix, layout in (("OBS", obs), ("INFO", named), ("REF", REF_LAYOUT), ("STATE", STATE_LAYOUT)):
        out += [f"-DFR_{prefix}_{name.upper()}={s.start}" for name, s in layout.items()]
    return out
