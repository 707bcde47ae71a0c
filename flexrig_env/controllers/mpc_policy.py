"""The MPC as a policy for either drone: the leader tracks the path, the follower the leader.

Leader-follower coordination (the paper's Section III): the leader's MPC tracks the scenario's
path with the path's yaw; the follower's tracks the leader's *predicted* trajectory plus the
lateral offset ``Dy`` (the env's :class:`~flexrig_env.formation.Formation`: a schedule, or a
baseline set during the flight), and the leader's predicted orientation. When the leader is flown
by an :class:`MPCPolicy` on the same env, its plan reaches the follower through the env's
:class:`~flexrig_env.envs.description.PlanBoard` (``env.description.plans``); otherwise (an SB3
policy, the reference controller) the follower predicts the leader from the leader's observed
state and the known path, so any pairing works.

A policy is built from the env's public :class:`~flexrig_env.envs.description.EnvDescription`
(the env itself, a Gymnasium view or the description may be passed) and acts on
``(observation, info)``.

The MPC re-plans every ``config.dt`` (a stage) and applies the planned inputs in between; if a
solve fails it flies the rest of its previous plan, and hovers when none is left. With
``config.motor_time_constant`` it keeps an estimate of its rotors' thrust, the commands it sent
through the same first-order lag (exact for a command held over a control step, as the env's
actuators hold it), and plans from it. A failed solve
never raises out of :meth:`MPCPolicy.act` (:attr:`MPCPolicy.last_info` says what happened); a bug
does.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from flexrig_env.assets.drone import rest_height
from flexrig_env.controllers.baseline_rules import BaselineEntry
from flexrig_env.controllers.commands import ActionEncoder
from flexrig_env.controllers.dynamics import NU, QUAT, RATE, VEL
from flexrig_env.controllers.mpc import MPCConfig, MPCProblem, MPCResult
from flexrig_env.controllers.observer import DisturbanceObserver
from flexrig_env.envs.description import EnvDescription, PlanBoard
from flexrig_env.formation import IN_FORMATION_DISTANCE
from flexrig_env.rotations import yaw_quat

MAX_REFERENCE_DISTANCE = 1.5  # m: a reference governor while joining from far away
AVOID_SLOT_FRACTION = 0.8  # two followers keep clear to at most this fraction of their slots' distance

__all__ = ["MAX_REFERENCE_DISTANCE", "MPCPolicy", "Plan", "PlanBoard"]


def _governed(position: np.ndarray, targets: np.ndarray, radius: float) -> np.ndarray:
    """Targets pulled to within ``radius`` of ``position`` (keeps the join manoeuvre's NLP mild)."""
    delta = targets - position
    dist = np.linalg.norm(delta, axis=1, keepdims=True)
    return position + delta * np.minimum(1.0, radius / np.maximum(dist, 1e-12))


@dataclass
class Plan:
    """A solved trajectory: states at ``t0 + i dt`` (i = 0..N) and the inputs of each stage (N rows).

    The inputs are what the planner decided: rotor thrusts (N, 4) in newtons for the NMPC's plans,
    thrust accelerations (N, 3) in m/s² for the cascade's outer plan.
    """

    t0: float
    dt: float
    states: np.ndarray
    inputs: np.ndarray

    @property
    def end(self) -> float:
        """The time the last stage's inputs run out (s)."""
        return self.t0 + self.dt * len(self.inputs)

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

    def input_at(self, t: float) -> np.ndarray | None:
        """The inputs of the stage that holds ``t``; None outside the plan."""
        i = int(math.floor((t - self.t0) / self.dt + 1e-9))
        return self.inputs[i] if 0 <= i < len(self.inputs) else None


def _state(info: dict[str, Any]) -> np.ndarray:
    """The model's state (13) from a drone's info."""
    return np.concatenate([info["position"], info["velocity"], info["quaternion"], info["angular_velocity"]])


class MPCBase:
    """What every MPC policy takes from the env's description once: the configuration, the drone's
    parameters, the path, the formation, the control period and the action encoding."""

    def __init__(self, env: Any, config: MPCConfig | None, agent: str | None = None, baseline: Any = None) -> None:
        d = EnvDescription.of(env)
        self.description = d
        self.config = config or MPCConfig()
        self.params = d.quadrotor
        self.path = d.path
        self.formation = d.formation  # the slots it plans for: the env's, changeable during the flight
        self.control_dt = d.control_dt
        self.encoder = ActionEncoder(d.quadrotor, d.action_type)
        self._hover = np.full(NU, self.params.hover_thrust / NU)
        self.baseline = BaselineEntry(d, agent or d.agents[0], baseline)  # the leader's fifth entry, if any

    def _action(self, thrusts: np.ndarray, plan: Plan | None, t: float) -> np.ndarray:
        """The env action for planned rotor thrusts at time ``t`` (for ``thrust_rates``, the plan's body
        rates at the next control step)."""
        rates = None
        if self.encoder.needs_rates:
            rates = plan.state_at(t + self.control_dt)[RATE] if plan is not None else np.zeros(3)
        return self.encoder.from_thrusts(thrusts, rates)


class MPCPolicy(MPCBase):
    """NMPC policy for ``agent`` of ``env``.

    Args:
        env: the env whose drone this policy flies (the parallel env, a Gymnasium view of it, or its
            ``env.description``); what the policy needs is read from its description once.
        agent: ``"leader"`` or ``"follower"`` (a larger rig's: ``"follower_1"`` .., each flying its
            own slot, publishing its plan under its name and keeping clear of the other followers'
            published plans: ``config.neighbours`` is set to their number).
        config: the :class:`~flexrig_env.controllers.mpc.MPCConfig`.
        board: where plans are shared; default: the env's (``env.description.plans``).
        baseline: for the leader of an env made with ``baseline_control=True``, where its commanded
            baseline comes from (:mod:`~flexrig_env.controllers.baseline_rules`): a rule, a number
            (m) or None (the scenario's baseline).
    """

    def __init__(self, env: Any, agent: str, config: MPCConfig | None = None, board: PlanBoard | None = None,
                 baseline: Any = None) -> None:
        super().__init__(env, config, EnvDescription.of(env).check_agent(agent), baseline)
        self.agent = self.description.check_agent(agent)
        agents = self.description.agents
        self._slot = max(agents.index(agent) - 1, 0)  # which follower's slot it flies
        # a rig of more than two drones: the other followers it keeps clear of
        self.neighbours = tuple(a for a in agents[1:] if a != agent) if len(agents) > 2 and agent != agents[0] else ()
        if self.neighbours and self.config.neighbours != len(self.neighbours):
            self.config = dataclasses.replace(self.config, neighbours=len(self.neighbours))
        self.problem = MPCProblem(self.params, self.config)
        self.board = board or self.description.plans
        lag = self.config.motor_time_constant
        if lag > 0 and self.description.action_type == "thrust_rates":
            raise ValueError("MPCConfig.motor_time_constant: the thrust_rates interface's rate loop sets the rotors' "
                             "commands, so the MPC cannot follow their lag; use action_type='thrust_torque'")
        self._lagged = lag > 0  # (the decay underflows to 0 for a lag of microseconds: a lag all the same)
        self._rotor_decay = math.exp(-self.control_dt / lag) if lag > 0 else 0.0
        self.observer = None  # offset-free MPC (MPCConfig.disturbance_observer)
        if self.config.disturbance_observer:
            self.observer = DisturbanceObserver(self.params, self.control_dt, self.config.observer_time_constant,
                                                angular=self.description.action_type != "thrust_rates",
                                                motor_time_constant=lag)
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        self._plan: Plan | None = None
        self._guess: np.ndarray | None = None
        self._next_solve = -math.inf
        self._f_prev = self._hover.copy()
        self._rotors: np.ndarray | None = None  # the rotors' thrust under a motor lag (set at the first act)
        self._vision = False
        self.board.withdraw(self.agent)
        self.baseline.reset()
        if self.observer is not None:
            self.observer.reset()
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
        plan = self.board.received("leader", t)  # what the link has delivered by now
        if plan is not None and plan.t0 <= t + 1e-9 and plan.end >= t:
            lead = np.array([plan.state_at(s) for s in times])
            lp, lv, lq = lead[:, 0:3], lead[:, VEL], lead[:, QUAT]
        else:  # predict the leader: where it is now, moving as the path does from now on
            p0, v0, _, _ = self.path(t)
            lp = np.asarray(partner["position"]) + (pos_ref - p0)
            lv = np.asarray(partner["velocity"]) + (vel_ref - v0)
            lq = np.tile(np.asarray(partner["quaternion"]), (len(times), 1))
        offsets = np.array([self.formation.offset(s, self._slot) for s in times])
        target = _governed(np.asarray(info["position"]), lp + offsets, MAX_REFERENCE_DISTANCE)
        if not self._vision:  # in formation: the vision constraints switch on (flexrig_env.formation)
            error = np.linalg.norm(np.asarray(info["position"]) - (np.asarray(partner["position"])
                                                                    + self.formation.offset(t, self._slot)))
            self._vision = error < IN_FORMATION_DISTANCE
        if self._vision:
            return target, lv, lq, self.config.attitude_weight, np.ones(3)
        return target, lv, lq, self.config.join_attitude_weight, np.array([0.0, 0.0, 1.0])

    # -- acting -------------------------------------------------------------------------------
    def act(self, observation: Any, info: dict[str, Any]) -> np.ndarray:
        t = float(info["time"])
        if self._lagged and self._rotors is None:  # the env starts rotors at hover thrust unless on the floor
            standing = info["position"][2] <= rest_height(self.params) + 1e-9
            self._rotors = np.zeros(NU) if standing else self._hover.copy()
        if self.observer is not None:  # the model's error over the last step, before planning from now
            self._disturbance = self.observer.observe(_state(info))
        if t + 1e-9 >= self._next_solve or self._plan is None:
            self._replan(t, info)
        thrusts = self._plan.input_at(t) if self._plan is not None else None
        if thrusts is None:
            thrusts = self._hover
            self.last_info["fallback"] = "hover"
        if self.observer is not None:
            self.observer.applied(thrusts, self._rotors)
        if self._lagged:
            sent = np.clip(thrusts, 0.0, self.params.max_rotor_thrust)
            self._rotors = sent + self._rotor_decay * (self._rotors - sent)
        return self.baseline.append(self._action(thrusts, self._plan, t), observation, info)

    def _replan(self, t: float, info: dict[str, Any]) -> None:
        x0 = _state(info)
        ref_p, ref_v, ref_q, w_att, mask = self._references(t, info)
        f_prev = self._f_prev if self._rotors is None else self._rotors
        self.last_problem = (x0, ref_p, ref_v, ref_q, f_prev.copy(), w_att, mask)  # for replay
        if self.observer is not None:
            self.last_problem += (self._disturbance,)
        if self.neighbours:
            self.last_problem = (*self.last_problem[:7], self._disturbance if self.observer is not None else None,
                                 *self._neighbour_positions(t))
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
        elif self._plan is not None and self._plan.input_at(t) is not None:
            fallback = "previous_plan"  # keep flying the rest of the last good plan
        else:
            fallback = "hover"
            self._plan = None
        self.last_info = {"status": result.status, "success": result.success, "solve_time": result.solve_time,
                          "iterations": result.iterations, "fallback": fallback, "vision_active": self._vision,
                          "cost": result.cost, "solve": self.solves}
        if self.observer is not None:  # the acceleration (world) and angular acceleration (body) it planned with
            self.last_info["disturbance"] = self._disturbance.tolist()

    def _neighbour_positions(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """The other followers' positions at the stages ahead, from the plans they published (a
        neighbour without one is left out: far away), and the distance to keep from each: the
        config's, or less where their slots are closer (keeping clear must not fight the formation)."""
        times = self._stage_times(t)
        agents = self.description.agents
        own = self.formation.offset(t, self._slot)
        rows, reach = [], []
        for agent in self.neighbours:
            plan = self.board.received(agent, t)
            if plan is not None:
                rows.append([plan.state_at(s)[0:3] for s in times])
                apart = float(np.linalg.norm(own - self.formation.offset(t, agents.index(agent) - 1)))
                reach.append(min(self.config.avoid_distance, AVOID_SLOT_FRACTION * apart))
        return np.array(rows, dtype=float).reshape(len(rows), len(times), 3), np.array(reach)

    def _use(self, result: MPCResult, t: float) -> None:
        self._plan = Plan(t, self.config.dt, result.states, result.thrusts)
        self._f_prev = result.thrusts[0].copy()
        if self.agent == "leader" or self.neighbours:
            self._publish(self._plan, t)

    def _publish(self, plan: Plan, t: float) -> None:
        self.board.publish(self.agent, plan, t)
