"""Action types: from a normalised action in [-1, 1]^4 to the four rotor thrusts (the MuJoCo controls).

- ``"thrust_torque"``: (u1, u2, u3, u4) = total thrust and body torques, mapped affinely onto the
  bounds of the paper's Eq. 11 (:attr:`QuadrotorParams.input_bounds`); the MPC's native interface.
- ``"rotor_speeds"``: the speed of each rotor, ``Omega_i = (a_i + 1) / 2 * Omega_max``.
- ``"thrust_rates"``: total thrust (as u1 above) and body-rate commands ``a_{1..3} max_body_rate``,
  tracked by an inner proportional rate loop with gyroscopic feed-forward,
  ``tau = I k (w_ref - w) + w x I w``, run at the physics rate.

Thrusts that the rotors cannot produce are clipped to ``[0, b Omega_max^2]`` rotor by rotor after
the inverse mixer; inputs inside Eq. 11's box can therefore still saturate (documented in the env).
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from flexrig_env.params import QuadrotorParams

ActionType = Literal["thrust_torque", "rotor_speeds", "thrust_rates"]
ACTION_TYPES: tuple[str, ...] = ("thrust_torque", "rotor_speeds", "thrust_rates")


class Actuation:
    """Maps one drone's normalised action to rotor thrusts for one action type."""

    def __init__(self, params: QuadrotorParams, action_type: ActionType) -> None:
        if action_type not in ACTION_TYPES:
            raise ValueError(f"action_type {action_type!r} is not one of {list(ACTION_TYPES)}")
        self.params = params
        self.action_type = action_type
        self._lo, self._hi = params.input_bounds
        self._mixer_inv = np.linalg.inv(params.mixer)
        self._fmax = params.max_rotor_thrust
        self._inertia = np.array([params.ixx, params.iyy, params.izz])
        self.needs_rate_loop = action_type == "thrust_rates"
        # thrust_torque in one affine map, thrusts = action @ W.T + c (the hot path of env.step)
        half = 0.5 * (self._hi - self._lo)
        self._W = self._mixer_inv * half
        self._c = self._mixer_inv @ (self._lo + half)

    @property
    def thrust_map(self) -> tuple[np.ndarray, np.ndarray]:
        """``(W, c)`` with rotor thrusts ``W a + c`` (before clipping) for a ``thrust_torque`` action ``a``."""
        return self._W, self._c

    def inputs_from_action(self, action: np.ndarray) -> np.ndarray:
        """(u1, u2, u3, u4) from a ``thrust_torque`` action; also the inverse of :meth:`action_from_inputs`."""
        return self._lo + 0.5 * (action + 1.0) * (self._hi - self._lo)

    def action_from_inputs(self, u: np.ndarray) -> np.ndarray:
        """The ``thrust_torque`` action for inputs u (clipped to [-1, 1]): what controllers emit."""
        return np.clip(2.0 * (np.asarray(u, dtype=float) - self._lo) / (self._hi - self._lo) - 1.0, -1.0, 1.0)

    def thrusts_from_inputs(self, u: np.ndarray) -> np.ndarray:
        """Rotor thrusts for inputs u (..., 4), clipped rotor by rotor to what the rotors can do."""
        return np.clip(np.asarray(u) @ self._mixer_inv.T, 0.0, self._fmax)

    def rotor_thrusts(self, action: np.ndarray, body_rates: np.ndarray | None) -> np.ndarray:
        """Rotor thrusts (..., 4) in newtons for actions (..., 4) given the body rates (..., 3) (rad/s;
        only ``thrust_rates`` reads them). Works on one drone or on a stack of drones."""
        if self.action_type == "thrust_torque":
            thrusts = np.asarray(action) @ self._W.T
            thrusts += self._c
            np.maximum(thrusts, 0.0, out=thrusts)
            return np.minimum(thrusts, self._fmax, out=thrusts)
        if self.action_type == "rotor_speeds":
            omega = 0.5 * (action + 1.0) * self.params.max_rotor_speed
            return self.params.thrust_coefficient * omega * omega
        action = np.asarray(action)
        u = np.empty(action.shape)
        u[..., 0] = self._lo[0] + 0.5 * (action[..., 0] + 1.0) * (self._hi[0] - self._lo[0])
        rate_ref = action[..., 1:] * self.params.max_body_rate
        iw = self._inertia * body_rates
        u[..., 1:] = self._inertia * self.params.rate_gain * (rate_ref - body_rates) + np.cross(body_rates, iw)
        return self.thrusts_from_inputs(u)
