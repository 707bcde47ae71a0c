"""From a controller's command to the env's normalised action, for each action type (one place).

Controllers compute the inputs ``u = (u1, u2, u3, u4)`` (total thrust, body torques) or the four
rotor thrusts, and, for ``thrust_rates``, the body rates they want. :class:`ActionEncoder` turns
them into the ``[-1, 1]^4`` action of the env's action type, the inverse of the env's
:class:`~flexrig_env.envs.actuation.Actuation`: rotor speeds ``Omega = sqrt(f / b)`` for
``rotor_speeds``, and rates normalised by ``max_body_rate`` for ``thrust_rates``.
"""

from __future__ import annotations

import numpy as np

from flexrig_env.envs.actuation import ActionType, Actuation
from flexrig_env.params import QuadrotorParams


class ActionEncoder:
    """The normalised action (float32) for commands of one drone type and one action type."""

    def __init__(self, params: QuadrotorParams, action_type: ActionType) -> None:
        self.params = params
        self.action_type = action_type
        self.actuation = Actuation(params, action_type)  # raises for an unknown action type
        self.needs_rates = action_type == "thrust_rates"

    def rotor_speeds(self, thrusts: np.ndarray) -> np.ndarray:
        """The ``rotor_speeds`` action for rotor thrusts (N; negative ones count as 0)."""
        p = self.params
        omega = np.sqrt(np.clip(thrusts, 0.0, None) / p.thrust_coefficient)
        return 2.0 * omega / p.max_rotor_speed - 1.0

    def from_inputs(self, u: np.ndarray, rates: np.ndarray | None = None) -> np.ndarray:
        """The action for inputs ``u`` (rotor thrusts clipped to what the rotors can do for
        ``rotor_speeds``); ``rates`` (rad/s, body frame) are read for ``thrust_rates`` only."""
        if self.action_type == "rotor_speeds":
            return self.rotor_speeds(self.actuation.thrusts_from_inputs(u)).astype(np.float32)
        return self._with_rates(self.actuation.action_from_inputs(u), rates)

    def from_thrusts(self, thrusts: np.ndarray, rates: np.ndarray | None = None) -> np.ndarray:
        """The action for four rotor thrusts (N); ``rates`` as in :meth:`from_inputs`."""
        if self.action_type == "rotor_speeds":
            return self.rotor_speeds(thrusts).astype(np.float32)
        return self._with_rates(self.actuation.action_from_inputs(self.params.mixer @ thrusts), rates)

    def _with_rates(self, action: np.ndarray, rates: np.ndarray | None) -> np.ndarray:
        if self.needs_rates:
            rates = np.zeros(3) if rates is None else rates
            action = np.concatenate([action[:1], np.clip(rates / self.params.max_body_rate, -1.0, 1.0)])
        return action.astype(np.float32)
