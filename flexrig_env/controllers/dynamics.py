"""The quadrotor's quaternion rigid-body model (the paper's Eq. 7-8) in CasADi symbols.

State ``x = [p (3), v (3), q (4, w x y z), w (3)]`` (position and velocity in the world, the
body-to-world quaternion, body rates); input ``u = [u1, u2, u3, u4]`` = total thrust (N) and body
torques (N m), the env's ``thrust_torque`` interface. Built from the same
:class:`~flexrig_env.params.QuadrotorParams` as the MuJoCo model:

    p' = v
    v' = R(q) e3 u1 / m - g e3
    q' = q ⊗ (0, w) / 2
    w' = I^-1 (tau - w x I w)

With a motor lag (:func:`rk4_lagged_step`) the rotors' thrust relaxes toward the command with time
constant ``T_m``: over a step from ``u0`` under command ``u``, ``u(s) = u + (u0 - u) exp(-s / T_m)``
(linear in the thrusts, so the same holds for ``u = M f``).
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from flexrig_env.params import GRAVITY, QuadrotorParams

NX, NU = 13, 4
ND = 6  # a disturbance: acceleration (world) and angular acceleration (body)
POS, VEL, QUAT, RATE = slice(0, 3), slice(3, 6), slice(6, 10), slice(10, 13)


def quat_mul(a, b):
    """Hamilton product of two CasADi 4-vectors (w, x, y, z)."""
    aw, ax, ay, az = a[0], a[1], a[2], a[3]
    bw, bx, by, bz = b[0], b[1], b[2], b[3]
    return ca.vertcat(aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                      aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)


def quat_conj(q):
    return ca.vertcat(q[0], -q[1], -q[2], -q[3])


def body_z(q):
    """Third column of R(q): the thrust direction in the world."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return ca.vertcat(2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y))


def dynamics(params: QuadrotorParams, disturbed: bool = False) -> ca.Function:
    """``f(x, u) -> x_dot`` as a CasADi Function; ``disturbed``: ``f(x, u, d)`` with ``d`` (6) an
    acceleration (m/s², world) and an angular acceleration (rad/s², body) that the model adds to
    ``v'`` and ``w'`` (offset-free MPC's disturbance estimate, :mod:`.observer`)."""
    x, u = ca.SX.sym("x", NX), ca.SX.sym("u", NU)
    q, w = x[QUAT], x[RATE]
    inertia = np.array([params.ixx, params.iyy, params.izz])
    iw = inertia * w
    acc = body_z(q) * u[0] / params.mass - ca.vertcat(0, 0, GRAVITY)
    qdot = 0.5 * quat_mul(q, ca.vertcat(0, w))
    wdot = (u[1:] - ca.cross(w, iw)) / inertia
    if not disturbed:
        return ca.Function("quadrotor_dynamics", [x, u], [ca.vertcat(x[VEL], acc, qdot, wdot)], ["x", "u"], ["x_dot"])
    d = ca.SX.sym("d", ND)
    return ca.Function("quadrotor_dynamics", [x, u, d], [ca.vertcat(x[VEL], acc + d[:3], qdot, wdot + d[3:])],
                       ["x", "u", "d"], ["x_dot"])


def rk4_step(params: QuadrotorParams, dt: float, substeps: int = 1, disturbed: bool = False) -> ca.Function:
    """``F(x, u) -> x(t + dt)`` by ``substeps`` classical Runge-Kutta steps, input held constant
    (``F(x, u, d)`` with a constant disturbance ``d`` when ``disturbed``, as :func:`dynamics`)."""
    f = dynamics(params, disturbed)
    x, u = ca.SX.sym("x", NX), ca.SX.sym("u", NU)
    extra = [ca.SX.sym("d", ND)] if disturbed else []
    h = dt / substeps
    xk = x
    for _ in range(substeps):
        k1 = f(xk, u, *extra)
        k2 = f(xk + h / 2 * k1, u, *extra)
        k3 = f(xk + h / 2 * k2, u, *extra)
        k4 = f(xk + h * k3, u, *extra)
        xk = xk + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function("quadrotor_rk4", [x, u, *extra], [xk], ["x", "u", *(["d"] if disturbed else [])], ["x_next"])


def lag_substeps(dt: float, time_constant: float, most: int = 8) -> int:
    """Runge-Kutta substeps of a step of ``dt`` under a lag of ``time_constant``: one per time
    constant, at most ``most`` (a lag under dt / most then loses under 2% of a thrust step's
    impulse where it loses none)."""
    return max(1, min(most, math.ceil(dt / time_constant - 1e-9)))


def rk4_lagged_step(params: QuadrotorParams, dt: float, time_constant: float, substeps: int = 1,
                    disturbed: bool = False) -> ca.Function:
    """``F(x, u, u0) -> x(t + dt)`` with the input lagging behind the command ``u`` from ``u0`` (the
    rotors' thrust at the step's start) as a first-order lag of ``time_constant`` (s): the input's
    exact trajectory ``u + (u0 - u) exp(-s / T_m)`` sampled at the Runge-Kutta nodes (``F(x, u, u0,
    d)`` when ``disturbed``). The rotors' thrust at the step's end is ``u + (u0 - u) exp(-dt / T_m)``.
    A step longer than the lag needs :func:`lag_substeps` substeps: each Runge-Kutta step gives its
    first node (the thrust at its start) a sixth of its weight, so one step over 70 ms flies a 1 ms
    lag as if it were 12 ms."""
    if not (np.isfinite(time_constant) and time_constant > 0):
        raise ValueError(f"rk4_lagged_step: time_constant must be a finite number > 0 (s), got {time_constant!r}")
    f = dynamics(params, disturbed)
    x, u, u0 = ca.SX.sym("x", NX), ca.SX.sym("u", NU), ca.SX.sym("u0", NU)
    extra = [ca.SX.sym("d", ND)] if disturbed else []
    h = dt / substeps

    def thrust(s: float):  # the input s seconds into the step
        return u + (u0 - u) * float(np.exp(-s / time_constant))

    xk = x
    for k in range(substeps):
        s0 = k * h
        k1 = f(xk, thrust(s0), *extra)
        k2 = f(xk + h / 2 * k1, thrust(s0 + h / 2), *extra)
        k3 = f(xk + h / 2 * k2, thrust(s0 + h / 2), *extra)
        k4 = f(xk + h * k3, thrust(s0 + h), *extra)
        xk = xk + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    names = ["x", "u", "u0", *(["d"] if disturbed else [])]
    return ca.Function("quadrotor_rk4_lagged", [x, u, u0, *extra], [xk], names, ["x_next"])
