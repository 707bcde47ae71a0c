"""Potential-based reward shaping for learning the follower's take-off and join.

The env's formation term, ``exp(-(e / 0.5 m)^2)``, is flat beyond about 1.5 m: a follower on the
floor 4.6 m from its slot (the paper's start) sees no gradient towards it. :class:`FormationShaping`
adds ``F = gamma * Phi(s') - Phi(s)`` to the follower's reward, with the potential

    Phi(s) = -(position * min(|p - p_slot|, max_distance) + attitude * angle(q_follower, q_leader))

(m and rad). Ng, Harada and Russell (ICML 1999) show that such a term leaves the optimal policies of
the discounted task unchanged while it guides exploration; its discounted sum over an episode is
``gamma^T Phi(s_T) - Phi(s_0)``. Their result takes the potential of a terminal state as zero. Here
a crash (``terminated``) keeps its state's potential, which adds a crash penalty of
``gamma^T |Phi(s_T)|`` growing with the distance from the slot (up to ``position * max_distance +
attitude * pi``, 13.6 with the take-off configs' weights, beside the env's safety weight of 10): a
changed task on purpose, so that crashing on the way costs more the farther it is from the slot.
A truncated episode is bootstrapped by the learner, as it should be.

``precision`` adds a second, non-potential term: ``precision * exp(-(|p - p_slot| / precision_scale)^2)``
per step, a reward for being at the slot that the env's 0.5 m formation scale hardly gives (it tells
5 cm from 10 cm by 0.03 per step). It changes the task on purpose: the issue's time to formation
counts from the moment the follower is within 5 cm, and this pays for getting there sooner.

A training device: evaluation and the benchmark score the env's own reward, and the sum of the
shaping terms is reported apart from it in ``info["shaping"]``.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium
import numpy as np


def attitude_angle(q: np.ndarray, p: np.ndarray) -> float:
    """The rotation angle (rad, in [0, pi]) between unit quaternions ``q`` and ``p`` (w, x, y, z)."""
    return 2.0 * math.acos(min(1.0, abs(float(np.dot(q, p)))))


class FormationShaping(gymnasium.Wrapper):
    """Adds the potential-based term above to the reward of ``FlexRig/Follower-v0``.

    Args:
        env: the follower's view (its ``info`` has ``position``, ``quaternion``, ``reference`` and
            ``partner``).
        position: weight of the slot distance in the potential (reward per m).
        attitude: weight of the attitude difference to the leader (reward per rad).
        gamma: the learner's discount factor (the shaping is policy-invariant only with it).
        max_distance: the distance (m) beyond which the potential is flat.
        precision: weight of the per-step reward for being at the slot (0: none).
        precision_scale: its distance scale (m).
    """

    def __init__(self, env: gymnasium.Env, position: float = 1.0, attitude: float = 0.5, gamma: float = 0.99,
                 max_distance: float = 6.0, precision: float = 0.0, precision_scale: float = 0.05) -> None:
        super().__init__(env)
        for name, value in (("position", position), ("attitude", attitude), ("max_distance", max_distance),
                            ("precision", precision)):
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"FormationShaping: {name} must be a finite number >= 0, got {value!r}")
        if not (math.isfinite(precision_scale) and precision_scale > 0):
            raise ValueError(f"FormationShaping: precision_scale must be a finite number > 0, got {precision_scale!r}")
        if not 0 < gamma <= 1:
            raise ValueError(f"FormationShaping: gamma must be in (0, 1], got {gamma!r}")
        self.position, self.attitude, self.gamma, self.max_distance = position, attitude, gamma, max_distance
        self.precision, self.precision_scale = precision, precision_scale
        self._potential = 0.0

    @staticmethod
    def distance(info: dict[str, Any]) -> float:
        """The follower's distance (m) to its slot."""
        return float(np.linalg.norm(np.asarray(info["position"]) - info["reference"]["position"]))

    def potential(self, info: dict[str, Any]) -> float:
        angle = attitude_angle(np.asarray(info["quaternion"]), np.asarray(info["partner"]["quaternion"]))
        return -(self.position * min(self.distance(info), self.max_distance) + self.attitude * angle)

    def reset(self, **kwargs: Any):
        obs, info = self.env.reset(**kwargs)
        self._potential = self.potential(info)
        return obs, info

    def step(self, action: Any):
        obs, reward, terminated, truncated, info = self.env.step(action)
        potential = self.potential(info)
        shaping = self.gamma * potential - self._potential
        if self.precision:
            shaping += self.precision * math.exp(-((self.distance(info) / self.precision_scale) ** 2))
        self._potential = potential
        return obs, float(reward) + shaping, terminated, truncated, {**info, "shaping": shaping}
