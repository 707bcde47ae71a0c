"""The scenario's ``[sfm]`` table: how the structure-from-motion pipeline (``perception="sfm"``) maps.

The defaults are the pipeline as every figure in the README was measured with. The other choices
are measured by ``benchmarks/map_error_budget.py`` (README, "What limits the map") and become the
defaults with one rerun of the benchmarks behind those figures (docs/decisions.md).
"""

from __future__ import annotations

import typing
from dataclasses import dataclass
from typing import Literal

from flexrig_env.perception.dense import DenseConfig
from flexrig_env.perception.map import FUSIONS
from flexrig_env.validation import Rule, validate

RELATIVE_POSES = ("estimated", "odometry_position", "odometry")  # SfMPipeline's relative_pose


@dataclass(frozen=True)
class SfMOptions:
    """The pipeline's choices (the scenario's ``[sfm]`` table; :class:`~.pipeline.SfMPipeline`'s
    arguments of the same names).

    Attributes:
        map_fusion: how a voxel's points make its point: ``"mean"``, ``"inverse_variance"`` (each
            weighted by ``1 / sigma^2`` of its depth) or ``"information"``.
        relative_pose: ``"estimated"`` (each keyframe pair's pose from its images, the rotation
            held near odometry's corrected by the bias estimate), ``"odometry_position"`` (the
            translation's direction from odometry's relative position, for positions as good as
            motion capture) or ``"odometry"`` (odometry's pose as given).
        bias_trim: 0 (off) or a factor > 1: each leader-motion measurement of odometry's attitude
            bias solved again without the points whose error exceeds this many times the median.
        lone_edge: 1 (off) or a fraction in [0.5, 1): block matching leaves out the pixels whose
            window holds more than this fraction of its gradient energy in the horizontal
            gradient, a lone vertical edge (:attr:`.dense.DenseConfig.lone_edge`: the border
            bleeding at occluding contours).
        slanted: block-matched disparities refined where a slope along the image's columns
            explains the matching window better (:func:`.slant.refine_slanted`: the floor).
        max_depth: the farthest point mapped (m, along the left camera's axis; block matching
            stops at 8 m of its own, and below that at this): over a 1 m baseline a point's depth
            error grows as its depth squared.
    """

    map_fusion: Literal[FUSIONS] = "mean"
    relative_pose: Literal[RELATIVE_POSES] = "estimated"
    bias_trim: float = 0.0
    lone_edge: float = 1.0
    slanted: bool = False
    max_depth: float = 12.0

    _RULES: typing.ClassVar[dict[str, Rule]] = {
        "map_fusion": (None, " or ".join(repr(f) for f in FUSIONS)),
        "relative_pose": (None, " or ".join(repr(p) for p in RELATIVE_POSES)),
        "bias_trim": (lambda v: v == 0 or v > 1, "0 (off) or a factor > 1 of the median error"),
        "lone_edge": (lambda v: 0.5 <= v <= 1, "a fraction in [0.5, 1] (1: off)"),
        "max_depth": (lambda v: 3 < v <= 100, "a depth in (3, 100] m (beyond the nearest block-matched point, 3 m)"),
    }

    def __post_init__(self) -> None:
        validate(self, self._RULES, "sfm")

    def pipeline_kwargs(self) -> dict:
        """:class:`~.pipeline.SfMPipeline`'s keyword arguments for these choices."""
        return {"map_fusion": self.map_fusion, "relative_pose": self.relative_pose,
                "bias_trim": self.bias_trim or None, "max_depth": self.max_depth,
                "dense": DenseConfig(lone_edge=self.lone_edge, slanted=self.slanted)}
