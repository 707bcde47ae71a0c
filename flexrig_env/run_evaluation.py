"""``flexrig evaluate``: a run folder's metrics recomputed from its files, with every file read
strictly. A folder whose files do not belong together is refused with the file and line named
(``ValueError``; ``metrics.json`` untouched): a cut or damaged file, a trajectory shorter or longer
than the flight recorded, a config changed since the flight or missing, a map missing or of
another size. Without ``metrics.json`` the figures are recomputed and the outcome marked unknown.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
from pathlib import Path
from typing import Any

import numpy as np

from flexrig_env.rig import slot_directions
from flexrig_env.run_folder import run_options

def trajectory_columns(agents: tuple[str, ...] = ("leader", "follower")) -> list[str]:
    """The columns ``trajectory.csv`` must hold for a rig of ``agents`` (a rig of more than two also
    each follower's own distance, slot and overlap)."""
    cols = ["time", *(f"{agent}_{key}_{j}" for agent in agents
                      for key, n in (("position", 3), ("quaternion", 4), ("velocity", 3)) for j in range(n)),
            "baseline", "baseline_reference", "overlap"]
    if len(agents) > 2:
        cols += [f"{f}_{key}" for f in agents[1:] for key in ("baseline", "baseline_reference", "overlap")]
    return cols


TRAJECTORY_COLUMNS = trajectory_columns()


def evaluate_folder(folder: Path) -> dict[str, Any]:
    """Recompute metrics.json from the files of a run folder, refusing (exit 2, metrics.json untouched)
    a folder whose files do not belong together: a cut or damaged file, a trajectory shorter or longer
    than the flight recorded, a config changed since, a map missing or of another size."""
    from flexrig_env.metrics import formation_metrics
    from flexrig_env.rotations import euler_from_quat
    from flexrig_env.runs import write_json

    if not folder.is_dir():
        raise ValueError(f"{folder} is not a run folder: {'not a folder' if folder.exists() else 'does not exist'}")
    traj = folder / "trajectory.csv"
    if not traj.is_file():
        raise ValueError(f"{folder} is not a run folder: {traj} does not exist")
    scenario, run, config_sha = _run_config(folder / "config.toml")
    old = _recorded_metrics(folder / "metrics.json")
    agents = scenario.agents
    columns = read_trajectory(traj, trajectory_columns(agents))
    n, t = len(columns["time"]), columns["time"]
    rate = float(run["control_rate"])
    late = np.flatnonzero(np.abs(t - np.arange(n) / rate) > 0.25 / rate)  # a line missing moves by 1 / rate
    if len(late):
        raise ValueError(f"{traj} line {late[0] + 2}: time {t[late[0]]!r}, expected {late[0] / rate!r} at "
                         f"{rate:g} Hz (a line missing or the file damaged)")
    full = int(round(scenario.duration * rate)) + 1
    if n > full:
        raise ValueError(f"{traj} holds {n} samples, more than the {full} of the configured flight (duration "
                         f"{scenario.duration:g} s at {rate:g} Hz): it belongs to another run")
    if old.get("config_sha256") not in (None, config_sha):
        raise ValueError(f"{folder / 'config.toml'} changed since the flight (its SHA-256 differs from metrics.json's "
                         "config_sha256): evaluate the flight against the config it flew")
    if old.get("samples") is not None and old["samples"] != n:
        raise ValueError(f"{traj} holds {n} samples but the flight recorded {old['samples']} (metrics.json): "
                         f"the file was {'cut short' if n < old['samples'] else 'replaced'}; metrics.json kept")
    # the scalar columns as they are (the vectors' end in their component's index)
    data: dict[str, np.ndarray] = {k: columns[k] for k in trajectory_columns(agents) if not k[-1].isdigit()}
    for agent in agents:
        for key, k in (("position", 3), ("quaternion", 4), ("velocity", 3)):
            data[f"{agent}_{key}"] = np.column_stack([columns[f"{agent}_{key}_{j}"] for j in range(k)])
        data[f"{agent}_euler"] = np.array([euler_from_quat(q) for q in data[f"{agent}_quaternion"]])
    # References: the leader's from the path; the follower's from the leader's position and the
    # baseline the flight's formation held (recorded: a commanded one is not the scenario's).
    data["leader_reference"] = scenario.reference(data["time"])[0]
    if len(agents) == 2:
        data["follower_reference"] = data["leader_position"] + data["baseline_reference"][:, None] * \
            scenario.lateral_direction
    for f, direction in zip(agents[1:], slot_directions(scenario)) if len(agents) > 2 else ():
        scale = data[f"{f}_baseline_reference"] / np.linalg.norm(direction)  # the baseline, from the slot's length
        data[f"{f}_reference"] = data["leader_position"] + scale[:, None] * direction
    metrics = {**old, **formation_metrics(data), "evaluated_from": "trajectory.csv"}
    if "samples" not in old:  # metrics.json was lost: the outcome is unknown, the length is known
        metrics.update({"complete": n == full, "outcome": None,
                        "evaluation_note": f"metrics.json was missing: the outcome of the flight is unknown; "
                                           f"trajectory.csv holds {n} of the {full} samples of its full duration"})
    _evaluate_map(folder, old, run, metrics)
    write_json(folder / "metrics.json", metrics)
    return metrics


def _run_config(path: Path) -> tuple[Any, dict[str, Any], str]:
    """The scenario, the [run] table and the SHA-256 of a run folder's config.toml (required)."""
    from flexrig_env.scenario import Scenario, tomllib

    if not path.is_file():
        raise ValueError(f"{path} does not exist: without it the run's scenario is unknown (refusing to evaluate "
                         "against a default one)")
    raw = path.read_bytes()
    try:
        config = tomllib.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ValueError(f"{path} is not valid TOML: {exc}") from None
    if "run" not in config or "control_rate" not in config.get("run", {}):
        raise ValueError(f"{path} has no [run] table with control_rate: not the config of a flexrig fly run")
    run = run_options(config.pop("run"), str(path))
    try:
        scenario = Scenario.from_dict(config)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
    return scenario, run, hashlib.sha256(raw).hexdigest()


def _recorded_metrics(path: Path) -> dict[str, Any]:
    if not path.exists():
        return {}
    try:
        old = json.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path} is not UTF-8 text ({exc}): remove it to recompute from trajectory.csv "
                         "alone") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path} line {exc.lineno}: not valid JSON ({exc.msg}); remove it to recompute from "
                         "trajectory.csv alone") from None
    if not isinstance(old, dict):
        raise ValueError(f"{path}: expected a JSON object, got {type(old).__name__}")
    return old


def _evaluate_map(folder: Path, old: dict[str, Any], run: dict[str, Any], metrics: dict[str, Any]) -> None:
    """The map's accuracy again from map.ply and scene.xml, when the run has a map."""
    ply, scene = folder / "map.ply", folder / "scene.xml"
    if not ply.exists():
        if "points" in old.get("map", {}) or run.get("perception") == "sfm":
            raise ValueError(f"{ply} is missing, but the run flew with perception 'sfm' and made a map")
        return
    vertices = check_ply(ply)
    recorded = old.get("map", {}).get("points")
    if recorded is not None and recorded != vertices:
        raise ValueError(f"{ply} holds {vertices} points but metrics.json records {recorded}: a map of another run")
    if not scene.is_file():
        raise ValueError(f"{scene} is missing: the map cannot be scored without the world it mapped")
    import mujoco

    from flexrig_env.assets.world import world_geometry
    from flexrig_env.perception.evaluation import map_accuracy
    from flexrig_env.perception.ply import read_ply

    try:
        world = world_geometry(mujoco.MjModel.from_xml_path(str(scene)))
    except ValueError as exc:
        raise ValueError(f"{scene}: MuJoCo cannot load it: {str(exc).splitlines()[0] if str(exc) else exc}") from None
    points, _ = read_ply(ply)
    metrics["map"] = {**old.get("map", {}), **map_accuracy(points, world)}
    metrics["evaluated_from"] = "trajectory.csv, map.ply, scene.xml"


# -- strict readers -------------------------------------------------------------------------------
def read_trajectory(path: Path, required: list[str]) -> dict[str, np.ndarray]:
    """The columns of ``trajectory.csv``; ``ValueError`` naming the file and line for an empty file,
    a header without samples, missing or unknown columns, a short line or a value that is not a number."""
    name = path.name
    raw = path.read_bytes()
    if not raw:
        raise ValueError(f"{path}: the file is empty (0 bytes)")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not UTF-8 text ({exc})") from None
    try:
        rows = list(csv.reader(io.StringIO(text, newline="")))
    except csv.Error as exc:
        raise ValueError(f"{path}: not a CSV file ({exc})") from None
    header = rows[0]
    missing = [c for c in required if c not in header]
    if missing:
        raise ValueError(f"{path} line 1 (the header): missing column(s) {missing}")
    duplicated = sorted({c for c in header if header.count(c) > 1})
    if duplicated:
        raise ValueError(f"{path} line 1 (the header): column(s) {duplicated} appear twice")
    if len(rows) < 2:
        raise ValueError(f"{path}: a header but no samples")
    if not text.endswith("\n"):
        raise ValueError(f"{path} line {len(rows)} is cut short: the file ends inside it (no line break)")
    body = np.empty((len(rows) - 1, len(header)))
    for i, row in enumerate(rows[1:]):
        if len(row) != len(header):
            raise ValueError(f"{path} line {i + 2}: {len(row)} values, the header names {len(header)} "
                             "(a line cut short?)")
        try:
            body[i] = [float(v) for v in row]
        except ValueError:
            bad = next(j for j, v in enumerate(row) if not _is_number(v))
            raise ValueError(f"{path} line {i + 2}, column {header[bad]!r}: {row[bad]!r} is not a number") from None
    t = body[:, header.index("time")]
    if not np.isfinite(t).all() or (len(t) > 1 and not np.all(np.diff(t) > 0)):
        line = 2 + int(np.flatnonzero(~np.isfinite(t) | np.r_[False, np.diff(t) <= 0])[0])
        raise ValueError(f"{path} line {line}: the time column must be finite and increasing ({name} is damaged)")
    return {c: body[:, j] for j, c in enumerate(header)}


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


PLY_SIZES = {"float": 4, "uchar": 1, "uint": 4}  # bytes of each PLY type VoxelMap.write_ply writes


def check_ply(path: Path) -> int:
    """The number of vertices of a ``map.ply`` written by flexrig; ``ValueError`` naming the file and
    line of the header, or the bytes missing, when it is not one or is cut short."""
    data = path.read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        what = "empty (0 bytes)" if not data else "not a PLY file, or cut inside its header (no end_header line)"
        raise ValueError(f"{path}: {what}")
    lines = data[:end].decode("ascii", errors="replace").splitlines()
    vertices, props = None, []
    for number, line in enumerate(lines, start=1):
        words = line.split()
        if words[:1] == ["format"] and words[1:] != ["binary_little_endian", "1.0"]:
            raise ValueError(f"{path} line {number}: format {' '.join(words[1:])!r}, expected binary_little_endian")
        if words[:2] == ["element", "vertex"]:
            if len(words) != 3 or not words[2].isdigit():
                raise ValueError(f"{path} line {number}: {line!r} is not 'element vertex COUNT'")
            vertices = int(words[2])
        elif words[:1] == ["element"]:
            raise ValueError(f"{path} line {number}: unexpected {line!r} (a flexrig map has vertices only)")
        elif words[:1] == ["property"]:
            props.append(tuple(words[1:]))
    if vertices is None:
        raise ValueError(f"{path}: the header has no 'element vertex' line")
    from flexrig_env.perception.ply import LEGACY_PLY_PROPERTIES, PLY_PROPERTIES

    # this version's layout, or the one before the uncertainty and observations (a run flown earlier)
    layout = next((lay for lay in (PLY_PROPERTIES, LEGACY_PLY_PROPERTIES) if props == [(k, n) for k, n, _ in lay]),
                  None)
    if layout is None:
        raise ValueError(f"{path}: vertex properties {props}, expected {[[k, n] for k, n, _ in PLY_PROPERTIES]}")
    need = vertices * sum(PLY_SIZES[kind] for kind, _, _ in layout)
    have = len(data) - end - len(b"end_header\n")
    if have != need:
        raise ValueError(f"{path}: {vertices} vertices need {need} bytes after the header, the file holds {have} "
                         f"({'cut short' if have < need else 'trailing bytes'})")
    return vertices
