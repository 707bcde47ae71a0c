"""The [sensors] table: a drifting VIO odometry, lost frames, image noise and motion blur between the
simulator and the SfM pipeline; the map reported as built and after one rigid alignment."""

import math
import re
import warnings

import numpy as np
import pytest

import flexrig_env
from flexrig_env.perception.bundle import rotation_matrix
from flexrig_env.perception.camera import CameraPose
from flexrig_env.perception.evaluation import rigid_alignment
from flexrig_env.scenario import Scenario, tomllib
from flexrig_env.sensors import CameraSensor, Sensors, VioOdometry
from flexrig_env.sensors.camera import blur_kernel, centre_flow


def test_the_vio_drift_grows_like_the_square_root_of_time():
    sensors = Sensors(odometry="vio", position_random_walk=0.01, attitude_random_walk=0.05)
    odo = VioOdometry(sensors, ("leader", "follower"))
    ends = {4.0: [], 16.0: []}
    for seed in range(400):
        odo.reset(np.random.default_rng(seed))
        for t in range(1, 321):  # 16 s at the camera's 20 Hz
            odo.step(0.05)
            if t * 0.05 in (4.0, 16.0):
                ends[t * 0.05].append(odo.position_error["leader"].copy())
    rms = {t: float(np.sqrt(np.mean(np.sum(np.square(v), axis=1)))) for t, v in ends.items()}
    # E|e|^2 = 3 sigma^2 t: 0.01 m/sqrt(s) over 16 s is 0.069 m, over 4 s half of it
    assert rms[16.0] == pytest.approx(0.01 * math.sqrt(3 * 16.0), rel=0.1)
    assert rms[16.0] / rms[4.0] == pytest.approx(2.0, rel=0.15)


def test_the_vio_estimate_is_the_truth_moved_by_its_drift_and_bias():
    odo = VioOdometry(Sensors(odometry="vio", attitude_bias=0.5), ("leader", "follower"))
    odo.reset(np.random.default_rng(1))
    truth = CameraPose(rotation_matrix(np.array([0.1, -0.2, 0.3])), np.array([1.0, 2.0, 3.0]))
    est = odo.estimate("leader", truth)
    np.testing.assert_allclose(est.position, truth.position)  # no position drift configured
    angle = np.degrees(np.arccos((np.trace(est.rotation @ truth.rotation.T) - 1) / 2))
    assert angle == pytest.approx(0.5, abs=1e-6)  # the bias alone, exactly its size
    assert not np.allclose(odo.bias["leader"], odo.bias["follower"])  # one per drone


def test_frames_are_lost_at_their_rate_and_noise_has_its_size():
    cam = CameraSensor(Sensors(frame_drop=0.2, image_noise=4.0), focal=580.0)
    cam.reset(np.random.default_rng(0))
    assert np.mean([cam.dropped() for _ in range(5000)]) == pytest.approx(0.2, abs=0.02)
    grey = np.full((120, 160, 3), 128, np.uint8)
    out = cam.deliver(grey, np.zeros(3), np.zeros(3), 5.0)
    assert out.dtype == np.uint8 and np.std(out.astype(float) - 128) == pytest.approx(4.0, rel=0.05)
    black = cam.deliver(np.zeros_like(grey), np.zeros(3), np.zeros(3), 5.0)
    assert black.min() == 0  # clipped to 8 bits, never wrapped


def test_motion_blur_smears_along_the_flow():
    # turning about the camera's y axis at 1 rad/s for 10 ms moves the centre 5.8 px along -x
    flow = 0.01 * centre_flow(580.0, np.zeros(3), np.array([0.0, 1.0, 0.0]), 5.0)
    np.testing.assert_allclose(flow, [-5.8, 0.0])
    kernel = blur_kernel(flow)
    assert kernel.shape[0] % 2 == 1 and kernel.sum() == pytest.approx(1.0)
    assert np.count_nonzero(kernel.sum(axis=1)) == 1  # a horizontal line
    assert blur_kernel(np.array([0.2, 0.1])) is None  # under half a pixel: none
    cam = CameraSensor(Sensors(exposure_time=0.01), focal=580.0)
    stripes = np.zeros((40, 40, 3), np.uint8)
    stripes[:, ::8] = 255
    blurred = cam.deliver(stripes, np.zeros(3), np.array([0.0, 1.0, 0.0]), 5.0)
    assert blurred[:, :, 0].std(axis=1).mean() < 0.6 * stripes[:, :, 0].std(axis=1).mean()  # across x: smeared
    assert np.all(blurred == blurred[:1])  # every row alike: nothing moved along y


def test_rigid_alignment_recovers_a_known_motion():
    rng = np.random.default_rng(2)
    R = rotation_matrix(np.array([0.01, -0.02, 0.03]))
    t = np.array([0.05, -0.02, 0.01])
    true = [CameraPose(rotation_matrix(rng.normal(0, 0.1, 3)), np.array([0.15 * k, math.sin(k / 3), 2.0]))
            for k in range(30)]
    # the estimate is the truth moved by the inverse: the alignment must find (R, t)
    est = [CameraPose(R.T @ p.rotation, R.T @ (p.position - t)) for p in true]
    R_fit, t_fit = rigid_alignment(est, true)
    np.testing.assert_allclose(R_fit, R, atol=1e-12)
    np.testing.assert_allclose(t_fit, t, atol=1e-12)
    np.testing.assert_array_equal(rigid_alignment([], [])[0], np.eye(3))


def test_the_table_is_checked_and_the_old_key_is_an_alias():
    with pytest.raises(ValueError, match=re.escape("sensors.position_random_walk = 0.01: expected 0 with odometry = "
                                                   "'exact'")):
        Sensors(position_random_walk=0.01)
    with pytest.raises(ValueError, match=re.escape("sensors.frame_drop = 1.0")):
        Sensors(frame_drop=1.0)
    with pytest.raises(ValueError, match=re.escape("sensors.odometry = 'gps'")):
        Scenario.from_dict({"sensors": {"odometry": "gps"}})
    with pytest.warns(FutureWarning, match="'odometry_noise' is now 'sensors.baseline_noise'"):
        old = Scenario.from_dict({"odometry_noise": 0.02})
    assert old.sensors.baseline_noise == 0.02
    with pytest.raises(ValueError, match="odometry_noise is the old name"), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        Scenario.from_dict({"odometry_noise": 0.02, "sensors": {"baseline_noise": 0.01}})
    typical = Scenario(sensors=Sensors.typical())
    assert Scenario.from_dict(tomllib.loads(typical.to_toml())) == typical
    assert flexrig_env.parallel_env(scenario=old, perception="sfm").odometry_noise == 0.02


def _sfm_run(sensors: Sensors, steps: int, seed: int = 0):
    sc = flexrig_env.builtin_scenario("paper_in_formation").replace(sensors=sensors)
    env = flexrig_env.parallel_env(scenario=sc, perception="sfm", max_cycles=steps)
    env.reset(seed=seed)
    hover = np.zeros(4, np.float32)
    from helpers import hover_action

    hover = hover_action(env)
    while env.agents:
        env.step({"leader": hover, "follower": hover})
    return env


def test_lost_frames_are_skipped_and_reported_never_raised():
    env = _sfm_run(Sensors(frame_drop=0.5, image_noise=2.0), 100)  # 20 camera ticks, half of them lost
    report = env.map_report()
    assert 0 < report["skipped_frames"]["frame dropped"] < report["frames"]
    assert env.sfm.keyframes >= 1 and report["world_frame"]["points"] > 0
    again = _sfm_run(Sensors(frame_drop=0.5, image_noise=2.0), 100)
    assert again.map_report()["skipped_frames"] == report["skipped_frames"]  # drawn from the reset seed
    np.testing.assert_array_equal(again.sfm.map.points, env.sfm.map.points)


def test_with_vio_the_pipeline_is_given_the_estimate_and_scored_against_the_truth():
    env = _sfm_run(Sensors(odometry="vio", position_random_walk=0.05, attitude_bias=1.0), 150)
    task = env._sfm
    true, est = task.keyframe_poses[-1]
    assert not np.allclose(est.position, true.position)  # the pipeline was given the estimate, not the truth
    odometry = env.map_report()["odometry"]
    assert len(task.keyframe_baselines) >= 2  # the first at the start, before any drift
    assert odometry["baseline_error_max"] > 0  # the scale the map was given is the estimate's
    drift = odometry["drift"]
    assert drift["leader"]["attitude"] == pytest.approx(1.0, abs=1e-9)  # no attitude walk: the bias alone
    exact = _sfm_run(Sensors(), 60).map_report()
    assert exact["odometry"]["drift"] is None and exact["alignment"]["rotation_deg"] == pytest.approx(0.0, abs=1e-9)
    assert exact["odometry"]["baseline_error_median"] == pytest.approx(0.0, abs=1e-12)
