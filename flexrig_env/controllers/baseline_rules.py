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
