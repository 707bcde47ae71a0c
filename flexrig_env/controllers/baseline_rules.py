"""Where the leader's commanded baseline comes from (``baseline_control=True``): a rule or a high-level policy.

A *baseline rule* has ``reset()`` and ``__call__(observation, info) -> baseline`` (m). The env's
leader action then carries it as its fifth entry: :class:`BaselineEntry` appends it to whatever
four entries a drone controller computed, so that the MPC and the reference controller fly a
baseline-controlled env unchanged. ``baseline=`` of those policies takes a rule, a number (a
fixed baseline, m) or None (hold the scenario's baseline).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np


class FixedBaseline:
    """Always command ``baseline`` (m)."""

    def __init__(self, baseline: float) -> None:
        if isinstance(baseline, bool) or not isinstance(baseline, (int, float, np.integer, np.floating)) \
                or not math.isfinite(baseline) or baseline <= 0:
            raise ValueError(f"baseline = {baseline!r}: expected a finite number > 0 (m)")
        self.baseline = float(baseline)

    def reset(self) -> None:
        """Stateless."""

    def __call__(self, observation: Any, info: dict[str, Any]) -> float:
        return self.baseline


class HoldBaseline:
    """Command the baseline the episode started with (the scenario's)."""

    def __init__(self, formation) -> None:
        self.formation = formation
        self.baseline = formation.base

    def reset(self) -> None:
        self.baseline = self.formation.base

    def __call__(self, observation: Any, info: dict[str, Any]) -> float:
        return self.baseline


def required_baseline(depth: float, target: float, focal: float, params=None) -> float:
    """The smallest baseline (m) at which a surface seen face on at ``depth`` (m, ahead of the left
    camera) has the predicted error ``target`` (m) under the stereo error model
    (:func:`~flexrig_env.perception.predicted.stereo_error`, ``focal`` in px); the baseline of the
    least error, ``depth``, where no baseline reaches the target.

    With the right ray's range ``r = sqrt(z^2 + b^2)`` and the parallax's sine ``b / r``, the model's
    error along the ray is ``(z^2 + b^2) dphi / b``; set to ``a = sqrt(target^2 - floor^2)``, that is
    ``dphi b^2 - a b + dphi z^2 = 0``, whose smaller root is the answer.
    """
    from flexrig_env.perception.predicted import CALIBRATED

    p = params or CALIBRATED
    dphi = math.sqrt(2.0 * (p.pixel_sigma / focal) ** 2 + math.radians(p.rotation_sigma_deg) ** 2)
    a2 = target * target - p.floor_sigma ** 2
    if a2 <= 0:
        return float(depth)
    a = math.sqrt(a2)
    disc = a * a - 4.0 * dphi * dphi * depth * depth
    if disc < 0:
        return float(depth)
    return (a - math.sqrt(disc)) / (2.0 * dphi)


class AdaptiveBaseline:
    """The baseline that keeps the predicted error of the median-depth surface at ``target_error``.

    Reads ``info["scene_depth"]`` (the env's, with ``perception="predicted"`` or ``"sfm"``:
    quantiles of the depth the leader's camera sees) and commands :func:`required_baseline` of its
    ``median``: the baseline grows with the square of the depth (the textbook ``z^2 sigma / (f b)``)
    until the model's error stops falling. The env clips it into ``baseline_range`` and limits its
    rate; while nothing is seen the last command holds.

    Args:
        env: the env (or a view, or its description) whose camera the model's focal length is read from.
        target_error: the predicted error (m) to hold; 2 cm by default (a point then lies within the
            5 cm of the completeness test with a chance of 0.99 under the model's normal part).
        quantile: ``"median"``, ``"near"`` or ``"far"`` (which depth to hold the error at).
    """

    def __init__(self, env: Any, target_error: float = 0.02, quantile: str = "median") -> None:
        from flexrig_env.envs.description import EnvDescription

        d = EnvDescription.of(env)
        if not (isinstance(target_error, (int, float)) and math.isfinite(target_error) and target_error > 0):
            raise ValueError(f"target_error = {target_error!r}: expected a finite error > 0 (m)")
        if quantile not in ("near", "median", "far"):
            raise ValueError(f"quantile = {quantile!r}: expected 'near', 'median' or 'far'")
        self.focal = float(d.camera.intrinsics[0, 0])
        self.target_error, self.quantile = float(target_error), quantile
        self.formation = d.formation
        self.reset()

    def reset(self) -> None:
        self.baseline = self.formation.base

    def __call__(self, observation: Any, info: dict[str, Any]) -> float:
        depth = info.get("scene_depth")
        if depth is None:
            raise ValueError("AdaptiveBaseline reads info['scene_depth']: fly it in an env made with "
                             "perception='predicted' or 'sfm'")
        if depth["seen"] > 0:
            self.baseline = required_baseline(depth[self.quantile], self.target_error, self.focal)
        return self.baseline


def as_rule(rule: Any, formation) -> Any:
    """A rule from ``rule``: a rule as it is, a number as :class:`FixedBaseline`, None as :class:`HoldBaseline`."""
    if rule is None:
        return HoldBaseline(formation)
    if isinstance(rule, (int, float, np.integer, np.floating)) and not isinstance(rule, bool):
        return FixedBaseline(rule)
    if not (callable(rule) and callable(getattr(rule, "reset", None))):
        raise ValueError(f"baseline = {rule!r}: expected None, a number (m) or a rule with reset() and "
                         "__call__(observation, info) -> baseline")
    return rule


class BaselineEntry:
    """The fifth action entry of ``agent`` in the env described by ``description``: ``rule``'s
    baseline encoded onto [-1, 1] for the leader of a baseline-controlled env; nothing otherwise."""

    def __init__(self, description, agent: str, rule: Any = None) -> None:
        command = description.baseline_command
        self.command = command if command is not None and agent == command.leader else None
        self.rule = as_rule(rule, description.formation) if self.command is not None else None
        if self.command is None and rule is not None:
            raise ValueError(f"baseline = {rule!r} given for {agent!r}, but only the leader of an env made with "
                             "baseline_control=True commands the baseline")

    def reset(self) -> None:
        if self.rule is not None:
            self.rule.reset()

    def append(self, action: np.ndarray, observation: Any, info: dict[str, Any]) -> np.ndarray:
        """``action`` with the commanded baseline's entry after it (``action`` itself when none)."""
        if self.command is None:
            return action
        baseline = self.rule(observation, info)
        if not (isinstance(baseline, (int, float, np.integer, np.floating)) and math.isfinite(baseline)):
            raise ValueError(f"the baseline rule {self.rule!r} returned {baseline!r}; expected a finite number (m)")
        entry = self.command.encode(baseline)
        return np.append(action, np.asarray(entry, dtype=action.dtype))
