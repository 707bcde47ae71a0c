"""Physical parameters: the single source of every number that describes a drone or a camera.

The MuJoCo model (``flexrig_env.assets.drone``), the actuation maps (``flexrig_env.envs.actuation``),
the reference controller and the MPC's CasADi model (``flexrig_env.controllers.dynamics``) all read
these dataclasses; none of them carries a copy of the numbers.

Values follow Table I of Kanellakis, Mansouri and Nikolakopoulos, "Dynamic visual sensing based on
MPC controlled UAVs", MED 2017 (the AscTec Hummingbird), except where ``docs/decisions.md`` says
why they depart from it (Izz, the arm length, the maximum rotor speed).
"""

from __future__ import annotations

import math
import typing
from dataclasses import dataclass, field

import numpy as np

from flexrig_env.validation import Problem, Rule, validate

GRAVITY = 9.81
"""Gravitational acceleration (m/s^2), the same constant MuJoCo is given."""

PHYSICS_DT = 0.005
"""MuJoCo's time step by default (s): the env's, the scene builder's and the exported scene's."""

MAX_SPEED = 30.0
"""The fastest a drone or its reference may move (m/s): the speed bound of the env's observations."""


def _up_to(hi: float):
    """The rule ``0 < v <= hi``."""
    return lambda v: 0 < v <= hi


@dataclass(frozen=True)
class QuadrotorParams:
    """A plus-configuration quadrotor with rotors at +x (0), +y (1), -x (2), -y (3).

    Rotor ``i`` at speed ``Omega_i`` (rad/s) produces thrust ``b Omega_i^2`` along the body z axis
    and a yaw reaction moment ``s_i d Omega_i^2`` with ``s = (+1, -1, +1, -1)``: rotors 0 and 2 spin
    clockwise seen from above, 1 and 3 counter-clockwise.

    Attributes:
        mass: total mass (kg). Table I: 0.51.
        ixx, iyy, izz: principal moments of inertia (kg m^2). Table I gives Ixx = Iyy = 5e-3 and
            Izz = 8.9e-2; that Izz violates Ixx + Iyy >= Izz, which every rigid body satisfies, so
            we take 8.9e-3 (a dropped digit is the likely misprint: it keeps Izz ~ Ixx + Iyy, as
            for a flat cross-shaped frame).
        thrust_coefficient: ``b`` (N s^2). Table I: 2.9e-5.
        drag_coefficient: ``d`` (N m s^2). Table I: 1.1e-6.
        arm_length: rotor distance from the centre (m). Hummingbird: 0.17.
        max_rotor_speed: ``Omega_max`` (rad/s). Not in the paper; 420 rad/s gives 20.5 N of total
            thrust, a thrust-to-weight ratio of 4.1, close to the Hummingbird's published figure.
        max_body_rate: body-rate command range of the ``thrust_rates`` action (rad/s).
        rate_gain: proportional gain of the inner body-rate loop (1/s) used by ``thrust_rates``.
        body_half_extents: half sizes of the collision box of the central body (m).
        rotor_radius: radius of the rotor discs (m), visual and collision.
    """

    mass: float = 0.51
    ixx: float = 5.0e-3
    iyy: float = 5.0e-3
    izz: float = 8.9e-3
    thrust_coefficient: float = 2.9e-5
    drag_coefficient: float = 1.1e-6
    arm_length: float = 0.17
    max_rotor_speed: float = 420.0
    max_body_rate: float = 2.0 * math.pi
    rate_gain: float = 25.0
    body_half_extents: tuple[float, float, float] = (0.06, 0.06, 0.03)
    rotor_radius: float = 0.08

    # Upper bounds: far beyond any multirotor (a 1e308 rotor speed overflowed b Omega^2), not physics.
    _LIMITS: typing.ClassVar[dict[str, tuple[float, str]]] = {
        "mass": (1e3, "kg"), "ixx": (1e3, "kg m^2"), "iyy": (1e3, "kg m^2"), "izz": (1e3, "kg m^2"),
        "thrust_coefficient": (1.0, "N s^2"), "drag_coefficient": (1.0, "N m s^2"), "arm_length": (10.0, "m"),
        "max_rotor_speed": (1e5, "rad/s"), "max_body_rate": (1e3, "rad/s"), "rate_gain": (1e4, "1/s"),
        "rotor_radius": (10.0, "m"),
    }
    _RULES: typing.ClassVar[dict[str, Rule]] = {
        **{name: (_up_to(hi), f"a number in (0, {hi:g}] ({unit})") for name, (hi, unit) in _LIMITS.items()},
        "body_half_extents": (lambda h: all(0 < v <= 10.0 for v in h), "3 numbers in (0, 10] (m)"),
    }

    def __post_init__(self) -> None:
        validate(self, self._RULES, "quadrotor", self._relations)

    def _relations(self) -> list[Problem]:
        problems = []
        i = (self.ixx, self.iyy, self.izz)
        if any(i[k] > i[(k + 1) % 3] + i[(k + 2) % 3] for k in range(3)):
            problems.append(Problem("quadrotor.izz", i, "", text=(
                f"quadrotor: inertia (ixx, iyy, izz) = {i} violates the triangle inequality (each moment must not "
                "exceed the sum of the other two); note that the paper's Table I value izz = 8.9e-2 does")))
        if self.max_thrust <= self.mass * GRAVITY:
            problems.append(Problem("quadrotor.max_rotor_speed", self.max_rotor_speed, "", text=(
                f"quadrotor: total thrust {self.max_thrust:.3g} N at max_rotor_speed cannot lift the weight "
                f"{self.mass * GRAVITY:.3g} N")))
        if max(self.body_half_extents[:2]) >= self.arm_length:
            problems.append(Problem("quadrotor.body_half_extents", self.body_half_extents,
                                    f"a body narrower than the arms (half extents in x and y < arm_length = "
                                    f"{self.arm_length:g} m)"))
        return problems

    # Derived quantities: computed, never stored twice.
    @property
    def inertia(self) -> np.ndarray:
        """Diagonal inertia matrix (3, 3) in the body frame."""
        return np.diag([self.ixx, self.iyy, self.izz])

    @property
    def yaw_moment_ratio(self) -> float:
        """``d / b`` (m): yaw moment per newton of rotor thrust (the actuator gear)."""
        return self.drag_coefficient / self.thrust_coefficient

    @property
    def footprint_radius(self) -> float:
        """``arm_length + rotor_radius`` (m): the drone's extent from its centre in the rotor plane."""
        return self.arm_length + self.rotor_radius

    @property
    def max_rotor_thrust(self) -> float:
        """``b Omega_max^2`` (N): the most one rotor can push."""
        return self.thrust_coefficient * self.max_rotor_speed**2

    @property
    def max_thrust(self) -> float:
        """``4 b Omega_max^2`` (N): the upper bound of u1 in Eq. 11."""
        return 4.0 * self.max_rotor_thrust

    @property
    def hover_thrust(self) -> float:
        """Total thrust that balances gravity (N)."""
        return self.mass * GRAVITY

    @property
    def rotor_positions(self) -> np.ndarray:
        """Rotor centres in the body frame (4, 3), plus configuration."""
        a = self.arm_length
        return np.array([[a, 0.0, 0.0], [0.0, a, 0.0], [-a, 0.0, 0.0], [0.0, -a, 0.0]])

    @property
    def rotor_spin(self) -> np.ndarray:
        """Sign ``s_i`` of each rotor's yaw reaction moment (4,)."""
        return np.array([1.0, -1.0, 1.0, -1.0])

    @property
    def mixer(self) -> np.ndarray:
        """Matrix M (4, 4) with ``(u1, u2, u3, u4) = M @ f`` for rotor thrusts ``f`` (N).

        u1 is the total thrust, u2..u4 the body torques about x, y, z (N m).
        """
        a, k = self.arm_length, self.yaw_moment_ratio
        return np.array(
            [
                [1.0, 1.0, 1.0, 1.0],
                [0.0, a, 0.0, -a],
                [-a, 0.0, a, 0.0],
                [k, -k, k, -k],
            ]
        )

    @property
    def input_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bounds of (u1, u2, u3, u4), the paper's Eq. 11 with the arm length.

        Eq. 11 bounds the roll and pitch inputs by ``b Omega_max^2``, a force; as torques they are
        ``l b Omega_max^2`` (one rotor at full speed, its opposite stopped). The yaw bound
        ``2 d Omega_max^2`` is the paper's.
        """
        bw = self.max_rotor_thrust
        dw = self.drag_coefficient * self.max_rotor_speed**2
        lo = np.array([0.0, -self.arm_length * bw, -self.arm_length * bw, -2.0 * dw])
        hi = np.array([4.0 * bw, self.arm_length * bw, self.arm_length * bw, 2.0 * dw])
        return lo, hi


@dataclass(frozen=True)
class CameraParams:
    """A forward-looking pinhole camera rigidly mounted on the drone.

    Attributes:
        width, height: image size (px). The paper: 640x480.
        fovy: vertical field of view (degrees); MuJoCo's convention. 45 degrees gives a horizontal
            field of view of 57.8 degrees at 640x480 and a focal length of 579.4 px.
        rate: frame rate (Hz). The paper: 20.
        pitch_down: inclination of the optical axis below the body x axis (degrees), a rotation
            about the body y axis. The paper: "5 degrees inclination to the Y-axis".
        offset: camera centre in the body frame (m); below the rotor plane, so that the front rotor
            stays out of the image.
        distortion: radial-tangential coefficients (k1, k2, p1, p2, k3), OpenCV's order. Zero by
            default; when non-zero, rendered frames are warped with them (see
            ``flexrig_env.perception.camera``) so that the undistortion downstream is exercised.
    """

    width: int = 640
    height: int = 480
    fovy: float = 45.0
    rate: float = 20.0
    pitch_down: float = 5.0
    offset: tuple[float, float, float] = (0.1, 0.0, -0.05)
    distortion: tuple[float, float, float, float, float] = field(default=(0.0, 0.0, 0.0, 0.0, 0.0))

    _RULES: typing.ClassVar[dict[str, Rule]] = {
        "width": (lambda v: 16 <= v <= 8192, "an integer in [16, 8192] (px)"),
        "height": (lambda v: 16 <= v <= 8192, "an integer in [16, 8192] (px)"),
        "fovy": (lambda v: 0.0 < v < 170.0, "an angle in (0, 170) degrees"),
        "rate": (lambda v: 0.0 < v <= 1000.0, "a frame rate in (0, 1000] Hz"),
        "pitch_down": (lambda v: -90.0 < v < 90.0, "an angle in (-90, 90) degrees"),
        "offset": (lambda o: all(abs(v) <= 1.0 for v in o), "3 finite numbers within 1 m of the body centre"),
        "distortion": (lambda d: all(abs(v) <= 10.0 for v in d), "5 finite coefficients (k1, k2, p1, p2, k3)"),
    }

    def __post_init__(self) -> None:
        validate(self, self._RULES, "camera")

    @property
    def focal_length(self) -> float:
        """Focal length (px): ``f = 0.5 H / tan(fovy / 2)``, square pixels."""
        return 0.5 * self.height / math.tan(math.radians(self.fovy) / 2.0)

    @property
    def fovx(self) -> float:
        """Horizontal field of view (degrees)."""
        return math.degrees(2.0 * math.atan(0.5 * self.width / self.focal_length))

    @property
    def intrinsics(self) -> np.ndarray:
        """Intrinsic matrix K (3, 3), OpenCV convention, principal point at the image centre."""
        f = self.focal_length
        return np.array([[f, 0.0, self.width / 2.0], [0.0, f, self.height / 2.0], [0.0, 0.0, 1.0]])

    @property
    def body_rotation(self) -> np.ndarray:
        """Rotation (3, 3) whose columns are the OpenCV camera axes (x right, y down, z forward)
        expressed in the drone's body frame."""
        p = math.radians(self.pitch_down)
        forward = np.array([math.cos(p), 0.0, -math.sin(p)])
        down = np.array([-math.sin(p), 0.0, -math.cos(p)])
        right = np.cross(down, forward)
        return np.column_stack([right, down, forward])

    @property
    def has_distortion(self) -> bool:
        return any(c != 0.0 for c in self.distortion)
