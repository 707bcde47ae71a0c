"""A sweep file: a base scenario, fixed run options and the axes to vary; every combination is a cell.

.. code-block:: toml

    scenario = "paper_sinusoid"     # a built-in name or a scenario TOML path (relative to the file)
    [run]                           # fixed options of flexrig fly
    duration = 5.0
    perception = "none"
    [axes]                          # a non-empty list per axis
    seed = [0, 1]
    baseline = [0.5, 1.0]
    "world.seed" = [7, 8]

A key of ``[run]`` or ``[axes]`` is one of ``flexrig fly``'s options (those of a run folder's
``[run]`` table: ``seed``, ``leader``, ``follower``, ``perception``, ``action_type``,
``control_rate``, ``physics_dt``; and ``duration`` and ``baseline``, which set the scenario's,
``baseline = "auto"`` the adaptive rule), or a scenario key by its dotted path (``world.seed``,
``camera.width``). :func:`read_sweep` checks everything before anything flies: an unknown key, an
empty axis, a value of the wrong type, a cell whose scenario or run options are refused; each
named with the cell's values.
"""

from __future__ import annotations

import itertools
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from flexrig_env.validation import ConfigError, Problem, raise_if_any

TOP_KEYS = ("scenario", "run", "axes")
RUN_KEYS = ("seed", "leader", "follower", "perception", "action_type", "control_rate", "physics_dt")
SCENARIO_OPTIONS = ("duration", "baseline")  # fly options that set the scenario's value


@dataclass(frozen=True)
class Cell:
    """One combination: its index, the axis values, the resolved scenario and the ``[run]`` table."""

    index: int
    values: dict[str, Any]
    scenario: Any  # flexrig_env.Scenario
    run: dict[str, Any]

    @property
    def name(self) -> str:
        """The run folder's name: ``cell-0003`` and the values (``seed=1_world.seed=8``), file-safe."""
        parts = [f"{k}={v}" for k, v in self.values.items()]
        text = re.sub(r"[^A-Za-z0-9._=+-]+", "-", "_".join(parts))[:100]
        return f"cell-{self.index:04d}" + (f"_{text}" if text else "")

    def config(self) -> dict[str, Any]:
        """What the cell's ``--scenario`` file holds: the scenario and its ``[run]`` table."""
        return {**self.scenario.to_dict(), "run": dict(self.run)}


@dataclass(frozen=True)
class Sweep:
    path: Path
    axes: dict[str, list[Any]]
    cells: list[Cell]


def _set_dotted(data: dict[str, Any], key: str, value: Any) -> str | None:
    """Set ``a.b.c`` in nested dicts; why not (None when set)."""
    *head, last = key.split(".")
    node = data
    for part in head:
        if not isinstance(node.get(part), dict):
            return f"{key!r} is neither a flexrig fly option {sorted(RUN_KEYS + SCENARIO_OPTIONS)} nor a scenario key"
        node = node[part]
    if last not in node or isinstance(node[last], dict):
        return f"{key!r} is neither a flexrig fly option {sorted(RUN_KEYS + SCENARIO_OPTIONS)} nor a scenario key"
    node[last] = value
    return None


def _cell(index: int, values: dict[str, Any], fixed: dict[str, Any], base: dict[str, Any]) -> Cell:
    from flexrig_env.run_folder import run_problems
    from flexrig_env.scenario import Scenario

    settings = {**fixed, **values}
    data = base  # a fresh copy per cell (Scenario.to_dict builds new dicts)
    run, problems = {}, []
    for key, value in settings.items():
        if key in RUN_KEYS:
            run[key] = value
        elif key == "baseline" and value == "auto":
            run["baseline"] = "auto"
        elif (why := _set_dotted(data, key, value)) is not None:
            problems.append(Problem(key, value, "", text=why))
    problems += run_problems(run)
    if not problems:
        try:
            scenario = Scenario.from_dict(data)
        except ConfigError as exc:
            problems += exc.problems
    where = ", ".join(f"{k} = {v!r}" for k, v in values.items()) or "the one cell"
    raise_if_any(problems, f"cell {index} ({where})")
    return Cell(index, dict(values), scenario, run)


def read_sweep(path: str | Path) -> Sweep:
    """Read and check a sweep file; ``ValueError`` (a ``ConfigError``) names every problem."""
    from flexrig_env.scenario import Scenario, builtin_scenario, read_toml
    from flexrig_env.missions import BUILTIN_SCENARIOS

    path = Path(path)
    data = read_toml(path, "sweep file")
    where = f"sweep file {str(path)!r}"
    problems = [Problem(k, data[k], "", text=f"{k!r}: unknown key (a sweep file takes {', '.join(TOP_KEYS)})")
                for k in data if k not in TOP_KEYS]
    fixed, axes = data.get("run", {}), data.get("axes", {})
    for name, table in (("run", fixed), ("axes", axes)):
        if not isinstance(table, dict):
            problems.append(Problem(name, table, f"a [{name}] table"))
    if isinstance(axes, dict):
        for key, values in axes.items():
            if not isinstance(values, list) or not values:
                problems.append(Problem(f"axes.{key}", values, "a non-empty list of values"))
            elif isinstance(fixed, dict) and key in fixed:
                problems.append(Problem(f"axes.{key}", values, "", text=f"axes.{key!r} is also fixed in [run]"))
    name = data.get("scenario", "paper_sinusoid")
    base = None
    if not isinstance(name, str):
        problems.append(Problem("scenario", name, "a built-in scenario name or a TOML path"))
    elif name in BUILTIN_SCENARIOS:
        base = builtin_scenario(name)
    else:
        file = (path.parent / name) if not Path(name).is_absolute() else Path(name)
        if not file.is_file():
            problems.append(Problem("scenario", name, f"a built-in scenario {sorted(BUILTIN_SCENARIOS)} or an "
                                                      f"existing TOML file (looked for {str(file)!r})"))
        else:
            base = Scenario.from_toml(file)
    if base is not None and isinstance(fixed, dict) and isinstance(axes, dict):
        probe = base.to_dict()
        for table, keys in (("run", fixed), ("axes", axes)):
            for key in keys:
                if key not in RUN_KEYS + SCENARIO_OPTIONS and (why := _set_dotted(probe, key, None)) is not None:
                    problems.append(Problem(f"{table}.{key}", keys[key], "", text=f"{table}.{why}"))
    raise_if_any(problems, where)
    keys = list(axes)
    cells = [_cell(i, dict(zip(keys, combo)), fixed, base.to_dict())
             for i, combo in enumerate(itertools.product(*(axes[k] for k in keys)))]
    return Sweep(path, {k: list(axes[k]) for k in keys}, cells)
