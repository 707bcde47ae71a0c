"""The MPC as a policy for either drone: the leader tracks the path, the follower the leader.

Leader-follower coordination (the paper's Section III): the leader's MPC tracks the scenario's
path with the path's yaw; the follower's tracks the leader's *predicted* trajectory plus the
lateral offset ``Dy`` (which may follow a schedule), and the leader's predicted orientation. When
the leader is flown by an :class:`MPCPolicy` on the same env, its plan is shared through a
:class:`PlanBoard`; otherwise (an SB3 policy, the reference controller) the follower predicts the
leader from the leader's observed state and the known path, so any pairing works.

The MPC re-plans every ``config.dt`` (a stage) and applies the planned inputs in between; if a
solve fails it flies the rest of its previous plan, and hovers when none is left. It never raises
out of :meth:`MPCPolicy.act`; :attr:`MPCPolicy.last_info` says what happened.
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass
from typing import Any

import numpy as np

from flexrig_env.controllers.dynamics import NU, QUAT, VEL
from flexrig_env.controllers.mpc import CentralizedMPCProblem, MPCConfig, MPCProblem, MPCResult
from flexrig_env.controllers.reference import _parallel_env
from flexrig_env.rotations import yaw_quat
from flexrig_env.scenario import PathEvaluator

FORMATION_TOLERANCE = 0.1  # m: the vision constraints switch on once the follower is this close
MAX_REFERENCE_DISTANCE = 1.5  # m: a reference governor while joining from far away


def _governed(position: np.ndarray, targets: np.ndarray, radius: float) -> np.ndarray:
    """Targets pulled to within ``radius`` of ``position`` (keeps the join manoeuvre's NLP mild)."""
    delta = targets - position
    dist = np.linalg.norm(delta, axis=1, keepdims=True)
    return position + delta * np.minimum(1.0, radius / np.maximum(dist, 1e-12))


@dataclass
class Plan:
    """A solved trajectory: states at ``t0 + i dt`` (i = 0..N) and rotor thrusts per stage."""

    t0: float
    dt: float
    states: np.ndarray
    thrusts: np.ndarray

    def state_at(self, t: float) -> np.ndarray:
        """Linear interpolation; beyond the end, the last state moved at its velocity."""
        s = (t - self.t0) / self.dt
        n = len(self.states) - 1
        if s >= n:
            last = self.states[-1].copy()
            last[0:3] += last[VEL] * (t - (self.t0 + n * self.dt))
            return last
        s = max(s, 0.0)
        i = int(s)
        a = s - i
        x = (1 - a) * self.states[i] + a * self.states[i + 1]
        x[QUAT] /= np.linalg.norm(x[QUAT])
        return x

    def thrust_at(self, t: float) -> np.ndarray | None:
        i = int(math.floor((t - self.t0) / self.dt + 1e-9))
        return self.thrusts[i] if 0 <= i < len(self.thrusts) else None


class PlanBoard:
    """Where MPC policies flying drones of the same env publish their plans."""

    _boards: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()

    def __init__(self) -> None:
        self.plans: dict[str, Plan] = {}

    @classmethod
    def for_env(cls, env: Any) -> PlanBoard:
        board = cls._boards.get(env)
        if board is None:
            board = cls._boards[env] = cls()
        return board


def _bind(policy: Any, env: Any, config: MPCConfig | None) -> Any:
    """What every MPC policy reads from its env once: parameters, path, actuation, rates."""
    par = _parallel_env(env)
    policy.config = config or MPCConfig()
    policy.params = par.scenario.quadrotor
    policy.scenario = par.scenario
    policy.formation = par.formation  # the slots it plans for: the env's, changeable during the flight
    policy.actuation = par.actuation
    policy.control_dt = par.control_dt
    policy.path = PathEvaluator(par.scenario)
    policy._hover = np.full(NU, policy.params.hover_thrust / NU)
    return par


class MPCPolicy:
    """NMPC policy for ``agent`` of ``env`` (the parallel env or a Gymnasium view of it).

    Args:
        env: the env whose drone this policy flies (parameters and path are read from it once).
        agent: ``"leader"`` or ``"follower"``.
        config: the :class:`~flexrig_env.controllers.mpc.MPCConfig`.
        board: where plans are shared; default: one board per env.
    """

    def __init__(self, env: Any, agent: str, config: MPCConfig | None = None, board: PlanBoard | None = None) -> None:
        par = _bind(self, env, config)
        if agent not in par.possible_agents:
            raise ValueError(f"unknown agent {agent!r}; agents are {par.possible_agents}")
        self.agent = agent
        self.problem = MPCProblem(self.params, self.config)
        self.board = board or PlanBoard.for_env(par)
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        self._plan: Plan | None = None
        self._guess: np.ndarray | None = None
        self._next_solve = -math.inf
        self._f_prev = self._hover.copy()
        self._vision = False
        self.board.plans.pop(self.agent, None)
        self.solves = 0
        self.last_info: dict[str, Any] = {"status": "not started", "success": False, "solve_time": 0.0,
                                          "iterations": 0, "fallback": None, "vision_active": False, "solve": 0}

    # -- references ---------------------------------------------------------------------------
    def _stage_times(self, t: float) -> np.ndarray:
        return t + self.config.dt * np.arange(1, self.config.horizon + 1)

    def _references(self, t: float, info: dict[str, Any], times: np.ndarray | None = None) -> tuple[np.ndarray, ...]:
        """Position, velocity and orientation references at ``times`` (default: the stages from
        ``t``), the attitude weight and the attitude mask."""
        times = self._stage_times(t) if times is None else times
        pos_ref, vel_ref, _, heading = self.path(times)
        if self.agent == "leader":
            quat = np.tile(yaw_quat(heading), (len(times), 1))
            mask = np.array([0.0, 0.0, 1.0])
            return pos_ref, vel_ref, quat, self.config.attitude_weight, mask
        partner = info["partner"]
        plan = self.board.plans.get("leader")
        if plan is not None and plan.t0 <= t + 1e-9 and plan.t0 + plan.dt * len(plan.thrusts) >= t:
            lead = np.array([plan.state_at(s) for s in times])
            lp, lv, lq = lead[:, 0:3], lead[:, VEL], lead[:, QUAT]
        else:  # predict the leader: where it is now, moving as the path does from now on
            p0, v0, _, _ = self.path(t)
            lp = np.asarray(partner["position"]) + (pos_ref - p0)
            lv = np.asarray(partner["velocity"]) + (vel_ref - v0)
            lq = np.tile(np.asarray(partner["quaternion"]), (len(times), 1))
        offsets = np.array([self.formation.offset(s) for s in times])
        target = _governed(np.asarray(info["position"]), lp + offsets, MAX_REFERENCE_DISTANCE)
        if not self._vision:
            error = np.linalg.norm(np.asarray(info["position"]) - (np.asarray(partner["position"])
                                                                    + self.formation.offset(t)))
            self._vision = error < FORMATION_TOLERANCE
        if self._vision:
            return target, lv, lq, self.config.attitude_weight, np.ones(3)
        return target, lv, lq, self.config.join_attitude_weight, np.array([0.0, 0.0, 1.0])

    # -- acting -------------------------------------------------------------------------------
    def act(self, observation: Any, info: dict[str, Any]) -> np.ndarray:
        t = float(info["time"])
        if t + 1e-9 >= self._next_solve or self._plan is None:
            self._replan(t, info)
        thrusts = self._plan.thrust_at(t) if self._plan is not None else None
        if thrusts is None:
            thrusts = self._hover
            self.last_info["fallback"] = "hover"
        return self._action(thrusts, t)

    def _replan(self, t: float, info: dict[str, Any]) -> None:
        x0 = np.concatenate([info["position"], info["velocity"], info["quaternion"], info["angular_velocity"]])
        ref_p, ref_v, ref_q, w_att, mask = self._references(t, info)
        self.last_problem = (x0, ref_p, ref_v, ref_q, self._f_prev.copy(), w_att, mask)  # for replay
        params = self.problem.pack(*self.last_problem)
        guess = self.problem.initial_guess(x0) if self._guess is None else self._guess
        guess[: len(x0)] = x0
        result = self.problem.solve(params, guess)
        self._next_solve = t + self.config.dt - 1e-9
        self.solves += 1
        fallback = None
        if np.isfinite(result.states).all() and np.isfinite(result.thrusts).all():
            # Real-time iterations: even an unconverged iterate is the best start for the next solve.
            self._guess = self.problem.warm_start(result)
        else:
            self._guess = None
        if result.success:
            self._use(result, t)
        elif self._plan is not None and self._plan.thrust_at(t) is not None:
            fallback = "previous_plan"  # keep flying the rest of the last good plan
        else:
            fallback = "hover"
            self._plan = None
        self.last_info = {"status": result.status, "success": result.success, "solve_time": result.solve_time,
                          "iterations": result.iterations, "fallback": fallback, "vision_active": self._vision,
                          "cost": result.cost, "solve": self.solves}

    def _use(self, result: MPCResult, t: float) -> None:
        self._plan = Plan(t, self.config.dt, result.states, result.thrusts)
        self._f_prev = result.thrusts[0].copy()
        if self.agent == "leader":
            self.board.plans["leader"] = self._plan

    def _action(self, thrusts: np.ndarray, t: float) -> np.ndarray:
        return thrusts_to_action(self.actuation, self.params, thrusts, self._plan, t + self.control_dt)


def thrusts_to_action(actuation, params, thrusts: np.ndarray, plan: Plan | None, t_next: float) -> np.ndarray:
    """The env action for planned rotor thrusts, in the env's action type (body rates for
    ``thrust_rates`` are the plan's at ``t_next``)."""
    kind = actuation.action_type
    if kind == "rotor_speeds":
        omega = np.sqrt(np.clip(thrusts, 0.0, None) / params.thrust_coefficient)
        return (2.0 * omega / params.max_rotor_speed - 1.0).astype(np.float32)
    action = actuation.action_from_inputs(params.mixer @ thrusts)
    if kind == "thrust_rates":
        rates = plan.state_at(t_next)[10:13] if plan is not None else np.zeros(3)
        action = np.concatenate([action[:1], np.clip(rates / params.max_body_rate, -1.0, 1.0)])
    return action.astype(np.float32)


def _state(info: dict[str, Any]) -> np.ndarray:
    return np.concatenate([info["position"], info["velocity"], info["quaternion"], info["angular_velocity"]])


class CentralizedMPC:
    """Both drones planned in one problem (:class:`~flexrig_env.controllers.mpc.CentralizedMPCProblem`).

    ``CentralizedMPC(env).policies()`` returns a policy per agent; whichever acts first at a new
    MPC period solves for both, from its own state and its partner's (``info["partner"]``).
    """

    def __init__(self, env: Any, config: MPCConfig | None = None) -> None:
        _bind(self, env, config)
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
        self.last_info: dict[str, Any] = {"status": "not started", "success": False, "solve_time": 0.0,
                                          "iterations": 0, "fallback": None, "vision_active": False, "solve": 0}

    def thrusts(self, agent: str, info: dict[str, Any]) -> np.ndarray:
        t = float(info["time"])
        if t + 1e-9 >= self._next_solve:
            self._replan(t, agent, info)
        plan = self.plans.get(agent)
        thrusts = plan.thrust_at(t) if plan is not None else None
        return self._hover if thrusts is None else thrusts

    def _replan(self, t: float, agent: str, info: dict[str, Any]) -> None:
        own, partner = _state(info), _state(info["partner"])
        xl, xf = (own, partner) if agent == "leader" else (partner, own)
        times = t + self.config.dt * np.arange(1, self.config.horizon + 1)
        pos, vel, _, heading = self.path(times)
        quat = np.tile(yaw_quat(heading), (len(times), 1))
        offsets = np.array([self.formation.offset(s) for s in times])
        if not self._vision:
            self._vision = np.linalg.norm(xf[0:3] - (xl[0:3] + self.formation.offset(t))) < FORMATION_TOLERANCE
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
        elif all(p.thrust_at(t) is not None for p in self.plans.values()) and self.plans:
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
        return thrusts_to_action(o.actuation, o.params, thrusts, o.plans.get(self.agent),
                                 float(info["time"]) + o.control_dt)
