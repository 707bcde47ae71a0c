"""The simulation core: the rig's quadrotors in the scenario's world. No rewards, no RL API.

:class:`FlexRigSim` owns the MuJoCo model and data, resolves every name once at construction,
writes rotor thrusts, steps the physics, reads drone states and camera poses, renders the onboard
cameras, and tells when a drone has crashed, left the flight volume or diverged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco  # MUJOCO_GL is defaulted by the package's __init__, which runs before this module
import numpy as np

from flexrig_env.assets.drone import ROTORS, rest_height
from flexrig_env.assets.world import FLOOR, build_scene, world_geometry
from flexrig_env.disturbances.air import AirLoads
from flexrig_env.disturbances.table import Disturbances
from flexrig_env.params import PHYSICS_DT
from flexrig_env.perception.camera import CameraModel, CameraPose
from flexrig_env.rig import follower_starts
from flexrig_env.scenario import Scenario

# Floor contact is a landing, not a crash, when gentle and upright.
LANDING_SPEED = 0.75  # m/s
LANDING_TILT = math.radians(30.0)
MIN_LAG = 1e-6  # s: the motor lag that stands for none in a model built with one
DIVERGENCE_WARNINGS = (
    mujoco.mjtWarning.mjWARN_BADQACC,
    mujoco.mjtWarning.mjWARN_BADQPOS,
    mujoco.mjtWarning.mjWARN_BADQVEL,
    mujoco.mjtWarning.mjWARN_BADCTRL,
)


@dataclass
class DroneHandle:
    """Indices of one drone in the compiled model, looked up by name once."""

    body: int
    qpos: slice
    qvel: slice
    actuators: np.ndarray
    camera: int
    geoms: np.ndarray


@dataclass(frozen=True)
class DroneState:
    """A drone's state (copies, world frame unless noted)."""

    position: np.ndarray
    quaternion: np.ndarray  # (w, x, y, z), body to world
    velocity: np.ndarray  # world frame
    angular_velocity: np.ndarray  # body frame


class FlexRigSim:
    """The rig's drones (``scenario.agents``: two, or a leader and k followers), their cameras and
    the world of one scenario."""

    def __init__(self, scenario: Scenario, physics_dt: float = PHYSICS_DT, control_dt: float | None = None) -> None:
        """``control_dt`` (s): the period :meth:`apply_air` is called at (the air's step); default
        ``physics_dt``."""
        self.scenario = scenario
        self.physics_dt = physics_dt
        self.model = build_scene(scenario, physics_dt=physics_dt).compile()
        self.data = mujoco.MjData(self.model)
        self.camera_model = CameraModel(scenario.camera)
        self.world = world_geometry(self.model)
        self.agents = agents = scenario.agents
        self.handles: dict[str, DroneHandle] = {a: self._lookup(a) for a in agents}

        # Geom owner: -1 world, k the k-th agent (0 the leader); floor flagged separately.
        self._geom_owner = np.full(self.model.ngeom, -1, dtype=np.int64)
        for k, agent in enumerate(agents):
            self._geom_owner[self.handles[agent].geoms] = k
        self._owner_list = self._geom_owner.tolist()  # the hot path loops over a few contacts in Python
        self._floor = self.model.geom(FLOOR).id
        self._renderer: mujoco.Renderer | None = None
        # Index arrays for reading and writing every drone at once (agent order).
        self.qpos_index = np.array([np.r_[self.handles[a].qpos] for a in agents])
        self.qvel_index = np.array([np.r_[self.handles[a].qvel] for a in agents])
        self.ctrl_index = np.concatenate([self.handles[a].actuators for a in agents])
        self.warning_index = np.array([int(w) for w in DIVERGENCE_WARNINGS])
        self._warnings = [0] * len(DIVERGENCE_WARNINGS)
        self.flight_volume = (tuple(scenario.flight_volume.lower), tuple(scenario.flight_volume.upper))
        self._lagged = scenario.disturbances.motor_time_constant > 0  # each rotor's thrust is an act state
        self._act_index = self.model.actuator_actadr[self.ctrl_index] if self._lagged else None
        self._air_dt = physics_dt if control_dt is None else control_dt
        self.air: AirLoads | None = None
        self.conditions = scenario.disturbances
        self.apply_conditions(scenario.disturbances)

    def _lookup(self, agent: str) -> DroneHandle:
        m = self.model
        body = m.body(f"{agent}/drone").id
        joint = m.joint(f"{agent}/root")
        qadr, vadr = int(joint.qposadr[0]), int(joint.dofadr[0])
        actuators = np.array([m.actuator(f"{agent}/motor{i}").id for i in range(ROTORS)])
        geoms = np.array([g for g in range(m.ngeom) if m.geom_bodyid[g] == body and m.geom_contype[g]])
        return DroneHandle(body, slice(qadr, qadr + 7), slice(vadr, vadr + 6), actuators,
                           m.camera(f"{agent}/camera").id, geoms)

    def apply_conditions(self, faults: Disturbances) -> None:
        """Fly under ``faults`` from now on (domain randomization sets each episode's before its
        reset): the rotors' gains and lag at once, the air (its generator is seeded at the next
        reset). A lag needs a model built with one (its ``act`` states)."""
        if faults.motor_time_constant > 0 and not self._lagged:
            raise ValueError("a motor lag needs a model built with one: give the scenario a motor_time_constant > 0")
        agents = self.agents
        for k, agent in enumerate(agents):
            ids = self.ctrl_index[k * ROTORS:(k + 1) * ROTORS]
            self.model.actuator_gainprm[ids, 0] = faults.rotor_efficiency.of(agent)
        if self._lagged:  # a lag of 0 in a lagged model: as good as instantaneous (MuJoCo's exact filter)
            self.model.actuator_dynprm[self.ctrl_index, 0] = max(faults.motor_time_constant, MIN_LAG)
        self.air = None
        self.data.xfrc_applied[[self.handles[a].body for a in agents]] = 0.0  # no drag left from the last air
        if faults.air:
            thrust_index = (self._act_index if self._lagged else self.ctrl_index).reshape(len(agents), ROTORS)
            self.air = AirLoads(faults, np.array([self.handles[a].body for a in agents]), self.qvel_index[:, :3],
                                thrust_index, self._lagged, self.scenario.quadrotor.thrust_coefficient, self._air_dt,
                                self.scenario.initial.leader.position[2])
        self.conditions = faults

    # -- state ------------------------------------------------------------------------------------
    def reset(self, rng: np.random.Generator) -> None:
        """Put every drone at the scenario's initial poses, perturbed by its noise, at rest."""
        mujoco.mj_resetData(self.model, self.data)
        init = self.scenario.initial
        floor_z = rest_height(self.scenario.quadrotor)
        poses = (init.leader, *follower_starts(self.scenario))  # the noise drawn drone by drone, leader first
        for agent, pose in zip(self.agents, poses):
            pos = np.asarray(pose.position, dtype=float) + rng.normal(0.0, init.position_noise, 3)
            if pose.position[2] <= floor_z:
                pos[2] = floor_z  # standing on the floor: only move it horizontally
            yaw = pose.yaw + rng.normal(0.0, init.yaw_noise)
            qpos = self.data.qpos[self.handles[agent].qpos]
            qpos[:3] = pos
            qpos[3:] = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
        if self._lagged:  # airborne rotors start at hover thrust, as a hovering drone's would be
            for k, pose in enumerate(poses):
                if pose.position[2] > floor_z:
                    self.data.act[self._act_index[k * ROTORS:(k + 1) * ROTORS]] = \
                        self.scenario.quadrotor.hover_thrust / ROTORS
        if self.air is not None:
            self.air.reset(rng)
        mujoco.mj_forward(self.model, self.data)
        self._warnings = self._warning_counts()

    def state(self, agent: str) -> DroneState:
        h = self.handles[agent]
        qpos, qvel = self.data.qpos[h.qpos], self.data.qvel[h.qvel]
        return DroneState(qpos[:3].copy(), qpos[3:].copy(), qvel[:3].copy(), qvel[3:].copy())

    def states(self) -> tuple[np.ndarray, np.ndarray]:
        """Every drone at once: qpos rows (n, 7) = position, quaternion and qvel rows (n, 6) =
        world velocity, body rates, in agent order (fresh arrays)."""
        return self.data.qpos[self.qpos_index], self.data.qvel[self.qvel_index]

    @property
    def time(self) -> float:
        return float(self.data.time)

    def set_all_rotor_thrusts(self, thrusts: np.ndarray) -> None:
        """Rotor thrusts (n, 4) of every drone in agent order."""
        self.data.ctrl[self.ctrl_index] = thrusts.ravel()

    def step(self, nstep: int = 1) -> None:
        mujoco.mj_step(self.model, self.data, nstep=nstep)

    def apply_air(self) -> None:
        """The air's drag over the next control step (:class:`~flexrig_env.disturbances.AirLoads`),
        written once per control step before its physics; nothing in still air."""
        if self.air is not None:
            self.air.apply(self.data)

    @property
    def air_velocity(self) -> np.ndarray:
        """The air's velocity over the last control step (m/s, world): zero in still air."""
        return np.zeros(3) if self.air is None else self.air.air_velocity.copy()

    # -- cameras ----------------------------------------------------------------------------------
    def camera_pose(self, agent: str) -> CameraPose:
        """The onboard camera's pose in the world, OpenCV axes (x right, y down, z forward)."""
        cam = self.handles[agent].camera
        return CameraPose.from_mujoco(self.data.cam_xpos[cam], self.data.cam_xmat[cam])

    @property
    def renderer(self) -> mujoco.Renderer:
        if self._renderer is None:
            cam = self.scenario.camera
            self._renderer = mujoco.Renderer(self.model, height=cam.height, width=cam.width)
        return self._renderer

    def render_camera(self, agent: str, depth: bool = False) -> np.ndarray:
        """The onboard image (H, W, 3) uint8, distorted with ``d`` when set; or linear depth (H, W) in m."""
        r = self.renderer
        r.update_scene(self.data, camera=self.handles[agent].camera)
        if depth:
            r.enable_depth_rendering()
            try:
                return r.render().copy()
            finally:
                r.disable_depth_rendering()
        return self.camera_model.distort_image(r.render().copy())

    def render_chase(self) -> np.ndarray:
        """A view from behind and above the drones, looking at their midpoint (of the two farthest apart)."""
        p = [self.data.xpos[self.handles[a].body] for a in self.agents]
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        if len(p) == 2:
            cam.lookat[:] = 0.5 * (p[0] + p[1])
            cam.distance = 3.0 + float(np.linalg.norm(p[0] - p[1]))
        else:
            lo, hi = np.min(p, axis=0), np.max(p, axis=0)
            cam.lookat[:] = 0.5 * (lo + hi)
            cam.distance = 3.0 + float(np.linalg.norm(hi - lo))
        cam.azimuth, cam.elevation = 20.0, -20.0  # behind and to the left, looking along +x
        r = self.renderer
        r.update_scene(self.data, camera=cam)
        return r.render().copy()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # -- termination ------------------------------------------------------------------------------
    def _warning_counts(self) -> list[int]:
        return self.data.warning.number[self.warning_index].tolist()

    def failure_flags(self, qpos: np.ndarray, qvel: np.ndarray) -> int:
        """The checks that need no contacts, as bits: 1 diverged (a MuJoCo warning counter rose since
        the last call, or the state is not finite), ``2 << k`` drone ``k`` outside the flight volume.
        (The compiled step kernel computes the same bits.)"""
        counts = self._warning_counts()
        diverged = counts != self._warnings  # counters only grow: any change is a new warning
        self._warnings = counts
        q, v = qpos.tolist(), qvel.tolist()
        # A sum is non-finite when any entry is (or when entries are so large that it overflows).
        flags = 1 if diverged or not math.isfinite(sum(map(sum, q)) + sum(map(sum, v))) else 0
        lo, hi = self.flight_volume
        for k in range(len(q)):
            x, y, z = q[k][:3]
            if not (lo[0] <= x <= hi[0] and lo[1] <= y <= hi[1] and lo[2] <= z <= hi[2]):
                flags |= 2 << k
        return flags

    def classify(self, flags: int, qpos: np.ndarray, qvel: np.ndarray) -> dict[str, str | None]:
        """The failure of each drone (``"diverged"``, ``"collision_with_partner"`` (another drone of the
        rig: both that touched), ``"collision_with_world"``,
        ``"crash_on_floor"``, ``"out_of_bounds"``, or None) from :meth:`failure_flags`' bits and the
        contacts now; a drone's own contact outranks leaving the volume."""
        agents = self.agents
        if flags & 1:
            return {a: "diverged" for a in agents}
        reasons: list[str | None] = [None] * len(agents)
        ncon = self.data.ncon
        if ncon:  # a handful of contacts: plain Python is cheaper than array operations
            own, floor = self._owner_list, self._floor
            on_floor = [False] * len(agents)
            partners: list[int] = []  # a rig's drones that touched another
            for g1, g2 in self.data.contact.geom[:ncon].tolist():
                o1, o2 = own[g1], own[g2]
                if o1 >= 0 and o2 >= 0:  # two drones touched: theirs outranks every other reason
                    if len(agents) == 2:
                        return {a: "collision_with_partner" for a in agents}
                    partners += (o1, o2)
                    continue
                if o1 >= 0:
                    k, other = o1, g2
                elif o2 >= 0:
                    k, other = o2, g1
                else:
                    continue
                if other != floor:
                    reasons[k] = "collision_with_world"
                else:
                    on_floor[k] = True
            for k in partners:
                reasons[k] = "collision_with_partner"
            q, v = qpos.tolist(), qvel.tolist()
            for k in range(len(agents)):
                if reasons[k] is None and on_floor[k] and not _gentle(q[k][3:], v[k][:3]):
                    reasons[k] = "crash_on_floor"
        for k in range(len(agents)):
            if reasons[k] is None and flags & (2 << k):
                reasons[k] = "out_of_bounds"
        return dict(zip(agents, reasons))

    # -- pickling: the renderer holds a GL context and is rebuilt on demand -----------------------
    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_renderer"] = None
        return state


def _gentle(quat, velocity) -> bool:
    """A floor contact slow and upright enough to be a landing (quaternion w, x, y, z and velocity
    as sequences)."""
    _, x, y, _ = quat
    up = 1.0 - 2.0 * (x * x + y * y)  # world z of the body z axis
    return math.hypot(*velocity) <= LANDING_SPEED and up >= math.cos(LANDING_TILT)
