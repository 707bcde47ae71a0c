"""A geometric SE(3) tracking controller: the built-in reference policy for either drone.

Lee, Leok and McClamroch, "Geometric tracking control of a quadrotor UAV on SE(3)", CDC 2010:
the desired force ``F = m (a_ref + g e3 - kp e_p - kv e_v)`` sets the thrust along the body z axis
and the desired body z axis; the reference yaw completes the desired attitude ``R_d``; the torque is
``-kR e_R - kw e_w + w x I w`` with ``e_R = vee(R_d^T R - R^T R_d) / 2``.

It reads the drone's state and reference from ``infos[agent]`` (position, quaternion, velocity,
angular_velocity, reference) and the drone's parameters and action type from the env's public
description (``env.description``), so it flies either agent in any pairing of policies, with any of
the env's action types.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from flexrig_env.controllers.baseline_rules import BaselineEntry
from flexrig_env.controllers.commands import ActionEncoder
from flexrig_env.controllers.observer import AIRBORNE
from flexrig_env.envs.description import EnvDescription
from flexrig_env.params import GRAVITY
from flexrig_env.rotations import quat_to_mat


INTEGRATE_WITHIN = 0.3  # m: the position error below which the integral acts
DISTURBANCE_INTEGRAL_GAIN = 2.0  # 1/s^3: ki for disturbed flight (a third of kp kv / 2: well inside stability)


def _vee(m: np.ndarray) -> np.ndarray:
    return np.array([m[2, 1], m[0, 2], m[1, 0]])


class ReferenceController:
    """Tracks ``infos[agent]["reference"]`` (position, velocity, acceleration, yaw).

    Args:
        env: the env whose drone this controller flies: the parallel env, a Gymnasium view of it, or
            its ``env.description``.
        agent: ``"leader"`` or ``"follower"``.
        position_gain, velocity_gain: kp (1/s^2) and kv (1/s), per unit mass.
        attitude_frequency: natural frequency (rad/s) of the attitude loop, critically damped.
        max_position_error: position errors are clipped to this length (m) to bound the tilt
            while joining from far away.
        max_tilt_acceleration: horizontal acceleration command limit (m/s^2).
        integral_gain: ki (1/s^3): integral action on the position error while airborne, so that
            wind or a weak rotor leave no steady offset (0: none, the still-air figures'
            controller; :data:`DISTURBANCE_INTEGRAL_GAIN` for disturbed flight), within
            :data:`INTEGRATE_WITHIN` of the reference. The integral's
            acceleration is clamped to ``max_integral`` (m/s^2), and it rests on the floor.
    """

    def __init__(self, env: Any, agent: str, *, position_gain: float = 4.0, velocity_gain: float = 3.2,
                 attitude_frequency: float = 14.0, max_position_error: float = 1.5,
                 max_tilt_acceleration: float = 5.0, integral_gain: float = 0.0, max_integral: float = 3.0,
                 baseline: Any = None) -> None:
        description = EnvDescription.of(env)
        for name, value in (("integral_gain", integral_gain), ("max_integral", max_integral)):
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"ReferenceController {name} must be a finite number >= 0, got {value!r}")
        self.ki, self.max_integral, self.dt = float(integral_gain), float(max_integral), description.control_dt
        self._integral = np.zeros(3)
        self.agent = description.check_agent(agent)
        self.baseline = BaselineEntry(description, self.agent, baseline)  # the leader's fifth entry, if any
        self.params = description.quadrotor
        self.encoder = ActionEncoder(description.quadrotor, description.action_type)
        self.kp, self.kv = float(position_gain), float(velocity_gain)
        inertia = np.array([self.params.ixx, self.params.iyy, self.params.izz])
        self._inertia = inertia
        self.k_r = inertia * attitude_frequency**2
        self.k_w = inertia * 2.0 * attitude_frequency
        self.max_position_error = float(max_position_error)
        self.max_tilt_acceleration = float(max_tilt_acceleration)

    def reset(self, seed: int | None = None) -> None:
        """Forget the integral (and a baseline rule's state)."""
        self.baseline.reset()
        self._integral = np.zeros(3)

    def inputs(self, info: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        """(u1, u2, u3, u4) and the desired body rates for the state and reference in ``info``."""
        ref = info["reference"]
        p, v = np.asarray(info["position"]), np.asarray(info["velocity"])
        rot = quat_to_mat(np.asarray(info["quaternion"]))
        w = np.asarray(info["angular_velocity"])
        e_p = p - ref["position"]
        n = np.linalg.norm(e_p)
        if n > self.max_position_error:
            e_p *= self.max_position_error / n
        e_v = v - ref["velocity"]
        acc = ref["acceleration"] - self.kp * e_p - self.kv * e_v
        if self.ki > 0:
            if p[2] - self.params.body_half_extents[2] < AIRBORNE:
                self._integral[:] = 0.0  # on the floor the contact holds the drone, not the controller
            elif n < INTEGRATE_WITHIN:  # conditional integration: no wind-up while joining from afar
                self._integral += self.ki * e_p * self.dt
                size = np.linalg.norm(self._integral)
                if size > self.max_integral:  # anti-windup
                    self._integral *= self.max_integral / size
            acc -= self._integral
        horiz = np.linalg.norm(acc[:2])
        if horiz > self.max_tilt_acceleration:
            acc[:2] *= self.max_tilt_acceleration / horiz
        force = self.params.mass * (acc + np.array([0.0, 0.0, GRAVITY]))
        thrust = float(force @ rot[:, 2])

        b3 = force / max(np.linalg.norm(force), 1e-9)
        yaw = ref["yaw"]
        b1c = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        b2 = np.cross(b3, b1c)
        b2 /= max(np.linalg.norm(b2), 1e-9)
        rot_d = np.column_stack([np.cross(b2, b3), b2, b3])
        e_r = 0.5 * _vee(rot_d.T @ rot - rot.T @ rot_d)
        torque = -self.k_r * e_r - self.k_w * w + np.cross(w, self._inertia * w)
        rates = -(self.k_r / self.k_w) * e_r  # first-order attitude loop for the rate interface
        return np.array([thrust, *torque]), rates

    def act(self, observation: Any, info: dict[str, Any]) -> np.ndarray:
        """The normalised action for the env's action type."""
        u, rates = self.inputs(info)
        return self.baseline.append(self.encoder.from_inputs(u, rates), observation, info)
