"""The air the rig flies in: mean wind, Dryden turbulence, discrete gusts, and the rotor drag they cause.

The model of the paper's "disturbances" (its closing line), one seeded process per episode:

- **Wind** (:class:`WindField`): the air's velocity in the world frame (m/s, the direction it
  blows toward), the sum of the mean ``wind``, turbulence and gusts, shared by both drones (they fly
  a few metres apart; the turbulence's length scales are tens of metres).
- **Turbulence**: the Dryden model of MIL-F-8785C (low altitude), with the frozen field carried
  past the rig at ``V = max(|wind|, 1 m/s)``. ``turbulence`` is sigma_u = sigma_v; sigma_w =
  0.1 W20 in the spec with sigma_u / sigma_w = 1 / (0.177 + 0.000823 h)^0.4, and the length scales
  L_w = h, L_u = L_v = h / (0.177 + 0.000823 h)^1.2 (h in feet, clamped to at least 10 ft as the
  spec's low-altitude form is used). Along-wind u has the first-order spectrum
  ``Phi_u(w) = sigma_u^2 (2 L_u / (pi V)) / (1 + (L_u w / V)^2)``, the cross components v, w the
  second-order ``Phi(w) = sigma^2 (L / (pi V)) (1 + 3 (L w / V)^2) / (1 + (L w / V)^2)^2`` (w in
  rad/s, one-sided). Each is white noise through its shaping filter, discretised exactly (the
  filter's state propagated by its matrix exponential, the noise by its exact covariance), so the
  variance and spectrum hold at any step. u runs along the mean wind (x when there is none), w is up.
- **Gusts** (:class:`Gust`): the 1-cosine shape, ``speed (1 - cos(2 pi (t - start) / duration)) / 2``
  over ``[start, start + duration]``.
- **Rotor drag** (:func:`rotor_drag`): each rotor spinning at Omega_i pushes against the air's
  velocity across its disc, ``F_i = -Omega_i c (v_perp)`` with ``c = 8.06428e-5 N s / (m rad)``,
  the AscTec Hummingbird's rotor drag coefficient in RotorS (Furrer et al., 2016,
  ``rotors_description/urdf/hummingbird.xacro``): the paper's drone. At hover (207.6 rad/s per
  rotor) it is 0.067 N per m/s on the whole drone, 0.13 m/s^2 per m/s on its 0.51 kg.

Everything is drawn from the generator given to :meth:`WindField.reset`, so one seed gives one gust
of wind bit for bit.
"""

from __future__ import annotations

import math
import typing
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from flexrig_env.validation import Rule, validate

ROTOR_DRAG_COEFFICIENT = 8.06428e-5  # N s / (m rad): RotorS, hummingbird.xacro
MIN_CARRY_SPEED = 1.0  # m/s: the speed the frozen turbulence passes the rig at, at least
FEET = 0.3048  # m
MAX_AIR_SPEED = 50.0  # m/s: a storm; more is a unit mistake (and far beyond what a 0.5 kg drone flies in)
MAX_TIME = 86400.0  # s: as a scenario's longest duration


@dataclass(frozen=True)
class Gust:
    """A 1-cosine gust: from ``start`` (s) for ``duration`` (s), peaking at ``speed`` (m/s, world frame)."""

    start: float
    duration: float
    speed: tuple[float, float, float]

    _RULES: typing.ClassVar[dict[str, Rule]] = {
        "start": (lambda v: 0 <= v <= MAX_TIME, f"a time in [0, {MAX_TIME:g}] s"),
        "duration": (lambda v: 0 < v <= MAX_TIME, f"a duration in (0, {MAX_TIME:g}] s"),
        "speed": (lambda v: all(abs(c) <= MAX_AIR_SPEED for c in v),
                  f"3 finite numbers within {MAX_AIR_SPEED:g} m/s (world frame)"),
    }

    def __post_init__(self) -> None:
        validate(self, self._RULES)

    def at(self, t: float) -> np.ndarray:
        """The gust's air velocity (m/s) at ``t``."""
        phase = (t - self.start) / self.duration
        if not 0.0 <= phase <= 1.0:
            return np.zeros(3)
        return np.asarray(self.speed) * (0.5 * (1.0 - math.cos(2.0 * math.pi * phase)))


def dryden_parameters(turbulence: float, altitude: float) -> tuple[np.ndarray, np.ndarray]:
    """(sigma_u, sigma_v, sigma_w) in m/s and (L_u, L_v, L_w) in m of MIL-F-8785C's low-altitude
    Dryden model for horizontal intensity ``turbulence`` (m/s) at ``altitude`` (m)."""
    h = max(altitude / FEET, 10.0)  # ft
    k = 0.177 + 0.000823 * h
    sigma_w = turbulence * k ** 0.4
    lengths = np.array([h / k ** 1.2, h / k ** 1.2, h]) * FEET
    return np.array([turbulence, turbulence, sigma_w]), lengths


def _shaping_filter(sigma: float, length: float, speed: float, order: int) -> tuple[np.ndarray, np.ndarray,
                                                                                      np.ndarray]:
    """(A, B, C) of the Dryden shaping filter driven by unit white noise: first order (along the
    wind) or second order (across it), output ``C x``."""
    tau = length / speed
    if order == 1:  # H(s) = sigma sqrt(2 L / (pi V)) / (1 + tau s), scaled for a one-sided PSD in rad/s
        return (np.array([[-1.0 / tau]]), np.array([[1.0]]),
                np.array([[sigma * math.sqrt(2.0 * length / (math.pi * speed)) / tau]]))
    # H(s) = sigma sqrt(L / (pi V)) (1 + sqrt(3) tau s) / (1 + tau s)^2, in controllable form
    gain = sigma * math.sqrt(length / (math.pi * speed)) / tau ** 2
    a = np.array([[0.0, 1.0], [-1.0 / tau ** 2, -2.0 / tau]])
    return a, np.array([[0.0], [1.0]]), np.array([[gain, gain * math.sqrt(3.0) * tau]])


def _discretise(a: np.ndarray, b: np.ndarray, dt: float, intensity: float) -> tuple[np.ndarray, np.ndarray]:
    """The exact step ``x' = F x + G n`` (n standard normal) of ``dx = A x dt + B dW`` with white
    noise of two-sided intensity ``intensity``: Van Loan's matrix exponential for the covariance."""
    n = len(a)
    q = intensity * (b @ b.T)
    block = np.zeros((2 * n, 2 * n))
    block[:n, :n], block[:n, n:], block[n:, n:] = -a, q, a.T
    e = scipy.linalg.expm(block * dt)
    f = e[n:, n:].T
    cov = f @ e[:n, n:]
    cov = 0.5 * (cov + cov.T)
    return f, _square_root(cov)


@dataclass
class _Filter:
    f: np.ndarray
    g: np.ndarray
    c: np.ndarray
    state: np.ndarray


class WindField:
    """The air's velocity over one episode, stepped at ``dt`` (s): mean ``wind`` (m/s, world),
    Dryden ``turbulence`` (m/s) at ``altitude`` (m) and ``gusts``."""

    def __init__(self, wind=(0.0, 0.0, 0.0), turbulence: float = 0.0, gusts: tuple[Gust, ...] = (),
                 dt: float = 0.01, altitude: float = 2.0) -> None:
        self.mean = np.asarray(wind, dtype=float).reshape(3)
        if not (np.isfinite(self.mean).all() and math.isfinite(turbulence) and turbulence >= 0):
            raise ValueError(f"wind = {wind!r}, turbulence = {turbulence!r}: expected finite numbers, turbulence >= 0")
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt = {dt!r}: expected a step > 0 (s)")
        self.turbulence, self.gusts, self.dt = float(turbulence), tuple(gusts), float(dt)
        self.sigma, self.lengths = dryden_parameters(self.turbulence, altitude)
        self.carry = max(float(np.linalg.norm(self.mean)), MIN_CARRY_SPEED)
        # the turbulence's axes: u along the mean wind's horizontal direction (x without one), w up
        horizontal = np.array([self.mean[0], self.mean[1], 0.0])
        u = horizontal / np.linalg.norm(horizontal) if np.linalg.norm(horizontal) > 1e-9 else np.array([1.0, 0, 0])
        self.axes = np.column_stack([u, np.cross([0.0, 0.0, 1.0], u), [0.0, 0.0, 1.0]])
        self._filters: list[_Filter] = []
        if self.turbulence > 0:
            for k, order in enumerate((1, 2, 2)):
                a, b, c = _shaping_filter(self.sigma[k], self.lengths[k], self.carry, order)
                # unit-intensity white noise in rad/s for a one-sided PSD: two-sided intensity pi
                f, g = _discretise(a, b, self.dt, math.pi)
                self._filters.append(_Filter(f, g, c, np.zeros(len(a))))
        self.time = 0.0
        self._rng: np.random.Generator | None = None

    def reset(self, rng: np.random.Generator) -> np.ndarray:
        """Start an episode at t = 0 drawing from ``rng``: the turbulence from its stationary
        distribution, so the first step is as gusty as any. Returns the air's velocity at t = 0."""
        self._rng, self.time = rng, 0.0
        for flt in self._filters:
            flt.state = _stationary_draw(flt.f, flt.g, rng)
        return self.velocity()

    def step(self) -> np.ndarray:
        """Advance ``dt``; the air's velocity (m/s, world) at the new time."""
        if self._rng is None:
            raise RuntimeError("WindField.step() before reset(rng)")
        self.time += self.dt
        for flt in self._filters:
            flt.state = flt.f @ flt.state + flt.g @ self._rng.standard_normal(len(flt.state))
        return self.velocity()

    def turbulence_now(self) -> np.ndarray:
        """The turbulence's (u, v, w) now (m/s, along-wind, cross-wind, up)."""
        return np.array([float((flt.c @ flt.state)[0]) for flt in self._filters]) if self._filters else np.zeros(3)

    def velocity(self) -> np.ndarray:
        """The air's velocity now (m/s, world): the mean wind, the turbulence and the gusts."""
        v = self.mean + self.axes @ self.turbulence_now()
        for gust in self.gusts:
            v = v + gust.at(self.time)
        return v


def _stationary_draw(f: np.ndarray, g: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A state drawn from the stationary distribution of ``x' = F x + G n`` (its Lyapunov covariance)."""
    cov = scipy.linalg.solve_discrete_lyapunov(f, g @ g.T)
    cov = 0.5 * (cov + cov.T)
    return _square_root(cov) @ rng.standard_normal(len(f))


def _square_root(cov: np.ndarray) -> np.ndarray:
    """A square root ``S`` of ``cov`` (``S S^T = cov``): Cholesky's, or, for a covariance singular to
    rounding (a filter state the step barely excites), the symmetric one with negative rounding clipped."""
    try:
        return np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        w, v = np.linalg.eigh(cov)
        return v * np.sqrt(np.clip(w, 0.0, None))


def dryden_psd(component: int, omega: np.ndarray, sigma: float, length: float, speed: float) -> np.ndarray:
    """The Dryden model's one-sided PSD ((m/s)^2 / (rad/s)) of component 0 (along the wind) or 1, 2
    (across it and up) at angular frequencies ``omega`` (rad/s): what :class:`WindField` realises."""
    x = (length * np.asarray(omega) / speed) ** 2
    if component == 0:
        return sigma ** 2 * (2.0 * length / (math.pi * speed)) / (1.0 + x)
    return sigma ** 2 * (length / (math.pi * speed)) * (1.0 + 3.0 * x) / (1.0 + x) ** 2


def rotor_drag(rotor_speeds: np.ndarray, body_z: np.ndarray, air_velocity: np.ndarray,
               coefficient: float = ROTOR_DRAG_COEFFICIENT) -> np.ndarray:
    """The drag force (N, world) on a drone whose rotors spin at ``rotor_speeds`` (rad/s, the last
    axis its rotors) with body z axis ``body_z`` (unit, world), moving at ``air_velocity`` relative
    to the air (its velocity minus the wind's): ``-sum_i Omega_i c v_perp``, ``v_perp`` the part of
    the air velocity across the rotor discs (their axis is the body z). Leading axes are drones."""
    z = np.asarray(body_z, dtype=float)
    v = np.asarray(air_velocity, dtype=float)
    across = v - np.sum(v * z, axis=-1, keepdims=True) * z
    return -(coefficient * np.sum(np.abs(rotor_speeds), axis=-1))[..., None] * across
