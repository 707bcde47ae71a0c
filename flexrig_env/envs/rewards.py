"""Reward terms as pure functions. The env reports each term unweighted in
``infos[agent]["reward_terms"]`` and its reward is ``sum(weights[k] * terms[k])``."""

from __future__ import annotations

import math
from dataclasses import dataclass

from flexrig_env.validation import validate

FORMATION_SCALE = 0.5  # m: formation term is exp(-(error / scale)^2)
ATTITUDE_SCALE = 0.2  # rad: attitude term is exp(-(angle / scale)^2)


@dataclass(frozen=True)
class RewardWeights:
    """Weight of each reward term; every term is also reported unweighted.

    Attributes:
        formation: tracking of the agent's own reference position (the leader's path, the
            follower's slot at the baseline beside the leader); term in (0, 1].
        attitude: the paper's vision constraint: the leader's orientation against its reference
            orientation, the follower's against the leader's; term in (0, 1].
        overlap: geometric field-of-view overlap of the two cameras, shared by both agents; [0, 1].
        safety: -1 on a crash, leaving the flight volume or divergence, and -(1 - d / d_safe) when
            the drones are closer than ``d_safe``; term in [-2, 0].
        coverage, match_overlap: the map terms, present only with ``perception="sfm"``; [0, 1].
        predicted_coverage, predicted_error: the predicted map's terms, present only with
            ``perception="predicted"``; [0, 1] each. ``predicted_error`` is a penalty (the
            keyframe's mean predicted error over 5 cm, at most 1): its weight is negative.
    """

    formation: float = 1.0
    attitude: float = 0.5
    overlap: float = 0.5
    safety: float = 10.0
    coverage: float = 0.5
    match_overlap: float = 0.5
    predicted_coverage: float = 1.0
    predicted_error: float = -0.5

    def __post_init__(self) -> None:
        validate(self, {}, "reward_weights")

    def total(self, terms: dict[str, float]) -> float:
        """The weighted sum of the terms present (the four base terms, and the map terms with SfM or
        the predicted map)."""
        value = (self.formation * terms["formation"] + self.attitude * terms["attitude"]
                 + self.overlap * terms["overlap"] + self.safety * terms["safety"])
        if len(terms) > 4:
            if "coverage" in terms:
                value += self.coverage * terms["coverage"] + self.match_overlap * terms["match_overlap"]
            else:
                value += (self.predicted_coverage * terms["predicted_coverage"]
                          + self.predicted_error * terms["predicted_error"])
        return float(value)


def formation_term(position_error: float) -> float:
    return math.exp(-((position_error / FORMATION_SCALE) ** 2))


def attitude_term(angle: float) -> float:
    return math.exp(-((angle / ATTITUDE_SCALE) ** 2))


def safety_term(failed: bool, partner_distance: float, safe_distance: float) -> float:
    proximity = max(0.0, 1.0 - partner_distance / safe_distance) if safe_distance > 0 else 0.0
    return -(1.0 if failed else 0.0) - proximity
