"""``flexrig sweep``: every cell of a sweep file flown as a ``flexrig fly`` run folder under ``--out``.

Cells run one after another in this process (``workers=1``, no Ray needed) or as Ray tasks of one
CPU each, on a local Ray started for the sweep or on a running cluster (``address``); Ray is
the ``[ray]`` extra. Each cell's ``--scenario`` file is ``OUT/.cells/<name>.toml`` and its run
folder ``OUT/<name>/`` holds the ``config.toml`` that flies it again alone, so a cell's
``trajectory.csv`` is the same however the sweep ran. A cell that raises is retried ``retries``
times and then recorded as failed with its error; the others go on. Running the same command again
resumes: a cell whose run folder is complete and was flown from the same configuration is kept.
Ctrl-C stops the sweep; finished cells stay valid, the interrupted one is flown again next time.
``sweep.json`` and ``sweep.csv`` hold one row per cell (its values, status, outcome and every
number of its ``metrics.json``, nested keys dotted).
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import os
import time
from pathlib import Path
from typing import Any

from flexrig_env.runs import atomic_write_text, write_json
from flexrig_env.sweep_file import Cell, Sweep

SUMMARY_METRICS = ("baseline_rmse", "roll_mad", "pitch_mad", "yaw_mad", "time_to_formation", "map.median",
                   "real_time_factor")
EXIT_INTERRUPTED = 130


def fly_cell(config_text: str, spec: str, folder: str) -> int:
    """Fly one cell (also a Ray task's body): its scenario file ``spec`` (written here) into ``folder``;
    returns ``flexrig fly``'s exit code. Exceptions propagate (to be retried)."""
    from flexrig_env.cli import fly

    atomic_write_text(spec, config_text)
    args = argparse.Namespace(scenario=spec, baseline=None, duration=None, seed=None, leader=None, follower=None,
                              action_type=None, perception=None, out=folder, overwrite=True, video=False,
                              rerun=False, quiet=True, export=None, export_rate=None)
    return fly(args)


def _metrics(folder: Path) -> dict[str, Any] | None:
    try:
        return json.loads((folder / "metrics.json").read_text())
    except (OSError, ValueError):
        return None


def is_done(cell: Cell, folder: Path) -> bool:
    """The cell's run folder is complete and was flown from this cell's configuration."""
    from flexrig_env.scenario import Scenario, dump_toml, read_toml

    metrics = _metrics(folder)
    if not metrics or metrics.get("complete") is not True:
        return False
    try:
        config = read_toml(folder / "config.toml", "run config")
        run = config.pop("run", {})
        flown = Scenario.from_dict(config)
    except ValueError:
        return False
    return (dump_toml(flown.to_dict()) == dump_toml(cell.scenario.to_dict())
            and all(run.get(k) == v for k, v in cell.run.items()))


def _flat(data: Any, prefix: str = "") -> dict[str, Any]:
    """Numbers, strings and booleans of nested dicts, with dotted keys."""
    out: dict[str, Any] = {}
    for key, value in data.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(_flat(value, name + "."))
        elif isinstance(value, (int, float, str, bool)) or value is None:
            out[name] = value
    return out


class SweepRun:
    """One execution of a sweep into ``out``: which cells to fly, their statuses, the result files."""

    def __init__(self, sweep: Sweep, out: str | Path, retries: int = 1) -> None:
        if not (isinstance(retries, int) and retries >= 0):
            raise ValueError(f"retries = {retries!r}: expected an integer >= 0")
        self.sweep, self.out, self.retries = sweep, Path(out), retries
        self.status: dict[str, dict[str, Any]] = {}

    def folder(self, cell: Cell) -> Path:
        return self.out / cell.name

    def _job(self, cell: Cell) -> tuple[str, str, str]:
        from flexrig_env.scenario import dump_toml

        return dump_toml(cell.config()), str(self.out / ".cells" / f"{cell.name}.toml"), str(self.folder(cell))

    def pending(self) -> list[Cell]:
        """Cells to fly; the complete ones are recorded as kept."""
        todo = []
        for cell in self.sweep.cells:
            if is_done(cell, self.folder(cell)):
                self.status[cell.name] = {"status": "kept", "error": None}
            else:
                todo.append(cell)
        return todo

    def record(self, cell: Cell, code: int | None, error: str | None, attempts: int) -> None:
        status = "failed" if error else {0: "completed", 3: "crashed"}.get(code, "interrupted")
        self.status[cell.name] = {"status": status, "error": error, "attempts": attempts}

    def run_local(self, cells: list[Cell], progress) -> int:
        """One cell after another in this process (its threads set as a Ray worker's are)."""
        from flexrig_env.workers import pool_worker_setup

        pool_worker_setup(1)
        for cell in cells:
            error, code, attempts = None, None, 0
            while attempts <= self.retries:
                attempts += 1
                try:
                    code, error = fly_cell(*self._job(cell)), None
                    break
                except KeyboardInterrupt:
                    return EXIT_INTERRUPTED
                except Exception as exc:  # a cell's bug or a refused input: retried, then recorded
                    error = f"{type(exc).__name__}: {exc}"
            self.record(cell, code, error, attempts)
            progress(self)
            if code == EXIT_INTERRUPTED:
                return EXIT_INTERRUPTED
        return 0

    def run_ray(self, cells: list[Cell], workers: int | None, address: str | None, progress) -> int:
        """Each cell a Ray task of one CPU (retried by Ray on an exception or a lost worker)."""
        import ray

        from flexrig_env.workers import remote_task, start_ray

        start_ray(workers, address)
        try:
            submit = remote_task(fly_cell, workers, address, self.retries)
            refs = {submit(*self._job(cell)): cell for cell in cells}
            while refs:
                done, _ = ray.wait(list(refs), num_returns=1)
                cell = refs.pop(done[0])
                try:
                    code = ray.get(done[0])
                except Exception as exc:  # the task failed on every attempt
                    self.record(cell, None, f"{type(exc).__name__}: {str(exc).splitlines()[-1]}", self.retries + 1)
                else:
                    lost = code in (0, 3) and _metrics(self.folder(cell)) is None  # flown where --out is not ours
                    self.record(cell, code, f"the cell flew, but its run folder {self.folder(cell)} is not on this "
                                "machine: on a cluster, --out must be a directory that every node shares (NFS)"
                                if lost else None, 1)
                progress(self)
        except KeyboardInterrupt:
            for ref in refs:
                ray.cancel(ref, force=True)
            return EXIT_INTERRUPTED
        finally:
            ray.shutdown()
        return 0

    def write(self) -> dict[str, Any]:
        """``sweep.json`` and ``sweep.csv``: every cell of the sweep, flown or not."""
        rows = []
        for cell in self.sweep.cells:
            metrics = _metrics(self.folder(cell)) or {}
            state = self.status.get(cell.name, {"status": "not flown", "error": None})
            numbers = {k: v for k, v in _flat(metrics).items() if not k.startswith(("options.", "provenance."))}
            rows.append({"cell": cell.name, **{f"axis.{k}": v for k, v in cell.values.items()}, **state,
                         "outcome": metrics.get("outcome"), **{f"metric.{k}": v for k, v in numbers.items()
                                                               if k != "outcome"}})
        payload = {"sweep": str(self.sweep.path), "axes": self.sweep.axes, "cells": rows}
        write_json(self.out / "sweep.json", payload)
        columns = list(dict.fromkeys(k for row in rows for k in row))
        buf = io.StringIO()
        writer = csv.writer(buf, lineterminator="\n")
        writer.writerow(columns)
        writer.writerows([_csv(row.get(c)) for c in columns] for row in rows)
        atomic_write_text(self.out / "sweep.csv", buf.getvalue())
        return payload


def _csv(value: Any) -> str:
    if value is None:
        return ""
    return repr(value) if isinstance(value, float) else str(value)


def run_sweep(path: str | Path, out: str | Path, workers: int | None = None, address: str | None = None,
              retries: int = 1, quiet: bool = False) -> tuple[int, dict[str, Any]]:
    """Read, check and run a sweep file; returns (exit code, the sweep.json payload)."""
    from flexrig_env.sweep_file import read_sweep

    sweep = read_sweep(path)  # every problem before anything flies
    try:
        import ray  # noqa: F401
        have_ray = True
    except ImportError:
        have_ray = False
    if workers is not None and (not isinstance(workers, int) or workers < 1):
        raise ValueError(f"--workers {workers!r}: expected an integer >= 1")
    if (address or (workers or 1) > 1) and not have_ray:
        raise ValueError("more than one worker, or a cluster address, needs Ray: pip install 'flexrig-env[ray]' "
                         "(or --workers 1 to fly the cells one at a time here)")
    local = not address and (workers == 1 or not have_ray)
    runner = SweepRun(sweep, out, retries)
    runner.out.mkdir(parents=True, exist_ok=True)
    todo = runner.pending()
    bar = None
    if not quiet:
        from tqdm import tqdm

        bar = tqdm(total=len(sweep.cells), initial=len(sweep.cells) - len(todo), unit="cell")
    start = time.perf_counter()

    def progress(run: SweepRun) -> None:
        if bar is None:
            return
        counts = {s: sum(v["status"] == s for v in run.status.values()) for s in ("completed", "crashed", "failed")}
        minutes = (time.perf_counter() - start) / 60
        flown = sum(counts.values())
        bar.update(1)
        bar.set_postfix_str(f"done {counts['completed']}, crashed {counts['crashed']}, failed {counts['failed']}, "
                            f"{flown / minutes if minutes > 0 else math.nan:.1f} cells/min")

    try:
        code = (runner.run_local(todo, progress) if local
                else runner.run_ray(todo, workers or os.cpu_count(), address, progress))
    finally:
        if bar is not None:
            bar.close()
        payload = runner.write()
    return code, payload


def summarize(out: str | Path, by: str) -> str:
    """A markdown table of a sweep's cells grouped by axis ``by``: counts and mean metrics."""
    path = Path(out) / "sweep.json"
    try:
        payload = json.loads(path.read_text())
    except (OSError, ValueError):
        raise ValueError(f"{str(out)!r} has no readable sweep.json: is it a sweep's --out folder?") from None
    if by not in payload["axes"]:
        raise ValueError(f"--by {by!r}: the sweep's axes are {list(payload['axes'])}")
    groups: dict[str, list[dict]] = {}
    for row in payload["cells"]:
        groups.setdefault(json.dumps(row.get(f"axis.{by}")), []).append(row)
    metrics = [m for m in SUMMARY_METRICS if any(row.get(f"metric.{m}") is not None for row in payload["cells"])]
    head = [by, "cells", "completed", "crashed", "failed", *metrics]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for value, rows in groups.items():
        outcome = [r.get("outcome") for r in rows]
        counts = [len(rows), outcome.count("completed"), outcome.count("crashed"),
                  sum(r["status"] == "failed" for r in rows)]
        means = []
        for m in metrics:
            vals = [r[f"metric.{m}"] for r in rows if isinstance(r.get(f"metric.{m}"), (int, float))]
            means.append(f"{sum(vals) / len(vals):.4g}" if vals else "n/a")
        lines.append("| " + " | ".join([json.loads(value).__repr__(), *map(str, counts), *means]) + " |")
    return "\n".join(lines)
