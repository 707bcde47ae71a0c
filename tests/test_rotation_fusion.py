"""The pipeline's rotation fusion on a flight: images measure odometry's relative-attitude bias."""

import numpy as np
import pytest

import flexrig_env
from flexrig_env.controllers import ReferenceController
from flexrig_env.perception.bundle import rotation_matrix
from flexrig_env.perception.camera import CameraPose
from flexrig_env.perception.evaluation import map_accuracy, relative_pose_error
from flexrig_env.perception.pipeline import SfMPipeline

BIAS = rotation_matrix(np.radians([0.3, -0.25, 0.2]))  # 0.44 degrees on the follower's odometry


@pytest.fixture(scope="module")
def flight():
    """12 s in formation at 20 Hz: the frames, the true poses and the follower's biased odometry."""
    env = flexrig_env.parallel_env(scenario="paper_in_formation", perception=None, max_cycles=1200)
    pol = {a: ReferenceController(env, a) for a in env.possible_agents}
    obs, infos = env.reset(seed=0)
    frames = []
    while env.agents:
        obs, _, _, _, infos = env.step({a: pol[a].act(obs[a], infos[a]) for a in env.agents})
        if env._steps % env.camera_period == 0:
            im = env.camera_images()
            frames.append((im["leader"], im["follower"], env.camera_pose("leader"), env.camera_pose("follower")))
    return env, frames


def run(env, frames, bias=BIAS, **kwargs):
    pipe = SfMPipeline(env.intrinsics, env.distortion, **kwargs)
    latest = {}  # frame -> its reconstruction as last merged (provisional ones are merged again)
    for left, right, pl, pf in frames:
        odometry = CameraPose(pf.rotation @ bias, pf.position)
        res = pipe.process(left, right, pl, float(np.linalg.norm(pf.position - pl.position)), odometry)
        latest.update({rec.frame: rec for rec in res.merged})
    merged = [latest[k] for k in sorted(latest)]
    errors = []
    for rec in merged:
        _, _, pl, pf = frames[rec.frame]
        true_R, true_t = pf.rotation.T @ pl.rotation, pf.rotation.T @ (pl.position - pf.position)
        two_view = rec.two_view_R if rec.two_view_R is not None else rec.R
        errors.append((*relative_pose_error(rec.R, rec.t, true_R, true_t),
                       relative_pose_error(two_view, rec.t, true_R, true_t)[0]))
    return pipe, merged, np.array(errors)


@pytest.mark.slow
def test_fusion_beats_two_view_rotation_despite_biased_odometry(flight):
    env, frames = flight
    pipe, merged, errors = run(env, frames)
    assert pipe.keyframes >= 10 and len(merged) == pipe.keyframes  # every keyframe is in the map
    fused, _, two_view = np.median(errors, axis=0)
    # The images alone: ~0.1 degrees; odometry alone: 0.44; their fusion: well under both.
    assert fused < 0.1 and fused < 0.7 * two_view
    alone, _, _ = run(env, frames, rotation_window=0)
    # ...and a better map than the images' rotation alone gives (11 cm median on this flight).
    assert (map_accuracy(pipe.map.points, env.world)["median"]
            < 0.6 * map_accuracy(alone.map.points, env.world)["median"])


@pytest.mark.slow
def test_without_fusion_the_images_alone_give_the_rotation(flight):
    env, frames = flight
    pipe, merged, errors = run(env, frames[:200], rotation_window=0)
    assert len(merged) == pipe.keyframes >= 5
    assert all(rec.two_view_R is None for rec in merged)
    assert np.median(errors[:, 0]) < 0.3  # images only: neither odometry's bias nor its help


@pytest.mark.slow
def test_the_leader_motion_measures_the_bias_better_than_the_images(flight):
    from flexrig_env.perception.bundle import rotation_vector

    env, frames = flight
    true_bias = rotation_vector(BIAS)  # R_true R_odometry^T, with R_odometry = BIAS^T R_true
    motion, _, errors = run(env, frames)
    images, _, images_errors = run(env, frames, bias_from_motion=False)
    assert len(motion.bias.motion) >= motion.keyframes - 2  # every keyframe after the first measures it
    motion_error = np.degrees(np.abs(motion.bias.estimate() - true_bias))
    assert np.all(motion_error < 0.015), motion_error  # of 0.44 degrees
    # The fused relative rotation: 0.012 against the images' window's 0.021 degrees on this flight.
    assert np.median(errors[:, 0]) < 0.8 * np.median(images_errors[:, 0])


@pytest.mark.slow
def test_trimmed_motion_measurements_estimate_the_bias_closer(flight):
    """bias_trim=2.5: each motion measurement solved again without its outlying points. On this
    flight the bias estimate ends 0.004 degrees off about the vertical axis instead of 0.012, the
    median keyframe's rotation 0.006 instead of 0.017, and the map is closer."""
    from flexrig_env.perception.bundle import rotation_vector

    env, frames = flight
    huber, _, errors = run(env, frames)
    trimmed, _, trimmed_errors = run(env, frames, bias_trim=2.5)
    true_bias = rotation_vector(BIAS)
    assert np.all(np.degrees(np.abs(trimmed.bias.estimate() - true_bias)) < 0.008)
    assert np.median(trimmed_errors[:, 0]) < 0.6 * np.median(errors[:, 0])
    assert (map_accuracy(trimmed.map.points, env.world)["median"]
            < 0.9 * map_accuracy(huber.map.points, env.world)["median"])


@pytest.mark.slow
def test_block_matching_fills_the_cells_the_features_leave_empty(flight):
    from flexrig_env.perception.evaluation import completeness, stereo_seen_cells, surface_cells

    env, frames = flight
    dense, merged, _ = run(env, frames)
    sparse, _, _ = run(env, frames, dense=None)
    assert all(rec.dense_points > 0 for rec in merged)
    cells = surface_cells(env.world)
    cam = env.scenario.camera
    pairs = [(frames[rec.frame][2], frames[rec.frame][3]) for rec in merged]
    seen = stereo_seen_cells(env.model, env.data, cells, pairs, env.intrinsics, cam.width, cam.height)

    def confirmed(pipe):
        return pipe.map.points[pipe.map.confirmed(2)]

    filled = completeness(confirmed(dense), env.world, cells, seen)
    assert filled > 1.5 * completeness(confirmed(sparse), env.world, cells, seen), filled
    acc = map_accuracy(confirmed(dense), env.world)
    assert acc["median"] < 0.02 and acc["precision_5cm"] > 0.85, acc


@pytest.mark.slow
def test_odometry_relative_pose_triangulates_with_odometry_as_given(flight):
    """relative_pose="odometry": every keyframe pair is triangulated with odometry's pose as given.
    Exact odometry then gives every keyframe the true relative pose and a closer map than the
    estimated pose (benchmarks/map_error_budget.py: 40% closer at the median on 40 s flights);
    a biased odometry is not corrected: every keyframe carries its bias, and the map is more than
    twice as far off."""
    env, frames = flight
    exact = np.eye(3)
    pipe, merged, errors = run(env, frames, bias=exact, relative_pose="odometry")
    assert pipe.keyframes >= 10 and len(merged) == pipe.keyframes and all(rec.fused for rec in merged)
    assert errors[:, 0].max() < 1e-4 and errors[:, 1].max() < 1e-4  # degrees: the truth, to arccos' rounding
    estimated, _, est_errors = run(env, frames, bias=exact)
    assert np.median(est_errors[:, 0]) > 1e-3  # the estimate is not the truth...
    accuracy = map_accuracy(pipe.map.points, env.world)["median"]
    assert accuracy < 0.85 * map_accuracy(estimated.map.points, env.world)["median"]  # ...and maps further off
    biased, biased_merged, biased_errors = run(env, frames, relative_pose="odometry")  # BIAS: 0.44 degrees
    assert all(rec.fused for rec in biased_merged)  # odometry's pose or none: no keyframe of the images' own
    assert np.median(biased_errors[:, 0]) == pytest.approx(np.degrees(np.linalg.norm(
        np.radians([0.3, -0.25, 0.2]))), rel=0.05)
    assert map_accuracy(biased.map.points, env.world)["median"] > 2 * accuracy


@pytest.mark.slow
def test_odometry_position_gives_the_translation_direction_the_images_leave_loose(flight):
    """relative_pose="odometry_position": the translation's direction from odometry's relative
    position, which the follower's attitude bias does not enter; the rotation still estimated
    (the bias measured by the leader's motion, as with "estimated")."""
    env, frames = flight
    estimated, _, est_errors = run(env, frames)  # BIAS: 0.44 degrees on the follower's attitude
    pipe, merged, errors = run(env, frames, relative_pose="odometry_position")
    assert pipe.keyframes >= 10 and len(merged) == pipe.keyframes and all(rec.fused for rec in merged)
    # The images' direction: 0.33 degrees off at the median here; odometry's positions give it (0.017:
    # t = -R c, so what is left is the rotation's error), scaled to the baseline.
    assert np.median(errors[:, 1]) < 0.1 * np.median(est_errors[:, 1])
    assert all(abs(np.linalg.norm(rec.t) - np.linalg.norm(frames[rec.frame][3].position
                                                          - frames[rec.frame][2].position)) < 1e-6 for rec in merged)
    # The bias still corrected as well as before (0.017 degrees; odometry's rotation is 0.44 off).
    assert np.median(errors[:, 0]) < 1.1 * np.median(est_errors[:, 0])
    assert (map_accuracy(pipe.map.points, env.world)["median"]
            < map_accuracy(estimated.map.points, env.world)["median"])


def test_relative_pose_is_checked():
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    with pytest.raises(ValueError, match="relative_pose must be one of"):
        SfMPipeline(K, relative_pose="truth")
    for bad in (0.0, -1.0, float("nan"), True, "0.9"):
        with pytest.raises(ValueError, match="matching_noise_px must be a finite number > 0"):
            SfMPipeline(K, matching_noise_px=bad)
    assert SfMPipeline(K, matching_noise_px=np.float32(0.5)).matching_noise_px == 0.5
    for bad in (1.0, 0.5, float("inf"), True, "2.5"):
        with pytest.raises(ValueError, match="bias_trim must be None or a finite number > 1"):
            SfMPipeline(K, bias_trim=bad)
    assert SfMPipeline(K, bias_trim=2.5).bias_trim == 2.5
    with pytest.raises(ValueError, match="rotation_window=0 has no fused adjustment"):
        SfMPipeline(K, relative_pose="odometry_position", rotation_window=0)
    image = np.zeros((480, 640, 3), np.uint8)
    for mode in ("odometry", "odometry_position"):
        pipe = SfMPipeline(K, relative_pose=mode)
        with pytest.raises(ValueError, match=f"relative_pose='{mode}' needs right_pose"):
            pipe.process(image, image, CameraPose(np.eye(3), np.zeros(3)), 1.0)
        assert pipe.frames == 0  # refused before anything changed
