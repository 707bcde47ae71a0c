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
structure HPIPM needs. ``codegen=True`` generates C for the whole SQP solver,
compiles it with the system's C compiler and caches the library on disk, keyed by a hash of the
problem; without a compiler it falls back to the interpreted solver and says so.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

import casadi as ca
import numpy as np

from flexrig_env.controllers.dynamics import NU, NX, QUAT, RATE, VEL, rk4_step
from flexrig_env.native import cache_dir, compile_shared, find_compiler
from flexrig_env.params import QuadrotorParams


MAX_DYNAMICS_GAP = 1e-3  # largest multiple-shooting defect of a plan that may be flown
# SQP statuses that end a real-time solve without convergence: the iterate is used when it is
# dynamically consistent (the iteration cap; a step smaller than ``MPCConfig.min_step``).
STOPPED_EARLY = ("Maximum_Iterations_Exceeded", "Search_Direction_Becomes_Too_Small")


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
        for name in ("max_speed", "max_rate"):
            if not getattr(self, name) > 0:
                raise ValueError(f"MPCConfig.{name} must be > 0, got {getattr(self, name)!r}")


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


class MPCProblem:
    """The NLP of one drone, built once; :meth:`solve` is called every MPC period."""

    def __init__(self, params: QuadrotorParams, config: MPCConfig | None = None) -> None:
        self.params = params
        self.config = config = config or MPCConfig()
        n = config.horizon
        self.n = n
        step = rk4_step(params, config.dt)
        mixer = params.mixer
        lo, hi = params.input_bounds
        span = hi - lo

        X = ca.SX.sym("X", NX, n + 1)
        F = ca.SX.sym("F", NU, n)
        P = ca.SX.sym("P", NU, n + 1)  # P_i: the thrusts of stage i - 1 (P_0 = f_prev)
        x0 = ca.SX.sym("x0", NX)
        ref_p = ca.SX.sym("ref_p", 3, n)
        ref_v = ca.SX.sym("ref_v", 3, n)
        ref_q = ca.SX.sym("ref_q", 4, n)
        f_prev = ca.SX.sym("f_prev", NU)
        w_att = ca.SX.sym("w_att")
        mask = ca.SX.sym("mask", 3)

        residuals, dynamics = [], []
        for i in range(n):
            dynamics.append(step(X[:, i], ca.mtimes(mixer, F[:, i])) - X[:, i + 1])
            residuals += _stage_residuals(config, mixer, span, X[:, i + 1], F[:, i], P[:, i], ref_p[:, i],
                                          ref_v[:, i], ref_q[:, i], w_att, mask)
        p = ca.vertcat(x0, ca.vec(ref_p), ca.vec(ref_v), ca.vec(ref_q), f_prev, w_att, mask)
        self._build(params, config, ca.vertcat(*residuals), X, P, F, p, dynamics, ca.vertcat(x0, f_prev))

    def _build(self, params: QuadrotorParams, config: MPCConfig, r, X, P, F, p, dynamics, initial) -> None:
        """Bounds and the solver for residuals ``r``.

        Stage ``i`` holds the state ``s_i = [X_i, P_i]`` (the drones' states and the previous
        stage's thrusts, so that the Δu cost is local to a stage) and the thrusts ``F_i``; the
        variables are laid out stage by stage ``[s_0, f_0, s_1, f_1, ..., s_N]`` and the
        constraints ``g_i = [dynamics_i, F_i - P_{i+1}]`` in stage order: the OCP structure HPIPM
        needs. ``s_0`` is fixed to ``initial`` (an expression of the parameters) by bounds."""
        n = config.horizon
        nx, nu = X.shape[0] + P.shape[0], F.shape[0]
        self.nx, self.nu, self.n_states = nx, nu, X.shape[0]
        S = ca.vertcat(X, P)
        w = ca.vertcat(*[ca.vertcat(S[:, i], F[:, i]) for i in range(n)], S[:, n])
        g = ca.vertcat(*[ca.vertcat(dynamics[i], F[:, i] - P[:, i + 1]) for i in range(n)])
        nlp = {"x": w, "p": p, "f": 0.5 * ca.dot(r, r), "g": g}
        self._initial = ca.Function("initial", [p], [initial])
        self.nw, self.np_, self.ng = w.shape[0], p.shape[0], g.shape[0]
        drones = X.shape[0] // NX
        lbs, ubs = np.full((drones, NX), -np.inf), np.full((drones, NX), np.inf)
        lbs[:, VEL], ubs[:, VEL] = -config.max_speed, config.max_speed
        lbs[:, RATE], ubs[:, RATE] = -config.max_rate, config.max_rate
        lbs = np.concatenate([lbs.ravel(), np.full(nu, -np.inf)])  # the memory states are free
        ubs = np.concatenate([ubs.ravel(), np.full(nu, np.inf)])
        lbf, ubf = np.zeros(nu), np.full(nu, params.max_rotor_thrust)
        self.lbw = np.concatenate([np.full(nx, -np.inf), lbf] + [lbs, lbf] * (n - 1) + [lbs])
        self.ubw = np.concatenate([np.full(nx, np.inf), ubf] + [ubs, ubf] * (n - 1) + [ubs])
        self.lbg = np.zeros(self.ng)
        self.ubg = np.zeros(self.ng)

        self.codegen_status = "off"
        if config.solver == "ipopt":
            opts = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": False,
                    "ipopt.max_iter": max(config.max_iter, 1), "error_on_fail": False,
                    "ipopt.warm_start_init_point": "yes", "show_eval_warnings": False}
            self.solver = ca.nlpsol("mpc", "ipopt", nlp, opts)
        else:
            jac = ca.jacobian(r, w)
            sigma, lam = ca.SX.sym("sigma"), ca.SX.sym("lam", self.ng)
            hess = ca.Function("nlp_hess_l", [w, p, sigma, lam], [sigma * ca.mtimes(jac.T, jac)],
                               ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"])
            if config.qp_solver == "hpipm":
                qp_opts = {"N": n, "nx": [nx] * (n + 1), "nu": [nu] * n + [0], "ng": [0] * (n + 1),
                           "error_on_fail": False,
                           "hpipm": {"iter_max": 50, "warm_start": 0, "mode": config.hpipm_mode}}
            else:
                qp_opts = {"print_iter": False, "print_header": False, "error_on_fail": False}
            opts = {"hess_lag": hess, "qpsol": config.qp_solver, "max_iter": config.max_iter, "error_on_fail": False,
                    "min_step_size": max(config.min_step, 1e-10),
                    "qpsol_options": qp_opts,
                    "print_header": False, "print_iteration": False, "print_time": False, "print_status": False,
                    "show_eval_warnings": False}
            self.solver = ca.nlpsol("mpc", "sqpmethod", nlp, opts)
            if config.codegen:
                self.solver, self.codegen_status = _compiled(self.solver, self._signature())

    def _signature(self) -> str:
        payload = json.dumps({"params": asdict(self.params), "config": asdict(self.config),
                              "casadi": ca.__version__, "layout": 3}, sort_keys=True)
        return hashlib.sha256(payload.encode()).hexdigest()[:16]

    def pack(self, x0, ref_p, ref_v, ref_q, f_prev, w_att, mask) -> np.ndarray:
        """The parameter vector; references are (N, 3), (N, 3), (N, 4)."""
        return np.concatenate([x0, np.asarray(ref_p).ravel(), np.asarray(ref_v).ravel(), np.asarray(ref_q).ravel(),
                               f_prev, [w_att], mask])

    def initial_guess(self, x0: np.ndarray) -> np.ndarray:
        """Hover in place: the cold start."""
        hover = np.full(self.nu, self.params.hover_thrust / NU)
        return self.join(np.tile(x0, (self.n + 1, 1)), np.tile(hover, (self.n, 1)))

    def join(self, states: np.ndarray, thrusts: np.ndarray) -> np.ndarray:
        """The variable vector from states (N + 1, 13 per drone) and thrusts (N, 4 per drone)."""
        memory = np.vstack([thrusts[:1], thrusts])  # P_0 is fixed by the bounds when solving
        stages = np.hstack([states[:-1], memory[:-1], thrusts]).ravel()
        return np.concatenate([stages, states[-1], memory[-1]])

    def split(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(states (N + 1, 13 per drone), thrusts (N, 4 per drone)) from the variable vector."""
        stages = w[: -self.nx].reshape(self.n, self.nx + self.nu)
        states = np.vstack([stages[:, : self.n_states], w[-self.nx: len(w) - self.nx + self.n_states]])
        return states, stages[:, self.nx:]

    def shift(self, w: np.ndarray) -> np.ndarray:
        """The previous solution moved one stage forward (last stage repeated): the warm start."""
        states, thrusts = self.split(w)
        return self.join(np.vstack([states[1:], states[-1:]]), np.vstack([thrusts[1:], thrusts[-1:]]))

    def warm_start(self, result: MPCResult) -> np.ndarray:
        """The next solve's initial guess: ``result``'s plan shifted one stage forward."""
        return self.shift(self.join(result.states, result.thrusts))

    def _call(self, params: np.ndarray, guess: np.ndarray):
        """One call of the solver with the first stage's state fixed by bounds."""
        lbw, ubw = self.lbw.copy(), self.ubw.copy()
        s0 = np.asarray(self._initial(params)).ravel()
        lbw[: self.nx] = ubw[: self.nx] = s0
        guess = np.array(guess, dtype=float)
        guess[: self.nx] = s0
        return self.solver(x0=guess, p=params, lbx=lbw, ubx=ubw, lbg=self.lbg, ubg=self.ubg)

    def solve(self, params: np.ndarray, guess: np.ndarray) -> MPCResult:
        """Solve from ``guess``; never raises on a numerical failure."""
        start = time.perf_counter()
        try:
            sol = self._call(params, guess)
        except RuntimeError as exc:  # CasADi raises only on programming errors with error_on_fail off
            return MPCResult(False, f"exception: {exc}", 0, time.perf_counter() - start,
                             *self.split(guess))
        elapsed = time.perf_counter() - start
        w = np.asarray(sol["x"]).ravel()
        stats = self.solver.stats() if hasattr(self.solver, "stats") else {}
        status = str(stats.get("return_status", "unknown"))
        iterations = int(stats.get("iter_count", -1))
        finite = bool(np.isfinite(w).all())
        gap = float(np.abs(np.asarray(sol["g"])).max()) if finite else float("inf")
        # Stopping at the iteration cap is fine when the iterate is dynamically consistent.
        converged = bool(stats.get("success", True)) or status in STOPPED_EARLY
        success = finite and gap < MAX_DYNAMICS_GAP and converged
        if not finite:
            status = f"{status} (non-finite iterate)"
        elif gap >= MAX_DYNAMICS_GAP:
            status = f"{status} (dynamics gap {gap:.2g})"
        return MPCResult(success, status, iterations, elapsed, *self.split(w), float(sol["f"]),
                         {"dynamics_gap": gap})


def _stage_residuals(config: MPCConfig, mixer, span, xi, fi, prev, ref_p, ref_v, ref_q, w_att, mask) -> list:
    """Least-squares residuals of one stage of one drone (Gauss-Newton uses their Jacobian)."""
    q = xi[QUAT]
    vec = ref_q[0] * q[1:4] - q[0] * ref_q[1:4] - ca.cross(ref_q[1:4], q[1:4])  # vector part of ref_q* ⊗ q
    return [np.sqrt(config.input_rate_weight) * ca.mtimes(mixer, fi - prev) / span,
            np.sqrt(np.asarray(config.position_weight, dtype=float)) * (xi[0:3] - ref_p),
            np.sqrt(config.velocity_weight) * (xi[VEL] - ref_v),
            ca.sqrt(w_att) * mask * vec,
            np.sqrt(config.rate_weight) * xi[RATE]]


def _compiled(solver: ca.Function, signature: str) -> tuple[ca.Function, str]:
    """Generate C for ``solver``, compile it (cached by ``signature``), load it back.

    Returns the interpreted solver and a reason when that is not possible."""
    compiler = find_compiler()
    if compiler is None:
        return solver, "unavailable: no C compiler found (set CC); using the interpreted solver"
    folder = cache_dir("mpc")
    lib = folder / f"mpc_{signature}.so"
    if not lib.exists():
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=folder) as tmp:
            src = Path(tmp) / "mpc.c"
            cwd = os.getcwd()
            try:
                os.chdir(tmp)
                solver.generate("mpc.c", {})
            finally:
                os.chdir(cwd)
            # CasADi's wheel ships HPIPM/BLASFEO headers and libraries; generated HPIPM code needs them.
            home = os.path.dirname(ca.__file__)
            hpipm = "hpipm" in src.read_text()
            flags = ["-O1", f"-I{home}/include"] if hpipm else ["-O1"]
            libs = [f"-L{home}", f"-Wl,-rpath,{home}", "-lhpipm", "-lblasfeo"] if hpipm else []
            failure = compile_shared(compiler, src, lib, flags, libs)
            if failure is not None:
                return solver, f"unavailable: {failure}"
    try:
        return ca.external("mpc", str(lib)), f"compiled ({lib})"
    except RuntimeError as exc:
        return solver, f"unavailable: loading {lib} failed ({exc})"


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
            residuals += _stage_residuals(config, mixer, span, xl, FL[:, i], P[:NU, i], ref_p[:, i], ref_v[:, i],
                                          ref_q[:, i], config.attitude_weight, yaw_only)
            residuals += _stage_residuals(config, mixer, span, XF[:, i + 1], FF[:, i], P[NU:, i],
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
        """Solve; returns (success, status, iterations, seconds, w) and never raises."""
        start = time.perf_counter()
        try:
            sol = self._call(params, guess)
        except RuntimeError as exc:
            return False, f"exception: {exc}", 0, time.perf_counter() - start, guess
        w = np.asarray(sol["x"]).ravel()
        stats = self.solver.stats() if hasattr(self.solver, "stats") else {}
        status = str(stats.get("return_status", "unknown"))
        finite = bool(np.isfinite(w).all())
        gap = float(np.abs(np.asarray(sol["g"])).max()) if finite else float("inf")
        ok = finite and gap < MAX_DYNAMICS_GAP and (bool(stats.get("success", True))
                                                    or status in STOPPED_EARLY)
        return ok, status, int(stats.get("iter_count", -1)), time.perf_counter() - start, w
