"""The COLMAP export (issue 21, section 1): the text model's convention, a flight's export against
``env.camera_pose``, the map's tracks reprojected, pycolmap reading it, and ``flexrig export``."""

from __future__ import annotations

import dataclasses
import json

import mujoco
import numpy as np
import pytest

import flexrig_env
from flexrig_env.cli import main
from flexrig_env.colmap_export import ColmapExport
from flexrig_env.controllers import MPCPolicy
from flexrig_env.params import CameraParams
from flexrig_env.perception.camera import CameraModel, CameraPose, rendered_intrinsics
from flexrig_env.perception.colmap_model import (ColmapCamera, ColmapImage, ColmapPoint, camera_pose, read_model,
                                                  to_colmap_pixels, world_to_camera, write_model)
from flexrig_env.policies import episode
from flexrig_env.rotations import mat_to_quat, quat_to_mat

FLIGHT_S = 9.0  # the formation forms after about 4 s: a handful of keyframes


def _rotation(rng) -> np.ndarray:
    q = rng.normal(size=4)
    return quat_to_mat(q / np.linalg.norm(q))


def test_quaternion_of_a_matrix_inverts_quat_to_mat():
    rng = np.random.default_rng(0)
    for _ in range(500):
        q = rng.normal(size=4)
        q = q / np.linalg.norm(q) * np.sign(q[0])
        np.testing.assert_allclose(mat_to_quat(quat_to_mat(q)), q, atol=1e-12)
    for axis in np.eye(3):  # half turns: w = 0, the largest component is an axis one
        R = 2 * np.outer(axis, axis) - np.eye(3)
        np.testing.assert_allclose(quat_to_mat(mat_to_quat(R)), R, atol=1e-12)


def test_world_to_camera_is_colmaps_convention_and_inverts():
    rng = np.random.default_rng(1)
    pose = CameraPose(_rotation(rng), rng.normal(size=3))
    q, t = world_to_camera(pose)
    X = rng.normal(size=(20, 3)) * 5
    # COLMAP: x_cam = R(q) X + t; ours: x_cam = pose.world_to_camera(X)
    np.testing.assert_allclose(X @ quat_to_mat(q).T + t, pose.world_to_camera(X), atol=1e-12)
    back = camera_pose(q, t)
    np.testing.assert_allclose(back.rotation, pose.rotation, atol=1e-12)
    np.testing.assert_allclose(back.position, pose.position, atol=1e-12)


def test_the_renderer_puts_the_optical_axis_at_the_image_centre():
    """White squares on known rays, rendered by MuJoCo at 640x480: their centroids land where
    rendered_intrinsics() projects them, half a pixel from where params.intrinsics does. (A
    centroid of pixels whose coverage is all or nothing is good to about 0.1 px; the mean over
    four squares to about 0.03.)"""
    cam = CameraParams()
    gaps = {"rendered": [], "params": []}
    for x, y in ((0.3, 0.2), (0.1, 0.07), (-0.4, 0.25), (0.55, -0.33)):
        xml = f"""<mujoco><visual><global offwidth="{cam.width}" offheight="{cam.height}"/>
        <headlight ambient="1 1 1" diffuse="0 0 0" specular="0 0 0"/></visual><worldbody>
        <camera name="c" pos="0 0 0" xyaxes="1 0 0 0 1 0" fovy="{cam.fovy}"/>
        <geom type="box" size="0.3 0.3 0.001" pos="{x} {y} -5" rgba="1 1 1 1"/></worldbody></mujoco>"""
        model = mujoco.MjModel.from_xml_string(xml)
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        with mujoco.Renderer(model, cam.height, cam.width) as renderer:
            renderer.update_scene(data, camera="c")
            image = renderer.render()[..., 0].astype(float)
        v, u = np.indices(image.shape)
        centroid = np.array([(u * image).sum(), (v * image).sum()]) / image.sum()
        point = np.array([x, -y, 5.0])  # OpenCV axes: x right, y down, z forward
        for name, K in (("rendered", rendered_intrinsics(cam)), ("params", cam.intrinsics)):
            gaps[name].append(K[:2, :2] @ (point[:2] / point[2]) + K[:2, 2] - centroid)
    assert np.abs(np.array(gaps["rendered"])).max() < 0.15
    np.testing.assert_allclose(np.mean(gaps["rendered"], axis=0), 0.0, atol=0.05)
    np.testing.assert_allclose(np.mean(gaps["params"], axis=0), 0.5, atol=0.05)


def test_camera_models_follow_the_distortion():
    K = CameraParams().intrinsics
    assert ColmapCamera.from_opencv(1, K, np.zeros(5), 640, 480).model == "PINHOLE"
    cam = ColmapCamera.from_opencv(1, K, np.array([0.1, -0.01, 1e-3, 2e-3, 0.0]), 640, 480)
    assert cam.model == "OPENCV" and cam.params[4:] == (0.1, -0.01, 1e-3, 2e-3)
    cam = ColmapCamera.from_opencv(1, K, np.array([0.1, -0.01, 1e-3, 2e-3, 0.05]), 640, 480)
    assert cam.model == "FULL_OPENCV" and len(cam.params) == 12 and cam.params[8] == 0.05
    assert cam.params[2:4] == (K[0, 2] + 0.5, K[1, 2] + 0.5)  # COLMAP's pixel centres sit at +0.5


def test_model_round_trips_and_inconsistent_tracks_are_refused(tmp_path):
    rng = np.random.default_rng(2)
    cam = ColmapCamera.from_opencv(1, CameraParams().intrinsics, np.zeros(5), 640, 480)
    images = [ColmapImage(1, 1, "a.png", CameraPose(_rotation(rng), rng.normal(size=3)), np.array([[10.5, 20.25]]),
                          np.array([1])),
              ColmapImage(2, 1, "b.png", CameraPose(_rotation(rng), rng.normal(size=3)))]  # no 2D points
    points = [ColmapPoint(1, rng.normal(size=3), np.array([1, 2, 3]), 0.4, [(1, 0)]),
              ColmapPoint(2, rng.normal(size=3), np.array([4, 5, 6]), -1.0)]
    write_model(tmp_path, [cam], images, points)
    cameras, read_images, read_points = read_model(tmp_path)
    assert cameras[1] == cam
    assert read_images[2].name == "b.png" and len(read_images[2].point3d_ids) == 0
    np.testing.assert_allclose(read_images[1].pose.rotation, images[0].pose.rotation, atol=1e-15)
    np.testing.assert_array_equal(read_images[1].points2d, [[10.5, 20.25]])
    assert read_points[1].track == [(1, 0)] and read_points[2].track == []
    np.testing.assert_array_equal(read_points[2].xyz, points[1].xyz)  # repr(): the same doubles back
    bad = [ColmapPoint(2, np.zeros(3), np.zeros(3, int), 0.0, [(1, 0)])]  # image 1's point 0 observes point 1
    with pytest.raises(ValueError, match="not an observation of it"):
        write_model(tmp_path / "bad", [cam], images, bad)
    assert not (tmp_path / "bad").exists()
    with pytest.raises(ValueError, match="no spaces"):
        write_model(tmp_path / "bad", [cam], [dataclasses.replace(images[1], name="a b.png")], [])


# -- a flight's export ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    """A short SfM flight of the paper's scenario exported at its keyframes, with the true camera
    poses at every camera tick and the pipeline's keyframe reconstructions, and odometry noise on
    (so that the odometry model differs from the truth)."""
    folder = tmp_path_factory.mktemp("export") / "colmap"
    scenario = flexrig_env.builtin_scenario("paper_sinusoid").replace(duration=FLIGHT_S)
    env = flexrig_env.parallel_env(scenario=scenario, perception="sfm", odometry_noise=0.02)
    policies = {a: MPCPolicy(env, a) for a in env.possible_agents}
    export = ColmapExport(env, folder)
    poses, recs = {}, {}
    steps = episode(env, policies, 0)
    next(steps)
    for _ in steps:  # (the paper's flight starts out of formation: the reset is no keyframe)
        export.observe()
        if env.step_count % env.camera_period == 0:
            poses[env.step_count // env.camera_period] = (env.camera_pose("leader"), env.camera_pose("follower"))
            for rec in env.sfm.last_result.merged if env.sfm.frames and env.sfm.last_result else []:
                recs[rec.frame] = rec
    summary = export.write()
    yield env, folder, summary, poses, recs, export
    env.close()


def test_export_poses_equal_env_camera_pose(flight):
    env, folder, summary, poses, _, _ = flight
    assert summary["keyframes"] >= 3 and summary["images"] == 2 * summary["keyframes"]
    assert sorted(p.name for p in (folder / "images").iterdir()) == sorted(
        ColmapExport.image_name(a, t) for t in {int(n[:6]) for n in
                                                 [p.name for p in (folder / "images").iterdir()]}
        for a in ("leader", "follower"))
    cameras, images, _ = read_model(folder / "sparse" / "truth")
    assert cameras[1].model == "PINHOLE" and cameras[1].params[2:] == (320.0, 240.0)
    for im in images.values():
        tick, agent = int(im.name[:6]), im.name[7:-4]
        true = poses[tick][0 if agent == "leader" else 1]
        np.testing.assert_allclose(im.pose.rotation, true.rotation, atol=1e-9)
        np.testing.assert_allclose(im.pose.position, true.position, atol=1e-9)
    _, odometry, _ = read_model(folder / "sparse" / "odometry")
    gaps = []
    for image_id, im in odometry.items():
        truth = images[image_id].pose
        np.testing.assert_allclose(im.pose.rotation, truth.rotation, atol=1e-9)  # odometry's attitude is true
        gaps.append(np.linalg.norm(im.pose.position - truth.position))
    gaps = np.array(gaps).reshape(-1, 2)
    assert np.all(gaps[:, 0] < 1e-9) and np.all(gaps[:, 1] > 1e-6)  # the measured baseline's noise moves the follower


def _reprojection(folder, name, env, shots, recs):
    """Per exported image (leader, follower), the distances (px) between each keyframe feature
    point's projection in model ``name`` and the pixel the pipeline matched it at."""
    cameras, images, _ = read_model(folder / "sparse" / name)
    fx, fy, cx, cy = cameras[1].params
    model = CameraModel(env.scenario.camera)
    by_name = {im.name: im for im in images.values()}
    errors = ([], [])
    for shot in shots:
        rec = recs[shot.frame]
        for side, agent in enumerate(("leader", "follower")):
            im = by_name[ColmapExport.image_name(agent, shot.tick)]
            cam = im.pose.world_to_camera(rec.points)
            uv = np.column_stack([fx * cam[:, 0] / cam[:, 2] + cx, fy * cam[:, 1] / cam[:, 2] + cy])  # PINHOLE
            measured = to_colmap_pixels(model.project(np.column_stack([rec.observations[side],
                                                                        np.ones(len(cam))]))[0])
            errors[side].append(np.linalg.norm(uv - measured, axis=1))
            if len(im.point3d_ids):  # the exported 2D points are those measured pixels
                assert np.isin(im.points2d.round(6).view(complex), measured.round(6).view(complex)).all()
    return [np.concatenate(e) for e in errors]


def test_map_points_reproject_where_the_pipeline_found_them(flight):
    """Each keyframe's triangulated feature points land where the pipeline matched them: in both
    images of the ``sfm`` model (the poses and intrinsics they were triangulated with) within a
    pixel for 95% (0.2 px at the median), and every one within the 2 px that the pipeline's
    filter after bundle adjustment allows. In the leader's images of the ``truth`` model they lie
    on its rays but 0.71 px away at the median: the pipeline's principal point is half a pixel off
    the renderer's in each axis (docs/decisions.md; fixing it turns this figure into the 0.2 px
    above). The follower's true pose sees them moved further by the noisy baseline's scale error. The
    voxel points of points3D.txt (means of many keyframes' points in a 5 cm cell) do so at the median."""
    env, folder, summary, _, recs, export = flight
    for errors in _reprojection(folder, "sfm", env, export._shots, recs):
        assert np.mean(errors <= 1.0) >= 0.95 and np.median(errors) < 0.25 and errors.max() <= 2.0 + 1e-6, \
            np.percentile(errors, [50, 95, 100])
    left, right = _reprojection(folder, "truth", env, export._shots, recs)
    assert np.median(left) == pytest.approx(np.sqrt(0.5), abs=0.15), np.percentile(left, [50, 95])
    assert np.median(right) > np.median(left)  # the scale error shows against the true follower
    _, _, points = read_model(folder / "sparse" / "sfm")
    tracked = [p for p in points.values() if p.track]
    assert len(tracked) > 100 and all(p.error == -1.0 for p in points.values() if not p.track)
    assert np.median([p.error for p in tracked]) <= 1.0
    assert summary["track_error_median_px"]["sfm"] == pytest.approx(np.median([p.error for p in tracked]))


def test_a_flight_that_starts_in_formation_exports_its_first_keyframe_at_the_reset(tmp_path):
    """paper_in_formation keyframes at the reset's camera tick: the export keeps exactly the ticks
    where the pipeline made a keyframe, that one included, each with its own image id in every model."""
    scenario = flexrig_env.builtin_scenario("paper_in_formation").replace(duration=2.0)
    env = flexrig_env.parallel_env(scenario=scenario, perception="sfm")
    policies = {a: MPCPolicy(env, a) for a in env.possible_agents}
    export = ColmapExport(env, tmp_path / "colmap")
    keyframe_ticks, seen = [], 0
    steps = episode(env, policies, 0)
    next(steps)
    while True:
        export.observe()
        if env.sfm.frames > seen:
            seen = env.sfm.frames
            if env.sfm.last_result.keyframe:
                keyframe_ticks.append(env.step_count // env.camera_period)
        if next(steps, None) is None:
            break
    summary = export.write()
    env.close()
    assert keyframe_ticks[0] == 0 and len(keyframe_ticks) >= 2
    assert [shot.tick for shot in export._shots] == keyframe_ticks
    assert summary["keyframes"] == len(keyframe_ticks) and summary["pose_sets"] == ["truth", "odometry", "sfm"]
    ids = [{im.name: i for i, im in read_model(tmp_path / "colmap" / "sparse" / n)[1].items()} for n in
           ("truth", "sfm")]
    assert ids[0] == ids[1]


def test_pycolmap_reads_the_export(flight):
    pycolmap = pytest.importorskip("pycolmap", reason="pycolmap is in the optional [compare] extra (CI installs it)")
    env, folder, summary, _, _, _ = flight
    _, images, points = read_model(folder / "sparse" / "truth")
    rec = pycolmap.Reconstruction(str(folder / "sparse" / "truth"))
    assert rec.num_images() == summary["images"] and rec.num_points3D() == summary["points"]
    for image_id, ours in images.items():
        theirs = rec.image(image_id)
        assert theirs.name == ours.name
        world_to_cam = theirs.cam_from_world()
        q, t = world_to_camera(ours.pose)
        np.testing.assert_allclose(world_to_cam.rotation.matrix(), quat_to_mat(q), atol=1e-9)
        np.testing.assert_allclose(world_to_cam.translation, t, atol=1e-9)
        for idx in range(0, len(ours.point3d_ids), 25):  # pycolmap's projection agrees with ours
            p3d = points[int(ours.point3d_ids[idx])]
            uv = theirs.project_point(p3d.xyz)
            cam = CameraModel(env.scenario.camera)
            mine = cam.project(ours.pose.world_to_camera(p3d.xyz[None]))[0][0] - cam.K[:2, 2] + \
                rendered_intrinsics(env.scenario.camera)[:2, 2]
            np.testing.assert_allclose(uv, to_colmap_pixels(mine), atol=1e-6)


@pytest.mark.slow  # four flights of 6 s
def test_flexrig_export_flies_a_run_again_and_refuses_another_flight(tmp_path, capsys):
    run = tmp_path / "run"
    fast = ["--duration", "6", "--quiet", "--seed", "3"]
    assert main(["fly", "--out", str(run), *fast]) == 0
    assert not (run / "colmap").exists()
    assert main(["export", str(run), "--quiet"]) == 0
    summary = json.loads((run / "colmap" / "export.json").read_text())
    assert summary["images"] == 2 * summary["keyframes"] > 0
    assert len(list((run / "colmap" / "images").iterdir())) == summary["images"]
    assert [p.name for p in tmp_path.iterdir()] == ["run"]  # the hidden re-flight is gone
    trajectory = run / "trajectory.csv"
    recorded = trajectory.read_text()
    rows = recorded.splitlines()
    rows[5] = rows[5].replace("1", "2", 1)
    trajectory.write_text("\n".join(rows) + "\n")
    before = sorted(p.name for p in (run / "colmap" / "images").iterdir())
    assert main(["export", str(run), "--quiet"]) == 2
    assert "did not reproduce the run (trajectory.csv row 5 differs)" in capsys.readouterr().err
    assert sorted(p.name for p in (run / "colmap" / "images").iterdir()) == before  # the earlier export stays
    trajectory.write_text(recorded)
    original = (run / "map.ply").read_bytes()
    (run / "map.ply").write_bytes(original[:-12] + bytes(12))  # another map of the same flight
    assert main(["export", str(run), "--quiet"]) == 2
    assert "the same trajectory but another map.ply" in capsys.readouterr().err
    (run / "map.ply").write_bytes(original)
    (run / "map.ply").write_bytes(_legacy_ply(run / "map.ply"))  # a run flown before the uncertainty column
    assert main(["export", str(run), "--quiet"]) == 0  # its map is the same in every property it has
    (run / "map.ply").write_bytes(original)
    metrics = json.loads((run / "metrics.json").read_text())
    (run / "metrics.json").write_text(json.dumps({**metrics, "complete": False}))
    assert main(["export", str(run), "--quiet"]) == 2
    assert "is not a complete run" in capsys.readouterr().err
    assert main(["export", str(tmp_path / "none")]) == 2
    assert main(["fly", "--out", str(tmp_path / "p"), "--perception", "predicted", "--export", "colmap"]) == 2
    assert main(["fly", "--out", str(tmp_path / "p"), "--export-rate", "2"]) == 2
    assert "not a run folder" in capsys.readouterr().err


def _legacy_ply(path):
    """``map.ply`` rewritten in the layout flexrig_env wrote before the voxels' uncertainty and
    observations (x, y, z, red, green, blue, count)."""
    from flexrig_env.perception.ply import LEGACY_PLY_PROPERTIES, encode_ply, read_ply_vertices

    return encode_ply(read_ply_vertices(path), LEGACY_PLY_PROPERTIES)


def _fly_line_rig(tmp_path, duration, extra, on_tick):
    """Fly the three-drone line rig (0.6 m + 1.4 m) on seed 0 with the COLMAP export into
    ``tmp_path / "colmap"``, calling ``on_tick(env, tick)`` at each camera tick; returns the
    scenario, the export, its summary and every tick's true camera poses."""
    scenario = flexrig_env.Scenario.from_dict({
        "followers": 2, "duration": duration, "formation": {"offsets": [[0.0, -0.6, 0.0], [0.0, -2.0, 0.0]]},
        "initial": {"follower": {"position": [0.0, -0.6, 2.0], "yaw": 0.0}}, **extra})
    env = flexrig_env.parallel_env(scenario=scenario, perception="sfm")
    policies = {a: MPCPolicy(env, a) for a in env.possible_agents}
    export = ColmapExport(env, tmp_path / "colmap")
    poses = {}
    steps = episode(env, policies, 0)
    next(steps)
    while True:
        export.observe()
        if env.step_count % env.camera_period == 0:
            tick = env.step_count // env.camera_period
            poses[tick] = {a: env.camera_pose(a) for a in env.possible_agents}
            on_tick(env, tick)
        if next(steps, None) is None:
            break
    summary = export.write()
    env.close()
    return scenario, export, summary, poses


def test_a_rig_exports_every_camera(tmp_path):
    """The three-drone line rig from formation: every camera's image at each keyframe (leader,
    follower_1, follower_2), the truth model's poses the env's, each follower's sfm pose its own
    pair's fused one, the tracks of both pairs' points in the leader's image and in their
    followers' (once the pairs have settled, after ten keyframes, points triangulated from all
    three cameras are seen in all three images of their tick), reprojecting within the pipeline's
    tolerance; pycolmap reads it."""
    recs = {}

    def keep(env, tick):
        for pair, pipeline in enumerate(env.sfm_pipelines):
            for rec in pipeline.last_result.merged if pipeline.last_result else []:
                recs[pair, rec.frame] = rec

    scenario, export, summary, poses = _fly_line_rig(tmp_path, 12.0, {}, keep)
    agents = ("leader", "follower_1", "follower_2")
    assert summary["keyframes"] >= 3 and summary["images"] == 3 * summary["keyframes"]
    ticks = sorted({int(p.name[:6]) for p in (tmp_path / "colmap" / "images").iterdir()})
    assert sorted(p.name for p in (tmp_path / "colmap" / "images").iterdir()) == sorted(
        ColmapExport.image_name(a, t) for t in ticks for a in agents)
    _, truth, _ = read_model(tmp_path / "colmap" / "sparse" / "truth")
    for im in truth.values():
        true = poses[int(im.name[:6])][im.name[7:-4]]
        np.testing.assert_allclose(im.pose.rotation, true.rotation, atol=1e-9)
        np.testing.assert_allclose(im.pose.position, true.position, atol=1e-9)
    _, sfm, points = read_model(tmp_path / "colmap" / "sparse" / "sfm")
    by_agent = {a: [im for im in sfm.values() if im.name.endswith(f"_{a}.png")] for a in agents}
    assert all(len(ims) >= 3 for ims in by_agent.values())
    leader_at = {im.name[:6]: im.pose for im in by_agent["leader"]}
    frame_at = {f"{shot.tick:06d}": shot.frame for shot in export._shots}
    for pair, a in enumerate(agents[1:]):  # each follower posed by its own pair's fused relative pose
        for im in by_agent[a]:
            left, rec = leader_at[im.name[:6]], recs[pair, frame_at[im.name[:6]]]
            np.testing.assert_allclose(im.pose.rotation, left.rotation @ rec.R.T, atol=1e-9)
            np.testing.assert_allclose(im.pose.position, left.position - left.rotation @ rec.R.T @ rec.t, atol=1e-9)
        assert sum(len(im.point3d_ids) for im in by_agent[a]) > 100
    agent_of = {image_id: im.name[7:-4] for image_id, im in sfm.items()}
    tick_of = {image_id: im.name[:6] for image_id, im in sfm.items()}
    three = 0
    for p in points.values():
        by_tick = {}
        for image_id, _ in p.track:
            by_tick.setdefault(tick_of[image_id], set()).add(agent_of[image_id])
        three += any(len(seen) == 3 for seen in by_tick.values())
    assert three > 100, three
    # Each pair's keyframe points land where its pipeline found them in the sfm model's leader and
    # follower images, as a pair's do (measured 0.15 px at the median, 1.4 at most); where the
    # multi-view step found them in a further follower's image they land within the true cameras'
    # half pixel (the pipeline's principal point: 0.64 px at the median, 0.97 at the 95th percentile):
    # in the sfm model, which poses that follower by its own pair's fused pose, not the corrected
    # odometry the step used, 0.47 px at the median.
    pair, further = _rig_reprojection(tmp_path / "colmap", "sfm", scenario, export, recs, agents)
    assert np.median(pair) < 0.25 and np.mean(pair <= 1.0) >= 0.95 and pair.max() <= 2.0 + 1e-6
    assert len(further) > 1000 and np.median(further) < 1.0
    _, further_true = _rig_reprojection(tmp_path / "colmap", "truth", scenario, export, recs, agents)
    assert np.median(further_true) == pytest.approx(np.sqrt(0.5), abs=0.15) and np.percentile(further_true, 95) < 1.5
    assert len([p for p in points.values() if p.track]) > 100
    pycolmap = pytest.importorskip("pycolmap", reason="pycolmap is in the optional [compare] extra (CI installs it)")
    rec = pycolmap.Reconstruction(str(tmp_path / "colmap" / "sparse" / "sfm"))
    assert rec.num_images() == len(sfm) and rec.num_points3D() == summary["points"]


def _rig_reprojection(folder, name, scenario, export, recs, agents):
    """Each rig pair's keyframe feature points projected into model ``name``'s images of their tick
    against the pixels they were found at: in the leader's and the pair's follower's images, and
    in the further followers' images the multi-view step found them in."""
    fx, fy, cx, cy = read_model(folder / "sparse" / name)[0][1].params
    model = CameraModel(scenario.camera)
    by_name = {im.name: im for im in read_model(folder / "sparse" / name)[1].values()}
    errors = {"pair": [], "further": []}
    for (pair, frame), rec in recs.items():
        tick = next((shot.tick for shot in export._shots if shot.frame == frame), None)
        if tick is None:
            continue
        views = [(0, rec.observations[0], "pair"), (pair + 1, rec.observations[1], "pair")]
        views += [(c, y, "further") for c, y in (rec.other_views or {}).items()]
        for camera, y, kind in views:
            image = ColmapExport.image_name(agents[camera], tick)
            if image not in by_name:
                continue
            cam = by_name[image].pose.world_to_camera(rec.points)
            uv = np.column_stack([fx * cam[:, 0] / cam[:, 2] + cx, fy * cam[:, 1] / cam[:, 2] + cy])
            found = np.isfinite(y[:, 0])
            measured = to_colmap_pixels(model.project(np.column_stack([y[found], np.ones(found.sum())]))[0])
            errors[kind].append(np.linalg.norm(uv[found] - measured, axis=1))
    return [np.concatenate(errors[k]) for k in ("pair", "further")]


def test_a_rig_losing_frames_exports_each_camera_as_its_pair_had_it(tmp_path):
    """The line rig with a quarter of each camera's frames lost: a keyframe some pair skipped (its
    follower's frame lost) is still exported with every camera's image; in ``sfm`` the leader is
    posed as the pairs that made the keyframe were given it (odometry exact here: the truth) and a
    follower whose pair skipped it is left out; in ``odometry`` that follower is at its true pose."""
    skipped = {}

    def keep(env, tick):
        skipped[tick] = [p.last_result.reason == "frame skipped: frame dropped" for p in env.sfm_pipelines]

    _, export, _, poses = _fly_line_rig(tmp_path, 4.0, {"sensors": {"frame_drop": 0.25}}, keep)
    agents = ("leader", "follower_1", "follower_2")
    _, sfm, _ = read_model(tmp_path / "colmap" / "sparse" / "sfm")
    _, odometry, _ = read_model(tmp_path / "colmap" / "sparse" / "odometry")
    in_sfm = {im.name for im in sfm.values()}
    partial = [shot.tick for shot in export._shots if any(skipped[shot.tick]) and not all(skipped[shot.tick])]
    assert partial, "no keyframe that one pair skipped: the flight does not test it"
    for tick in partial:
        for pair, lost in enumerate(skipped[tick]):
            assert (ColmapExport.image_name(agents[pair + 1], tick) in in_sfm) is not lost
    for im in sfm.values():
        if im.name.endswith("_leader.png"):
            true = poses[int(im.name[:6])]["leader"]
            np.testing.assert_allclose(im.pose.position, true.position, atol=1e-9)
    for im in odometry.values():
        tick, agent = int(im.name[:6]), im.name[7:-4]
        if agent != "leader" and skipped[tick][agents.index(agent) - 1]:
            np.testing.assert_allclose(im.pose.position, poses[tick][agent].position, atol=1e-9)


def test_flexrig_fly_exports_a_rig(tmp_path):
    """``flexrig fly --export colmap`` on the built-in three-drone rig: its three cameras' images."""
    assert main(["fly", "--scenario", "paper_three_drones", "--duration", "1", "--export", "colmap",
                 "--export-rate", "2", "--out", str(tmp_path / "run"), "--quiet"]) == 0
    names = sorted(p.name for p in (tmp_path / "run" / "colmap" / "images").iterdir())
    assert names and {n[7:-4] for n in names} == {"leader", "follower_1", "follower_2"}
    summary = json.loads((tmp_path / "run" / "colmap" / "export.json").read_text())
    assert summary["images"] == len(names) == 3 * len({n[:6] for n in names})
