"""A visual-inertial odometry's pose estimate: the true pose with a drift that random-walks and a constant bias.

Each drone's estimate of its camera pose (:class:`VioOdometry`) is the truth moved by a position
error and turned by an attitude error (a rotation vector in the world frame):

    c_est = c + e_p,   R_est = Exp(b + e_w) R

``e_p`` and ``e_w`` are Wiener processes (``position_random_walk`` in m / sqrt(s) and
``attitude_random_walk`` in deg / sqrt(s) per axis, sampled exactly at each camera tick:
increments N(0, sigma^2 dt)), starting at zero; ``b`` is a constant bias of ``attitude_bias``
degrees about an axis drawn uniformly from the seed. The drift of a VIO grows like sqrt(t) in this
model (Forster et al. and the VIO benchmarks report drift per distance flown; at the rig's 0.15 m/s
the two are alike over a 40 s flight).
"""

from __future__ import annotations

import math

import numpy as np

from flexrig_env.perception.bundle import rotation_matrix
from flexrig_env.perception.camera import CameraPose
from flexrig_env.sensors.table import Sensors


class VioOdometry:
    """The drifting pose estimates of ``agents`` under ``sensors`` (``odometry = "vio"``)."""

    def __init__(self, sensors: Sensors, agents: tuple[str, ...]) -> None:
        self.agents = agents
        self.sigma_p = sensors.position_random_walk
        self.sigma_w = math.radians(sensors.attitude_random_walk)
        self.bias_angle = math.radians(sensors.attitude_bias)
        self.reset(np.random.default_rng(0))

    def reset(self, rng: np.random.Generator) -> None:
        """Zero drift; a new bias per drone, drawn from ``rng`` (which the drift then draws from)."""
        self._rng = rng
        self.position_error = {a: np.zeros(3) for a in self.agents}
        self.attitude_error = {a: np.zeros(3) for a in self.agents}
        self.bias = {}
        for a in self.agents:
            axis = rng.normal(size=3)
            self.bias[a] = self.bias_angle * axis / np.linalg.norm(axis)
        self.time = 0.0

    def step(self, dt: float) -> None:
        """Advance the drift by ``dt`` (s)."""
        s = math.sqrt(dt)
        for a in self.agents:
            self.position_error[a] = self.position_error[a] + self._rng.normal(0.0, self.sigma_p * s, 3)
            self.attitude_error[a] = self.attitude_error[a] + self._rng.normal(0.0, self.sigma_w * s, 3)
        self.time += dt

    def estimate(self, agent: str, truth: CameraPose) -> CameraPose:
        """``agent``'s estimate of its camera pose ``truth``."""
        turn = rotation_matrix(self.bias[agent] + self.attitude_error[agent])
        return CameraPose(turn @ truth.rotation, truth.position + self.position_error[agent])

    def drift(self) -> dict[str, dict[str, float]]:
        """Each drone's accumulated error now: position (m) and attitude (deg, drift and bias together)."""
        return {a: {"position": float(np.linalg.norm(self.position_error[a])),
                    "attitude": float(np.degrees(np.linalg.norm(self.bias[a] + self.attitude_error[a])))}
                for a in self.agents}
