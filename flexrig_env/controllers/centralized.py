"""Both drones in one NMPC problem: the centralized variant of the formation controller, and its policies.

The follower's targets are the leader's own decision variables plus the offset, and the vision
constraint ``vec(q_L* ⊗ q_F)`` couples the two attitudes at every stage: the paper's Eq. 13 as
written (still a soft penalty). ``docs/decisions.md`` ("Centralized variant") compares it with the
default leader-follower scheme. One problem plans both drones, so the scenario's plan link (its
delay and loss) does not apply; it has no disturbance observer (``MPCConfig.for_disturbances()``
is refused).
"""

from __future__ import annotations

import math
from typing import Any

import casadi as ca
import numpy as np

from flexrig_env.controllers.dynamics import NU, NX, QUAT, VEL, rk4_step
from flexrig_env.controllers.mpc import MPCConfig, MPCProblem, stage_residuals
from flexrig_env.controllers.mpc_policy import MPCBase, Plan
from flexrig_env.formation import IN_FORMATION_DISTANCE
from flexrig_env.params import QuadrotorParams
from flexrig_env.rotations import yaw_quat

__all__ = ["CentralizedMPC", "CentralizedMPCProblem"]


class CentralizedMPCProblem(MPCProblem):
    """Both drones in one NLP: the leader tracks the path, the follower the leader's own decision
    variables plus the offset, and the vision constraint ``vec(q_L* ⊗ q_F)`` couples their attitudes
    at every stage (the paper's Eq. 13 exactly, still as a soft penalty).

    Stage variables ``[x_leader, x_follower, f_leader, f_follower]``; parameters ``[x0_L, x0_F, path
    positions, path velocities, path yaw quaternions, offsets (N, 3), f_prev_L, f_prev_F, w_att]``.
    """

    def __init__(self, params: QuadrotorParams, config: MPCConfig | None = None) -> None:
        self.params = params
        self.config = config = config or MPCConfig()
        if config.disturbance_observer or config.floor_weight > 0 or config.motor_time_constant > 0:
            raise ValueError("the centralized MPC has no disturbance observer, no floor term and no motor lag: use "
                             "MPCPolicy with MPCConfig.for_disturbances() (or a config without them)")
        n = self.n = config.horizon
        step = rk4_step(params, config.dt)
        mixer = params.mixer
        lo, hi = params.input_bounds
        span = hi - lo
        XL, XF = ca.SX.sym("XL", NX, n + 1), ca.SX.sym("XF", NX, n + 1)
        FL, FF = ca.SX.sym("FL", NU, n), ca.SX.sym("FF", NU, n)
        x0L, x0F = ca.SX.sym("x0L", NX), ca.SX.sym("x0F", NX)
        ref_p, ref_v, ref_q = ca.SX.sym("ref_p", 3, n), ca.SX.sym("ref_v", 3, n), ca.SX.sym("ref_q", 4, n)
        offset = ca.SX.sym("offset", 3, n)
        fpL, fpF = ca.SX.sym("fpL", NU), ca.SX.sym("fpF", NU)
        w_att = ca.SX.sym("w_att")
        yaw_only, full = np.array([0.0, 0.0, 1.0]), np.ones(3)
        P = ca.SX.sym("P", 2 * NU, n + 1)  # previous thrusts: leader's, then follower's
        residuals, dynamics = [], []
        for i in range(n):
            dynamics.append(ca.vertcat(step(XL[:, i], ca.mtimes(mixer, FL[:, i])) - XL[:, i + 1],
                                       step(XF[:, i], ca.mtimes(mixer, FF[:, i])) - XF[:, i + 1]))
            xl = XL[:, i + 1]
            residuals += stage_residuals(config, mixer, span, xl, FL[:, i], P[:NU, i], ref_p[:, i], ref_v[:, i],
                                         ref_q[:, i], config.attitude_weight, yaw_only)
            residuals += stage_residuals(config, mixer, span, XF[:, i + 1], FF[:, i], P[NU:, i],
                                         xl[0:3] + offset[:, i], xl[VEL], xl[QUAT], w_att, full)
        p = ca.vertcat(x0L, x0F, ca.vec(ref_p), ca.vec(ref_v), ca.vec(ref_q), ca.vec(offset), fpL, fpF, w_att)
        self._build(params, config, ca.vertcat(*residuals), ca.vertcat(XL, XF), P, ca.vertcat(FL, FF), p,
                    dynamics, ca.vertcat(x0L, x0F, fpL, fpF))

    def pack(self, x0_leader, x0_follower, ref_p, ref_v, ref_q, offsets, f_prev_leader, f_prev_follower,
             w_att) -> np.ndarray:
        return np.concatenate([x0_leader, x0_follower, np.ravel(ref_p), np.ravel(ref_v), np.ravel(ref_q),
                               np.ravel(offsets), f_prev_leader, f_prev_follower, [w_att]])

    def initial_guess(self, x0_leader: np.ndarray, x0_follower: np.ndarray) -> np.ndarray:
        return super().initial_guess(np.concatenate([x0_leader, x0_follower]))

    def split_both(self, w: np.ndarray):
        """((leader states, follower states), (leader thrusts, follower thrusts))."""
        states, thrusts = self.split(w)
        return (states[:, :NX], states[:, NX:]), (thrusts[:, :NU], thrusts[:, NU:])

    def solve_both(self, params: np.ndarray, guess: np.ndarray):
        """Solve; returns (success, status, iterations, seconds, w). A numerical failure is a value
        (``success`` False, ``w`` the guess when nothing was solved); a programming error raises."""
        out = self._solve(params, guess)
        return out.success, out.status, out.iterations, out.seconds, out.w


def _state(info: dict[str, Any]) -> np.ndarray:
    return np.concatenate([info["position"], info["velocity"], info["quaternion"], info["angular_velocity"]])


class CentralizedMPC(MPCBase):
    """Both drones planned in one problem (:class:`CentralizedMPCProblem`).

    ``CentralizedMPC(env).policies()`` returns a policy per agent; whichever acts first at a new
    MPC period solves for both, from its own state and its partner's (``info["partner"]``).
    ``env`` as for :class:`~flexrig_env.controllers.MPCPolicy`: the env, a view or its description.
    A failed solve flies the rest of both previous plans, else hovers (``last_info["fallback"]``).
    ``baseline``: the leader's commanded baseline in an env made with ``baseline_control=True``, as
    for :class:`~flexrig_env.controllers.MPCPolicy`.
    """

    def __init__(self, env: Any, config: MPCConfig | None = None, baseline: Any = None) -> None:
        super().__init__(env, config, None, baseline)
        self.problem = CentralizedMPCProblem(self.params, self.config)
        self.reset()

    def policies(self) -> dict[str, _CentralHandle]:
        return {a: _CentralHandle(self, a) for a in ("leader", "follower")}

    def reset(self, seed: int | None = None) -> None:
        self.plans: dict[str, Plan] = {}
        self._guess: np.ndarray | None = None
        self._next_solve = -math.inf
        self._f_prev = {a: self._hover.copy() for a in ("leader", "follower")}
        self._vision = False
        self.solves = 0
        self.baseline.reset()
        self.last_info: dict[str, Any] = {"status": "not started", "success": False, "solve_time": 0.0,
                                          "iterations": 0, "fallback": None, "vision_active": False, "solve": 0}

    def thrusts(self, agent: str, info: dict[str, Any]) -> np.ndarray:
        t = float(info["time"])
        if t + 1e-9 >= self._next_solve:
            self._replan(t, agent, info)
        plan = self.plans.get(agent)
        thrusts = plan.input_at(t) if plan is not None else None
        return self._hover if thrusts is None else thrusts

    def _replan(self, t: float, agent: str, info: dict[str, Any]) -> None:
        own, partner = _state(info), _state(info["partner"])
        xl, xf = (own, partner) if agent == "leader" else (partner, own)
        times = t + self.config.dt * np.arange(1, self.config.horizon + 1)
        pos, vel, _, heading = self.path(times)
        quat = np.tile(yaw_quat(heading), (len(times), 1))
        offsets = np.array([self.formation.offset(s) for s in times])
        if not self._vision:  # in formation: the vision constraints switch on (flexrig_env.formation)
            self._vision = np.linalg.norm(xf[0:3] - (xl[0:3] + self.formation.offset(t))) < IN_FORMATION_DISTANCE
        w_att = self.config.attitude_weight if self._vision else self.config.join_attitude_weight
        params = self.problem.pack(xl, xf, pos, vel, quat, offsets, self._f_prev["leader"], self._f_prev["follower"],
                                   w_att)
        guess = self.problem.initial_guess(xl, xf) if self._guess is None else self._guess
        ok, status, iterations, seconds, w = self.problem.solve_both(params, guess)
        self._next_solve = t + self.config.dt - 1e-9
        self.solves += 1
        self._guess = self.problem.shift(w) if np.isfinite(w).all() else None
        fallback = None
        if ok:
            (sl, sf), (fl, ff) = self.problem.split_both(w)
            self.plans = {"leader": Plan(t, self.config.dt, sl, fl), "follower": Plan(t, self.config.dt, sf, ff)}
            self._f_prev = {"leader": fl[0].copy(), "follower": ff[0].copy()}
        elif all(p.input_at(t) is not None for p in self.plans.values()) and self.plans:
            fallback = "previous_plan"
        else:
            fallback, self.plans = "hover", {}
        self.last_info = {"status": status, "success": ok, "solve_time": seconds, "iterations": iterations,
                          "fallback": fallback, "vision_active": self._vision, "solve": self.solves}


class _CentralHandle:
    """One agent's view of a :class:`CentralizedMPC` (the common policy interface)."""

    def __init__(self, owner: CentralizedMPC, agent: str) -> None:
        self.owner, self.agent = owner, agent

    @property
    def last_info(self) -> dict[str, Any]:
        return self.owner.last_info

    def reset(self, seed: int | None = None) -> None:
        if self.agent == "leader":  # one reset for the pair
            self.owner.reset(seed)

    def act(self, observation: Any, info: dict[str, Any]) -> np.ndarray:
        o = self.owner
        thrusts = o.thrusts(self.agent, info)
        action = o._action(thrusts, o.plans.get(self.agent), float(info["time"]))
        return o.baseline.append(action, observation, info) if self.agent == o.description.agents[0] else action
