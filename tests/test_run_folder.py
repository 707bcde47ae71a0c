"""A run folder tells the truth about the run: it is replaced whole (no stale files), a crash is
named (and exits 3), metrics.json says what produced it, and `flexrig evaluate` refuses files that
do not belong together."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

import flexrig_env.cli as cli
from flexrig_env.cli import main
from flown_run import FAST, flown_once


def _strict(path: Path) -> dict:
    def refuse(constant):
        raise AssertionError(f"{path} holds {constant}: not JSON")

    return json.loads(path.read_text(), parse_constant=refuse)


@pytest.fixture(scope="module")
def flown(tmp_path_factory) -> Path:
    """One short run folder (shared with the property tests); tests work on copies (:func:`run`)."""
    return flown_once(tmp_path_factory)


@pytest.fixture
def run(flown, tmp_path) -> Path:
    copy = tmp_path / "run"
    shutil.copytree(flown, copy)
    return copy


# -- the folder is replaced whole --------------------------------------------------------------
@pytest.mark.slow  # flies (about 8 s here)
def test_flying_again_leaves_no_file_of_the_earlier_run(run, tmp_path):
    for stale in ("cameras.mp4", "run.rrd", "map.ply", "figures/reconstruction.png"):
        (run / stale).write_bytes(b"an earlier run's")
    assert main(["fly", "--out", str(run), *FAST]) == 0
    for stale in ("cameras.mp4", "run.rrd", "map.ply", "figures/reconstruction.png"):
        assert not (run / stale).exists(), stale
    assert (run / "metrics.json").exists() and (run / "figures" / "baseline.png").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]  # no staging or retired folder left


def test_a_folder_that_is_not_a_run_is_refused_and_kept(tmp_path, capsys):
    mine = tmp_path / "thesis"
    mine.mkdir()
    (mine / "chapter1.tex").write_text("precious")
    assert main(["fly", "--out", str(mine), *FAST]) == 2
    err = capsys.readouterr().err
    assert "not a flexrig run folder" in err and "--overwrite" in err
    assert sorted(p.name for p in mine.iterdir()) == ["chapter1.tex"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["thesis"]


@pytest.mark.slow  # flies (about 8 s here)
def test_overwrite_replaces_a_folder_that_is_not_a_run(tmp_path):
    mine = tmp_path / "scratch"
    mine.mkdir()
    (mine / "old.txt").write_text("x")
    assert main(["fly", "--out", str(mine), "--overwrite", *FAST]) == 0
    assert not (mine / "old.txt").exists() and (mine / "trajectory.csv").exists()


@pytest.mark.slow  # flies (about 8 s here)
def test_an_empty_folder_is_used(tmp_path):
    (tmp_path / "empty").mkdir()
    assert main(["fly", "--out", str(tmp_path / "empty"), *FAST]) == 0
    assert (tmp_path / "empty" / "metrics.json").exists()


def test_a_failed_commit_puts_the_earlier_run_back(run, tmp_path, monkeypatch):
    import os

    from flexrig_env.run_folder import RunFolder

    before = (run / "trajectory.csv").read_bytes()
    folder = RunFolder(run)
    (folder.path / "new.txt").write_text("new")
    real_rename = os.rename

    def rename(src, dst):
        if Path(src) == folder.path:
            raise OSError(28, "No space left on device")
        return real_rename(src, dst)

    monkeypatch.setattr(os, "rename", rename)
    with pytest.raises(OSError):
        folder.commit()
    monkeypatch.undo()
    assert (run / "trajectory.csv").read_bytes() == before and not (run / "new.txt").exists()
    folder.discard()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


# -- crashes are named ---------------------------------------------------------------------------
class _Falling:
    """No thrust: the drone drops to the floor."""

    def __init__(self, env):
        self.action = env.actuation.action_from_inputs([0.0, 0.0, 0.0, 0.0]).astype(np.float32)

    def reset(self, seed=None):
        pass

    def act(self, observation, info):
        return self.action


@pytest.mark.slow  # flies (about 8 s here)
def test_a_crash_is_named_everywhere_and_exits_3(tmp_path, monkeypatch, capsys):
    real = cli._policy
    monkeypatch.setattr(cli, "_policy", lambda env, agent, spec: _Falling(env) if agent == "follower"
                        else real(env, agent, spec))
    out = tmp_path / "run"
    args = ["fly", "--scenario", "hover", "--duration", "1.5", "--out", str(out), "--leader", "reference",
            "--perception", "none"]
    assert main(args) == cli.EXIT_CRASHED == 3
    m = _strict(out / "metrics.json")
    assert m["outcome"] == "crashed" and m["complete"] is True
    assert m["failures"] == {"leader": None, "follower": "crash_on_floor"} and m["ended_by"] == ["follower"]
    assert m["termination_reason"] == "partner_terminated"  # the leader's, kept as before
    assert 0.3 < m["end_time"] < 1.0 and m["samples"] < 151
    summary = capsys.readouterr().out
    assert summary.startswith("CRASHED (follower crash_on_floor at") and "complete" not in summary.split(":")[0]


def test_rollout_names_the_crash(tmp_path):
    import flexrig_env
    from flexrig_env.controllers import ReferenceController
    from flexrig_env.policies import rollout

    scenario = flexrig_env.builtin_scenario("hover").replace(duration=1.0)
    env = flexrig_env.parallel_env(scenario=scenario, perception=None)
    lead = ReferenceController(env, "leader")
    crashed, = rollout(env, {"leader": lead, "follower": _Falling(env)}, [0])
    assert crashed["failures"] == {"leader": None, "follower": "crash_on_floor"}
    assert crashed["ended_by"] == ["follower"] and crashed["outcome"] == "crashed"
    assert crashed["termination_reason"] == "partner_terminated"
    flown, = rollout(env, {"leader": lead, "follower": ReferenceController(env, "follower")}, [0])
    assert flown["outcome"] == "completed" and flown["ended_by"] == [] and flown["steps"] == 100
    stopped, = rollout(env, {"leader": lead, "follower": ReferenceController(env, "follower")}, [0], max_steps=5)
    assert stopped["outcome"] == "stopped" and stopped["failures"] == {"leader": None, "follower": None}


# -- provenance ----------------------------------------------------------------------------------
def test_metrics_say_what_produced_them(flown):
    import mujoco

    import flexrig_env

    m = _strict(flown / "metrics.json")
    p = m["provenance"]
    assert p["flexrig_env"] == flexrig_env.__version__
    assert p["versions"]["mujoco"] == mujoco.__version__ and p["versions"]["numpy"] == np.__version__
    assert {"casadi", "kiss-icp", "opencv"} <= set(p["versions"]) and "torch" not in p["versions"]
    assert p["machine"]["cores"] >= 1 and p["machine"]["cpu"]
    assert p["step_kernel"] in ("c", "python") and p["step_kernel_status"]
    if (Path(flexrig_env.__file__).parents[1] / ".git").exists():
        assert len(p["git"]["commit"]) == 40
    assert m["options"]["video"] is False and m["options"]["rerun"] is False and m["options"]["duration"] == 0.5
    assert m["options"]["perception"] == "none" and m["options"]["out"].endswith("run")
    assert m["real_time_factor"] > 0 and m["samples"] == 51 and m["outcome"] == "completed"
    assert len(m["config_sha256"]) == 64
    assert m["mpc"] == {}  # no MPC flew


@pytest.mark.slow
def test_the_mpc_solver_and_its_solve_times_are_recorded(tmp_path):
    out = tmp_path / "run"
    assert main(["fly", "--out", str(out), "--leader", "mpc", "--follower", "reference", "--perception", "none",
                 "--quiet", "--duration", "0.5"]) == 0
    mpc = _strict(out / "metrics.json")["mpc"]
    assert set(mpc) == {"leader"}
    lead = mpc["leader"]
    assert lead["solver"] == "sqp" and lead["horizon"] >= 1 and lead["stage_s"] > 0
    assert lead["solves"] == int(0.49 / lead["stage_s"] + 1e-9) + 1  # one per stage, from t = 0 to 0.49 s
    assert 0 <= lead["failures"] <= lead["solves"]
    assert 0 < lead["solve_ms"]["median"] <= lead["solve_ms"]["p99"] <= lead["solve_ms"]["max"]


# -- evaluate refuses what does not belong together ---------------------------------------------------
def _evaluate(run, capsys):
    before = (run / "metrics.json").read_bytes() if (run / "metrics.json").exists() else None
    code = main(["evaluate", str(run)])
    err = capsys.readouterr().err
    if code != 0:
        assert len(err.strip().splitlines()) == 1 and err.startswith("flexrig: error:"), err
        after = (run / "metrics.json").read_bytes() if (run / "metrics.json").exists() else None
        assert after == before, "a refused evaluation must not touch metrics.json"
    return code, err


def _rewrite(path: Path, edit):
    path.write_bytes(edit(path.read_bytes()))


@pytest.mark.parametrize("edit, fragments", [
    (lambda b: b"", ["trajectory.csv", "empty (0 bytes)"]),
    (lambda b: b.split(b"\n")[0] + b"\n", ["trajectory.csv", "a header but no samples"]),
    (lambda b: b.replace(b"leader_position_0", b"leader_x", 1), ["trajectory.csv line 1", "leader_position_0"]),
    (lambda b: b[: len(b) - 40], ["trajectory.csv line 52", "cut short"]),
    (lambda b: b"\n".join(b.split(b"\n")[:30]) + b"\n", ["trajectory.csv holds 29 samples", "recorded 51",
                                                         "cut short"]),
    (lambda b: b.replace(b"\n", b"\nabc,1\n", 1), ["trajectory.csv line 2", "2 values"]),
    (lambda b: b"\n".join(r if i != 5 else r.replace(b",", b",x", 1) for i, r in enumerate(b.split(b"\n"))),
     ["trajectory.csv line 6", "is not a number"]),
    (lambda b: b"\n".join(r for i, r in enumerate(b.split(b"\n")) if i != 10), ["trajectory.csv line 11", "time"]),
])
def test_evaluate_refuses_a_damaged_trajectory(run, capsys, edit, fragments):
    _rewrite(run / "trajectory.csv", edit)
    code, err = _evaluate(run, capsys)
    assert code == 2
    for fragment in fragments:
        assert fragment in err, (fragment, err)


def test_evaluate_refuses_a_run_without_config(run, capsys):
    (run / "config.toml").unlink()
    code, err = _evaluate(run, capsys)
    assert code == 2 and "config.toml does not exist" in err and "default" in err


def test_evaluate_refuses_a_config_changed_since_the_flight(run, capsys):
    _rewrite(run / "config.toml", lambda b: b.replace(b"amplitude = ", b"amplitude = 0.5 #", 1))
    code, err = _evaluate(run, capsys)
    assert code == 2 and "changed since the flight" in err


def test_evaluate_refuses_a_damaged_metrics_file(run, capsys):
    _rewrite(run / "metrics.json", lambda b: b[: len(b) // 2])
    code, err = _evaluate(run, capsys)
    assert code == 2 and "metrics.json line" in err and "not valid JSON" in err


def test_evaluate_without_metrics_flags_the_unknown_outcome(run, capsys):
    (run / "metrics.json").unlink()
    _rewrite(run / "trajectory.csv", lambda b: b"\n".join(b.split(b"\n")[:30]) + b"\n")
    code, _ = _evaluate(run, capsys)
    assert code == 0
    m = _strict(run / "metrics.json")
    assert m["complete"] is False and m["outcome"] is None and "29 of the 51 samples" in m["evaluation_note"]


def test_evaluate_keeps_the_recorded_outcome_and_provenance(run, capsys, flown):
    code, _ = _evaluate(run, capsys)
    assert code == 0
    m, original = _strict(run / "metrics.json"), _strict(flown / "metrics.json")
    assert m["complete"] is True and m["outcome"] == "completed" and m["provenance"] == original["provenance"]
    assert m["leader_path_rmse"] == pytest.approx(original["leader_path_rmse"], rel=1e-9)


def _write_map(run: Path, n=40, recorded=None, legacy=False):
    """A map of ``n`` points in ``map.ply``: written by VoxelMap.write_ply, or with ``legacy`` in the
    layout flexrig_env wrote before the uncertainty and observations (x y z red green blue count)."""
    from flexrig_env.perception.map import VoxelMap

    points = np.random.default_rng(0).uniform([2, -2, 0], [8, 2, 3], (n, 3))
    if legacy:
        header = (f"ply\nformat binary_little_endian 1.0\ncomment test map\nelement vertex {n}\nproperty float x\n"
                  "property float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n"
                  "property uint count\nend_header\n")
        body = np.zeros(n, dtype=[("xyz", "<f4", 3), ("rgb", "u1", 3), ("count", "<u4")])
        body["xyz"] = points
        (run / "map.ply").write_bytes(header.encode() + body.tobytes())
    else:
        vmap = VoxelMap(0.01)
        vmap.add(points, np.zeros((n, 3)), sigma=np.full(n, 0.02))
        assert len(vmap) == n
        vmap.write_ply(run / "map.ply")
    m = json.loads((run / "metrics.json").read_text())
    m["map"] = {"points": n if recorded is None else recorded}
    (run / "metrics.json").write_text(json.dumps(m))


@pytest.mark.parametrize("legacy", [False, True])
def test_evaluate_scores_a_map(run, capsys, legacy):
    """This version's map.ply, and the earlier layout (a run flown before the uncertainty and
    observations were written), score alike."""
    _write_map(run, legacy=legacy)
    code, _ = _evaluate(run, capsys)
    assert code == 0
    m = _strict(run / "metrics.json")
    assert m["map"]["points"] == 40 and m["evaluated_from"] == "trajectory.csv, map.ply, scene.xml"
    assert 0 < m["map"]["median"] < 5


def _drop_property(data: bytes) -> bytes:
    """map.ply without its observations property (header line and the 4 bytes of each record)."""
    end = data.index(b"end_header\n") + len(b"end_header\n")
    body = np.frombuffer(data[end:], dtype=np.uint8).reshape(40, 27)[:, :23]
    return data[:end].replace(b"property uint observations\n", b"") + body.tobytes()


@pytest.mark.parametrize("damage, fragments", [
    (lambda run: _rewrite(run / "map.ply", lambda b: b[:-7]), ["map.ply", "cut short"]),
    (lambda run: _rewrite(run / "map.ply", lambda b: b[:-27]), ["map.ply", "cut short"]),  # a whole record
    (lambda run: _rewrite(run / "map.ply", _drop_property), ["map.ply", "vertex properties", "expected"]),
    (lambda run: _rewrite(run / "map.ply", lambda b: b[:60]), ["map.ply", "no end_header"]),
    (lambda run: (run / "map.ply").write_bytes(b""), ["map.ply", "empty"]),
    (lambda run: (run / "map.ply").unlink(), ["map.ply is missing"]),
    (lambda run: (run / "scene.xml").unlink(), ["scene.xml is missing"]),
    (lambda run: _rewrite(run / "scene.xml", lambda b: b[: len(b) // 2]), ["scene.xml", "MuJoCo cannot load it"]),
    (lambda run: _write_map(run, n=40, recorded=41), ["holds 40 points", "records 41"]),
])
def test_evaluate_refuses_a_damaged_map(run, capsys, damage, fragments):
    _write_map(run)
    damage(run)
    code, err = _evaluate(run, capsys)
    assert code == 2
    for fragment in fragments:
        assert fragment in err, (fragment, err)
