"""Property (Hypothesis): `flexrig evaluate` on a run folder with one file cut at a random byte, at a
line boundary, or deleted. It never raises; it either refuses (exit 2, one line naming the file,
metrics.json untouched) or writes the same figures as for the intact folder. A cut trajectory,
config or map is always refused: none of them can be evaluated as if it were the whole run."""

import contextlib
import io
import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flexrig_env.cli import main
from flown_run import flown_once

FILES = ("trajectory.csv", "config.toml", "metrics.json", "map.ply", "scene.xml")
ALWAYS_REFUSED = ("trajectory.csv", "config.toml", "map.ply")  # any cut or loss of these
FIGURES = ("duration", "samples", "leader_path_rmse", "time_to_formation")


def _write_map(folder: Path, n: int = 30) -> None:
    """A small map written by VoxelMap.write_ply, recorded in metrics.json as the flight's."""
    from flexrig_env.perception.map import VoxelMap

    vmap = VoxelMap(0.01)
    vmap.add(np.random.default_rng(1).uniform([2, -2, 0], [8, 2, 3], (n, 3)), np.zeros((n, 3)),
             sigma=np.full(n, 0.02))
    assert len(vmap) == n
    vmap.write_ply(folder / "map.ply")
    metrics = json.loads((folder / "metrics.json").read_text())
    metrics["map"] = {"points": n}
    (folder / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")


def _evaluate(folder: Path) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        code = main(["evaluate", str(folder)])
    return code, err.getvalue()


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    """A flown run folder with a map, and what evaluate makes of it intact."""
    folder = tmp_path_factory.mktemp("pristine") / "run"
    shutil.copytree(flown_once(tmp_path_factory), folder, symlinks=True)
    _write_map(folder)
    reference = tmp_path_factory.mktemp("reference") / "run"
    shutil.copytree(folder, reference)
    code, err = _evaluate(reference)
    assert code == 0, err
    return folder, json.loads((reference / "metrics.json").read_text())


@st.composite
def damage(draw, sizes: dict[str, bytes]):
    """(file, bytes kept or None for deleted): a cut anywhere, at a line boundary, or the file gone."""
    name = draw(st.sampled_from(FILES))
    data = sizes[name]
    line_ends = [i + 1 for i, b in enumerate(data[:-1]) if b == ord("\n")] or [0]
    keep = draw(st.one_of(st.integers(0, len(data) - 1), st.sampled_from(line_ends), st.none()))
    return name, keep


@settings(deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_evaluate_on_a_truncated_run_folder_refuses_or_tells_the_truth(pristine, data):
    folder, intact = pristine
    originals = {name: (folder / name).read_bytes() for name in FILES}
    name, keep = data.draw(damage(originals), label="damage")
    work = Path(tempfile.mkdtemp(prefix="flexrig-prop-"))
    try:
        run = work / "run"
        run.mkdir()
        for f in FILES:
            (run / f).write_bytes(originals[f])
        os.symlink(folder / "textures", run / "textures")  # scene.xml's textures, never cut here
        if keep is None:
            (run / name).unlink()
        else:
            (run / name).write_bytes(originals[name][:keep])
        before = (run / "metrics.json").read_bytes() if (run / "metrics.json").exists() else None
        code, err = _evaluate(run)  # never raises: a traceback fails the property
        assert code in (0, 2), err
        if name in ALWAYS_REFUSED:
            assert code == 2, f"{name} cut to {keep} bytes was evaluated as a whole run"
        if code == 2:
            lines = err.strip().splitlines()
            assert len(lines) == 1 and lines[0].startswith("flexrig: error:"), err
            assert name in lines[0], (name, lines[0])
            after = (run / "metrics.json").read_bytes() if (run / "metrics.json").exists() else None
            assert after == before
            return
        metrics = json.loads((run / "metrics.json").read_text(),
                             parse_constant=lambda c: pytest.fail(f"{c} in metrics.json"))
        for key in FIGURES:
            assert metrics[key] == intact[key], key
        assert metrics["map"]["points"] == intact["map"]["points"]
        if name == "metrics.json" and keep is None:  # lost: recomputed, the outcome unknown
            assert metrics["outcome"] is None and metrics["complete"] is True
        else:
            assert metrics["outcome"] == intact["outcome"] and metrics["complete"] is intact["complete"]
    finally:
        shutil.rmtree(work, ignore_errors=True)
