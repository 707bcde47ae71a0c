"""``flexrig export RUN --format colmap``: a recorded run's COLMAP export, by flying it again.

A run folder keeps no images (they would be most of its size), but it keeps what made it:
``config.toml`` flies the run again exactly (the env is deterministic bit for bit). The export flies
it again into a hidden sibling folder with ``--export colmap``, checks that the flight reproduced the
run's ``trajectory.csv`` and ``map.ply`` byte for byte (else it is not this run's export, and
nothing is written), and moves ``colmap/`` into the run folder, replacing an earlier export whole.
Only a complete run is exported (an interrupted one would be flown past where it stopped).
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
from pathlib import Path

FORMATS = ("colmap",)


def _differs(a: Path, b: Path) -> str | None:
    """The first line where two CSV files part (None when they are equal)."""
    left, right = a.read_text().splitlines(), b.read_text().splitlines()
    for i, (x, y) in enumerate(zip(left, right)):
        if x != y:
            return f"trajectory.csv row {i} differs"
    return None if len(left) == len(right) else f"trajectory.csv: {len(right)} rows flown against the run's {len(left)}"


def export_run(run: Path, fmt: str = "colmap", rate: float | None = None, quiet: bool = False) -> dict:
    """Export ``run`` (a folder ``flexrig fly`` wrote, with ``perception = "sfm"``); returns the
    export's summary (also in ``RUN/colmap/export.json``). ``ValueError`` names what is wrong."""
    from flexrig_env.cli import EXIT_INTERRUPTED, fly
    from flexrig_env.run_folder import is_run_folder
    from flexrig_env.scenario import read_toml

    if fmt not in FORMATS:
        raise ValueError(f"--format {fmt!r}: expected one of {list(FORMATS)}")
    run = Path(run)
    if not run.is_dir() or not is_run_folder(run):
        raise ValueError(f"{str(run)!r} is not a run folder (no config.toml with a [run] table written by flexrig fly)")
    if not (run / "trajectory.csv").is_file():
        raise ValueError(f"{str(run)!r} has no trajectory.csv: a run that flew no step has nothing to export")
    options = read_toml(run / "config.toml", "run config").get("run", {})
    if options.get("perception", "sfm") != "sfm":
        raise ValueError(f"{str(run)!r} was flown with perception = {options.get('perception')!r}: the export "
                         "needs the SfM's keyframes and map (fly it with --perception sfm)")
    try:
        complete = json.loads((run / "metrics.json").read_text()).get("complete")
    except (OSError, ValueError):
        complete = None
    if complete is not True:
        raise ValueError(f"{str(run)!r} is not a complete run (metrics.json: complete = {complete!r}): flying it "
                         "again would fly past where it stopped; fly it whole first")
    for agent in ("leader", "follower"):
        spec = options.get(agent, "")
        if spec.endswith(".zip") and not Path(spec).is_file():
            raise ValueError(f"the run's {agent} is the checkpoint {spec!r}, which is not there from this directory "
                             "(a relative path names it from where the run was flown)")
    tmp = Path(tempfile.mkdtemp(prefix=f".{run.name}.flexrig-export-", dir=run.resolve().parent))
    try:
        args = argparse.Namespace(scenario=str(run / "config.toml"), baseline=None, duration=None, seed=None,
                                  leader=None, follower=None, action_type=None, perception=None, out=str(tmp),
                                  overwrite=False, video=False, rerun=False, quiet=True, export=fmt,
                                  export_rate=rate)
        if not quiet:
            print(f"flying {run}/config.toml again for its {fmt} export ...", flush=True)
        if fly(args) == EXIT_INTERRUPTED:
            raise KeyboardInterrupt  # nothing of the export is kept
        why = _differs(run / "trajectory.csv", tmp / "trajectory.csv") if (tmp / "trajectory.csv").is_file() \
            else "the flight flew no step"
        if why is None and (run / "map.ply").is_file() and not _same_map(run / "map.ply", tmp / "map.ply"):
            why = "the same trajectory but another map.ply: the SfM pipeline changed"
        if why is not None:
            raise ValueError(f"flying {str(run / 'config.toml')!r} again did not reproduce the run "
                             f"({why}): it was flown by another version (run.flexrig_env = "
                             f"{options.get('flexrig_env')!r}) or with files that changed since")
        summary = json.loads((tmp / "colmap" / "export.json").read_text())
        target, retired = run / "colmap", run / f".colmap.flexrig-old-{tmp.name[-8:]}"
        if target.exists():
            target.rename(retired)
        (tmp / "colmap").rename(target)
        shutil.rmtree(retired, ignore_errors=True)
        return summary
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _same_map(old: Path, new: Path) -> bool:
    """Whether the run's ``map.ply`` is the map flown again: byte for byte, or, for a map written
    in the layout before the voxels' uncertainty and observations, equal in every property it has."""
    if old.read_bytes() == new.read_bytes():
        return True
    import numpy as np

    from flexrig_env.perception.ply import read_ply_vertices

    try:
        before, after = read_ply_vertices(old), read_ply_vertices(new)
    except (ValueError, StopIteration):
        return False
    return len(before) < len(after) and all(np.array_equal(before[k], after[k]) for k in before)
