"""The world of the paper (columns of 1 m cubes on a floor) and the rig's drones, via ``MjSpec``.

:func:`build_scene` returns the compiled model's spec: the world from the scenario's
:class:`~flexrig_env.scenario.WorldSpec`, lights and sky, and a copy of the drone from
:func:`~flexrig_env.assets.drone.build_drone` per agent, attached with the prefixes ``leader/`` and
``follower/`` (``follower_1/`` .. for a larger rig). :func:`world_geometry` reads the ground truth
back from a compiled model by name, so evaluation always sees exactly what was simulated.

World geoms live in geom group 0 and the drones in groups 2 (visual) and 3 (collision): ray casts
against group 0 see the world and nothing else.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import mujoco
import numpy as np

from flexrig_env.assets.drone import build_drone
from flexrig_env.assets.textures import cube_texture, noise_texture
from flexrig_env.params import GRAVITY, PHYSICS_DT
from flexrig_env.scenario import Scenario

AGENTS = ("leader", "follower")
WORLD_GROUP = 0
FLOOR = "floor"
CUBE_PREFIX = "cube"
DRONE_RGBA = {"leader": (0.85, 0.2, 0.15, 1.0), "follower": (0.15, 0.35, 0.85, 1.0)}
# The followers of a larger rig, in turn (blue, green, amber, violet, ...).
FOLLOWER_RGBA = ((0.15, 0.35, 0.85, 1.0), (0.15, 0.65, 0.3, 1.0), (0.9, 0.65, 0.1, 1.0), (0.55, 0.25, 0.75, 1.0))


def drone_rgba(agent: str) -> tuple[float, float, float, float]:
    """The colour agent ``agent``'s drone is drawn in."""
    if agent in DRONE_RGBA:
        return DRONE_RGBA[agent]
    return FOLLOWER_RGBA[(int(agent.rsplit("_", 1)[1]) - 1) % len(FOLLOWER_RGBA)]


def build_scene(scenario: Scenario, physics_dt: float = PHYSICS_DT) -> mujoco.MjSpec:
    """The full scene (world and every drone of ``scenario.agents``) for ``scenario`` as an uncompiled spec."""
    spec = mujoco.MjSpec()
    spec.modelname = f"flexrig_{scenario.name}"
    spec.compiler.autolimits = True
    spec.option.timestep = physics_dt
    spec.option.gravity = [0.0, 0.0, -GRAVITY]
    # Bad accelerations must end the episode with a reason, never silently reset the state.
    spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_AUTORESET
    spec.visual.quality.offsamples = 0  # multisampling halves llvmpipe's frame rate
    spec.visual.global_.offwidth = max(640, scenario.camera.width)
    spec.visual.global_.offheight = max(480, scenario.camera.height)
    spec.visual.headlight.ambient = [0.35, 0.35, 0.35]
    spec.visual.headlight.diffuse = [0.3, 0.3, 0.3]
    spec.visual.map.znear = 0.01  # relative to the model extent: about 0.3 m here

    _add_world(spec, scenario)
    for agent in scenario.agents:
        faults = scenario.disturbances
        drone = build_drone(scenario.quadrotor, scenario.camera, rgba=drone_rgba(agent),
                            rotor_efficiency=faults.rotor_efficiency.of(agent),
                            motor_time_constant=faults.motor_time_constant)
        spec.attach(drone, prefix=f"{agent}/", frame=spec.worldbody.add_frame())
    for key in list(spec.keys):
        spec.delete(key)  # the drones' own keyframes; the env sets the start state itself
    return spec


FLOOR_TEXTURE_SIZE = 1024


@functools.lru_cache(maxsize=2)
def world_textures(seed: int, texture_size: int, cubes: int) -> tuple[bytes, tuple[bytes, ...]]:
    """The floor's texture and each cube's (RGB bytes), drawn from ``seed`` in the world's order.

    Cached (the last two worlds, about 32 MB each for the paper's): the textures are most of the
    time an env takes to build (1.5 of 1.8 s), and envs of one world are often built many times
    in a process (vectorised training, tests). The bytes are immutable, so envs cannot share a change.
    """
    rng = np.random.default_rng(seed)
    floor = noise_texture(rng, FLOOR_TEXTURE_SIZE, levels=6, octaves=6, tileable=True).tobytes()
    return floor, tuple(cube_texture(rng, texture_size).tobytes() for _ in range(cubes))


def _add_world(spec: mujoco.MjSpec, scenario: Scenario) -> None:
    world = scenario.world
    layout = world.column_layout()
    floor_bytes, cube_bytes = world_textures(world.seed, world.texture_size, sum(h for _, _, h in layout))

    sky = spec.add_texture(name="sky", type=mujoco.mjtTexture.mjTEXTURE_SKYBOX,
                           builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT, width=256, height=256,
                           rgb1=[0.55, 0.7, 0.9], rgb2=[0.95, 0.97, 1.0])
    del sky

    _add_buffer_texture(spec, "floor_tex", mujoco.mjtTexture.mjTEXTURE_2D, floor_bytes,
                        FLOOR_TEXTURE_SIZE, FLOOR_TEXTURE_SIZE)
    repeat = 1.0 / world.floor_texture_tile  # texture repeats per metre
    floor_mat = spec.add_material(name="floor_mat", texuniform=True, texrepeat=[repeat, repeat])
    floor_mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "floor_tex"
    spec.worldbody.add_geom(name=FLOOR, type=mujoco.mjtGeom.mjGEOM_PLANE,
                            size=[world.floor_half_size, world.floor_half_size, 0.1],
                            material="floor_mat", group=WORLD_GROUP)

    half = world.cube_size / 2.0
    textures = iter(cube_bytes)
    for c, (x, y, height) in enumerate(layout):
        for k in range(height):
            name = f"{CUBE_PREFIX}{c}_{k}"
            _add_buffer_texture(spec, f"{name}_tex", mujoco.mjtTexture.mjTEXTURE_CUBE, next(textures),
                                world.texture_size, 6 * world.texture_size)
            mat = spec.add_material(name=f"{name}_mat")
            mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = f"{name}_tex"
            spec.worldbody.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_BOX, size=[half, half, half],
                                    pos=[x, y, half + k * world.cube_size], material=f"{name}_mat",
                                    group=WORLD_GROUP)

    spec.worldbody.add_light(name="sun", type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
                             pos=[0.0, 0.0, 20.0], dir=[-0.3, 0.2, -1.0], castshadow=False,
                             diffuse=[0.6, 0.6, 0.6], specular=[0.0, 0.0, 0.0])


def _add_buffer_texture(spec: mujoco.MjSpec, name: str, kind: mujoco.mjtTexture, rgb: bytes, width: int,
                        height: int) -> None:
    tex = spec.add_texture(name=name, type=kind, width=width, height=height, nchannel=3)
    tex.data = rgb


@dataclass(frozen=True)
class BoxGeometry:
    """One box of the world: centre (3,), half extents (3,), rotation (3, 3) body-to-world."""

    name: str
    center: np.ndarray
    half_extents: np.ndarray
    rotation: np.ndarray


@dataclass(frozen=True)
class WorldGeometry:
    """Ground-truth geometry of the world, read from a compiled model.

    Attributes:
        boxes: every cube, exactly as simulated.
        floor_height: z of the floor plane (m).
        floor_half_size: half extent of the finite floor in x and y (m).
    """

    boxes: tuple[BoxGeometry, ...]
    floor_height: float
    floor_half_size: float

    def distance_to_surface(self, points: np.ndarray) -> np.ndarray:
        """Unsigned distance (N,) from each point (N, 3) to the nearest true surface (box faces or floor)."""
        points = np.atleast_2d(np.asarray(points, dtype=float))
        best = np.abs(points[:, 2] - self.floor_height)
        for box in self.boxes:
            local = (points - box.center) @ box.rotation
            q = np.abs(local) - box.half_extents
            outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
            inside = np.minimum(q.max(axis=1), 0.0)
            best = np.minimum(best, np.abs(outside + inside))
        return best


def world_geometry(model: mujoco.MjModel) -> WorldGeometry:
    """The world's boxes and floor, looked up by name in ``model``."""
    boxes = []
    floor = model.geom(FLOOR)
    for i in range(model.ngeom):
        geom = model.geom(i)
        if geom.name.startswith(CUBE_PREFIX) and int(geom.type[0]) == mujoco.mjtGeom.mjGEOM_BOX:
            # World geoms are static: their world pose is the body-frame pose of the world body.
            rot = np.zeros(9)
            mujoco.mju_quat2Mat(rot, geom.quat)
            boxes.append(BoxGeometry(geom.name, geom.pos.copy(), geom.size.copy(), rot.reshape(3, 3)))
    return WorldGeometry(tuple(boxes), float(floor.pos[2]), float(floor.size[0]))
