"""The flexrig command: a run folder with every file, exact re-runs, clear errors, safe interruption."""

import json
import os
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest

from flexrig_env.cli import main

FAST = ["--leader", "reference", "--follower", "reference", "--perception", "geometric", "--quiet"]


def _fly(out, *extra):
    return main(["fly", "--duration", "1.5", "--out", str(out), *FAST, *extra])


@pytest.mark.slow
def test_fly_writes_every_file(tmp_path):
    out = tmp_path / "run"
    assert _fly(out, "--video") == 0
    for name in ("config.toml", "scene.xml", "trajectory.csv", "metrics.json", "cameras.mp4",
                 "figures/trajectory_3d.png", "figures/attitude_difference.png", "figures/baseline.png",
                 "figures/overlap.png", "figures/chase_view.png", "textures/floor_tex.png"):
        assert (out / name).stat().st_size > 0, name
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["complete"] is True and metrics["samples"] == 151
    header = (out / "trajectory.csv").read_text().splitlines()[0].split(",")
    assert header[0] == "time" and "leader_inputs_0" in header and "follower_quaternion_3" in header
    video = cv2.VideoCapture(str(out / "cameras.mp4"))
    assert int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == 30  # 1.5 s at 20 Hz
    assert int(video.get(cv2.CAP_PROP_FRAME_WIDTH)) == 1280
    assert not list(out.rglob("*.tmp*"))


@pytest.mark.slow
def test_rerunning_config_reproduces_the_trajectory_exactly(tmp_path):
    assert _fly(tmp_path / "a", "--seed", "4", "--baseline", "1.5") == 0
    assert main(["fly", "--scenario", str(tmp_path / "a" / "config.toml"), "--out", str(tmp_path / "b"),
                 "--quiet"]) == 0
    a = (tmp_path / "a" / "trajectory.csv").read_text()
    b = (tmp_path / "b" / "trajectory.csv").read_text()
    assert a == b
    assert json.loads((tmp_path / "b" / "metrics.json").read_text())["seed"] == 4


@pytest.mark.slow
def test_evaluate_recomputes_the_metrics(tmp_path):
    out = tmp_path / "run"
    assert _fly(out) == 0
    flown = json.loads((out / "metrics.json").read_text())
    (out / "metrics.json").unlink()
    assert main(["evaluate", str(out)]) == 0
    again = json.loads((out / "metrics.json").read_text())
    for key in ("leader_path_rmse", "duration", "samples"):
        assert again[key] == pytest.approx(flown[key], rel=1e-9, abs=1e-12), key


def test_bad_scenario_file_gives_the_documented_error(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[path]\namplitude = 'big'\n")
    assert main(["fly", "--scenario", str(bad), "--out", str(tmp_path / "x"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "path.amplitude = 'big': expected a number in [0, 10000] (m)" in err and "bad.toml" in err
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("args, match", [
    (["--leader", "genius"], "expected one of"),
])
def test_missing_capabilities_fail_clearly(tmp_path, capsys, args, match):
    assert main(["fly", "--out", str(tmp_path / "x"), "--quiet", *args]) == 2
    assert match in capsys.readouterr().err


def test_scenarios_lists_the_builtins(capsys):
    assert main(["scenarios"]) == 0
    assert "paper_sinusoid" in capsys.readouterr().out


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_interrupted_run_leaves_a_valid_folder(tmp_path, sig):
    out = tmp_path / "run"
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    # 10 simulated minutes: far longer than the test waits, so the signal always lands mid-flight
    # (a 60 s flight at 20x real time was over within the old fixed wait on a fast run).
    # SIGINT back to its default in the child: a shell that starts pytest in the background hands
    # its children SIGINT ignored, and Python then never raises KeyboardInterrupt.
    # The hover scenario: a 10-minute path of the paper's would leave the flight volume (refused).
    proc = subprocess.Popen([sys.executable, "-m", "flexrig_env", "fly", "--scenario", "hover", "--duration", "600",
                             "--out", str(out), *FAST], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.time() + 60
    # The run is written in a hidden sibling (swapped into place at the end): it has started when that
    # sibling holds scene.xml.
    while not list(tmp_path.glob(".run.flexrig-new-*/scene.xml")) and time.time() < deadline:
        time.sleep(0.1)
    assert not out.exists()  # nothing in place before the end
    time.sleep(1.5)  # fly for a while
    proc.send_signal(sig)
    proc.communicate(timeout=60)
    assert proc.returncode == 130
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["complete"] is False
    rows = (out / "trajectory.csv").read_text().splitlines()
    assert 10 < len(rows) - 1 < 60001
    times = np.array([float(r.split(",")[0]) for r in rows[1:]])
    assert np.all(np.diff(times) > 0)
    assert not list(out.rglob("*.tmp*"))
    assert metrics["outcome"] == "interrupted"
    assert [p.name for p in tmp_path.iterdir()] == ["run"]  # no staging folder left beside it


@pytest.mark.slow
def test_fly_with_sfm_writes_a_map_near_the_true_surfaces(tmp_path):
    from plyfile import PlyData  # a standard PLY reader, not ours

    from flexrig_env.assets.world import world_geometry

    out = tmp_path / "run"
    assert main(["fly", "--duration", "6", "--out", str(out), *FAST, "--perception", "sfm"]) == 0
    vertex = PlyData.read(str(out / "map.ply"))["vertex"]
    xyz = np.column_stack([vertex["x"], vertex["y"], vertex["z"]]).astype(float)
    rgb = np.column_stack([vertex["red"], vertex["green"], vertex["blue"]])
    assert len(xyz) > 300 and rgb.shape == (len(xyz), 3)
    import mujoco

    world = world_geometry(mujoco.MjModel.from_xml_path(str(out / "scene.xml")))
    d = world.distance_to_surface(xyz)
    assert np.median(d) < 0.15
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["map"]["points"] == len(xyz) and metrics["map"]["keyframes"] >= 2
    # Completeness as the reconstruction benchmark measures it, from the true poses of every keyframe.
    done = metrics["map"]["completeness"]
    assert done["cells_stereo_seen"] > 100 and done["cells_seen"] >= done["cells_stereo_seen"]
    assert 0.05 < done["of_stereo_seen_cells"] <= 1 and done["of_stereo_seen_cells_confirmed"] <= done[
        "of_stereo_seen_cells"]
    # map.ply's count property: keyframes that saw each voxel (>= 1), as documented.
    assert vertex["count"].min() >= 1 and vertex["count"].max() <= metrics["map"]["keyframes"]
    # its uncertainty (the stereo model's standard deviation, m): a point at 6 m over 1 m is
    # uncertain by centimetres (36 * 0.89 / 579 px: 5.5 cm), none more than one point at the
    # pipeline's 12 m limit (0.22 m), and a voxel that more points made is less uncertain
    from flexrig_env.params import CameraParams

    sigma = np.asarray(vertex["uncertainty"], dtype=float)
    one_at_12m = 12.0 ** 2 * 0.89 / (CameraParams().focal_length * 0.95)  # the baseline within 5% of 1 m
    assert np.isfinite(sigma).all() and 0.01 < np.median(sigma) < 0.15 and sigma.max() <= one_at_12m
    many = vertex["observations"] >= np.percentile(vertex["observations"], 75)
    assert np.median(sigma[many]) < np.median(sigma[~many])
    assert (out / "figures" / "reconstruction.png").stat().st_size > 0
    # the map two ways (issue 16): with exact odometry, as built is where the truth is
    m = metrics["map"]
    assert m["world_frame"]["points"] == m["aligned"]["points"] > 300 and m["skipped_frames"] == {}
    assert m["alignment"]["rotation_deg"] < 1e-3 and m["alignment"]["translation_m"] < 1e-4
    assert m["aligned"]["median"] == pytest.approx(m["world_frame"]["median"], abs=1e-4)
    # the processing time per stage, each against its budget
    timing = metrics["processing_time"]
    assert timing["camera_period_ms"] == pytest.approx(50.0)
    stages = timing["stages"]
    assert {"render", "tracking", "matching", "two_view", "adjustment", "map_merge"} <= set(stages)
    assert stages["render"]["samples"] >= stages["matching"]["samples"] >= metrics["map"]["keyframes"] - 1
    assert all(0 < v["median_ms"] <= v["p99_ms"] and v["budget_ms"] > 0 for v in stages.values())
    # evaluate recomputes the map's accuracy from map.ply and scene.xml alone.
    flown = metrics["map"]["median"]
    (out / "metrics.json").unlink()
    assert main(["evaluate", str(out)]) == 0
    again = json.loads((out / "metrics.json").read_text())["map"]
    assert again["points"] == len(xyz) and again["median"] == pytest.approx(flown, rel=1e-4)


@pytest.mark.slow
def test_fly_with_an_sb3_follower(tmp_path):
    sb3 = pytest.importorskip("stable_baselines3", reason="the RL parts need the [rl] extra")
    import gymnasium

    env = gymnasium.make("FlexRig/Follower-v0", perception=None, action_type="thrust_rates")
    model = sb3.PPO("MlpPolicy", env, n_steps=64, batch_size=32, seed=0, device="cpu")
    model.learn(64)
    ckpt = tmp_path / "ppo_follower.zip"
    model.save(str(ckpt))
    out = tmp_path / "run"
    code = main(["fly", "--duration", "0.5", "--out", str(out), "--quiet", "--perception", "none",
                 "--action-type", "thrust_rates", "--leader", "reference", "--follower", str(ckpt)])
    assert code == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["follower"] == str(ckpt) and metrics["complete"]
    versions = metrics["provenance"]["versions"]  # an SB3 policy flew: its libraries are recorded too
    assert versions["stable-baselines3"] == sb3.__version__ and versions["torch"]


@pytest.mark.slow
def test_fly_writes_a_rerun_recording(tmp_path):
    pytest.importorskip("rerun", reason="Rerun recordings need the [viz] extra")
    out = tmp_path / "run"
    assert main(["fly", "--duration", "1", "--out", str(out), "--rerun", *FAST]) == 0
    data = (out / "run.rrd").read_bytes()
    assert data[:4] == b"RRF2" and len(data) > 20_000  # Rerun's file magic; images and poses inside
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["rerun_image_frames"] == 6  # 1 s at 5 Hz, plus the first


def test_bench_reports_missing_scripts_clearly(tmp_path, capsys):
    assert main(["bench", "env", "--benchmarks", str(tmp_path)]) == 2
    assert "env_throughput.py" in capsys.readouterr().err


def test_bench_runs_a_benchmark_script(tmp_path):
    (tmp_path / "benchmarks").mkdir()
    script = tmp_path / "benchmarks" / "env_throughput.py"
    script.write_text("import pathlib; pathlib.Path('ran.txt').write_text('yes')\n")
    assert main(["bench", "env", "--benchmarks", str(tmp_path / "benchmarks")]) == 0
    assert (tmp_path / "ran.txt").read_text() == "yes"  # run from the checkout's root
