"""The paper's controller structure: an outer and an inner MPC loop, each with Np = 4.

The paper (Section IV) assigns "Np = 4 for both inner and outer loop controllers, while the
control horizon time is 0.1 s" without saying what each loop models. Our reading, recorded in
``docs/decisions.md``:

- **Outer loop** (position, 10 Hz): a point mass ``p'' = a - g e_z`` with the thrust acceleration
  ``a`` as input, Np = 4 stages of 0.1 s, the paper's cost (Qx, Qy, Qz on the position error, R on
  Δa) plus a velocity term, |v| <= v_max (Eq. 12) and ``a`` bounded by the thrust and a tilt limit.
  A linear-quadratic problem: one QP per solve (CasADi ``conic``).
- **Inner loop** (attitude and thrust, 40 Hz): the full quaternion model of
  :class:`~flexrig_env.controllers.mpc.MPCProblem` with Np = 4 stages of 0.025 s (the outer
  stage split in four: a 0.1 s horizon), tracking the outer plan's positions and velocities and
  the attitude that points the thrust along ``a`` with the reference yaw.
- **Vision constraint** (Eq. 13): the leader's reference yaw is the path's; the follower's is the
  leader's predicted yaw, and its outer loop tracks the leader's predicted (outer) plan plus the
  offset Dy, so that once in formation both outer loops ask for the same acceleration and hence
  the same attitude.

This is the reproducible configuration of the paper's structure; the default
:class:`~flexrig_env.controllers.MPCPolicy` (one loop, Np = 15 x 0.07 s) is what this project
recommends; the README and the decisions page compare the two.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import mujoco
import numpy as np

from flexrig_env.controllers.dynamics import QUAT, RATE, VEL
from flexrig_env.controllers.mpc import MPCConfig
from flexrig_env.controllers.mpc_policy import MPCPolicy, Plan
from flexrig_env.params import GRAVITY
from flexrig_env.rotations import euler_from_quat


@dataclass(frozen=True)
class CascadeConfig:
    """The two loops. Outer: ``horizon`` x ``dt`` (the paper: 4 x 0.1 s); inner: ``inner``.

    Attributes:
        horizon, dt: outer-loop stages and stage length (s).
        position_weight: Qx, Qy, Qz (1/m²); velocity_weight (s²/m²); accel_rate_weight: R on Δa (s⁴/m²).
        max_speed: v_max (m/s, every axis); max_tilt: largest tilt of the thrust (rad);
        max_accel: largest thrust acceleration (m/s²).
        inner: the inner loop's :class:`MPCConfig` (Np = 4 x 0.025 s).
    """

    horizon: int = 4
    dt: float = 0.1
    position_weight: tuple[float, float, float] = (20.0, 20.0, 30.0)
    velocity_weight: float = 2.0
    accel_rate_weight: float = 0.05
    max_speed: float = 3.0
    max_tilt: float = 0.5
    max_accel: float = 18.0
    inner: MPCConfig = field(default_factory=lambda: MPCConfig(
        horizon=4, dt=0.025, position_weight=(20.0, 20.0, 30.0), velocity_weight=4.0, attitude_weight=40.0,
        join_attitude_weight=40.0, rate_weight=0.05, input_rate_weight=0.2, max_iter=8))

    def __post_init__(self) -> None:
        if not (isinstance(self.horizon, int) and self.horizon >= 1):
            raise ValueError(f"CascadeConfig.horizon must be an integer >= 1, got {self.horizon!r}")
        for name in ("dt", "max_speed", "max_tilt", "max_accel"):
            if not getattr(self, name) > 0:
                raise ValueError(f"CascadeConfig.{name} must be > 0, got {getattr(self, name)!r}")
        if self.max_accel <= GRAVITY:
            raise ValueError(f"CascadeConfig.max_accel must exceed gravity, got {self.max_accel!r}")
        if self.inner.motor_time_constant > 0:
            raise ValueError("CascadeConfig.inner: the cascade does not follow a motor lag (motor_time_constant "
                             "must be 0); MPCPolicy does")


class OuterProblem:
    """The outer loop's QP over stage variables ``[p, v, a_prev | a]``: Hessian and constraint
    matrix are constant; references, the initial state and the previous input enter the linear
    term and the bounds."""

    def __init__(self, config: CascadeConfig) -> None:
        self.config = c = config
        n, dt = c.horizon, c.dt
        self.n = n
        ns, nu = 9, 3
        self.ns, self.nu = ns, nu
        nv = n * (ns + nu) + ns
        self.nv = nv
        # exact discretisation of the double integrator, a_prev carried as state
        A = np.zeros((ns, ns))
        A[0:3, 0:3] = np.eye(3)
        A[0:3, 3:6] = dt * np.eye(3)
        A[3:6, 3:6] = np.eye(3)
        B = np.zeros((ns, nu))
        B[0:3] = 0.5 * dt**2 * np.eye(3)
        B[3:6] = dt * np.eye(3)
        B[6:9] = np.eye(3)
        self._drift = np.zeros(ns)
        self._drift[0:3] = np.array([0.0, 0.0, -0.5 * GRAVITY * dt**2])
        self._drift[3:6] = np.array([0.0, 0.0, -GRAVITY * dt])
        rows = []
        for k in range(n):
            row = np.zeros((ns, nv))
            s, u, s1 = k * (ns + nu), k * (ns + nu) + ns, (k + 1) * (ns + nu)
            row[:, s:s + ns] = A
            row[:, u:u + nu] = B
            row[:, s1:s1 + ns] = -np.eye(ns)
            rows.append(row)
        self.A = np.vstack(rows)
        # cost: sum_k |Qp^½ (p_k - r_k)|² + qv |v_k - rv_k|² + R |a_k - a_prev_k|²  (k = 1..N for states)
        H = np.zeros((nv, nv))
        self._qp = np.asarray(c.position_weight, dtype=float)
        for k in range(1, n + 1):
            s = k * (ns + nu)
            H[s:s + 3, s:s + 3] += 2 * np.diag(self._qp)
            H[s + 3:s + 6, s + 3:s + 6] += 2 * c.velocity_weight * np.eye(3)
        for k in range(n):
            s, u = k * (ns + nu), k * (ns + nu) + ns
            D = np.zeros((nu, nv))
            D[:, u:u + nu] = np.eye(3)
            D[:, s + 6:s + 9] = -np.eye(3)
            H += 2 * c.accel_rate_weight * D.T @ D
        H += 1e-8 * np.eye(nv)  # strictly convex for the QP solver
        self.H = H
        self.solver = ca.conic("outer", "qrqp", {"h": ca.Sparsity.dense(nv, nv), "a": ca.Sparsity.dense(*self.A.shape)},
                               {"print_iter": False, "print_header": False, "error_on_fail": False,
                                "print_info": False})
        lo = np.full(ns, -np.inf)
        hi = np.full(ns, np.inf)
        lo[3:6], hi[3:6] = -c.max_speed, c.max_speed
        horizontal = c.max_accel * math.sin(c.max_tilt)
        alo = np.array([-horizontal, -horizontal, 0.3 * GRAVITY])
        ahi = np.array([horizontal, horizontal, c.max_accel])
        self._lbx = np.concatenate([lo, alo] + [lo, alo] * (n - 1) + [lo])
        self._ubx = np.concatenate([hi, ahi] + [hi, ahi] * (n - 1) + [hi])

    def solve(self, p0, v0, a_prev, ref_p, ref_v) -> tuple[bool, str, np.ndarray, np.ndarray, np.ndarray, float]:
        """(success, status, positions (N+1, 3), velocities (N+1, 3), accelerations (N, 3), seconds)."""
        n, ns, nu = self.n, self.ns, self.nu
        g = np.zeros(self.nv)
        for k in range(1, n + 1):
            s = k * (ns + nu)
            g[s:s + 3] = -2 * self._qp * ref_p[k - 1]
            g[s + 3:s + 6] = -2 * self.config.velocity_weight * ref_v[k - 1]
        lbx, ubx = self._lbx.copy(), self._ubx.copy()
        s0 = np.concatenate([p0, np.clip(v0, -self.config.max_speed, self.config.max_speed), a_prev])
        lbx[:ns] = ubx[:ns] = s0
        b = -np.tile(self._drift, n)
        start = time.perf_counter()
        if not (np.isfinite(s0).all() and np.isfinite(g).all()):  # CasADi refuses non-finite bounds (raises)
            return False, "non-finite state or references: not solved", None, None, None, time.perf_counter() - start
        sol = self.solver(h=self.H, g=g, a=self.A, lba=b, uba=b, lbx=lbx, ubx=ubx)
        elapsed = time.perf_counter() - start
        w = np.asarray(sol["x"]).ravel()
        stats = self.solver.stats()
        ok = bool(stats.get("success", False)) and np.isfinite(w).all()
        stages = w[:-ns].reshape(n, ns + nu)
        states = np.vstack([stages[:, :ns], w[-ns:]])
        return ok, str(stats.get("return_status", "unknown")), states[:, 0:3], states[:, 3:6], stages[:, ns:], elapsed


def attitude_for(accel: np.ndarray, yaw: float) -> np.ndarray:
    """The quaternion (w, x, y, z) whose body z axis is along ``accel`` with heading ``yaw``."""
    zb = accel / max(np.linalg.norm(accel), 1e-9)
    xc = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    yb = np.cross(zb, xc)
    yb /= max(np.linalg.norm(yb), 1e-9)
    xb = np.cross(yb, zb)
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.column_stack([xb, yb, zb]).ravel())  # unit length, row-major matrix
    return q if q[0] >= 0 else -q


class CascadeMPCPolicy(MPCPolicy):
    """The paper's inner/outer MPC structure for ``agent`` (same interface as :class:`MPCPolicy`).

    ``last_info`` adds ``outer_status`` and ``outer_solve_time``. Failures are values: an outer QP
    that fails keeps the previous outer plan; the inner loop falls back as :class:`MPCPolicy` does.
    """

    def __init__(self, env: Any, agent: str, config: CascadeConfig | None = None, board=None,
                 baseline: Any = None) -> None:
        self.cascade = config or CascadeConfig()
        super().__init__(env, agent, config=self.cascade.inner, board=board, baseline=baseline)
        self.outer = OuterProblem(self.cascade)

    def reset(self, seed: int | None = None) -> None:
        super().reset(seed)
        self._outer_plan: Plan | None = None
        self._next_outer = -math.inf
        self._a_prev = np.array([0.0, 0.0, GRAVITY])
        self._outer_info = {"outer_status": "not started", "outer_solve_time": 0.0}

    def _outer_solve(self, t: float, info: dict[str, Any]) -> None:
        c = self.cascade
        times = t + c.dt * np.arange(1, c.horizon + 1)
        if self.agent == "leader":
            ref_p, ref_v, _, heading = self.path(times)
            yaws = np.full(len(times), heading)
        else:  # the leader's predicted plan plus the offset, as the single-loop MPC does
            ref_p, ref_v, ref_q, _, _ = self._references(t, info, times)
            yaws = np.array([euler_from_quat(q)[2] for q in ref_q])
        ok, status, ps, vs, acc, seconds = self.outer.solve(np.asarray(info["position"]), np.asarray(info["velocity"]),
                                                            self._a_prev, ref_p, ref_v)
        self._outer_info = {"outer_status": status, "outer_solve_time": seconds}
        self._next_outer = t + c.dt - 1e-9
        if not ok:
            return  # keep the previous outer plan
        quats = [attitude_for(a, y) for a, y in zip(acc, yaws)]
        quats.append(quats[-1])
        states = np.zeros((len(ps), 13))
        states[:, 0:3], states[:, VEL], states[:, QUAT] = ps, vs, quats
        states[0, QUAT] = info["quaternion"]
        self._outer_plan = Plan(t, c.dt, states, acc)  # its inputs: the thrust accelerations (m/s²)
        self._a_prev = acc[0].copy()
        if self.agent == "leader":  # the follower predicts 0.4 s ahead from it, not 0.1 s
            self.board.publish("leader", self._outer_plan, t)

    def _references(self, t: float, info: dict[str, Any], times: np.ndarray | None = None):
        if times is not None:  # the outer loop asking for the follower's slot along the leader's plan
            return super()._references(t, info, times)
        if t + 1e-9 >= self._next_outer or self._outer_plan is None:
            self._outer_solve(t, info)
        inner_times = self._stage_times(t)
        plan = self._outer_plan
        if plan is None:  # the outer QP never succeeded: hold position
            pos = np.tile(info["position"], (len(inner_times), 1))
            return pos, np.zeros_like(pos), np.tile(info["quaternion"], (len(inner_times), 1)), 0.0, np.ones(3)
        states = np.array([plan.state_at(s) for s in inner_times])
        t0, acc = plan.t0, plan.inputs
        idx = np.clip(((inner_times - t0) / self.cascade.dt).astype(int), 0, len(acc) - 1)
        quats = np.array([plan.states[min(i + 1, len(plan.states) - 1), QUAT] for i in idx])
        states[:, RATE] = 0.0
        return states[:, 0:3], states[:, VEL], quats, self.config.attitude_weight, np.ones(3)

    def _publish(self, plan: Plan, t: float) -> None:
        """The leader shares its outer plans (published as they are made), not the inner ones."""

    def _replan(self, t: float, info: dict[str, Any]) -> None:
        super()._replan(t, info)
        self.last_info.update(self._outer_info)


__all__ = ["CascadeConfig", "CascadeMPCPolicy", "OuterProblem", "attitude_for"]
