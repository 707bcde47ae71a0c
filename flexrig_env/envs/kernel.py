"""The env step's arithmetic compiled to C (``step_kernel.c``), loaded with ctypes.

A state-only step spends most of its time in Python arithmetic on a few dozen numbers (thrusts,
observations, rewards, failure checks), not in MuJoCo. The kernel does that arithmetic in one call
before and one after the physics (:class:`CompiledStep`); the pure-Python step beside it
(``python_step.py``) stays, as the reference that tests compare against and as the fallback where
no C compiler exists.

The library is built on first use with the system compiler and cached (``$FLEXRIG_CACHE/kernel``,
keyed by a hash of the source), like the MPC's generated solver.
"""

from __future__ import annotations

import ctypes
import math
from pathlib import Path

import numpy as np

import mujoco

from flexrig_env.envs.actions import fast_pair, fast_rows, validate_actions
from flexrig_env.envs.layout import (AGENTS_N, INFO_SIZE, OBS_SIZE, REF_LAYOUT, REF_SIZE, REFERENCE_HORIZONS, c_defines,
                                     info_fields, obs_fields)
from flexrig_env.native import load_c_library
from flexrig_env.rig import MAX_FOLLOWERS, agent_names

SOURCE = Path(__file__).with_name("step_kernel.c")
OBS_N, INFO_N, REF_COLS, HORIZONS_N = OBS_SIZE, INFO_SIZE, REF_SIZE, len(REFERENCE_HORIZONS)
_TIME = REF_LAYOUT["time"].start
_BASELINE = REF_LAYOUT["baseline"]
MAX_WARNINGS = 8
ACTION_CODES = {"thrust_torque": 0, "rotor_speeds": 1, "thrust_rates": 2}


def _config_fields(n: int) -> list[tuple[str, type]]:
    """``FrConfig``'s fields for a rig of ``n`` drones (the pair's: :class:`FrConfig`)."""
    obs_n = sum(size for _, size in obs_fields(n))
    info_n = sum(size for _, size in info_fields(agent_names(n - 1)))
    return [
        ("qpos", ctypes.c_void_p), ("qvel", ctypes.c_void_p), ("ctrl", ctypes.c_void_p),
        ("warnings", ctypes.c_void_p), ("warning_stride", ctypes.c_long), ("nwarn", ctypes.c_int),
        ("warning_index", ctypes.c_int * MAX_WARNINGS), ("warning_last", ctypes.c_int * MAX_WARNINGS),
        ("qadr", ctypes.c_int * n), ("vadr", ctypes.c_int * n), ("cadr", ctypes.c_int * (n * 4)),
        ("action_type", ctypes.c_int), ("actions", ctypes.c_double * (n * 4)),
        ("W", ctypes.c_double * 16), ("c", ctypes.c_double * 4), ("fmax", ctypes.c_double),
        ("omega_max", ctypes.c_double), ("thrust_coefficient", ctypes.c_double),
        ("u_lo", ctypes.c_double), ("u_hi", ctypes.c_double), ("inertia", ctypes.c_double * 3),
        ("rate_gain", ctypes.c_double), ("max_rate", ctypes.c_double), ("mixer_inv", ctypes.c_double * 16),
        ("obs_lo", ctypes.c_float * obs_n), ("obs_hi", ctypes.c_float * obs_n),
        ("heading", ctypes.c_double), ("heading_quat", ctypes.c_double * 4), ("lateral", ctypes.c_double * 3),
        ("vol_lo", ctypes.c_double * 3), ("vol_hi", ctypes.c_double * 3),
        ("formation_scale", ctypes.c_double), ("attitude_scale", ctypes.c_double),
        ("safe_distance", ctypes.c_double), ("weights", ctypes.c_double * 4),
        ("obs", ctypes.c_float * (n * obs_n)), ("info", ctypes.c_double * info_n),
        ("slots", ctypes.c_double * (n * 3)), ("overlaps", ctypes.c_double * n),
    ]


class FrConfig(ctypes.Structure):
    """Mirror of ``FrConfig`` in step_kernel.c for two drones (the size is checked against the library's)."""

    _fields_ = _config_fields(AGENTS_N)


def config_class(n: int) -> type[ctypes.Structure]:
    """The ``FrConfig`` mirror of a rig of ``n`` drones."""
    if n == AGENTS_N:
        return FrConfig
    return _CONFIGS.setdefault(n, type(f"FrConfig{n}", (ctypes.Structure,), {"_fields_": _config_fields(n)}))


_CONFIGS: dict[int, type[ctypes.Structure]] = {}


_LIBRARIES: dict[int, tuple[ctypes.PyDLL | None, str]] = {}


def load_library(n: int = AGENTS_N) -> tuple[ctypes.PyDLL | None, str]:
    """The compiled kernel of a rig of ``n`` drones (built and cached on first use; one library per
    size) and a status line; (None, reason) when it cannot be built or loaded. Once per process and size."""
    if not 2 <= n <= MAX_FOLLOWERS + 1:
        raise ValueError(f"the step kernel flies 2 to {MAX_FOLLOWERS + 1} drones, not {n}")
    if n not in _LIBRARIES:
        _LIBRARIES[n] = _build(n)
    return _LIBRARIES[n]


def _build(n: int) -> tuple[ctypes.PyDLL | None, str]:
    # IEEE arithmetic, as Python's; the layouts' offsets as macros
    lib, status = load_c_library(SOURCE, "kernel", ["-O2", "-fno-fast-math", *c_defines(n)])
    if lib is None:
        return None, status
    mismatch = config_mismatch(lib, n)
    if mismatch is not None:
        return None, f"unavailable: the library does not match FrConfig: {mismatch} ({status})"
    ptr = ctypes.POINTER(config_class(n))
    lib.fr_actuate.argtypes, lib.fr_actuate.restype = [ptr], ctypes.c_int
    lib.fr_sync_warnings.argtypes, lib.fr_sync_warnings.restype = [ptr], None
    lib.fr_observe.argtypes, lib.fr_observe.restype = [ptr, ctypes.c_void_p, ctypes.c_double], ctypes.c_int
    vp, i = ctypes.c_void_p, ctypes.c_int
    lib.fr_overlap_rays.argtypes, lib.fr_overlap_rays.restype = [vp, vp, i, vp], None
    lib.fr_overlap_targets.argtypes = [vp, vp, vp, vp, i, vp, vp, vp, vp, vp, vp]
    lib.fr_overlap_targets.restype = i
    lib.fr_overlap_count.argtypes, lib.fr_overlap_count.restype = [vp, vp, vp, i, ctypes.c_double], i
    return lib, status


def config_mismatch(lib: ctypes.PyDLL, n: int = AGENTS_N) -> str | None:
    """Where the library's FrConfig differs from the ctypes mirror of a rig of ``n`` drones (its
    size, then every field's offset, in declaration order), or None."""
    FrConfig = config_class(n)  # the mirror's name, as in the C source
    lib.fr_config_size.restype = ctypes.c_long
    lib.fr_config_offset.restype, lib.fr_config_offset.argtypes = ctypes.c_long, [ctypes.c_int]
    if lib.fr_config_size() != ctypes.sizeof(FrConfig):
        return f"size {lib.fr_config_size()} vs {ctypes.sizeof(FrConfig)}"
    for i, (name, _) in enumerate(FrConfig._fields_):
        if lib.fr_config_offset(i) != getattr(FrConfig, name).offset:
            return f"field {name!r} at {lib.fr_config_offset(i)} vs {getattr(FrConfig, name).offset}"
    if lib.fr_config_offset(len(FrConfig._fields_)) != -1:
        return "the library has more fields"
    return None


def _address(array: np.ndarray) -> int:
    return array.__array_interface__["data"][0]


class StepKernel:
    """The kernel bound to one simulation: pointers into its MjData, the actuation's and the
    observation's constants. It does not pickle (the env rebinds one after unpickling).

    ``actions`` (n, 4) is where the env stages the raw actions; :meth:`actuate` clips them in place
    and writes the rotor thrusts. ``obs`` (n, 34) float32 ((n, 41) for a rig of more than two) and
    ``info`` (58,) for two drones are the outputs of :meth:`observe` (overwritten by the next call:
    copy what is kept). A rig's kernel also holds each follower's slot per metre of baseline
    (``slots``, from the formation) and each drone's overlap term (``overlaps``, set before observing).
    """

    def __init__(self, lib: ctypes.PyDLL, sim, actuation, obs_low: np.ndarray, obs_high: np.ndarray,
                 heading: float, lateral: np.ndarray, scales: tuple[float, float]) -> None:
        """``sim``: the FlexRigSim; ``actuation``: its Actuation; ``obs_low``/``obs_high``: one drone's
        state observation's bounds; ``heading``: the path's yaw; ``lateral``: the unit vector to the
        follower's slot; ``scales``: the formation and attitude terms' scales (m, rad)."""
        self.lib = lib
        self.n = n = len(sim.agents)
        cf = self.config = config_class(n)()
        data = sim.data
        self._data = data  # keeps the buffers the pointers point into alive
        for name in ("qpos", "qvel", "ctrl"):
            setattr(cf, name, _address(getattr(data, name)))
        counts = data.warning.number
        cf.warnings = _address(counts)
        cf.warning_stride = counts.strides[0] // counts.itemsize
        idx = [int(w) for w in sim.warning_index]
        cf.nwarn = len(idx)
        cf.warning_index[:len(idx)] = idx
        model = sim.model
        for k in range(n):
            cf.qadr[k], cf.vadr[k] = sim.qpos_index[k][0], sim.qvel_index[k][0]
            if list(sim.qpos_index[k]) != list(range(cf.qadr[k], cf.qadr[k] + 7)) or \
                    list(sim.qvel_index[k]) != list(range(cf.vadr[k], cf.vadr[k] + 6)):
                raise ValueError("the step kernel needs each drone's qpos and qvel contiguous")
        if not (sim.qpos_index.max() < model.nq and sim.qvel_index.max() < model.nv
                and sim.ctrl_index.max() < model.nu and max(idx) < len(counts)):
            raise ValueError("state or control index outside the model")
        cf.cadr[:] = [int(i) for i in sim.ctrl_index]
        cf.action_type = ACTION_CODES[actuation.action_type]
        p = actuation.params
        cf.W[:] = actuation.thrust_map[0].ravel().tolist()
        cf.c[:] = actuation.thrust_map[1].tolist()
        cf.fmax = p.max_rotor_thrust
        cf.omega_max, cf.thrust_coefficient = p.max_rotor_speed, p.thrust_coefficient
        lo, hi = p.input_bounds
        cf.u_lo, cf.u_hi = float(lo[0]), float(hi[0])
        cf.inertia[:] = [p.ixx, p.iyy, p.izz]
        cf.rate_gain, cf.max_rate = p.rate_gain, p.max_body_rate
        cf.mixer_inv[:] = np.linalg.inv(p.mixer).ravel().tolist()
        cf.obs_lo[:], cf.obs_hi[:] = obs_low.tolist(), obs_high.tolist()
        cf.heading = heading
        cf.heading_quat[:] = [math.cos(heading / 2), 0.0, 0.0, math.sin(heading / 2)]
        cf.lateral[:] = [float(x) for x in lateral]
        (cf.vol_lo[:], cf.vol_hi[:]) = [list(v) for v in sim.flight_volume]
        cf.formation_scale, cf.attitude_scale = scales
        self._ptr = ctypes.pointer(cf)
        self.actions = np.frombuffer(cf.actions, dtype=np.float64).reshape(n, 4)
        self.obs = np.frombuffer(cf.obs, dtype=np.float32).reshape(n, len(obs_low))
        self.info = np.frombuffer(cf.info, dtype=np.float64)
        self.slots = np.frombuffer(cf.slots, dtype=np.float64).reshape(n, 3)
        self.overlaps = np.frombuffer(cf.overlaps, dtype=np.float64)
        self._actuate = lib.fr_actuate
        self._observe = lib.fr_observe

    def configure(self, weights: tuple[float, float, float, float], safe_distance: float) -> None:
        """The reward weights (formation, attitude, overlap, safety) and the safe distance."""
        self.config.weights[:] = [float(w) for w in weights]
        self.config.safe_distance = float(safe_distance)

    def sync_warnings(self) -> None:
        self.lib.fr_sync_warnings(self._ptr)

    def actuate(self) -> bool:
        """Clip the staged actions and write the thrusts; False (nothing written) when one is not finite."""
        return self._actuate(self._ptr) == 0

    def observe(self, ref_address: int, overlap: float) -> int:
        """Fill ``obs`` and ``info`` from the state now; failure flags (1 diverged, 2 / 4 the leader /
        follower out of the flight volume)."""
        return self._observe(self._ptr, ref_address, overlap)

    def bind_overlap(self, overlap, camera_a: int, camera_b: int) -> None:
        """Compute ``overlap``'s fraction (a :class:`~flexrig_env.perception.overlap.GeometricOverlap`)
        of camera ids ``camera_a`` and ``camera_b`` with :meth:`overlap_fraction`: the same rays and
        ray casts (``mj_multiRay``), the arithmetic around them compiled."""
        n = overlap.nray
        self._ov = overlap
        self._ov_dirs_cam = np.ascontiguousarray(overlap.ray_directions, dtype=np.float64)
        self._ov_dirs = np.zeros(3 * n)
        self._ov_dirs_b = np.zeros(3 * n)
        self._ov_ranges = np.zeros(n)
        self._ov_geomid = np.zeros((2, n), dtype=np.int32)
        self._ov_dist = np.zeros((2, n))
        self._ov_nhit = ctypes.c_int(0)
        self._ov_half_tan = np.ascontiguousarray(overlap.half_tan, dtype=np.float64)
        data = self._data
        self._ov_pos = data.cam_xpos[camera_a], data.cam_xpos[camera_b]
        xpos, xmat = _address(data.cam_xpos), _address(data.cam_xmat)
        self._ov_cameras = (xpos + 24 * camera_a, xmat + 72 * camera_a, xpos + 24 * camera_b, xmat + 72 * camera_b)
        # the buffers never move: their addresses once, not at every camera tick
        self._ov_ptr = {name: _address(getattr(self, f"_ov_{name}")) for name in
                        ("dirs_cam", "dirs", "dirs_b", "ranges", "half_tan")}
        self._ov_ptr.update(geomid_a=_address(self._ov_geomid[0]), dist_a=_address(self._ov_dist[0]),
                            geomid_b=_address(self._ov_geomid[1]), dist_b=_address(self._ov_dist[1]))

    def overlap_fraction(self) -> float:
        """The bound overlap's fraction now (cameras as of the last ``mj_forward``/``mj_step``)."""
        ov, lib, n, p = self._ov, self.lib, self._ov.nray, self._ov_ptr
        pos_a, xmat_a, pos_b, xmat_b = self._ov_cameras
        geomid, dist = self._ov_geomid, self._ov_dist
        lib.fr_overlap_rays(xmat_a, p["dirs_cam"], n, p["dirs"])
        ov.cast_into(self._data, self._ov_pos[0], self._ov_dirs, n, geomid[0], dist[0])
        m = lib.fr_overlap_targets(pos_a, p["dirs"], p["geomid_a"], p["dist_a"], n, pos_b, xmat_b, p["half_tan"],
                                   p["dirs_b"], p["ranges"], ctypes.byref(self._ov_nhit))
        hits = self._ov_nhit.value
        if hits == 0 or m == 0:
            return 0.0
        ov.cast_into(self._data, self._ov_pos[1], self._ov_dirs_b[:3 * m], m, geomid[1, :m], dist[1, :m])
        seen = lib.fr_overlap_count(p["geomid_b"], p["dist_b"], p["ranges"], m, ov.ray_tolerance)
        return seen / hits

    def __reduce__(self):
        raise TypeError("a StepKernel holds pointers into one MjData and does not pickle; bind a new one")


class ReferenceTable:
    """The reference rows (the kernel's layout) of the control steps ahead, computed in blocks.

    Row ``k`` holds the leader path at ``t_k + h`` for each horizon, its velocity and acceleration
    at ``t_k`` and the baseline at ``t_k + h``, where ``t_k`` is the time MuJoCo's clock shows after
    ``k`` more steps (accumulated substep by substep, as MuJoCo does). A clock that shows anything
    else (someone set ``data.time``) rebuilds the table from now; a formation changed since the rows
    were made (its ``version``) refreshes the baselines of each row as it is used, from then on
    (a commanded baseline changes at every step: refilling whole blocks would cost more than the step).
    """

    def __init__(self, path, formation, horizons: tuple[float, ...], physics_dt: float, substeps: int,
                 block: int = 512) -> None:
        if len(horizons) != HORIZONS_N:
            raise ValueError(f"the step kernel takes {HORIZONS_N} reference horizons, got {len(horizons)}")
        self.path, self.formation, self.horizons = path, formation, np.asarray(horizons, dtype=float)
        self._version = -1  # the formation's version the rows hold
        self._stale = 0  # the first row whose baselines may be an older version's
        self._horizons = [float(h) for h in horizons]
        self.physics_dt, self.substeps, self.block = physics_dt, substeps, block
        self._rows = np.zeros((0, REF_COLS))
        self._base = 0
        self._next = 0
        self.fills = 0  # blocks computed (a clock that matches the table needs one per block)

    def address(self, time: float) -> int:
        """The address of the row for the clock reading ``time`` (a step after the last, or a new start)."""
        k = self._next
        if k >= len(self._rows) or self._rows[k, _TIME] != time:
            self._fill(time)
            k = 0
        elif self.formation.version != self._version:  # the path rows still hold; the baselines may not
            self._version, self._stale = self.formation.version, k
        if k >= self._stale:  # rows from _stale on hold an older formation's baselines: refresh the one used
            self._rows[k, _BASELINE] = [self.formation.baseline_at(time + h) for h in self._horizons]
        self._next = k + 1
        return self._base + k * REF_COLS * 8

    def _fill(self, t0: float) -> None:
        steps = np.full(self.block * self.substeps, self.physics_dt)
        steps[0] = t0
        times = np.add.accumulate(steps)[:: self.substeps]  # the clock after 0, 1, 2, ... steps
        th = times[:, None] + self.horizons[None, :]
        pos, _, _, _ = self.path(th)
        _, vel, acc, _ = self.path(times)
        rows = np.empty((len(times), REF_COLS))
        rows[:, REF_LAYOUT["time"]] = times[:, None]
        rows[:, REF_LAYOUT["path_position"]] = pos.reshape(len(times), -1)
        rows[:, REF_LAYOUT["path_velocity"]], rows[:, REF_LAYOUT["path_acceleration"]] = vel, acc
        rows[:, REF_LAYOUT["baseline"]] = self.formation.baselines_at(th)
        self._version = self.formation.version
        self._stale = len(times)  # no row holds an older formation's baselines
        self._rows = np.ascontiguousarray(rows)
        self._base = _address(self._rows)
        self._next = 0
        self.fills += 1

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_rows"], state["_next"], state["_base"] = np.zeros((0, REF_COLS)), 0, 0
        return state



class CompiledStep:
    """What :class:`~flexrig_env.envs.python_step.PythonStep` does, through the compiled kernel:
    :meth:`advance` (actions to thrusts, physics) and :meth:`observe` (the state to observations,
    the info vector and failure flags), with the reference rows from a :class:`ReferenceTable`."""

    def __init__(self, kernel: StepKernel, table: ReferenceTable, sim, needs_rate_loop: bool, substeps: int) -> None:
        self.kernel, self.table, self.sim = kernel, table, sim
        self.needs_rate_loop, self.substeps = needs_rate_loop, substeps
        self._rewards: tuple = (None, None)  # the weights and safe distance the kernel holds

    def reset(self, weights, safe_distance: float) -> None:
        self._configure(weights, safe_distance)
        self.kernel.sync_warnings()

    def _configure(self, weights, safe_distance: float) -> None:
        w = weights
        self.kernel.configure((w.formation, w.attitude, w.overlap, w.safety), safe_distance)
        self._rewards = (w, safe_distance)  # a user may replace them mid-episode

    def advance(self, actions, agents: list[str]) -> None:
        """Stage every action and write the thrusts (raising on bad input with nothing written), then
        step the physics."""
        kernel, sim = self.kernel, self.sim
        staged = kernel.actions
        if kernel.n == 2:
            pair = fast_pair(actions, agents)
            if pair is not None:  # the common case: the kernel checks finiteness itself
                staged[0] = pair[0]
                staged[1] = pair[1]
        else:
            pair = fast_rows(actions, agents)
            if pair is not None:
                for k, row in enumerate(pair):
                    staged[k] = row
        if pair is None or not kernel.actuate():
            staged[:] = validate_actions(actions, agents)  # raises with the reason
            if not kernel.actuate():
                raise RuntimeError("the step kernel refused actions that passed validation")
        if sim.air is not None:  # the air's drag, held over the control step
            sim.air.apply(sim.data)
        if self.needs_rate_loop:  # the rate loop reads the body rates every substep
            mujoco.mj_step(sim.model, sim.data)
            for _ in range(self.substeps - 1):
                kernel.actuate()
                mujoco.mj_step(sim.model, sim.data)
        else:
            mujoco.mj_step(sim.model, sim.data, nstep=self.substeps)

    def observe(self, overlap: float, weights, safe_distance: float) -> tuple[np.ndarray, np.ndarray, int]:
        if self._rewards[0] is not weights or self._rewards[1] != safe_distance:
            self._configure(weights, safe_distance)
        kernel = self.kernel
        if type(overlap) is list:  # a rig: each drone's
            kernel.overlaps[:] = overlap
            overlap = 0.0
        flags = kernel.observe(self.table.address(self.sim.data.time), overlap)
        return kernel.obs.copy(), kernel.info.copy(), flags
