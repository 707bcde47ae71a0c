"""Each SfM stage on synthetic data with known truth, and on bad input."""

import numpy as np
import pytest

from flexrig_env.perception.bundle import bundle_adjust, rotation_vector
from flexrig_env.perception.features import check_image, detect, match
from flexrig_env.perception.twoview import (
    filter_points,
    projection_matrices,
    relative_pose,
    triangulate,
    undistort,
)
from flexrig_env.rotations import quat_to_mat


def _scene(n=300, seed=0, baseline=(1.0, 0.05, -0.02), noise=0.0):
    """Random points 3-12 m in front of camera 1; camera 2 rotated a little and displaced."""
    rng = np.random.default_rng(seed)
    X = np.column_stack([rng.uniform(-4, 4, n), rng.uniform(-3, 3, n), rng.uniform(3, 12, n)])
    q = np.array([1.0, 0.01, -0.03, 0.02])
    R = quat_to_mat(q / np.linalg.norm(q))
    c2 = np.array(baseline)  # centre of camera 2 in camera-1 coordinates
    t = -R @ c2
    x1 = X[:, :2] / X[:, 2:3]
    X2 = X @ R.T + t
    x2 = X2[:, :2] / X2[:, 2:3]
    x1 = x1 + rng.normal(0, noise, x1.shape)
    x2 = x2 + rng.normal(0, noise, x2.shape)
    return X, R, t, x1, x2


def _angle_deg(R):
    return np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))


def test_five_point_recovers_the_relative_pose():
    X, R, t, x1, x2 = _scene(noise=0.5 / 580)  # half a pixel of noise
    x2[:30] += np.random.default_rng(1).uniform(-0.05, 0.05, (30, 2))  # 10% gross outliers
    pose = relative_pose(x1, x2, threshold=2e-3)
    assert pose.ok, pose.reason
    assert _angle_deg(pose.R.T @ R) < 0.05
    t_dir = t / np.linalg.norm(t)
    assert np.degrees(np.arccos(np.clip(pose.t @ t_dir, -1, 1))) < 0.5
    assert pose.inliers[:30].mean() < 0.2 and pose.inliers[30:].mean() > 0.9


def test_triangulation_recovers_points_and_filters_bad_ones():
    X, R, t, x1, x2 = _scene()
    P1, P2 = projection_matrices(R, t)
    Xh = triangulate(P1, P2, x1, x2)
    np.testing.assert_allclose(Xh, X, atol=1e-8)
    keep = filter_points(Xh, P1, P2, x1, x2)
    assert keep.all()
    Xbad = Xh.copy()
    Xbad[0, 2] = -5.0  # behind the camera
    Xbad[1] += 0.5  # reprojects badly
    keep = filter_points(Xbad, P1, P2, x1, x2)
    assert not keep[0] and not keep[1] and keep[2:].all()
    # A point very far away is seen under a tiny angle and is dropped.
    far = np.array([[0.0, 0.0, 5000.0]])
    xf1, xf2 = far[:, :2] / far[:, 2:], ((far @ R.T + t)[:, :2] / (far @ R.T + t)[:, 2:])
    assert not filter_points(triangulate(P1, P2, xf1, xf2), P1, P2, xf1, xf2)[0]


def test_bundle_adjustment_lowers_reprojection_error_and_recovers_truth():
    X, R, t, x1, x2 = _scene(n=150, noise=0.3 / 580, seed=3)
    rng = np.random.default_rng(4)
    # Start from perturbed poses and points.
    R0 = R @ _small_rotation(rng, 0.01)
    t0 = t + rng.normal(0, 0.03, 3)
    X0 = X + rng.normal(0, 0.05, X.shape)
    n = len(X)
    cam = np.r_[np.zeros(n, int), np.ones(n, int)]
    pts = np.r_[np.arange(n), np.arange(n)]
    obs = np.vstack([x1, x2])
    res = bundle_adjust([np.eye(3), R0], [np.zeros(3), t0], X0, cam, pts, obs,
                        baseline_prior=(0, 1, float(np.linalg.norm(t)), 0.1))
    assert res.final_rms < 0.2 * res.initial_rms
    assert res.final_rms < 1.0 / 580  # below a pixel, from 6.7 px
    assert _angle_deg(res.rotations[1].T @ R) < 0.1  # from 0.57 degrees
    # Points at 3-12 m seen over a 1 m baseline: depth errors grow as z^2 (sqrt(2) sigma + dtheta) / b,
    # about 5 cm at the median depth for 0.3 px of noise and the remaining 0.07 degrees of rotation.
    err = np.linalg.norm(res.points - X, axis=1)
    assert np.median(err) < 0.1
    assert np.median(err) < np.median(np.linalg.norm(X0 - X, axis=1))  # better than where it started


def _small_rotation(rng, angle):
    from flexrig_env.perception.bundle import rotation_matrix

    axis = rng.normal(size=3)
    return rotation_matrix(axis / np.linalg.norm(axis) * angle)


def test_undistort_inverts_the_distortion_model():
    from flexrig_env.params import CameraParams
    from flexrig_env.perception.camera import CameraModel

    cam = CameraModel(CameraParams(distortion=(-0.2, 0.05, 0.001, -0.001, 0.0)))
    rng = np.random.default_rng(0)
    pc = np.column_stack([rng.uniform(-1, 1, 50), rng.uniform(-0.7, 0.7, 50), np.full(50, 2.0)])
    uv, _ = cam.project(pc, distort=True)
    np.testing.assert_allclose(undistort(uv, cam.K, cam.dist), pc[:, :2] / 2.0, atol=1e-6)


def test_rotation_vector_round_trip():
    from flexrig_env.perception.bundle import rotate, rotation_matrix

    v = np.array([0.1, -0.2, 0.3])
    p = np.array([[1.0, 2.0, 3.0]])
    np.testing.assert_allclose(rotate(v[None], p)[0], rotation_matrix(v) @ p[0], atol=1e-12)
    np.testing.assert_allclose(rotation_vector(rotation_matrix(v)), v, atol=1e-12)


# -- bad input -------------------------------------------------------------------------------------
@pytest.mark.parametrize("image, reason", [
    (np.zeros((480, 640, 3), np.uint8), "uniform"),
    (np.full((480, 640, 3), 128, np.uint8), "uniform"),
    (np.zeros((480, 640), np.uint8), "shape"),
    (np.zeros((480, 640, 3), np.float32), "dtype"),
    ("not an image", "numpy array"),
])
def test_bad_frames_give_reasons_not_exceptions(image, reason):
    assert reason in check_image(image)
    f = detect(image)
    assert len(f) == 0 and reason in f.reason


def test_textureless_frame_yields_no_matches():
    from flexrig_env.assets.textures import noise_texture

    smooth = np.tile(np.linspace(0, 255, 640, dtype=np.uint8)[None, :, None], (480, 1, 3))  # a ramp: no corners
    f = detect(smooth)
    assert len(f) == 0 and f.reason == "no features found"
    assert f.points.shape == (0, 2) and f.descriptors.shape == (0, 32)
    tex = noise_texture(np.random.default_rng(1), 512, levels=6, octaves=6)
    textured = detect(np.ascontiguousarray(np.tile(tex, (1, 2, 1))[:480, :640]))
    assert len(match(textured, textured)) > 1000  # the control: the matcher does match a textured frame
    one = type(textured)(textured.points[:1], textured.descriptors[:1], textured.colors[:1])
    for backend in ("auto", "opencv"):
        for a, b in ((f, f), (f, textured), (textured, f), (one, textured), (textured, one)):
            pairs = match(a, b, backend=backend)
            assert pairs.shape == (0, 2) and pairs.dtype == np.int64, (backend, len(a), len(b))


def test_too_few_matches_and_pure_rotation_are_reported():
    X, R, t, x1, x2 = _scene(n=4)
    pose = relative_pose(x1, x2)
    assert not pose.ok and "at least" in pose.reason
    # Zero baseline: camera 2 only rotated.
    Xs, R, _, x1, _ = _scene(n=200, baseline=(0.0, 0.0, 0.0))
    X2 = Xs @ R.T
    x2 = X2[:, :2] / X2[:, 2:3]
    pose = relative_pose(x1, x2)
    assert not pose.ok
    mismatched = relative_pose(x1, x2[:50])
    assert not mismatched.ok and "points in view 1" in mismatched.reason


def test_grid_detection_spreads_keypoints_over_the_image():
    from flexrig_env.assets.textures import noise_texture

    tex = noise_texture(np.random.default_rng(1), 512, levels=6, octaves=6)
    img = np.ascontiguousarray(np.tile(tex, (1, 2, 1))[:480, :640])
    img[:, 320:] = 64 + img[:, 320:] // 3  # the right half: the same texture at a third of the contrast
    plain, spread = detect(img, 1000, grid=None), detect(img, 1000, grid=(16, 12))
    right_share = [float((f.points[:, 0] >= 320).mean()) for f in (plain, spread)]
    assert right_share[0] < 0.1  # plain ORB keeps the strongest corners: nearly all on the contrasted half
    assert right_share[1] > 0.3
    assert 900 <= len(spread) <= 1000 + 12 * 16  # about n_features: one common cap per cell
    again = detect(img, 1000, grid=(16, 12))
    assert np.array_equal(again.points, spread.points) and np.array_equal(again.descriptors, spread.descriptors)


def test_matching_real_texture_with_ratio_test():
    from flexrig_env.assets.textures import noise_texture

    rng = np.random.default_rng(0)
    tex = noise_texture(rng, 512, levels=6, octaves=6)
    img = np.ascontiguousarray(np.tile(tex[:480, :512], (1, 2, 1))[:, :640])
    shifted = np.roll(img, 7, axis=1)
    a, b = detect(img), detect(shifted)
    m = match(a, b, ratio=0.8)
    assert len(m) > 50
    dx = b.points[m[:, 1], 0] - a.points[m[:, 0], 0]
    assert np.median(dx) == pytest.approx(7.0, abs=0.5)


def test_compiled_matcher_gives_opencvs_pairs():
    from flexrig_env.assets.textures import noise_texture
    from flexrig_env.perception.features import Features, hamming_library, nearest_two

    lib, status = hamming_library()
    assert lib is not None, status  # CI installs a C compiler: the compiled path must be the one tested
    rng = np.random.default_rng(1)
    tex = noise_texture(rng, 512, levels=6, octaves=6)
    img = np.ascontiguousarray(np.tile(tex[:480, :512], (1, 2, 1))[:, :640])
    a, b = detect(img), detect(np.roll(img, 5, axis=0))
    for ratio in (0.6, 0.8, 0.95):
        compiled = match(a, b, ratio=ratio)
        assert len(compiled) > 50
        assert np.array_equal(compiled, match(a, b, ratio=ratio, backend="opencv"))
    assert np.array_equal(match(a, b, cross_check=True), match(a, b, cross_check=True, backend="opencv"))
    # Few distinct bits: many ties for the nearest and the second nearest.
    desc = lambda n: np.packbits(rng.random((n, 256)) < 0.02, axis=1)  # noqa: E731
    fa = Features(np.zeros((300, 2)), desc(300), np.zeros((300, 3), np.uint8))
    fb = Features(np.zeros((257, 2)), desc(257), np.zeros((257, 3), np.uint8))
    assert np.array_equal(match(fa, fb), match(fa, fb, backend="opencv"))
    index, first, second = nearest_two(fa.descriptors, fb.descriptors)
    bits = np.unpackbits(fa.descriptors[:, None, :] ^ fb.descriptors[None, :, :], axis=2).sum(axis=2)
    np.testing.assert_array_equal(first, bits.min(axis=1))
    np.testing.assert_array_equal(second, np.sort(bits, axis=1)[:, 1])
    np.testing.assert_array_equal(bits[np.arange(300), index], first)
    with pytest.raises(ValueError, match="backend"):
        match(a, b, backend="flann")
