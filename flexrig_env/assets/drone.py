"""The quadrotor as an ``mujoco.MjSpec``, built from :class:`~flexrig_env.params.QuadrotorParams`.

Layout follows MuJoCo Menagerie's ``skydio_x2``: one body with a free joint and explicit inertia
(the geoms carry no mass, so the parameters alone set the dynamics); visual geoms in group 2 without
contacts; collision geoms in group 3; one ``motor`` actuator per rotor at a thrust site whose gear
``(0, 0, 1, 0, 0, s d/b)`` turns the rotor thrust ``b Omega^2`` (the control, in newtons) into the
yaw moment ``s d Omega^2`` as well; an IMU site with gyro, accelerometer and orientation sensors;
one forward camera; a ``hover`` keyframe. A damaged propeller and a motor lag (the scenario's
``[disturbances]``) are the motors' gain and filter dynamics.

Names inside one drone (prefixed ``leader/`` or ``follower/`` once attached to a scene):
body ``drone``, joint ``root``, sites ``imu`` and ``rotor0..3``, actuators ``motor0..3``,
camera ``camera``, sensors ``gyro``, ``accelerometer``, ``orientation``.
"""

from __future__ import annotations

import mujoco
import numpy as np

from flexrig_env.params import CameraParams, QuadrotorParams

VISUAL_GROUP = 2
COLLISION_GROUP = 3
ROTORS = 4


def camera_quaternion(camera: CameraParams) -> np.ndarray:
    """Quaternion (w, x, y, z) of the MuJoCo camera frame in the body frame.

    MuJoCo cameras look along their local -z with +y up; OpenCV's look along +z with +y down, so
    the MuJoCo frame's columns are the OpenCV ones times diag(1, -1, -1).
    """
    r_mj = camera.body_rotation @ np.diag([1.0, -1.0, -1.0])
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, r_mj.flatten())
    return quat


def rest_height(params: QuadrotorParams) -> float:
    """Height of the body centre when the drone stands on the floor (m)."""
    return params.body_half_extents[2]


def build_drone(params: QuadrotorParams, camera: CameraParams, rgba: tuple[float, float, float, float]
                = (0.8, 0.2, 0.2, 1.0), rotor_efficiency: tuple[float, ...] = (1.0,) * ROTORS,
                motor_time_constant: float = 0.0) -> mujoco.MjSpec:
    """A standalone drone spec (its own world with the drone at the origin, resting height).

    ``rotor_efficiency``: each rotor's thrust fraction, the motor's gain (a damaged propeller gives
    that fraction of the commanded thrust and of its yaw moment); ``motor_time_constant`` (s): a
    first-order lag of each rotor's thrust behind its command (MuJoCo's exact filter dynamics, an
    ``act`` state per rotor), 0 for none."""
    spec = mujoco.MjSpec()
    spec.modelname = "hummingbird"
    spec.compiler.autolimits = True
    spec.compiler.degree = False

    body = spec.worldbody.add_body(name="drone", pos=[0.0, 0.0, rest_height(params)])
    body.add_freejoint(name="root")
    body.explicitinertial = True
    body.mass = params.mass
    body.inertia = [params.ixx, params.iyy, params.izz]
    body.ipos = [0.0, 0.0, 0.0]

    hull = params.body_half_extents
    frame_rgba = [0.15, 0.15, 0.15, 1.0]
    visual = dict(contype=0, conaffinity=0, group=VISUAL_GROUP, density=0.0)
    collision = dict(group=COLLISION_GROUP, density=0.0, rgba=[0.5, 0.5, 0.5, 0.3])

    body.add_geom(name="hull", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(hull), **collision)
    body.add_geom(name="hull_visual", type=mujoco.mjtGeom.mjGEOM_BOX,
                  size=[hull[0] * 0.8, hull[1] * 0.8, hull[2] * 0.7], rgba=list(rgba), **visual)
    for i, (pos, spin) in enumerate(zip(params.rotor_positions, params.rotor_spin)):
        top = pos + np.array([0.0, 0.0, hull[2] * 0.5])
        body.add_geom(name=f"arm{i}", type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.008, 0.0, 0.0],
                      fromto=[0.0, 0.0, 0.0, *pos], rgba=frame_rgba, **visual)
        disc_rgba = [0.9, 0.9, 0.9, 0.6] if spin > 0 else [0.3, 0.3, 0.3, 0.6]
        body.add_geom(name=f"rotor{i}_visual", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                      size=[params.rotor_radius, 0.003, 0.0], pos=list(top), rgba=disc_rgba, **visual)
        body.add_geom(name=f"rotor{i}_collision", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                      size=[params.rotor_radius, 0.01, 0.0], pos=list(top), **collision)
        body.add_site(name=f"rotor{i}", pos=list(top), size=[0.01, 0.0, 0.0], group=VISUAL_GROUP)

    body.add_site(name="imu", pos=[0.0, 0.0, 0.0], size=[0.01, 0.0, 0.0], group=VISUAL_GROUP)
    body.add_geom(name="lens", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.012, 0.01, 0.0],
                  pos=list(camera.offset), quat=list(camera_quaternion(camera)),
                  rgba=[0.05, 0.05, 0.05, 1.0], **visual)
    body.add_camera(name="camera", pos=list(camera.offset), quat=list(camera_quaternion(camera)),
                    fovy=camera.fovy, resolution=[camera.width, camera.height])

    for i, spin in enumerate(params.rotor_spin):
        act = spec.add_actuator(name=f"motor{i}", target=f"rotor{i}",
                                trntype=mujoco.mjtTrn.mjTRN_SITE)
        act.set_to_motor()
        act.gear = [0.0, 0.0, 1.0, 0.0, 0.0, float(spin) * params.yaw_moment_ratio]
        act.ctrlrange = [0.0, params.max_rotor_thrust]
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.gainprm[0] = float(rotor_efficiency[i])
        if motor_time_constant > 0:
            act.dyntype = mujoco.mjtDyn.mjDYN_FILTEREXACT
            act.dynprm[0] = float(motor_time_constant)
            act.actearly = True  # the force of a step from the filtered thrust at its end: no extra step of delay

    for name, kind in (("gyro", mujoco.mjtSensor.mjSENS_GYRO),
                       ("accelerometer", mujoco.mjtSensor.mjSENS_ACCELEROMETER),
                       ("orientation", mujoco.mjtSensor.mjSENS_FRAMEQUAT)):
        sensor = spec.add_sensor(name=name, type=kind, objname="imu", objtype=mujoco.mjtObj.mjOBJ_SITE)
        del sensor

    spec.add_key(name="hover", qpos=[0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0],
                 ctrl=[params.hover_thrust / ROTORS] * ROTORS)
    return spec
