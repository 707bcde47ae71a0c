"""The air's force on the drones inside the physics step: rotor drag against the air-relative velocity.

:class:`AirLoads` steps the episode's :class:`~flexrig_env.disturbances.wind.WindField` once per
control step and writes each drone's rotor drag (:func:`~flexrig_env.disturbances.wind.rotor_drag`)
into MuJoCo's ``xfrc_applied`` at its centre of mass, where it holds over the control step's
physics substeps (a zero-order hold: the drag's time constant, mass over 0.067 N s/m, is 7.6 s
against a 10 ms step). The rotor speeds are the thrusts the rotors produce now (``act`` with a
motor lag, else ``ctrl``) through ``f = b Omega^2``; a damaged propeller spins as commanded.

MuJoCo's own fluid model (``opt.wind`` with ``fluidshape="ellipsoid"``) was the alternative: it
models a body's form drag, not the rotors' induced drag, which dominates for a quadrotor at these
speeds (``docs/decisions.md``, "Disturbances").
"""

from __future__ import annotations

import numpy as np

from flexrig_env.disturbances.table import Disturbances
from flexrig_env.disturbances.wind import WindField, rotor_drag


class AirLoads:
    """The wind and its drag on drones ``bodies`` (MuJoCo body ids) of one simulation.

    ``velocity_index`` (n, 3): each drone's world linear velocity in ``qvel``; ``thrust_index``
    (n, 4): where each drone's rotor thrusts are read (``act`` addresses when ``lagged``, else
    ``ctrl``); ``thrust_coefficient``: b (N s^2); ``dt``: the control period (s), the field's step;
    ``altitude``: the height the turbulence's length scales are taken at (m).
    """

    def __init__(self, table: Disturbances, bodies: np.ndarray, velocity_index: np.ndarray,
                 thrust_index: np.ndarray, lagged: bool, thrust_coefficient: float, dt: float,
                 altitude: float) -> None:
        self.field = WindField(table.wind, table.turbulence, table.gusts, dt=dt, altitude=altitude)
        self.bodies, self.velocity_index, self.thrust_index = bodies, velocity_index, thrust_index
        self.lagged, self.b = lagged, thrust_coefficient
        self.air_velocity = self.field.mean.copy()  # what acted over the last control step (m/s, world)

    def reset(self, rng: np.random.Generator) -> None:
        """Start the episode's air. The turbulence draws from its own generator, seeded by one draw
        from ``rng`` only when there is turbulence (still air leaves ``rng``'s stream untouched)."""
        own = np.random.default_rng(int(rng.integers(2**63))) if self.field.turbulence > 0 else rng
        self.air_velocity = self.field.reset(own)

    def apply(self, data) -> None:
        """Write the drag of the air now into ``data.xfrc_applied`` (held over the control step),
        then advance the air one control step."""
        air = self.field.velocity()
        self.air_velocity = air
        thrusts = (data.act if self.lagged else data.ctrl)[self.thrust_index]
        speeds = np.sqrt(np.maximum(thrusts, 0.0) / self.b)  # Omega_i (n, 4)
        z = data.xmat[self.bodies][:, [2, 5, 8]]  # each body's z axis in the world (xmat is row-major)
        data.xfrc_applied[self.bodies, :3] = rotor_drag(speeds, z, data.qvel[self.velocity_index] - air)
        self.field.step()
