"""``flexrig sweep`` (issue 19, section 1): cells as run folders, retries, resume, bad files, the summary."""

from __future__ import annotations

import json
import os

import pytest

import flexrig_env.sweep as sweep_mod
from flexrig_env.cli import main
from flexrig_env.sweep import run_sweep, summarize
from flexrig_env.sweep_file import read_sweep

SWEEP = """scenario = "paper_sinusoid"
[run]
duration = 1.0
perception = "none"
[axes]
seed = [0, 1]
baseline = [0.8, 1.0]
"""


@pytest.fixture
def sweep_file(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text(SWEEP)
    return path


def _statuses(out):
    return {c["cell"]: c["status"] for c in json.loads((out / "sweep.json").read_text())["cells"]}


def test_cells_are_the_product_of_the_axes_with_the_fixed_options(sweep_file):
    sweep = read_sweep(sweep_file)
    assert [c.values for c in sweep.cells] == [{"seed": s, "baseline": b} for s in (0, 1) for b in (0.8, 1.0)]
    cell = sweep.cells[3]
    assert cell.name == "cell-0003_seed=1_baseline=1.0"
    assert cell.run == {"seed": 1, "perception": "none"}
    assert cell.scenario.duration == 1.0 and cell.scenario.baseline == 1.0
    other = read_sweep(sweep_file.parent / _write(sweep_file.parent, "w.toml", 'scenario = "paper_sinusoid"\n'
                                                                           '[axes]\n"world.seed" = [7, 8]\n'))
    assert [c.scenario.world.seed for c in other.cells] == [7, 8]


def _write(folder, name, text):
    (folder / name).write_text(text)
    return name


def test_a_sweep_flies_every_cell_as_a_run_folder_that_flies_again_alone(sweep_file, tmp_path):
    out = tmp_path / "out"
    code, payload = run_sweep(sweep_file, out, workers=1, quiet=True)
    assert code == 0 and [c["status"] for c in payload["cells"]] == ["completed"] * 4
    rows = (out / "sweep.csv").read_text().splitlines()
    assert rows[0].startswith("cell,axis.seed,axis.baseline,status") and len(rows) == 5
    for name in ("cell-0000_seed=0_baseline=0.8", "cell-0003_seed=1_baseline=1.0"):
        again = tmp_path / f"again-{name}"
        assert main(["fly", "--scenario", str(out / name / "config.toml"), "--out", str(again), "--quiet"]) == 0
        assert (again / "trajectory.csv").read_bytes() == (out / name / "trajectory.csv").read_bytes()
    seeds = {c["cell"]: c["metric.seed"] for c in payload["cells"]}
    assert seeds["cell-0002_seed=1_baseline=0.8"] == 1
    table = summarize(out, "baseline")
    assert table.splitlines()[0].startswith("| baseline | cells | completed | crashed | failed |")
    assert "| 0.8 | 2 | 2 | 0 | 0 |" in table and "| 1.0 | 2 | 2 | 0 | 0 |" in table

    # The same command again keeps every complete cell; a cell left incomplete is flown again.
    metrics = out / "cell-0001_seed=0_baseline=1.0" / "metrics.json"
    data = json.loads(metrics.read_text())
    metrics.write_text(json.dumps({**data, "complete": False}))
    kept = out / "cell-0000_seed=0_baseline=0.8" / "trajectory.csv"
    stamp = kept.stat().st_mtime_ns
    code, payload = run_sweep(sweep_file, out, workers=1, quiet=True)
    assert code == 0 and _statuses(out) == {"cell-0000_seed=0_baseline=0.8": "kept",
                                            "cell-0001_seed=0_baseline=1.0": "completed",
                                            "cell-0002_seed=1_baseline=0.8": "kept",
                                            "cell-0003_seed=1_baseline=1.0": "kept"}
    assert kept.stat().st_mtime_ns == stamp
    # A changed sweep file is a different configuration: no cell is kept.
    sweep_file.write_text(SWEEP.replace("duration = 1.0", "duration = 0.5"))
    run_sweep(sweep_file, out, workers=1, quiet=True)
    assert set(_statuses(out).values()) == {"completed"}


def test_a_cell_that_raises_is_retried_then_recorded_while_the_others_finish(sweep_file, tmp_path, monkeypatch):
    real, attempts = sweep_mod.fly_cell, []

    def flaky(config_text, spec, folder):
        if folder.endswith("cell-0002_seed=1_baseline=0.8"):
            attempts.append(folder)
            raise RuntimeError("the cell's bug")
        return real(config_text, spec, folder)

    monkeypatch.setattr(sweep_mod, "fly_cell", flaky)
    out = tmp_path / "out"
    code, payload = run_sweep(sweep_file, out, workers=1, retries=2, quiet=True)
    assert len(attempts) == 3
    failed = next(c for c in payload["cells"] if c["status"] == "failed")
    assert failed["cell"] == "cell-0002_seed=1_baseline=0.8" and failed["error"] == "RuntimeError: the cell's bug"
    assert failed["attempts"] == 3
    assert sorted(_statuses(out).values()) == ["completed", "completed", "completed", "failed"]
    monkeypatch.setattr(sweep_mod, "fly_cell", real)
    assert main(["sweep", str(sweep_file), "--out", str(out), "--workers", "1", "--quiet"]) == 0  # resumed
    assert sorted(_statuses(out).values()) == ["completed", "kept", "kept", "kept"]


def test_ctrl_c_stops_the_sweep_and_the_next_run_resumes(sweep_file, tmp_path, monkeypatch):
    real = sweep_mod.fly_cell

    def interrupted(config_text, spec, folder):
        if "cell-0001" in folder:
            raise KeyboardInterrupt
        return real(config_text, spec, folder)

    monkeypatch.setattr(sweep_mod, "fly_cell", interrupted)
    out = tmp_path / "out"
    code, _ = run_sweep(sweep_file, out, workers=1, quiet=True)
    assert code == 130
    assert list(_statuses(out).values()) == ["completed", "not flown", "not flown", "not flown"]
    monkeypatch.setattr(sweep_mod, "fly_cell", real)
    run_sweep(sweep_file, out, workers=1, quiet=True)
    assert list(_statuses(out).values()) == ["kept", "completed", "completed", "completed"]


@pytest.mark.parametrize("text, message", [
    ('scenario = "paper_sinusoid"\nsceanrio = 1\n', "'sceanrio': unknown key"),
    ('[run]\nduraton = 1.0\n', "run.'duraton' is neither a flexrig fly option"),
    ('[axes]\nseed = []\n', "axes.seed = []: expected a non-empty list of values"),
    ('[axes]\nseed = 3\n', "axes.seed = 3: expected a non-empty list of values"),
    ('[axes]\n"world.sed" = [1]\n', "axes.'world.sed' is neither"),
    ('[axes]\nbaseline = ["wide"]\n', "baseline = 'wide': expected a finite number > 0"),
    ('[axes]\nseed = [0, -1]\n', "cell 1 (seed = -1): run.seed = -1: expected an integer >= 0"),
    ('[run]\nseed = 1\n[axes]\nseed = [2]\n', "axes.'seed' is also fixed in [run]"),
    ('scenario = "nowhere.toml"\n', "scenario = 'nowhere.toml': expected a built-in scenario"),
])
def test_a_bad_sweep_file_fails_before_anything_flies_naming_the_key(tmp_path, capsys, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    out = tmp_path / "out"
    with pytest.raises(ValueError) as err:
        run_sweep(path, out, workers=1, quiet=True)
    assert message in str(err.value)
    assert main(["sweep", str(path), "--out", str(out), "--workers", "1"]) == 2
    assert message in capsys.readouterr().err and not out.exists()


def test_workers_and_addresses_without_ray_say_how_to_install_it(sweep_file, tmp_path, capsys, monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_ray(name, *args, **kwargs):
        if name == "ray":
            raise ImportError("no ray here")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_ray)
    for extra in (["--workers", "2"], ["--address", "auto"]):
        assert main(["sweep", str(sweep_file), "--out", str(tmp_path / "o"), *extra]) == 2
        assert "pip install 'flexrig-env[ray]'" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
    assert main(["sweep", "--summarize", str(tmp_path), "--by", "seed"]) == 2
    assert "no readable sweep.json" in capsys.readouterr().err


@pytest.mark.slow
def test_two_ray_workers_fly_the_same_cells_byte_for_byte(sweep_file, tmp_path):
    pytest.importorskip("ray", reason="Ray is the optional [ray] extra (CI installs it)")
    one, two = tmp_path / "one", tmp_path / "two"
    assert run_sweep(sweep_file, one, workers=1, quiet=True)[0] == 0
    os.environ.setdefault("MUJOCO_GL", "egl")
    assert run_sweep(sweep_file, two, workers=2, quiet=True)[0] == 0
    for cell in read_sweep(sweep_file).cells:
        assert (one / cell.name / "trajectory.csv").read_bytes() == (two / cell.name / "trajectory.csv").read_bytes()


@pytest.mark.slow
def test_a_two_node_cluster_started_by_ray_start_flies_the_sweep_with_address_auto(sweep_file, tmp_path):
    """``ray start --head`` and a second node joining it, on this machine; ``flexrig sweep --address
    auto`` flies the cells on that cluster, byte for byte as one worker here does. The nodes run
    with ``--block`` and are stopped by ending those two processes (``ray stop`` would stop every
    Ray on the machine)."""
    import shutil
    import subprocess
    import sys
    import time
    from pathlib import Path

    pytest.importorskip("ray", reason="Ray is the optional [ray] extra (CI installs it)")
    ray_cli = shutil.which("ray", path=str(Path(sys.executable).parent)) or shutil.which("ray")
    assert ray_cli, "the ray command comes with the [ray] extra"
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    env.update(MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), RAY_USAGE_STATS_ENABLED="0")
    address = "127.0.0.1:6391"
    nodes = []

    def alive() -> int:
        out = subprocess.run([ray_cli, "status", f"--address={address}"], env=env, capture_output=True, text=True,
                             timeout=60).stdout
        return out.count(" node_")

    import tempfile

    temp = tempfile.mkdtemp(prefix="ray", dir="/tmp")  # short: Ray's socket paths live in it
    try:  # --temp-dir: the cluster's files, its address included, stay out of the user's /tmp/ray
        for args in (["--head", f"--port={address.split(':')[1]}", f"--temp-dir={temp}"], [f"--address={address}"]):
            nodes.append(subprocess.Popen([ray_cli, "start", *args, "--num-cpus=1", "--block"], env=env,
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
            deadline = time.monotonic() + 120
            while alive() < len(nodes):
                assert time.monotonic() < deadline, f"node {len(nodes)} of the cluster did not come up"
                assert nodes[-1].poll() is None, f"ray start {args} exited {nodes[-1].returncode}"
                time.sleep(2)
        cluster = tmp_path / "cluster"
        proc = subprocess.run([sys.executable, "-m", "flexrig_env", "sweep", str(sweep_file), "--out", str(cluster),
                               "--address", "auto"], env={**env, "RAY_ADDRESS": address}, capture_output=True,
                              text=True, timeout=600)
        assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    finally:
        for node in reversed(nodes):
            node.terminate()
            node.wait(timeout=120)
        shutil.rmtree(temp, ignore_errors=True)
    local = tmp_path / "local"
    assert run_sweep(sweep_file, local, workers=1, quiet=True)[0] == 0
    assert set(_statuses(cluster).values()) == {"completed"}
    for cell in read_sweep(sweep_file).cells:
        flown = (cluster / cell.name / "trajectory.csv").read_bytes()
        assert flown == (local / cell.name / "trajectory.csv").read_bytes()
