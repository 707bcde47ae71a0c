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
from flexrig_env.controllers.mpc import MPCConfig, MPCProblem, avoidance_residual, stage_residuals
from flexrig_env.controllers.mpc_policy import MPCBase, Plan
from flexrig_env.formation import IN_FORMATION_DISTANCE
from flexrig_env.params import QuadrotorParams
from flexrig_env.rotations import yaw_quat

__all__ = ["CentralizedMPC", "CentralizedMPCProblem"]


class CentralizedMPCProblem(MPCProblem):
    """The leader and its followers in one NLP: the leader tracks the path, each follower the
    leader's own decision variables plus its offset, and the vision constraint ``vec(q_L* ⊗ q_F)``
    couples the attitudes at every stage (the paper's Eq. 13 exactly, still as a soft penalty).
    With more than one follower, every two followers also keep ``config.avoid_distance`` apart
    (the leader-follower NMPC's soft constraint, here between decision variables).

    Stage variables ``[x_leader, x_follower(s), f_leader, f_follower(s)]``; parameters ``[x0_L,
    x0_F.., path positions, path velocities, path yaw quaternions, offsets (N, 3) per follower,
    f_prev_L, f_prev_F.., w_att]``.
    """

    def __init__(self, params: QuadrotorParams, config: MPCConfig | None = None, followers: int = 1) -> None:
        self.params = params
        self.config = config = config or MPCConfig()
        if config.disturbance_observer or config.floor_weight > 0 or config.motor_time_constant > 0:
            raise ValueError("the centralized MPC has no disturbance observer, no floor term and no motor lag: use "
                             "MPCPolicy with MPCConfig.for_disturbances() (or a config without them)")
        self.followers = k = int(followers)
        n = self.n = config.horizon
        step = rk4_step(params, config.dt)
        mixer = params.mixer
        lo, hi = params.input_bounds
        span = hi - lo
        tag = [""] if k == 1 else [str(j) for j in range(1, k + 1)]  # the pair's symbols keep their names
        XL, XF = ca.SX.sym("XL", NX, n + 1), [ca.SX.sym(f"XF{j}", NX, n + 1) for j in tag]
        FL, FF = ca.SX.sym("FL", NU, n), [ca.SX.sym(f"FF{j}", NU, n) for j in tag]
        x0L, x0F = ca.SX.sym("x0L", NX), [ca.SX.sym(f"x0F{j}", NX) for j in tag]
        ref_p, ref_v, ref_q = ca.SX.sym("ref_p", 3, n), ca.SX.sym("ref_v", 3, n), ca.SX.sym("ref_q", 4, n)
        offset = [ca.SX.sym(f"offset{j}", 3, n) for j in tag]
        fpL, fpF = ca.SX.sym("fpL", NU), [ca.SX.sym(f"fpF{j}", NU) for j in tag]
        w_att = ca.SX.sym("w_att")
        yaw_only, full = np.array([0.0, 0.0, 1.0]), np.ones(3)
        P = ca.SX.sym("P", (k + 1) * NU, n + 1)  # previous thrusts: leader's, then each follower's
        residuals, dynamics = [], []
        for i in range(n):
            dynamics.append(ca.vertcat(step(XL[:, i], ca.mtimes(mixer, FL[:, i])) - XL[:, i + 1],
                                       *[step(X[:, i], ca.mtimes(mixer, F[:, i])) - X[:, i + 1]
                                         for X, F in zip(XF, FF)]))
            xl = XL[:, i + 1]
            residuals += stage_residuals(config, mixer, span, xl, FL[:, i], P[:NU, i], ref_p[:, i], ref_v[:, i],
                                         ref_q[:, i], config.attitude_weight, yaw_only)
            for j in range(k):
                residuals += stage_residuals(config, mixer, span, XF[j][:, i + 1], FF[j][:, i],
                                             P[(j + 1) * NU:(j + 2) * NU, i], xl[0:3] + offset[j][:, i], xl[VEL],
                                             xl[QUAT], w_att, full)
            residuals += [avoidance_residual(config, XF[a][0:3, i + 1], XF[b][0:3, i + 1], config.avoid_distance)
                          for a in range(k) for b in range(a + 1, k)]
        p = ca.vertcat(x0L, *x0F, ca.vec(ref_p), ca.vec(ref_v), ca.vec(ref_q), *[ca.vec(o) for o in offset], fpL,
                       *fpF, w_att)
        self._build(params, config, ca.vertcat(*residuals), ca.vertcat(XL, *XF), P, ca.vertcat(FL, *FF), p,
                    dynamics, ca.vertcat(x0L, *x0F, fpL, *fpF))

    def pack(self, x0_leader, x0_follower, ref_p, ref_v, ref_q, offsets, f_prev_leader, f_prev_follower,
             w_att) -> np.ndarray:
        """The parameters; for more than one follower ``x0_follower``, ``offsets`` and
        ``f_prev_follower`` are sequences of one per follower."""
        if self.followers == 1:
            x0_follower, offsets, f_prev_follower = [x0_follower], [offsets], [f_prev_follower]
        return np.concatenate([x0_leader, *x0_follower, np.ravel(ref_p), np.ravel(ref_v), np.ravel(ref_q),
                               *[np.ravel(o) for o in offsets], f_prev_leader, *f_prev_follower, [w_att]])

    def initial_guess(self, x0_leader: np.ndarray, x0_follower: np.ndarray) -> np.ndarray:
        rest = [x0_follower] if self.followers == 1 else list(x0_follower)
        return super().initial_guess(np.concatenate([x0_leader, *rest]))

    def split_both(self, w: np.ndarray):
        """((leader states, follower states), (leader thrusts, follower thrusts)); for more than one
        follower each of the two is (leader's, [each follower's])."""
        states, thrusts = self.split(w)
        if self.followers == 1:
            return (states[:, :NX], states[:, NX:]), (thrusts[:, :NU], thrusts[:, NU:])
        return ((states[:, :NX], [states[:, (j + 1) * NX:(j + 2) * NX] for j in range(self.followers)]),
                (thrusts[:, :NU], [thrusts[:, (j + 1) * NU:(j + 2) * NU] for j in range(self.followers)]))

    def solve_both(self, params: np.ndarray, guess: np.ndarray):
        """Solve; returns (success, status, iterations, seconds, w). A numerical failure is a value
        (``success`` False, ``w`` the guess when nothing was solved); a programming error raises."""
        out = self._solve(params, guess)
        return out.success, out.status, out.iterations, out.seconds, out.w


def _state(info: dict[str, Any]) -> np.ndarray:
    return np.concatenate([info["position"], info["velocity"], info["quaternion"], info["angular_velocity"]])


class CentralizedMPC(MPCBase):
    """Every drone planned in one problem (:class:`CentralizedMPCProblem`).

    ``CentralizedMPC(env).policies()`` returns a policy per agent; for two drones whichever acts
    first at a new MPC period solves for both, from its own state and its partner's
    (``info["partner"]``). For a rig of more, the leader's act solves for all, from its info's
    ``"followers"`` (every follower's state); a follower acting before the leader in a step flies the
    plan of the last solve.
    ``env`` as for :class:`~flexrig_env.controllers.MPCPolicy`: the env, a view or its description.
    A failed solve flies the rest of both previous plans, else hovers (``last_info["fallback"]``).
    ``baseline``: the leader's commanded baseline in an env made with ``baseline_control=True``, as
    for :class:`~flexrig_env.controllers.MPCPolicy`.
    """

    def __init__(self, env: Any, config: MPCConfig | None = None, baseline: Any = None) -> None:
        super().__init__(env, config, None, baseline)
        self.agents = self.description.agents
        self.problem = CentralizedMPCProblem(self.params, self.config, len(self.agents) - 1)
        self.reset()

    def policies(self) -> dict[str, _CentralHandle]:
        return {a: _CentralHandle(self, a) for a in self.agents}

    def reset(self, seed: int | None = None) -> None:
        self.plans: dict[str, Plan] = {}
        self._guess: np.ndarray | None = None
        self._next_solve = -math.inf
        self._f_prev = {a: self._hover.copy() for a in self.agents}
        self._vision = False
        self.solves = 0
        self.baseline.reset()
        self.last_info: dict[str, Any] = {"status": "not started", "success": False, "solve_time": 0.0,
                                          "iterations": 0, "fallback": None, "vision_active": False, "solve": 0}

    def thrusts(self, agent: str, info: dict[str, Any]) -> np.ndarray:
        t = float(info["time"])
        if t + 1e-9 >= self._next_solve and (len(self.agents) == 2 or agent == self.agents[0]):
            self._replan(t, agent, info)
        plan = self.plans.get(agent)
        thrusts = plan.input_at(t) if plan is not None else None
        return self._hover if thrusts is None else thrusts

    def _replan(self, t: float, agent: str, info: dict[str, Any]) -> None:
        if len(self.agents) == 2:
            own, partner = _state(info), _state(info["partner"])
            xl, xf = (own, partner) if agent == "leader" else (partner, own)
        else:  # the leader's info: every follower's state
            xl, xf = _state(info), [_state(info["followers"][a]) for a in self.agents[1:]]
        times = t + self.config.dt * np.arange(1, self.config.horizon + 1)
        pos, vel, _, heading = self.path(times)
        quat = np.tile(yaw_quat(heading), (len(times), 1))
        if len(self.agents) == 2:
            offsets = np.array([self.formation.offset(s) for s in times])
            if not self._vision:  # in formation: the vision constraints switch on (flexrig_env.formation)
                self._vision = np.linalg.norm(xf[0:3] - (xl[0:3] + self.formation.offset(t))) < IN_FORMATION_DISTANCE
            f_prev = self._f_prev["follower"]
        else:  # every follower in formation, for the vision constraints
            offsets = [np.array([self.formation.offset(s, j) for s in times]) for j in range(len(xf))]
            if not self._vision:
                self._vision = all(np.linalg.norm(x[0:3] - (xl[0:3] + self.formation.offset(t, j))) <
                                   IN_FORMATION_DISTANCE for j, x in enumerate(xf))
            f_prev = [self._f_prev[a] for a in self.agents[1:]]
        w_att = self.config.attitude_weight if self._vision else self.config.join_attitude_weight
        params = self.problem.pack(xl, xf, pos, vel, quat, offsets, self._f_prev["leader"], f_prev, w_att)
        guess = self.problem.initial_guess(xl, xf) if self._guess is None else self._guess
        ok, status, iterations, seconds, w = self.problem.solve_both(params, guess)
        self._next_solve = t + self.config.dt - 1e-9
        self.solves += 1
        self._guess = self.problem.shift(w) if np.isfinite(w).all() else None
        fallback = None
        if ok:
            (sl, sf), (fl, ff) = self.problem.split_both(w)
            if len(self.agents) == 2:
                sf, ff = [sf], [ff]
            self.plans = {"leader": Plan(t, self.config.dt, sl, fl),
                          **{a: Plan(t, self.config.dt, s, f) for a, s, f in zip(self.agents[1:], sf, ff)}}
            self._f_prev = {"leader": fl[0].copy(), **{a: f[0].copy() for a, f in zip(self.agents[1:], ff)}}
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
