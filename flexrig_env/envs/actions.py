"""Checking the actions of a step: a dict of one real (4,) array per active agent, finite; clipped to [-1, 1].

Bad input raises ``ValueError`` naming the agent and the problem before anything is written, so a
refused step changes nothing. Both step implementations (compiled and Python) call this module.
"""

from __future__ import annotations

from typing import Any

import numpy as np

ACTION_SIZE = 4
# Dtypes whose cast to float64 cannot overflow (longdouble can): the fast paths take only these.
FAST_DTYPES = frozenset(np.dtype(t) for t in (np.float64, np.float32, np.float16, np.int64, np.int32, np.int16,
                                                np.int8, np.uint8, np.uint16, np.uint32, np.uint64))


def fast_pair(actions: Any, agents: tuple[str, str]) -> tuple[np.ndarray, np.ndarray] | None:
    """The two arrays when ``actions`` is the common case (a dict of exactly the two agents' (4,)
    arrays of a safe dtype), else None; finiteness is left to the caller's (compiled) check."""
    if type(actions) is dict and len(actions) == 2:
        a0, a1 = actions.get(agents[0]), actions.get(agents[1])
        if (type(a0) is np.ndarray and type(a1) is np.ndarray and a0.shape == (ACTION_SIZE,)
                and a1.shape == (ACTION_SIZE,) and a0.dtype in FAST_DTYPES and a1.dtype in FAST_DTYPES):
            return a0, a1
    return None


def fast_rows(actions: Any, agents: list[str]) -> list[np.ndarray] | None:
    """:func:`fast_pair` for any number of agents: their (4,) arrays in agent order, or None."""
    if type(actions) is not dict or len(actions) != len(agents):
        return None
    rows = [actions.get(a) for a in agents]
    for r in rows:
        if not (type(r) is np.ndarray and r.shape == (ACTION_SIZE,) and r.dtype in FAST_DTYPES):
            return None
    return rows


def validate_actions(actions: Any, agents: list[str]) -> np.ndarray:
    """The actions as a (len(agents), 4) float64 array in agent order, clipped to [-1, 1]; raises on bad input."""
    if not isinstance(actions, dict):
        raise ValueError(f"actions must be a dict from agent to action, got {type(actions).__name__}")
    if len(actions) != len(agents) or any(a not in actions for a in agents):
        unknown = [a for a in actions if a not in agents]
        if unknown:
            raise ValueError(f"actions for unknown or finished agent(s) {unknown}; active agents are {agents}")
        missing = [a for a in agents if a not in actions]
        raise ValueError(f"no action for agent(s) {missing}; every active agent must act each step")
    raw = [actions[a] for a in agents]
    ok = all(type(r) is np.ndarray and r.dtype in FAST_DTYPES for r in raw)
    if ok:  # fast path: arrays whose cast to float64 is exact or rounds (never overflows)
        try:
            stacked = np.array(raw, dtype=np.float64)
            ok = stacked.shape == (len(agents), ACTION_SIZE) and bool(np.isfinite(stacked).all())
        except ValueError:  # ragged
            ok = False
    if not ok:
        for agent in agents:
            check_action(agent, actions[agent])
        stacked = np.array([np.asarray(actions[a]) for a in agents], dtype=np.float64)
    np.maximum(stacked, -1.0, out=stacked)
    return np.minimum(stacked, 1.0, out=stacked)


def check_action(agent: str, raw: Any, size: int = ACTION_SIZE) -> None:
    """Raise ``ValueError`` saying what is wrong with one agent's action of ``size`` entries (None
    when it is fine)."""
    try:
        a = np.asarray(raw)
    except Exception as exc:  # ragged sequences and the like
        raise ValueError(f"action for {agent!r} is not an array: {exc}") from None
    if a.dtype.kind not in "fiu":
        raise ValueError(f"action for {agent!r} has dtype {a.dtype}; expected a real number array")
    if a.shape != (size,):
        raise ValueError(f"action for {agent!r} has shape {a.shape}; expected ({size},)")
    if not np.isfinite(a).all():
        raise ValueError(f"action for {agent!r} contains NaN or Inf: {a.tolist()}")
    with np.errstate(over="ignore"):  # a longdouble beyond float64's range would become inf
        if not np.isfinite(a.astype(np.float64)).all():
            raise ValueError(f"action for {agent!r} holds values beyond float64's range: {a.tolist()}")
