"""The flexrig command never shows a traceback for a user's mistake: one line naming the problem,
exit 2, and nothing written (no folder, no half-made staging folder beside it)."""

import os
import sys
from pathlib import Path

import pytest

from flexrig_env.cli import main

FAST = ["--leader", "reference", "--follower", "reference", "--perception", "none", "--quiet", "--duration", "0.5"]


def _one_error_line(capsys, *fragments):
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith(("flexrig: error:", "flexrig fly: error:")), lines[0]
    assert "Traceback" not in captured.err
    for fragment in fragments:
        assert fragment in lines[0], (fragment, lines[0])
    return lines[0]


def _listing(folder: Path):
    return sorted(p.name for p in folder.iterdir())


def test_out_on_an_existing_file(tmp_path, capsys):
    target = tmp_path / "file"
    target.write_text("mine")
    assert main(["fly", "--out", str(target), *FAST]) == 2
    _one_error_line(capsys, str(target), "existing file")
    assert target.read_text() == "mine" and _listing(tmp_path) == ["file"]


def test_out_under_a_regular_file(tmp_path, capsys):
    (tmp_path / "file").write_text("mine")
    assert main(["fly", "--out", str(tmp_path / "file" / "run"), *FAST]) == 2
    _one_error_line(capsys, "is a file, not a folder")
    assert _listing(tmp_path) == ["file"]


def test_out_where_the_file_system_refuses_even_root(tmp_path, capsys):
    # chmod does not stop root; /sys refuses new entries to every user (EPERM), as a read-only mount would.
    if not Path("/sys").is_dir():
        pytest.skip("no /sys here")
    out = "/sys/flexrig_test_run"
    assert main(["fly", "--out", out, *FAST]) == 2
    _one_error_line(capsys, out, "cannot be written")
    assert not os.path.exists(out)


def test_out_in_a_folder_without_write_permission(tmp_path, capsys, monkeypatch):
    # What a read-only file system answers: access(2) says no (also for root, with EROFS).
    parent = tmp_path / "ro"
    parent.mkdir()
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda p, mode, **kw: False if Path(p) == parent else real_access(p, mode, **kw))
    assert main(["fly", "--out", str(parent / "run"), *FAST]) == 2
    _one_error_line(capsys, "cannot be written", "Permission denied")
    assert _listing(parent) == []


def test_missing_parents_made_for_a_refused_run_are_removed(tmp_path, capsys):
    # --follower names a checkpoint that does not exist: found once the env is built, inside the staging.
    out = tmp_path / "a" / "b" / "run"
    assert main(["fly", "--out", str(out), *FAST, "--follower", str(tmp_path / "missing.zip")]) == 2
    _one_error_line(capsys, "missing.zip", "does not exist")
    assert _listing(tmp_path) == []


@pytest.mark.parametrize("args, fragment", [
    (["--seed", "-1"], "--seed: -1 is negative"),
    (["--seed", "x"], "--seed: 'x' is not an integer"),
    (["--duration", "nan"], "--duration: 'nan' is not a finite number"),
    (["--baseline", "inf"], "--baseline: 'inf' is not a finite number"),
    (["--perception", "lidar"], "--perception: invalid choice"),
    (["--action-type", "wings"], "--action-type: invalid choice"),
    (["--leader", "genius"], "--leader 'genius': expected one of"),
])
def test_bad_options(tmp_path, capsys, args, fragment):
    code = main(["fly", "--out", str(tmp_path / "run"), "--quiet", *args])
    assert code == 2
    _one_error_line(capsys, fragment)
    assert _listing(tmp_path) == []


def test_bad_options_exit_2_from_the_real_command(tmp_path):
    import subprocess

    proc = subprocess.run([sys.executable, "-m", "flexrig_env", "fly", "--seed", "-1", "--out", str(tmp_path / "r")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and "--seed" in proc.stderr


def test_a_directory_as_scenario(tmp_path, capsys):
    assert main(["fly", "--scenario", str(tmp_path), "--out", str(tmp_path / "run"), *FAST]) == 2
    _one_error_line(capsys, "is a directory", "config.toml")
    assert _listing(tmp_path) == []


def test_rerun_without_the_viz_extra_fails_before_writing(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "rerun", None)  # `import rerun` now raises ImportError
    out = tmp_path / "run"
    assert main(["fly", "--out", str(out), "--rerun", *FAST]) == 2
    _one_error_line(capsys, "--rerun needs rerun-sdk", "[viz]")
    assert _listing(tmp_path) == []


@pytest.mark.slow  # flies (about 8 s here)
def test_rerun_without_the_viz_extra_leaves_an_earlier_run_as_it_was(tmp_path, capsys, monkeypatch):
    out = tmp_path / "run"
    assert main(["fly", "--out", str(out), *FAST]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    monkeypatch.setitem(sys.modules, "rerun", None)
    assert main(["fly", "--out", str(out), "--rerun", *FAST]) == 2
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before
    assert _listing(tmp_path) == ["run"]


@pytest.mark.parametrize("table, fragments", [
    ('folower = "x.zip"', ["run.folower = 'x.zip': unknown key", "follower"]),
    ("seed = -3", ["run.seed = -3: expected an integer >= 0"]),
    ("seed = 1.5", ["run.seed = 1.5: expected an integer >= 0"]),
    ("seed = true", ["run.seed = True: expected an integer >= 0"]),
    ('perception = "lidar"', ["run.perception = 'lidar': expected one of"]),
    ('action_type = "wings"', ["run.action_type = 'wings': expected one of"]),
    ('leader = "genius"', ["run.leader = 'genius': expected one of"]),
    ("control_rate = nan", ["run.control_rate = nan: expected a positive number"]),
    ('physics_dt = "fast"', ["run.physics_dt = 'fast': expected a positive number"]),
    ('seed = -1\nfolower = "x"', ["run.seed = -1", "run.folower = 'x': unknown key"]),  # all at once
])
def test_the_run_table_is_checked(tmp_path, capsys, table, fragments):
    config = tmp_path / "site.toml"
    config.write_text(f"[run]\n{table}\n")
    assert main(["fly", "--scenario", str(config), "--out", str(tmp_path / "run"), *FAST]) == 2
    _one_error_line(capsys, "site.toml", *fragments)
    assert _listing(tmp_path) == ["site.toml"]


def test_a_run_table_that_is_not_a_table(tmp_path, capsys):
    config = tmp_path / "site.toml"
    config.write_text('run = "fast"\n')
    assert main(["fly", "--scenario", str(config), "--out", str(tmp_path / "run"), *FAST]) == 2
    _one_error_line(capsys, "expected a [run] table")


@pytest.mark.slow  # flies (about 8 s here)
def test_the_run_table_is_honoured(tmp_path):
    import json

    config = tmp_path / "site.toml"
    config.write_text("[run]\nseed = 7\ncontrol_rate = 200.0\n")
    out = tmp_path / "run"
    assert main(["fly", "--scenario", str(config), "--out", str(out), *FAST]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["seed"] == 7 and metrics["samples"] == 101  # 0.5 s at 200 Hz, plus the start


def test_version(capsys):
    import flexrig_env

    assert main(["--version"]) == 0
    assert capsys.readouterr().out.startswith(f"flexrig {flexrig_env.__version__}")


def test_bench_writes_under_runs_not_over_the_tracked_results(tmp_path, monkeypatch):
    scripts = tmp_path / "checkout" / "benchmarks"
    scripts.mkdir(parents=True)
    (scripts / "env_throughput.py").write_text(
        "import pathlib, sys; pathlib.Path('argv.txt').write_text(repr(sys.argv[1:]))\n")
    monkeypatch.chdir(tmp_path)
    assert main(["bench", "env", "--benchmarks", str(scripts)]) == 0
    argv = eval((tmp_path / "checkout" / "argv.txt").read_text())
    assert argv == ["--out", str(tmp_path / "runs" / "bench" / "env_throughput.json")]
    assert main(["bench", "env", "--benchmarks", str(scripts), "--out", "elsewhere"]) == 0
    assert eval((tmp_path / "checkout" / "argv.txt").read_text())[1] == str(tmp_path / "elsewhere" /
                                                                          "env_throughput.json")
    assert main(["bench", "env", "--benchmarks", str(scripts), "--update-results"]) == 0
    assert eval((tmp_path / "checkout" / "argv.txt").read_text()) == []  # the script's default: benchmarks/results


def test_every_benchmark_script_takes_out():
    root = Path(__file__).resolve().parents[1] / "benchmarks"
    from flexrig_env.cli import BENCHMARKS

    for script in BENCHMARKS.values():
        assert '"--out"' in (root / script).read_text(), script
