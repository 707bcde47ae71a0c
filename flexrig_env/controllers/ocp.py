"""The NMPC's nonlinear program laid out stage by stage, and its solver: bounds, options, one call, the outcome.

Shared by the one-drone problem (:class:`~flexrig_env.controllers.mpc.MPCProblem`) and the
centralized one (:class:`~flexrig_env.controllers.centralized.CentralizedMPCProblem`), which build
the symbols of their stages and hand them to :meth:`StagedOCP._build`.

Failures are values: CasADi's solvers run with ``error_on_fail`` off, so that a solve that does not
converge returns, and :meth:`StagedOCP._solve` says whether its iterate may be flown (finite,
dynamically consistent, converged or stopped early by the real-time scheme). CasADi raises on
ill-posed input (a non-finite bound: the measured state fixes the first stage by bounds), so
non-finite parameters are answered as a failed solve before the solver is called. Any other
exception is a bug and propagates.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from flexrig_env.controllers.codegen import compiled, signature
from flexrig_env.controllers.dynamics import NX, RATE, VEL

MAX_DYNAMICS_GAP = 1e-3  # largest multiple-shooting defect of a plan that may be flown
# SQP statuses that end a real-time solve without convergence: the iterate is used when it is
# dynamically consistent (the iteration cap; a step smaller than ``MPCConfig.min_step``).
STOPPED_EARLY = ("Maximum_Iterations_Exceeded", "Search_Direction_Becomes_Too_Small")
NON_FINITE_PARAMETERS = "non-finite parameters (state, references or previous thrusts): not solved"


@dataclass
class SolveOutcome:
    """One call of the solver: ``w`` is the variable vector (the guess when nothing was solved)."""

    success: bool
    status: str
    iterations: int
    seconds: float
    w: np.ndarray
    cost: float
    dynamics_gap: float


class StagedOCP:
    """Variables, bounds and solver of a multiple-shooting OCP whose stages hold states and thrusts."""

    def _build(self, params: Any, config: Any, r, X, P, F, p, dynamics, initial, memory=None) -> None:
        """Bounds and the solver for residuals ``r``.

        Stage ``i`` holds the state ``s_i = [X_i, P_i]`` (the drones' states and the previous
        stage's thrusts, so that the Δu cost is local to a stage) and the thrusts ``F_i``; the
        variables are laid out stage by stage ``[s_0, f_0, s_1, f_1, ..., s_N]`` and the
        constraints ``g_i = [dynamics_i, memory_i - P_{i+1}]`` in stage order: the OCP structure HPIPM
        needs. ``memory_i``: what stage ``i + 1`` remembers, an expression of ``s_i`` and ``F_i``
        (default ``F_i``; the rotors' lagged thrust under a motor lag). ``s_0`` is fixed to
        ``initial`` (an expression of the parameters) by bounds."""
        n = config.horizon
        nx, nu = X.shape[0] + P.shape[0], F.shape[0]
        self.nx, self.nu, self.n_states = nx, nu, X.shape[0]
        S = ca.vertcat(X, P)
        w = ca.vertcat(*[ca.vertcat(S[:, i], F[:, i]) for i in range(n)], S[:, n])
        memory = [F[:, i] for i in range(n)] if memory is None else memory
        g = ca.vertcat(*[ca.vertcat(dynamics[i], memory[i] - P[:, i + 1]) for i in range(n)])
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
                self.solver, self.codegen_status = compiled(self.solver, signature(params, config))

    # -- the variable vector ----------------------------------------------------------------------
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

    # -- solving --------------------------------------------------------------------------------------
    def _call(self, params: np.ndarray, guess: np.ndarray):
        """One call of the solver with the first stage's state fixed by bounds."""
        lbw, ubw = self.lbw.copy(), self.ubw.copy()
        s0 = np.asarray(self._initial(params)).ravel()
        lbw[: self.nx] = ubw[: self.nx] = s0
        guess = np.array(guess, dtype=float)
        guess[: self.nx] = s0
        return self.solver(x0=guess, p=params, lbx=lbw, ubx=ubw, lbg=self.lbg, ubg=self.ubg)

    def _solve(self, params: np.ndarray, guess: np.ndarray) -> SolveOutcome:
        """Solve from ``guess``. A numerical failure is an outcome with ``success`` False and the reason
        in ``status``; a programming error (a wrong shape, say) raises."""
        start = time.perf_counter()
        if not np.isfinite(params).all():
            return SolveOutcome(False, NON_FINITE_PARAMETERS, 0, time.perf_counter() - start, guess, float("nan"),
                                float("inf"))
        sol = self._call(params, guess)
        elapsed = time.perf_counter() - start
        w = np.asarray(sol["x"]).ravel()
        stats = self.solver.stats() if hasattr(self.solver, "stats") else {}  # a compiled solver reports none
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
        return SolveOutcome(success, status, iterations, elapsed, w, float(sol["f"]), gap)
