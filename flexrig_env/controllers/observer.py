"""Offset-free MPC's disturbance observer: what the model misses, estimated from its own prediction errors.

The NMPC's model (:mod:`.dynamics`) knows no wind, no damaged propeller, no motor lag. With
``MPCConfig.disturbance_observer`` it adds a constant disturbance ``d = (a, alpha)`` over its
horizon, an acceleration ``a`` (m/s², world) on ``v'`` and an angular acceleration ``alpha``
(rad/s², body) on ``w'``, and :class:`DisturbanceObserver` estimates ``d`` as an integrating
disturbance (Pannocchia and Rawlings, AIChE J. 49(2), 2003; Maeder, Borrelli and Morari,
Automatica 45(10), 2009): at every control step the model predicts the state now from the state
and thrusts one step earlier, and the estimate moves toward removing the error in velocity and
body rates,

    d_k = d_{k-1} + (dt / tau) (x_k - f(x_{k-1}, u_{k-1}, d_{k-1}))_{v, w} / dt

a first-order filter of time constant ``tau`` on the acceleration error. In steady flight the
error vanishes only when ``d`` matches the truth, so the MPC holds the reference without an offset.

The estimate is frozen at zero while the drone stands on (or skims) the floor, where the contact
force is what the model misses; ``angular=False`` (the ``thrust_rates`` interface, whose body-rate
loop sets the torques itself) estimates the acceleration only. Both parts are clamped to what a
0.5 kg drone can meet (:data:`MAX_ACCELERATION`, :data:`MAX_ANGULAR_ACCELERATION`). With a
``motor_time_constant`` the prediction lets the rotors' thrust lag behind the command, as the MPC's
model does (:func:`~.dynamics.rk4_lagged_step`).
"""

from __future__ import annotations

import numpy as np

from flexrig_env.controllers.dynamics import ND, RATE, VEL, lag_substeps, rk4_lagged_step, rk4_step
from flexrig_env.params import QuadrotorParams

MAX_ACCELERATION = 5.0  # m/s²: about half g; beyond, the estimate is of something the MPC cannot fly through
MAX_ANGULAR_ACCELERATION = 30.0  # rad/s²
AIRBORNE = 0.05  # m above standing: below, the floor's contact force is in the error


class DisturbanceObserver:
    """The disturbance estimate of one drone flown at control period ``dt`` (s)."""

    def __init__(self, params: QuadrotorParams, dt: float, time_constant: float, angular: bool = True,
                 motor_time_constant: float = 0.0) -> None:
        if not (np.isfinite(dt) and dt > 0 and np.isfinite(time_constant) and time_constant > 0):
            raise ValueError(f"DisturbanceObserver: dt = {dt!r} and time_constant = {time_constant!r} must be "
                             "finite numbers > 0 (s)")
        self.params, self.dt = params, float(dt)
        self.gain = min(1.0, self.dt / float(time_constant))
        self.angular = angular
        self.lagged = motor_time_constant > 0
        self._step = (rk4_lagged_step(params, self.dt, motor_time_constant, lag_substeps(self.dt, motor_time_constant),
                                      disturbed=True) if self.lagged else rk4_step(params, self.dt, disturbed=True))
        self._mixer = params.mixer
        self._standing = params.body_half_extents[2]
        self.reset()

    def reset(self) -> None:
        self.estimate = np.zeros(ND)
        self._last: tuple[np.ndarray, np.ndarray, np.ndarray | None] | None = None

    def observe(self, state: np.ndarray) -> np.ndarray:
        """Update with the state now (13: position, velocity, quaternion, body rates) against the
        prediction from the last :meth:`applied` step; the estimate (6)."""
        state = np.asarray(state, dtype=float)
        if state[2] - self._standing < AIRBORNE:
            self.estimate[:] = 0.0
        elif self._last is not None:
            x, f, rotors = self._last
            lagged = (self._mixer @ rotors,) if self.lagged else ()
            predicted = np.asarray(self._step(x, self._mixer @ f, *lagged, self.estimate)).ravel()
            error = np.concatenate([state[VEL] - predicted[VEL], state[RATE] - predicted[RATE]]) / self.dt
            if not self.angular:
                error[3:] = 0.0
            d = self.estimate + self.gain * error
            d[:3] *= min(1.0, MAX_ACCELERATION / max(np.linalg.norm(d[:3]), 1e-12))
            d[3:] = np.clip(d[3:], -MAX_ANGULAR_ACCELERATION, MAX_ANGULAR_ACCELERATION)
            self.estimate = d
        self._last = None
        self._state = state
        return self.estimate.copy()

    def applied(self, thrusts: np.ndarray, rotors: np.ndarray | None = None) -> None:
        """The rotor thrusts (4, N) sent for the step that follows the last :meth:`observe`;
        ``rotors``: the rotors' thrust at that step's start (needed with a motor lag)."""
        if self.lagged and rotors is None:
            raise ValueError("DisturbanceObserver.applied: a lagged model needs the rotors' thrust at the step's start")
        lo, hi = 0.0, self.params.max_rotor_thrust
        self._last = (self._state, np.clip(np.asarray(thrusts, dtype=float), lo, hi),
                      None if rotors is None else np.asarray(rotors, dtype=float).copy())


__all__ = ["AIRBORNE", "MAX_ACCELERATION", "MAX_ANGULAR_ACCELERATION", "DisturbanceObserver"]
