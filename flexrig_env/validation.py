"""Checks of user input: each value named by its key, every problem of one input reported at once.

Scenarios (``flexrig_env.scenario``), the physical parameters (``flexrig_env.params``) and the env's
keyword arguments go through the same conversions here, whether they come from Python or from a
TOML file, so that both give the same messages: ``path.heading = nan: expected a finite angle in
radians``. Numbers are Python or NumPy numbers (never ``bool``); floats must be finite; integers
must be integers (``1.7`` cubes is refused, not truncated); arrays are lists, tuples or 1-D NumPy
arrays of the right length. A :class:`ConfigError` (a ``ValueError``) lists every :class:`Problem`.
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
import functools
import math
import types
import typing
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np


@dataclass(frozen=True)
class Problem:
    """One bad value: its key (``world.columns[0][2]``), the value, and what was expected."""

    key: str
    value: Any
    expected: str
    text: str | None = None  # a whole message instead of "key = value: expected ..."

    def __str__(self) -> str:
        return self.text or f"{self.key} = {show(self.value)}: expected {self.expected}"

    def under(self, prefix: str) -> Problem:
        """The same problem with its key inside table ``prefix`` (unless it already is)."""
        if not prefix or self.key == prefix or self.key.startswith(prefix + "."):
            return self
        text = self.text.replace(f"'{self.key}'", f"'{prefix}.{self.key}'") if self.text else None
        return dataclasses.replace(self, key=f"{prefix}.{self.key}", text=text)


class ConfigError(ValueError):
    """Bad input, with every problem found (``.problems``); its message names each key."""

    def __init__(self, problems: list[Problem], context: str | None = None) -> None:
        self.problems = list(problems)
        self.context = context
        body = "; ".join(str(p) for p in self.problems)
        if len(self.problems) > 1:
            body = f"{len(self.problems)} problems: {body}"
        super().__init__(f"{context}: {body}" if context else body)


def raise_if_any(problems: list[Problem], context: str | None = None) -> None:
    if problems:
        raise ConfigError(problems, context)


def show(value: Any) -> str:
    """``repr`` with NumPy scalars and arrays as plain Python values (``nan``, not ``np.float64(nan)``)."""
    if isinstance(value, np.ndarray):
        value = value.tolist()
    elif isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, (list, tuple)):
        inner = ", ".join(show(v) for v in value)
        return f"[{inner}]" if isinstance(value, list) else f"({inner}{',' if len(value) == 1 else ''})"
    return repr(value)


# -- scalars ----------------------------------------------------------------------------------------
def is_real(value: Any) -> bool:
    """A Python or NumPy integer or float, not a bool."""
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))


def is_integer(value: Any) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def real(value: Any, key: str, expected: str = "a finite number",
         check: Callable[[float], bool] | None = None) -> float:
    """``value`` as a finite float; raises :class:`ConfigError` naming ``key`` otherwise."""
    if not is_real(value) or not math.isfinite(float(value)) or (check is not None and not check(float(value))):
        raise ConfigError([Problem(key, value, expected)])
    return float(value)


def integer(value: Any, key: str, expected: str = "an integer", check: Callable[[int], bool] | None = None) -> int:
    if not is_integer(value) or (check is not None and not check(int(value))):
        raise ConfigError([Problem(key, value, expected)])
    return int(value)


# -- typed fields -----------------------------------------------------------------------------------
def coerce(tp: Any, value: Any, key: str, expected: str | None = None) -> Any:
    """``value`` converted to the annotated type ``tp`` (float, int, str, bool, a Literal, a tuple,
    a union, a dataclass); raises :class:`ConfigError` with every problem found."""
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if isinstance(value, dict):
            return from_plain(tp, value, key)
        raise ConfigError([Problem(key, value, expected or f"a {tp.__name__} or a table")])
    if origin is Literal:
        allowed = typing.get_args(tp)
        if not isinstance(value, str) or value not in allowed:
            raise ConfigError([Problem(key, value, expected or f"one of {list(allowed)}")])
        return str(value)
    if origin in (typing.Union, types.UnionType):
        errors: list[Problem] = []
        for arg in typing.get_args(tp):
            if arg is type(None):
                if value is None:
                    return None
                continue
            try:
                return coerce(arg, value, key, expected)
            except ConfigError as exc:
                errors += exc.problems
        raise ConfigError(errors[:1])
    if origin is tuple:
        args = typing.get_args(tp)
        if isinstance(value, np.ndarray) and value.ndim == 1:
            value = value.tolist()
        if not isinstance(value, (list, tuple)):
            raise ConfigError([Problem(key, value, expected or "an array")])
        if len(args) == 2 and args[1] is Ellipsis:
            args = (args[0],) * len(value)
        elif len(value) != len(args):
            raise ConfigError([Problem(key, value, expected or f"{len(args)} entries")])
        out, problems = [], []
        for i, (arg, v) in enumerate(zip(args, value)):
            try:
                out.append(coerce(arg, v, f"{key}[{i}]"))
            except ConfigError as exc:
                problems += exc.problems
        if problems:
            # the field's own expectation reads better than an entry's generic one
            raise ConfigError([Problem(key, value, expected)] if expected else problems)
        return tuple(out)
    if tp is float:
        return real(value, key, expected or "a finite number")
    if tp is int:
        return integer(value, key, expected or "an integer")
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError([Problem(key, value, expected or "a string")])
        return str(value)
    if tp is bool:
        if not isinstance(value, (bool, np.bool_)):
            raise ConfigError([Problem(key, value, expected or "true or false")])
        return bool(value)
    raise TypeError(f"no conversion for {tp!r} at {key}")  # a programming error, not user input


Rule = tuple[Callable[[Any], bool] | None, str]
"""A field's range check on its converted value (or None) and what is expected of it."""


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


_FIELDS_ONLY: contextvars.ContextVar[bool] = contextvars.ContextVar("fields_only", default=False)


@contextlib.contextmanager
def fields_only() -> Iterator[None]:
    """Within: :func:`validate` checks fields but skips relations between them (used while another
    part of the same input is already known to be bad, so that its defaults cause no false alarms)."""
    token = _FIELDS_ONLY.set(True)
    try:
        yield
    finally:
        _FIELDS_ONLY.reset(token)


def validate(obj: Any, rules: dict[str, Rule], prefix: str = "",
             relations: Callable[[], list[Problem]] | None = None) -> None:
    """Convert every field of the frozen dataclass ``obj`` to its annotated type in place, check
    ``rules``, then (when every field is fine) ``relations``; raises with all problems found."""
    problems: list[Problem] = []
    hints = _hints(type(obj))
    for f in dataclasses.fields(obj):
        raw = getattr(obj, f.name)
        check, expected = rules.get(f.name, (None, None))
        key = f"{prefix}.{f.name}" if prefix else f.name
        try:
            value = coerce(hints[f.name], raw, key, expected)
        except ConfigError as exc:
            problems += [p.under(prefix) for p in exc.problems]
            continue
        if check is not None and not check(value):
            problems.append(Problem(key, value, expected))
            continue
        object.__setattr__(obj, f.name, value)
    if not problems and relations is not None and not _FIELDS_ONLY.get():
        problems += relations()
    raise_if_any(problems)


def from_plain(cls: type, data: Any, where: str = "", base: Any = None) -> Any:
    """A dataclass ``cls`` from nested dicts (a TOML table). Keys missing take their value from
    ``base`` (an instance; default: the class's defaults). Raises with every problem of the table."""
    if isinstance(data, cls):
        return data
    if not isinstance(data, dict):
        raise ConfigError([Problem(where or "scenario", data, "a table")])
    hints = _hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    problems: list[Problem] = []
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        full = f"{where}.{key}" if where else str(key)
        if key not in fields:
            problems.append(Problem(full, value, "", text=f"unknown key {full!r}; expected one of {sorted(fields)}"))
            continue
        tp = hints[key]
        if dataclasses.is_dataclass(tp) and isinstance(value, dict):
            nested_base = getattr(base, key) if base is not None else field_default(fields[key])
            try:
                kwargs[key] = from_plain(tp, value, full, nested_base)
            except ConfigError as exc:
                problems += [p.under(full) for p in exc.problems]
        else:
            kwargs[key] = value  # the constructor converts and checks it
    if base is not None:
        kwargs = {**{name: getattr(base, name) for name in fields if name not in kwargs}, **kwargs}
    missing = [name for name, f in fields.items() if name not in kwargs and f.init and _required(f)]
    for name in missing:
        full = f"{where}.{name}" if where else name
        problems.append(Problem(full, None, "", text=f"missing key {full!r} (a {cls.__name__} has no default for it)"))
    if missing:
        raise_if_any(problems)
    try:
        with fields_only() if problems else contextlib.nullcontext():
            obj = cls(**kwargs)
    except ConfigError as exc:
        problems += [p.under(where) for p in exc.problems]
    raise_if_any(problems)
    return obj


def _required(f: dataclasses.Field) -> bool:
    return f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING


def field_default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


def to_plain(obj: Any) -> Any:
    """Nested dicts and lists of a dataclass tree (what :func:`from_plain` reads back)."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple):
        return [to_plain(v) for v in obj]
    return obj
