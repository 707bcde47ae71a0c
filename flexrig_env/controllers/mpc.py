"""The formation NMPC of the paper's Section III (Eq. 9-13), in CasADi.

One optimal control problem per drone, multiple shooting with an RK4 step per stage:

    min  sum_i |Qp^½ (p_i - r_i)|² + |Qv^½ (v_i - rv_i)|² + w_att |m ∘ vec(q_ref,i* ⊗ q_i)|²
              + |Qw^½ w_i|² + |R^½ Δu_i / span|²
    s.t. x_0 = x(t),  x_{i+1} = F(x_i, M f_i),  0 <= f_i <= b Ω_max²,  |v_i| <= v_max,  |w_i| <= w_max

Departures from the paper, each a decision recorded in ``docs/decisions.md``:

- The decision variables are the four rotor thrusts ``f`` instead of ``u = M f`` (the same
  problem through the invertible mixer ``M``): the rotor limits become simple bounds, which are
  exact (Eq. 11's box is larger than what four rotors can produce) and keep the QPs cheap.
- The vision constraints (Eq. 13) are **soft**: ``w_att |vec(q_ref* ⊗ q)|²``, with ``q_ref`` the
  path's yaw for the leader (mask ``m = (0, 0, 1)``: only yaw, since the leader must tilt to move)
  and the leader's *predicted* orientation for the follower (mask ``(1, 1, 1)``). Hard equality
  would leave the follower unable to correct its position (its thrust direction would be fixed to
  the leader's). As in the paper they are switched on once the formation is reached.
- A small velocity-tracking and body-rate term is added to the paper's position and Δu cost; it
  damps the solution at short horizons.

Solvers: ``"sqp"`` (CasADi ``sqpmethod`` with a Gauss-Newton Hessian built from the residuals,
warm-started from the shifted previous solution, at most ``max_iter`` iterations per call; its QPs
solved by HPIPM, an interior point method with a Riccati recursion over the stages, or by
``qrqp``) and ``"ipopt"`` (exact Hessian). The variables are laid out stage by stage with the
previous thrusts carried as extra states (so that the Δu cost is local to a stage): the OCP
structure HPIPM needs (:mod:`~flexrig_env.controllers.ocp`). ``codegen=True`` generates C for the
whole SQP solver, compiles it with the system's C compiler and caches the library on disk, keyed by
a hash of the problem; without a compiler it falls back to the interpreted solver and says so
(:mod:`~flexrig_env.controllers.codegen`). Both drones in one problem:
:mod:`~flexrig_env.controllers.centralized`.

This module: the configuration (:class:`MPCConfig`), the one-drone problem (:class:`MPCProblem`)
and the result of a solve (:class:`MPCResult`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import casadi as ca
import numpy as np

from flexrig_env.controllers.dynamics import (ND, NU, NX, QUAT, RATE, VEL, body_z, lag_substeps, rk4_lagged_step,
                                             rk4_step)
from flexrig_env.controllers.ocp import MAX_DYNAMICS_GAP, STOPPED_EARLY, StagedOCP
from flexrig_env.params import QuadrotorParams

FLOOR_WEIGHT = 200.0  # :meth:`MPCConfig.for_disturbances`' tilt penalty near the floor
NO_NEIGHBOUR = 1e4  # m: where an absent neighbour is placed (it costs nothing there)

__all__ = ["FLOOR_WEIGHT", "MAX_DYNAMICS_GAP", "STOPPED_EARLY", "MPCConfig", "MPCProblem", "MPCResult",
           "floor_residual", "stage_residuals"]


@dataclass(frozen=True)
class MPCConfig:
    """Configuration of one drone's NMPC.

    Attributes:
        horizon: prediction horizon Np (stages). The paper: 4.
        dt: stage length (s). The paper: 0.1.
        solver: ``"sqp"`` (Gauss-Newton SQP) or ``"ipopt"``.
        qp_solver: the SQP's QP solver: ``"qrqp"`` (CasADi's active set on the sparse KKT system)
            or ``"hpipm"`` (interior point with a Riccati recursion over the stages).
        hpipm_mode: HPIPM's preset: ``"speed_abs"`` (absolute tolerances only, no safeguards:
            the fastest), ``"speed"``, ``"balance"`` or ``"robust"``. In the take-off, where thrust
            bounds are active, "speed_abs" solved the same SQP steps in half the time of "speed".
        max_iter: iteration cap per solve. Warm-started SQP needs one or two iterations in steady
            flight; hitting the cap is not a failure when the plan is dynamically consistent.
        min_step: an SQP solve also ends when its step's largest component is below this (the
            variables' units: m, m/s, quaternion, rad/s, N). Far from the reference the
            Gauss-Newton residuals are large and SQP converges linearly: in the take-off it used
            all 8 iterations while the cost had settled to 1e-4 after three or four. Ending there
            is the real-time scheme's choice (the next solve continues from the iterate).
        codegen: compile the SQP solver to C (cached on disk).
        position_weight: Qx, Qy, Qz (1/m²).
        velocity_weight: on the velocity error (s²/m²).
        attitude_weight: w_att, the vision-constraint penalty once active.
        join_attitude_weight: w_att before the formation is reached (yaw only).
        rate_weight: on the body rates (s²/rad²).
        input_rate_weight: R, on Δu normalised by the span of Eq. 11's bounds.
        max_speed: v_max of Eq. 12 (m/s), every axis.
        max_rate: w_max of Eq. 12 (rad/s), every axis.
        disturbance_observer: offset-free MPC: the model adds an acceleration and an angular
            acceleration estimated from its own prediction errors
            (:class:`~flexrig_env.controllers.observer.DisturbanceObserver`), so that wind, a weak
            rotor or a wrong mass leave no steady offset. Off by default: the still-air figures are
            the model's alone.
        observer_time_constant: how fast the estimate follows the prediction error (s).
        floor_weight: a penalty on tilt near the floor (the take-off), on ``(R13, R23)`` times
            ``max(0, 1 - h / floor_clearance)`` with ``h`` the height above standing: a tilted
            drone's rotors touch the floor, and a weak rotor or a slow motor tilts it more.
        floor_clearance: the height (m) below which the floor penalty acts.
        motor_time_constant: the rotors' first-order lag (s) that the model knows (the motors'
            identified time constant; 0: thrust follows the command at once, the paper's model).
            The plan then carries the rotors' thrust as a state: each stage's thrust relaxes from
            the last toward its command (:func:`~flexrig_env.controllers.dynamics.rk4_lagged_step`),
            the first from the policy's estimate of the rotors' thrust now, and the Δu cost is on
            the command against that thrust.
        neighbours: how many other drones the plan keeps clear of (a soft constraint: the residual
            ``sqrt(avoid_weight) * max(0, d - |p_i - n_i|)`` per stage and neighbour, ``n_i`` the
            neighbour's predicted position, ``d`` a parameter of each solve); 0, the default, adds
            nothing. The MPC policy sets it for the followers of a rig of more than two drones.
        avoid_distance: the distance (m) under which a neighbour is pushed away; the MPC policy
            uses less for two followers whose slots are closer (``AVOID_SLOT_FRACTION`` of their
            distance), so that keeping clear never fights the formation.
        avoid_weight: the avoidance residual's weight (1/m²).

    :meth:`for_disturbances` switches the observer and the floor term on.
    """

    horizon: int = 15
    dt: float = 0.07
    solver: Literal["sqp", "ipopt"] = "sqp"
    qp_solver: Literal["qrqp", "hpipm"] = "hpipm"
    hpipm_mode: Literal["speed_abs", "speed", "balance", "robust"] = "speed_abs"
    max_iter: int = 8
    min_step: float = 0.1
    codegen: bool = False
    position_weight: tuple[float, float, float] = (20.0, 20.0, 30.0)
    velocity_weight: float = 1.0
    attitude_weight: float = 40.0
    join_attitude_weight: float = 2.0
    rate_weight: float = 0.02
    input_rate_weight: float = 1.0
    max_speed: float = 3.0
    max_rate: float = 4.0
    disturbance_observer: bool = False
    observer_time_constant: float = 0.2
    floor_weight: float = 0.0
    floor_clearance: float = 0.3
    motor_time_constant: float = 0.0
    neighbours: int = 0
    avoid_distance: float = 0.7
    avoid_weight: float = 2000.0

    @classmethod
    def for_disturbances(cls, **changes) -> MPCConfig:
        """The configuration for flight in wind and with faults: offset-free (a disturbance
        observer) and level near the floor (``docs/decisions.md``, "Disturbances")."""
        return cls(**{"disturbance_observer": True, "floor_weight": FLOOR_WEIGHT, **changes})

    def __post_init__(self) -> None:
        if not (isinstance(self.horizon, int) and self.horizon >= 1):
            raise ValueError(f"MPCConfig.horizon must be an integer >= 1, got {self.horizon!r}")
        if not (self.dt > 0):
            raise ValueError(f"MPCConfig.dt must be > 0, got {self.dt!r}")
        if self.solver not in ("sqp", "ipopt"):
            raise ValueError(f"MPCConfig.solver must be 'sqp' or 'ipopt', got {self.solver!r}")
        if self.qp_solver not in ("qrqp", "hpipm"):
            raise ValueError(f"MPCConfig.qp_solver must be 'qrqp' or 'hpipm', got {self.qp_solver!r}")
        if self.hpipm_mode not in ("speed_abs", "speed", "balance", "robust"):
            raise ValueError("MPCConfig.hpipm_mode must be 'speed_abs', 'speed', 'balance' or 'robust', "
                             f"got {self.hpipm_mode!r}")
        if not (isinstance(self.max_iter, int) and self.max_iter >= 0):
            raise ValueError(f"MPCConfig.max_iter must be an integer >= 0, got {self.max_iter!r}")
        if not (np.isfinite(self.min_step) and self.min_step >= 0):
            raise ValueError(f"MPCConfig.min_step must be a finite number >= 0, got {self.min_step!r}")
        if len(self.position_weight) != 3 or not all(np.isfinite(w) and w >= 0 for w in self.position_weight):
            raise ValueError(f"MPCConfig.position_weight must be 3 finite numbers >= 0, got {self.position_weight!r}")
        for name in ("velocity_weight", "attitude_weight", "join_attitude_weight", "rate_weight", "input_rate_weight"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"MPCConfig.{name} must be a finite number >= 0, got {value!r}")
        for name in ("max_speed", "max_rate", "observer_time_constant", "floor_clearance"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"MPCConfig.{name} must be a finite number > 0, got {getattr(self, name)!r}")
        if not isinstance(self.disturbance_observer, bool):
            raise ValueError(f"MPCConfig.disturbance_observer must be True or False, got {self.disturbance_observer!r}")
        if not (np.isfinite(self.floor_weight) and self.floor_weight >= 0):
            raise ValueError(f"MPCConfig.floor_weight must be a finite number >= 0, got {self.floor_weight!r}")
        if not (isinstance(self.neighbours, int) and not isinstance(self.neighbours, bool) and self.neighbours >= 0):
            raise ValueError(f"MPCConfig.neighbours must be an integer >= 0, got {self.neighbours!r}")
        for name in ("avoid_distance", "avoid_weight"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"MPCConfig.{name} must be a finite number > 0, got {getattr(self, name)!r}")
        if not (isinstance(self.motor_time_constant, (int, float)) and np.isfinite(self.motor_time_constant)
                and self.motor_time_constant >= 0):
            raise ValueError("MPCConfig.motor_time_constant must be a finite number >= 0 (s), "
                             f"got {self.motor_time_constant!r}")


@dataclass
class MPCResult:
    """The outcome of one solve. Failure is a value: ``success`` is False with a ``status``."""

    success: bool
    status: str
    iterations: int
    solve_time: float
    states: np.ndarray  # (N + 1, 13)
    thrusts: np.ndarray  # (N, 4) rotor thrusts, N
    cost: float = float("nan")
    extra: dict = field(default_factory=dict)


class MPCProblem(StagedOCP):
    """The NLP of one drone, built once; :meth:`solve` is called every MPC period."""

    def __init__(self, params: QuadrotorParams, config: MPCConfig | None = None) -> None:
        self.params = params
        self.config = config = config or MPCConfig()
        n = config.horizon
        self.n = n
        disturbed = config.disturbance_observer
        lag = config.motor_time_constant
        if lag > 0:
            step = rk4_lagged_step(params, config.dt, lag, lag_substeps(config.dt, lag), disturbed=disturbed)
            decay = float(np.exp(-config.dt / lag))  # of the rotors' thrust toward its command over a stage
        else:
            step = rk4_step(params, config.dt, disturbed=disturbed)
        mixer = params.mixer
        lo, hi = params.input_bounds
        span = hi - lo

        X = ca.SX.sym("X", NX, n + 1)
        F = ca.SX.sym("F", NU, n)
        # P_i: the thrusts of stage i - 1 (P_0 = f_prev); under a motor lag, the rotors' thrust at
        # stage i's start (P_0: the policy's estimate of it now)
        P = ca.SX.sym("P", NU, n + 1)
        x0 = ca.SX.sym("x0", NX)
        ref_p = ca.SX.sym("ref_p", 3, n)
        ref_v = ca.SX.sym("ref_v", 3, n)
        ref_q = ca.SX.sym("ref_q", 4, n)
        f_prev = ca.SX.sym("f_prev", NU)
        w_att = ca.SX.sym("w_att")
        mask = ca.SX.sym("mask", 3)
        d = [ca.SX.sym("d", ND)] if disturbed else []  # the observer's estimate, held over the horizon
        # the neighbours' predicted positions, stage by stage (a rig of more than two drones)
        others = [ca.SX.sym(f"n{j}", 3, n) for j in range(config.neighbours)]
        reach = [ca.SX.sym(f"d{j}") for j in range(config.neighbours)]  # each one's avoidance distance

        residuals, dynamics, memory = [], [], None if lag <= 0 else []
        for i in range(n):
            if lag > 0:
                dynamics.append(step(X[:, i], ca.mtimes(mixer, F[:, i]), ca.mtimes(mixer, P[:, i]), *d) - X[:, i + 1])
                memory.append(F[:, i] + decay * (P[:, i] - F[:, i]))
            else:
                dynamics.append(step(X[:, i], ca.mtimes(mixer, F[:, i]), *d) - X[:, i + 1])
            residuals += stage_residuals(config, mixer, span, X[:, i + 1], F[:, i], P[:, i], ref_p[:, i],
                                         ref_v[:, i], ref_q[:, i], w_att, mask)
            if config.floor_weight > 0:
                residuals.append(floor_residual(config, params, X[:, i + 1]))
            residuals += [avoidance_residual(config, X[0:3, i + 1], other[:, i], r) for other, r in zip(others, reach)]
        p = ca.vertcat(x0, ca.vec(ref_p), ca.vec(ref_v), ca.vec(ref_q), f_prev, w_att, mask, *d,
                       *[ca.vec(other) for other in others], *reach)
        self._build(params, config, ca.vertcat(*residuals), X, P, F, p, dynamics, ca.vertcat(x0, f_prev), memory)

    def pack(self, x0, ref_p, ref_v, ref_q, f_prev, w_att, mask, disturbance=None, neighbours=None,
             distances=None) -> np.ndarray:
        """The parameter vector; references are (N, 3), (N, 3), (N, 4); ``f_prev`` the last stage's
        thrusts (under a motor lag: the rotors' thrust now); ``disturbance`` (6) the observer's
        estimate (with ``disturbance_observer``; None: zero); ``neighbours`` (up to
        ``config.neighbours``, N, 3) their predicted positions (None, or fewer: the rest far away,
        where they cost nothing) and ``distances`` each one's avoidance distance (m; default
        ``config.avoid_distance``)."""
        extra = []
        if self.config.disturbance_observer:
            extra = [np.zeros(ND) if disturbance is None else np.asarray(disturbance, dtype=float)]
        if self.config.neighbours:
            far = np.full((self.config.neighbours, self.n, 3), NO_NEIGHBOUR)
            reach = np.full(self.config.neighbours, self.config.avoid_distance)
            if neighbours is not None and len(neighbours):
                far[:len(neighbours)] = neighbours
                if distances is not None:
                    reach[:len(neighbours)] = distances
            extra += [np.asarray(nb, dtype=float).ravel() for nb in far]  # (N, 3) row by row: vec of (3, N)
            extra.append(reach)
        return np.concatenate([x0, np.asarray(ref_p).ravel(), np.asarray(ref_v).ravel(), np.asarray(ref_q).ravel(),
                               f_prev, [w_att], mask, *extra])

    def initial_guess(self, x0: np.ndarray) -> np.ndarray:
        """Hover in place: the cold start."""
        hover = np.full(self.nu, self.params.hover_thrust / NU)
        return self.join(np.tile(x0, (self.n + 1, 1)), np.tile(hover, (self.n, 1)))

    def warm_start(self, result: MPCResult) -> np.ndarray:
        """The next solve's initial guess: ``result``'s plan shifted one stage forward."""
        return self.shift(self.join(result.states, result.thrusts))

    def solve(self, params: np.ndarray, guess: np.ndarray) -> MPCResult:
        """Solve from ``guess``; a numerical failure is a result with ``success`` False (never raised)."""
        out = self._solve(params, guess)
        return MPCResult(out.success, out.status, out.iterations, out.seconds, *self.split(out.w), out.cost,
                         {"dynamics_gap": out.dynamics_gap})


def avoidance_residual(config: MPCConfig, position, other, distance):
    """How far inside ``distance`` of ``other`` the drone is, weighted (0 outside)."""
    gap = ca.sqrt(ca.sumsqr(position - other) + 1e-9)
    return np.sqrt(config.avoid_weight) * ca.fmax(0.0, distance - gap)


def floor_residual(config: MPCConfig, params: QuadrotorParams, xi):
    """The tilt near the floor (z = 0, the scenario's frame): the body z axis' horizontal part,
    weighted by how far below ``floor_clearance`` above standing the drone is."""
    height = xi[2] - params.body_half_extents[2]
    near = ca.fmax(0.0, 1.0 - height / config.floor_clearance)
    tilt = body_z(xi[QUAT])[0:2]
    return np.sqrt(config.floor_weight) * near * tilt


def stage_residuals(config: MPCConfig, mixer, span, xi, fi, prev, ref_p, ref_v, ref_q, w_att, mask) -> list:
    """Least-squares residuals of one stage of one drone (Gauss-Newton uses their Jacobian)."""
    q = xi[QUAT]
    vec = ref_q[0] * q[1:4] - q[0] * ref_q[1:4] - ca.cross(ref_q[1:4], q[1:4])  # vector part of ref_q* ⊗ q
    return [np.sqrt(config.input_rate_weight) * ca.mtimes(mixer, fi - prev) / span,
            np.sqrt(np.asarray(config.position_weight, dtype=float)) * (xi[0:3] - ref_p),
            np.sqrt(config.velocity_weight) * (xi[VEL] - ref_v),
            ca.sqrt(w_att) * mask * vec,
            np.sqrt(config.rate_weight) * xi[RATE]]
