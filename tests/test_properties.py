"""Property-based tests (Hypothesis): arbitrary input never crashes the env or the scenario loader.

- ``env.step`` with arbitrary actions, on both step kernels and all three action types: an action
  that cannot be flown (non-finite, wrong shape or dtype, not an array, missing or extra agents, not
  a dict, before ``reset``, after the episode's end) raises ``ValueError`` or ``RuntimeError`` with a
  message naming the problem and changes nothing (qpos, qvel, time, ctrl; and no hidden state: the
  accepted calls replayed alone from the same seed give the same results bit for bit); an action
  that can be flown gives a valid step (finite observations inside the observation space, finite
  float rewards, bool flags).
- ``Scenario.from_dict`` on arbitrary TOML-like dicts: either a valid scenario (every number finite,
  every given value kept as given, a TOML round trip that gives it back) or a ``ValueError`` whose
  message names a key. A valid scenario is one that can be flown: its leader's reference is
  finite and no faster than ``params.MAX_SPEED`` over the whole duration.

The profiles are in conftest.py: ``ci`` (default, a few seconds) and ``large``
(the scenario property runs ten times the profile's examples: a dict costs a millisecond)
(``HYPOTHESIS_PROFILE=large``, or ``python benchmarks/fuzz.py``, which records the counts). The envs
are built once per module (2.4 s each with the default world's textures, 0.4 s with 16 px ones:
textures play no part in a step's input checks) and reset per example.
"""

from __future__ import annotations

import dataclasses
import math
import re
import sys
import types
import typing
from collections import Counter, OrderedDict
from typing import Any

import numpy as np
import pytest
from hypothesis import assume, given, note, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import flexrig_env
from flexrig_env import params
from flexrig_env.scenario import Scenario

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

AGENTS = ("leader", "follower")
KERNELS = ("c", "python")
ACTION_TYPES = ("thrust_torque", "rotor_speeds", "thrust_rates")
MAX_CYCLES = 20  # short episodes: sequences of calls reach the end (truncation) often
MAX_SPEED = getattr(params, "MAX_SPEED", 30.0)  # m/s: the bound of the observations' speeds
COUNTS: Counter = Counter()  # what the properties exercised (read by benchmarks/fuzz.py)

# -- the envs: built once per module -------------------------------------------------------------
_ENVS: dict[tuple[str, str, bool], Any] = {}


def _scenario() -> Scenario:
    sc = Scenario()
    return dataclasses.replace(sc, world=dataclasses.replace(sc.world, texture_size=16))


def _env(kernel: str, action_type: str, fresh: bool = False):
    """The module's env of this kernel and action type; ``fresh=True``: one that is never reset."""
    key = (kernel, action_type, fresh)
    if key not in _ENVS:
        env = flexrig_env.parallel_env(scenario=_scenario(), step_kernel=kernel, action_type=action_type,
                                       max_cycles=MAX_CYCLES)
        assert env.step_kernel == kernel, env.step_kernel_status
        _ENVS[key] = env
    return _ENVS[key]


def _state(env) -> tuple:
    d = env.data
    return d.qpos.copy(), d.qvel.copy(), float(d.time), d.ctrl.copy(), list(env.agents)


def _assert_same_state(before: tuple, after: tuple) -> None:
    for name, b, a in zip(("qpos", "qvel", "time", "ctrl", "agents"), before, after):
        if isinstance(b, np.ndarray):
            assert np.array_equal(a, b, equal_nan=True), f"{name} changed by a rejected step"
        else:
            assert a == b, f"{name} changed by a rejected step: {b!r} -> {a!r}"


# -- action strategies ----------------------------------------------------------------------------
# Each per-agent value comes with its expectation: "ok" (must be accepted), "bad" (must be refused
# with a message holding one of the keywords) or "either" (a defensible value either way: refused
# with one of the keywords, or flown).
OK, BAD, EITHER = "ok", "bad", "either"
REAL_DTYPES = [np.dtype(t) for t in ("<f8", "<f4", "<f2", "<i8", "<i4", "<i2", "i1", "u1", "<u2", "<u4", "<u8",
                                     ">f8", ">f4", ">i4", np.longdouble)]
FLOAT_DTYPES = [d for d in REAL_DTYPES if d.kind == "f"]
LONGDOUBLE_WIDER = bool(np.isfinite(np.longdouble("1e4000")))  # x86-64: 80-bit extended precision


def _finite_elements(dtype: np.dtype) -> st.SearchStrategy:
    if dtype.kind == "f":
        width = min(64, 8 * dtype.itemsize)
        return st.floats(allow_nan=False, allow_infinity=False, width=width)
    return hnp.from_dtype(dtype)


@st.composite
def finite_arrays(draw, shape) -> np.ndarray:
    dtype = draw(st.sampled_from(REAL_DTYPES))
    return draw(hnp.arrays(dtype, shape, elements=_finite_elements(dtype)))


@st.composite
def non_finite_arrays(draw) -> np.ndarray:
    dtype = draw(st.sampled_from(FLOAT_DTYPES))
    a = draw(hnp.arrays(dtype, 4, elements=_finite_elements(dtype)))
    bad = draw(st.lists(st.integers(0, 3), min_size=1, max_size=4, unique=True))
    for i in bad:
        a[i] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
    return a


@st.composite
def strided(draw) -> np.ndarray:  # a non-contiguous view
    return draw(finite_arrays((8,)))[::2]


@st.composite
def huge_longdoubles(draw) -> np.ndarray:  # finite as longdouble, beyond float64's range
    a = np.zeros(4, np.longdouble)
    a[draw(st.integers(0, 3))] = np.longdouble(draw(st.sampled_from(["1e4000", "-1e4000", "1e309"])))
    return a


SCALARS = st.one_of(st.floats(), st.integers(-10, 10), st.none(), st.text(max_size=4), st.binary(max_size=4))


def action_values() -> st.SearchStrategy:
    """(value, expectation, keywords) for one agent's action."""
    finite_py = st.floats(allow_nan=False, allow_infinity=False)
    small_ints = st.integers(-(2 ** 53), 2 ** 53)
    choices = [
        finite_arrays((4,)).map(lambda a: (a, OK, ())),
        strided().map(lambda a: (a, OK, ())),
        st.lists(st.one_of(finite_py, small_ints), min_size=4, max_size=4).map(lambda v: (v, OK, ())),
        st.tuples(finite_py, finite_py, small_ints, finite_py).map(lambda v: (v, OK, ())),
        non_finite_arrays().map(lambda a: (a, BAD, ("NaN or Inf",))),
        st.lists(st.one_of(finite_py, st.sampled_from([math.nan, math.inf, -math.inf])), min_size=4, max_size=4)
        .filter(lambda v: not all(math.isfinite(x) for x in v)).map(lambda v: (v, BAD, ("NaN or Inf",))),
        st.sampled_from([(), (0,), (1,), (3,), (5,), (8,), (2, 4), (4, 1), (1, 4), (2, 2)])
        .flatmap(finite_arrays).map(lambda a: (a, BAD, ("shape",))),
        st.lists(finite_py, min_size=0, max_size=7).filter(lambda v: len(v) != 4).map(lambda v: (v, BAD, ("shape",))),
        hnp.arrays(st.sampled_from([np.dtype(bool), np.dtype(complex), np.dtype("U3"), np.dtype("S2"),
                                    np.dtype("datetime64[s]"), np.dtype("timedelta64[s]"),
                                    np.dtype([("a", "f8"), ("b", "i4")])]), 4)
        .map(lambda a: (a, BAD, ("dtype",))),
        st.lists(st.booleans(), min_size=4, max_size=4).map(lambda v: (v, BAD, ("dtype",))),
        st.tuples(st.one_of(st.none(), st.text(max_size=3)), finite_py, finite_py, finite_py)
        .map(lambda v: (list(v), BAD, ("dtype",))),
        st.lists(st.lists(finite_py, min_size=1, max_size=3), min_size=2, max_size=4)
        .filter(lambda v: len({len(x) for x in v}) > 1).map(lambda v: (v, BAD, ("not an array", "shape"))),
        SCALARS.map(lambda v: (v, BAD, ("shape", "dtype"))),
        st.sampled_from([{}, {"x": 1.0}, set(), object()]).map(lambda v: (v, BAD, ("shape", "dtype", "not an array"))),
        # Numbers all right in themselves, in containers NumPy makes object arrays of: refusing them is fair.
        st.lists(finite_py, min_size=4, max_size=4).map(lambda v: (np.array(v, dtype=object), EITHER, ("dtype",))),
        st.tuples(st.integers(2 ** 64, 2 ** 80), finite_py, finite_py, finite_py)
        .map(lambda v: (list(v), EITHER, ("dtype", "range"))),
    ]
    if LONGDOUBLE_WIDER:
        choices.append(huge_longdoubles().map(lambda a: (a, BAD, ("range",))))
    return st.one_of(choices)


def ok_values() -> st.SearchStrategy:
    return st.one_of(finite_arrays((4,)), st.lists(st.floats(-2, 2), min_size=4, max_size=4))


EXTRA_KEYS = st.one_of(st.sampled_from(["drone3", "Leader", "follower ", "", "agent_0"]), st.integers(-3, 3),
                       st.none(), st.tuples(st.integers(0, 2)))


@st.composite
def calls(draw) -> tuple:
    """One call of ``env.step``: ("finish",) flies valid actions to the episode's end; otherwise
    ("step", actions, expectation, keywords by agent or for the dict)."""
    kind = draw(st.sampled_from(["valid", "valid", "fuzzed", "fuzzed", "fuzzed", "keys", "not_a_dict", "finish"]))
    if kind == "finish":
        return ("finish",)
    if kind == "valid":
        d = {a: draw(ok_values()) for a in AGENTS}
        return ("step", d, OK, {})
    if kind == "not_a_dict":
        v = draw(st.one_of(st.lists(ok_values(), max_size=3), ok_values().map(tuple), st.none(), finite_arrays((2, 4)),
                           st.text(max_size=5), st.integers()))
        return ("step", v, BAD, {None: ("dict",)})
    if kind == "keys":  # missing or extra agents; the values themselves are fine
        present = draw(st.lists(st.sampled_from(AGENTS), unique=True, max_size=2))
        extra = draw(st.lists(EXTRA_KEYS, unique=True, max_size=2))
        assume(len(present) < 2 or extra)
        d = {a: draw(ok_values()) for a in present}
        for k in extra:
            d[k] = draw(ok_values())
        keywords = (("unknown",) if extra else ()) + (("no action",) if len(present) < 2 else ())
        return ("step", d, BAD, {None: keywords, "extra": tuple(extra), "missing": tuple(set(AGENTS) - set(present))})
    values = {a: draw(action_values()) for a in AGENTS}
    d: dict = {a: values[a][0] for a in AGENTS}
    if draw(st.booleans()):  # the other order of keys, and a dict subclass
        d = OrderedDict((a, d[a]) for a in reversed(AGENTS))
    expectations = {values[a][1] for a in AGENTS}
    expect = BAD if BAD in expectations else EITHER if EITHER in expectations else OK
    return ("step", d, expect, {a: (values[a][1], values[a][2]) for a in AGENTS})


def _hover(env) -> dict:
    return {a: np.zeros(4, np.float32) for a in env.agents}


def _check_accepted(env, agents, out) -> None:
    obs, rewards, terminations, truncations, infos = out
    assert set(obs) == set(rewards) == set(terminations) == set(truncations) == set(infos) == set(agents)
    for a in agents:
        assert np.all(np.isfinite(obs[a])), f"non-finite observation of {a}: {obs[a]}"
        assert env.observation_space(a).contains(obs[a]), f"observation of {a} outside its space: {obs[a]}"
        assert type(rewards[a]) is float and math.isfinite(rewards[a]), rewards[a]
        assert type(terminations[a]) is bool and type(truncations[a]) is bool


def _check_refusal(exc: Exception, expect: str, detail: dict) -> None:
    msg = str(exc)
    assert isinstance(exc, ValueError), f"{type(exc).__name__} instead of ValueError: {msg}"
    if None in detail:  # a dict-level problem
        assert any(k in msg for k in detail[None]), f"message {msg!r} names none of {detail[None]}"
        named = [repr(k) for k in detail.get("extra", ())] + [repr(k) for k in detail.get("missing", ())]
        assert not named or any(n in msg for n in named), f"message {msg!r} names none of {named}"
        return
    culprits = [a for a, (e, _) in detail.items() if e != OK]
    assert any(repr(a) in msg and any(k in msg for k in detail[a][1]) for a in culprits), (
        f"message {msg!r} names none of the bad agents {culprits} with its problem")


def _replay(env, seed: int, accepted: list) -> None:
    """The accepted calls alone, from the same seed, give the same results: a refused call left no trace."""
    env.reset(seed=seed)
    for actions, expected in accepted:
        out = env.step(actions)
        for got, want in zip(out, expected):
            for a in want:
                if isinstance(want[a], np.ndarray):
                    assert np.array_equal(got[a], want[a]), f"replay differs for {a}"
                elif not isinstance(want[a], dict):
                    assert got[a] == want[a], f"replay differs for {a}: {got[a]!r} vs {want[a]!r}"


@pytest.mark.parametrize("action_type", ACTION_TYPES)
@pytest.mark.parametrize("kernel", KERNELS)
@given(seed=st.integers(0, 2 ** 32 - 1), sequence=st.lists(calls(), min_size=1, max_size=10))
def test_step_refuses_bad_actions_and_flies_good_ones(kernel, action_type, seed, sequence):
    env = _env(kernel, action_type)
    env.reset(seed=seed)
    accepted = []
    for call in sequence:
        if call[0] == "finish":
            while env.agents:
                actions = _hover(env)
                out = env.step(actions)
                accepted.append((actions, out))
                COUNTS["step accepted"] += 1
            continue
        _, actions, expect, detail = call
        note(f"actions={actions!r} expect={expect}")
        before = _state(env)
        agents = list(env.agents)
        try:
            out = env.step(actions)
        except (ValueError, RuntimeError) as exc:
            if not agents:  # after the end: the end is the problem, whatever the actions
                assert isinstance(exc, RuntimeError) and "reset" in str(exc), repr(exc)
                COUNTS["step refused after the end"] += 1
            else:
                assert expect != OK, f"a valid action refused: {exc!r}"
                _check_refusal(exc, expect, detail)
                COUNTS["step refused"] += 1
            _assert_same_state(before, _state(env))
            continue
        assert agents, "a step after the episode's end was accepted"
        assert expect != BAD, f"a bad action was flown: {actions!r}"
        _check_accepted(env, agents, out)
        accepted.append((actions, out))
        COUNTS["step accepted"] += 1
    COUNTS["step sequences"] += 1
    _replay(env, seed, accepted)


@pytest.mark.parametrize("action_type", ACTION_TYPES)
@pytest.mark.parametrize("kernel", KERNELS)
@given(call=calls())
def test_step_before_reset_is_refused(kernel, action_type, call):
    env = _env(kernel, action_type, fresh=True)
    actions = _hover(env) if call[0] == "finish" else call[1]
    before = _state(env)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(actions)
    _assert_same_state(before, _state(env))
    COUNTS["step refused before reset"] += 1


# -- scenarios from arbitrary TOML-like dicts -----------------------------------------------------
def _schema(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls)


DEFAULTS = Scenario().to_dict()


def _paths(cls, default: Any, prefix: str = "") -> tuple[list, list]:
    """(leaf paths with their type and default, table paths) of the scenario's schema."""
    leaves, tables = [], []
    for f in dataclasses.fields(cls):
        path = f"{prefix}.{f.name}" if prefix else f.name
        tp = _schema(cls)[f.name]
        sub = default.get(f.name) if isinstance(default, dict) else None
        if dataclasses.is_dataclass(tp):
            tables.append(path)
            more_leaves, more_tables = _paths(tp, sub, path)
            leaves += more_leaves
            tables += more_tables
        else:
            leaves.append((path, tp, sub))
    return leaves, tables


LEAVES, TABLES = _paths(Scenario, DEFAULTS)
KEY_PATHS = sorted({p for p, _, _ in LEAVES} | set(TABLES), key=len, reverse=True)

TOML_SCALARS = st.one_of(st.text(max_size=8), st.integers(-(2 ** 63), 2 ** 63 - 1), st.floats(), st.booleans(),
                         st.datetimes(), st.dates(), st.times())
TOML_VALUES = st.recursive(TOML_SCALARS, lambda inner: st.one_of(
    st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=6), inner, max_size=3)), max_leaves=8)


def _floats_near(default: Any) -> st.SearchStrategy:
    d = float(default) if isinstance(default, (int, float)) and not isinstance(default, bool) else 1.0
    return st.one_of(st.just(d), st.floats(-0.5, 0.5).map(lambda u: d * (1 + u)), st.integers(-3, 3),
                     st.sampled_from([0.0, -d, 1e-12, -1e-12, 1e12, -1e12, 1e308, math.nan, math.inf, -math.inf]),
                     st.floats())


def _ints_near(default: Any) -> st.SearchStrategy:
    d = default if isinstance(default, int) and not isinstance(default, bool) else 1
    return st.one_of(st.just(d), st.integers(d - 3, d + 3), st.integers(-(2 ** 63), 2 ** 63 - 1),
                     st.floats(-10, 10))


def _value(tp: Any, default: Any) -> st.SearchStrategy:
    """Values for a key of type ``tp``: mostly of its type and near its default, sometimes any TOML value."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if dataclasses.is_dataclass(tp):
        return _table(tp, default if isinstance(default, dict) else {})
    if origin in (typing.Union, getattr(types, "UnionType", typing.Union)):
        return st.one_of([_value(a, default) for a in args if a is not type(None)])
    if origin is typing.Literal:
        typed = st.one_of(st.sampled_from(args), st.text(max_size=8))
    elif origin is tuple and len(args) == 2 and args[1] is Ellipsis:
        item = default[0] if isinstance(default, (list, tuple)) and default else None
        typed = st.lists(_value(args[0], item), max_size=4)
    elif origin is tuple:
        fits = isinstance(default, (list, tuple)) and len(default) == len(args)
        parts = list(default) if fits else [None] * len(args)
        exact = st.tuples(*[_value(a, p) for a, p in zip(args, parts)]).map(list)
        typed = st.one_of(exact, exact, st.lists(_value(args[0], parts[0]), max_size=len(args) + 1))
    elif tp is float:
        typed = _floats_near(default)
    elif tp is int:
        typed = _ints_near(default)
    elif tp is bool:
        typed = st.booleans()
    elif tp is str:
        typed = st.one_of(st.just(default) if isinstance(default, str) else st.nothing(), st.text(max_size=12))
    else:
        typed = st.nothing()
    return st.one_of(typed, typed, typed, TOML_VALUES)


def _table(cls, default: dict) -> st.SearchStrategy:
    fields = {f.name: _value(_schema(cls)[f.name], default.get(f.name)) for f in dataclasses.fields(cls)}
    return st.fixed_dictionaries({}, optional=fields)


def _put(data: dict, path: str, value: Any) -> None:
    *parents, last = path.split(".")
    for p in parents:
        child = data.setdefault(p, {})
        if not isinstance(child, dict):
            return  # a parent already holds a non-table value: that is the example's problem
        data = child
    data[last] = value


LEAF_TYPES = {p: (tp, d) for p, tp, d in LEAVES}
SCENARIO_FACTOR = 10  # a dict costs a millisecond, a step sequence tens: ten times the profile's examples


@st.composite
def scenario_dicts(draw) -> dict:
    """Sparse TOML-like scenarios: a few keys set (most near their defaults), sometimes a table
    replaced by another value, unknown keys."""
    data: dict = {}
    for path in draw(st.lists(st.sampled_from(sorted(LEAF_TYPES)), max_size=6, unique=True)):
        tp, default = LEAF_TYPES[path]
        _put(data, path, draw(_value(tp, default)))
    if draw(st.integers(0, 9)) == 0:
        _put(data, draw(st.sampled_from(TABLES)), draw(TOML_VALUES))
    if draw(st.integers(0, 9)) == 0:
        table = draw(st.sampled_from(["", *TABLES]))
        key = draw(st.text(min_size=1, max_size=8))
        _put(data, f"{table}.{key}" if table else key, draw(TOML_SCALARS))
    return data


def _leaves(data: Any, prefix: str = "") -> list[tuple[str, Any]]:
    if isinstance(data, dict):
        return [leaf for k, v in data.items() for leaf in _leaves(v, f"{prefix}.{k}" if prefix else str(k))]
    return [(prefix, data)]


def _numbers(value: Any) -> list:
    if isinstance(value, dict):
        return [x for v in value.values() for x in _numbers(v)]
    if isinstance(value, (list, tuple)):
        return [x for v in value for x in _numbers(v)]
    return [value] if isinstance(value, (int, float)) and not isinstance(value, bool) else []


def _get(data: dict, path: str) -> Any:
    for p in path.split("."):
        data = data[p]
    return data


def _same(given_value: Any, kept: Any) -> bool:
    if isinstance(given_value, (list, tuple)):
        return (isinstance(kept, (list, tuple)) and len(given_value) == len(kept)
                and all(_same(g, k) for g, k in zip(given_value, kept)))
    if isinstance(given_value, bool) or isinstance(kept, bool):
        return given_value is kept
    return given_value == kept and type(given_value) in (type(kept), int) and type(kept) in (int, float, str)


def _names_a_key(msg: str, data: dict) -> bool:
    keys = set(KEY_PATHS) | {p for p, _ in _leaves(data)} | {p.rsplit(".", 1)[0] for p, _ in _leaves(data)}
    return any(re.search(r"(?<![\w.])" + re.escape(k) + r"(?![\w])", msg) for k in keys if k)


@settings(max_examples=SCENARIO_FACTOR * settings.default.max_examples)
@given(data=scenario_dicts())
def test_scenario_from_arbitrary_dicts_is_valid_or_names_a_key(data):
    try:
        scenario = Scenario.from_dict(data)
    except ValueError as exc:
        assert _names_a_key(str(exc), data), f"the error names no key: {exc}"
        COUNTS["scenario refused"] += 1
        return
    assert isinstance(scenario, Scenario)
    plain = scenario.to_dict()
    bad = [x for x in _numbers(plain) if not math.isfinite(x)]
    assert not bad, f"a scenario holding non-finite numbers was accepted: {bad}"
    for path, value in _leaves(data):
        assert _same(value, _get(plain, path)), f"{path} = {value!r} was kept as {_get(plain, path)!r}"
    assert Scenario.from_dict(tomllib.loads(scenario.to_toml())) == scenario
    # What can be flown: the leader's reference finite, no faster than any drone may move.
    times = np.linspace(0.0, scenario.duration, 41)
    position, velocity, acceleration, _ = scenario.reference(times)
    assert np.isfinite(position).all() and np.isfinite(velocity).all() and np.isfinite(acceleration).all(), (
        "an accepted scenario's reference is not finite")
    speed = float(np.linalg.norm(velocity, axis=1).max())
    assert speed <= MAX_SPEED * (1 + 1e-9), f"an accepted scenario's reference moves at {speed:.3g} m/s > {MAX_SPEED}"
    COUNTS["scenario accepted"] += 1
