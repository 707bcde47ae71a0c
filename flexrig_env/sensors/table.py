"""The scenario's ``[sensors]`` table: what the rig's odometry and cameras deliver instead of the truth.

Everything is off by default (exact odometry, perfect frames): the SfM pipeline then receives the
true camera poses, as before the table existed. :meth:`Sensors.typical` is the issue's realistic
set (a visual-inertial odometry's drift, frame drops, sensor noise, motion blur).
"""

from __future__ import annotations

import typing
from dataclasses import dataclass
from typing import Literal

from flexrig_env.validation import Problem, Rule, validate

MAX_RANDOM_WALK = 10.0  # m/sqrt(s) or deg/sqrt(s): beyond, a unit mistake
MAX_BIAS = 45.0  # deg
MAX_IMAGE_NOISE = 128.0  # grey levels
MAX_EXPOSURE = 0.05  # s: the camera period at 20 Hz
VIO_KEYS = ("position_random_walk", "attitude_random_walk", "attitude_bias")


@dataclass(frozen=True)
class Sensors:
    """The rig's sensors (the scenario's ``[sensors]`` table).

    Attributes:
        odometry: ``"exact"`` (the true poses) or ``"vio"`` (each drone's drifting estimate).
        position_random_walk: each drone's position drift (m / sqrt(s), per axis) with ``"vio"``.
        attitude_random_walk: its attitude drift (deg / sqrt(s), per axis) with ``"vio"``.
        attitude_bias: a constant attitude error per drone (deg, about an axis drawn from the seed).
        baseline_noise: noise on the baseline length given to SfM as its scale (m, standard
            deviation per frame; the scenario's old ``odometry_noise``).
        frame_drop: the probability that one camera's frame is lost, each camera on its own; the
            pair is skipped when either is (a pair is lost with probability ``1 - (1 - p)^2``).
        image_noise: Gaussian sensor noise (grey levels, standard deviation).
        exposure_time: the exposure (s): the image is blurred along the drone's motion during it.
    """

    odometry: Literal["exact", "vio"] = "exact"
    position_random_walk: float = 0.0
    attitude_random_walk: float = 0.0
    attitude_bias: float = 0.0
    baseline_noise: float = 0.0
    frame_drop: float = 0.0
    image_noise: float = 0.0
    exposure_time: float = 0.0

    _RULES: typing.ClassVar[dict[str, Rule]] = {
        "odometry": (None, "'exact' or 'vio'"),
        "position_random_walk": (lambda v: 0 <= v <= MAX_RANDOM_WALK, f"a drift in [0, {MAX_RANDOM_WALK:g}] m/sqrt(s)"),
        "attitude_random_walk": (lambda v: 0 <= v <= MAX_RANDOM_WALK,
                                 f"a drift in [0, {MAX_RANDOM_WALK:g}] deg/sqrt(s)"),
        "attitude_bias": (lambda v: 0 <= v <= MAX_BIAS, f"a bias in [0, {MAX_BIAS:g}] deg"),
        "baseline_noise": (lambda v: v >= 0, "a finite standard deviation >= 0 (m)"),
        "frame_drop": (lambda v: 0 <= v < 1, "a probability in [0, 1)"),
        "image_noise": (lambda v: 0 <= v <= MAX_IMAGE_NOISE, f"a standard deviation in [0, {MAX_IMAGE_NOISE:g}] "
                                                             "grey levels"),
        "exposure_time": (lambda v: 0 <= v <= MAX_EXPOSURE, f"an exposure in [0, {MAX_EXPOSURE:g}] s"),
    }

    def __post_init__(self) -> None:
        validate(self, self._RULES, "sensors", self._relations)

    def _relations(self) -> list[Problem]:
        if self.odometry == "exact":
            return [Problem(f"sensors.{k}", getattr(self, k), "0 with odometry = 'exact' (a drift needs "
                            "odometry = 'vio')") for k in VIO_KEYS if getattr(self, k) != 0]
        return []

    @classmethod
    def typical(cls, **changes) -> Sensors:
        """The issue's realistic sensors: a VIO drifting 1 cm and 0.05 deg per sqrt(s), biased 0.5
        deg; 5% of the frames lost; 2 grey levels of noise; a 10 ms exposure."""
        return cls(**{"odometry": "vio", "position_random_walk": 0.01, "attitude_random_walk": 0.05,
                      "attitude_bias": 0.5, "frame_drop": 0.05, "image_noise": 2.0, "exposure_time": 0.01,
                      **changes})

    @property
    def images(self) -> bool:
        """Whether the frames differ from the rendered ones (noise or blur)."""
        return self.image_noise > 0 or self.exposure_time > 0

    @property
    def active(self) -> bool:
        """Whether anything differs from exact odometry and perfect frames (the baseline's noise aside)."""
        return self.odometry != "exact" or self.frame_drop > 0 or self.images
