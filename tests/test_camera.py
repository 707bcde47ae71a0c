"""Intrinsics, projection and distortion against what MuJoCo actually renders."""

import itertools

import cv2
import numpy as np
import pytest

import flexrig_env
from flexrig_env.params import CameraParams
from flexrig_env.perception.camera import CameraModel
from flexrig_env.scenario import DronePose, InitialConditions, Scenario, WorldSpec

# One cube in front of both drones, the follower slightly rotated and higher: no noise.
ONE_CUBE = Scenario(name="one_cube", world=WorldSpec(columns=((6.0, 0.4, 1),)),
                    initial=InitialConditions(follower=DronePose((0.3, -1.0, 2.2), 0.1),
                                              position_noise=0.0, yaw_noise=0.0))


def test_intrinsics_from_fovy():
    cam = CameraParams()
    f = 240.0 / np.tan(np.radians(22.5))
    np.testing.assert_allclose(cam.intrinsics, [[f, 0, 320], [0, f, 240], [0, 0, 1]])
    assert cam.fovx == pytest.approx(57.82, abs=0.01)
    env = flexrig_env.parallel_env()
    np.testing.assert_allclose(env.intrinsics, cam.intrinsics)
    assert env.model.cam_fovy[env.model.camera("leader/camera").id] == pytest.approx(45.0)


def _segmentation(env, agent):
    r = env.sim.renderer
    r.update_scene(env.data, camera=env.sim.handles[agent].camera)
    r.enable_segmentation_rendering()
    try:
        return r.render()[..., 0].copy()
    finally:
        r.disable_segmentation_rendering()


@pytest.mark.parametrize("agent", ["leader", "follower"])
def test_projected_cube_corners_match_the_rendered_silhouette(agent):
    """Known 3D points (a cube's corners) projected with K land within 1 px of the rendered cube."""
    env = flexrig_env.parallel_env(scenario=ONE_CUBE)
    env.reset(seed=0)
    box = env.world.boxes[0]
    corners = np.array([box.center + box.rotation @ (np.array(s) * box.half_extents)
                        for s in itertools.product((-1, 1), repeat=3)])
    pose = env.camera_pose(agent)
    cam = env.sim.camera_model
    uv, front = cam.project(pose.world_to_camera(corners))
    assert front.all() and cam.in_image(uv).all()
    seg = _segmentation(env, agent)
    mask = seg == env.model.geom(box.name).id
    ys, xs = np.nonzero(mask)
    # The silhouette of a convex box is the convex hull of its projected corners; compare extents
    # (pixel centres sit at integer + 0.5 in OpenCV's continuous coordinates).
    rendered = np.array([xs.min(), xs.max() + 1, ys.min(), ys.max() + 1], dtype=float)
    predicted = np.array([uv[:, 0].min(), uv[:, 0].max(), uv[:, 1].min(), uv[:, 1].max()])
    np.testing.assert_allclose(rendered, predicted, atol=1.0)
    # And the hull's area matches the mask's pixel count to within the boundary pixels.
    hull = cv2.convexHull(uv.astype(np.float32))
    perimeter = cv2.arcLength(hull, True)
    assert abs(cv2.contourArea(hull) - mask.sum()) < perimeter


def test_depth_backprojection_lies_on_true_surfaces():
    env = flexrig_env.parallel_env()
    env.reset(seed=0)
    depth = env.sim.render_camera("leader", depth=True)
    pose = env.camera_pose("leader")
    K = env.intrinsics
    v, u = np.mgrid[10:480:40, 10:640:40]
    z = depth[v, u]
    keep = z < 50  # sky pixels come back at the far plane
    pix = np.stack([u[keep] + 0.5, v[keep] + 0.5, np.ones(keep.sum())], axis=1)
    cam_pts = (pix @ np.linalg.inv(K).T) * z[keep, None]
    world = cam_pts @ pose.rotation.T + pose.position
    err = env.world.distance_to_surface(world)
    assert keep.sum() > 100
    assert np.median(err) < 0.01 and np.percentile(err, 90) < 0.05


def test_distortion_moves_a_point_where_the_model_says():
    params = CameraParams(distortion=(-0.25, 0.08, 0.001, -0.0015, 0.0))
    cam = CameraModel(params)
    # Points on a ring 0.3-0.42 (normalised radius) off the optical axis, all around it: there the
    # model moves a pixel by 2-9 px, far more than the 0.6 px the centroid is compared within, so an
    # image left undistorted (or distorted the wrong way) cannot pass.
    rng = np.random.default_rng(1)
    for k in range(8):
        angle = 2 * np.pi * k / 8 + rng.uniform(0, 0.3)
        r = rng.uniform(0.3, 0.42)
        p_cam = np.array([3.0 * r * np.cos(angle), 3.0 * r * np.sin(angle) * 0.75, 3.0])
        ideal, _ = cam.project(p_cam, distort=False)
        expected, _ = cam.project(p_cam, distort=True)
        img = np.zeros((params.height, params.width, 3), np.uint8)
        cv2.circle(img, tuple(int(round(c)) for c in ideal[0]), 3, (255, 255, 255), -1)
        out = cam.distort_image(img)[..., 0].astype(float)
        ys, xs = np.nonzero(out > 0)
        w = out[ys, xs]
        centroid = np.array([(xs * w).sum() / w.sum(), (ys * w).sum() / w.sum()])
        # The dot was drawn at the rounded ideal pixel; compare displacements.
        shift = expected[0] - ideal[0]
        measured = centroid - np.round(ideal[0])
        assert np.linalg.norm(shift) > 2.0, (k, shift)  # the case is one where distortion shows
        assert np.linalg.norm(measured - shift) < 0.6, (k, measured, shift)


@pytest.mark.slow
def test_env_renders_distorted_frames_when_d_is_set():
    sc = Scenario().replace(camera=CameraParams(distortion=(-0.2, 0.05, 0, 0, 0)))
    env = flexrig_env.parallel_env(scenario=sc)
    env.reset(seed=0)
    np.testing.assert_allclose(env.distortion, [-0.2, 0.05, 0, 0, 0])
    distorted = env.camera_image("leader")
    plain = flexrig_env.parallel_env()
    plain.reset(seed=0)
    ideal = plain.camera_image("leader")
    assert distorted.shape == ideal.shape == (480, 640, 3)
    assert not np.array_equal(distorted, ideal)
    # The centre of the image barely moves under radial distortion.
    c = (slice(230, 250), slice(310, 330))
    assert np.abs(distorted[c].astype(int) - ideal[c].astype(int)).mean() < 20


@pytest.mark.slow
def test_images_only_rendered_at_the_camera_rate():
    env = flexrig_env.parallel_env(obs_type="rgb")
    obs, _ = env.reset(seed=0)
    calls = []
    original = env.sim.render_camera
    env.sim.render_camera = lambda agent, depth=False: calls.append(agent) or original(agent, depth)
    hover = env.actuation.action_from_inputs([env.scenario.quadrotor.hover_thrust, 0, 0, 0])
    for _ in range(10):
        env.step({a: hover for a in env.agents})
    assert env.camera_period == 5
    assert len(calls) == 2 * 2  # two ticks in ten steps, two cameras each
