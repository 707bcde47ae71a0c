"""A synchronised pair from the simulated rig, reconstructed and checked against ground truth."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

import flexrig_env
from flexrig_env.controllers import ReferenceController
from flexrig_env.perception.bundle import rotation_matrix
from flexrig_env.perception.dense import DenseConfig, dense_points, lone_edges, retriangulate
from flexrig_env.perception.evaluation import map_accuracy, relative_pose_error
from flexrig_env.perception.pipeline import SfMPipeline
from flexrig_env.perception.stereo import reconstruct_pair


@pytest.fixture(scope="module")
def pair():
    env = flexrig_env.parallel_env()
    pol = {a: ReferenceController(env, a) for a in env.possible_agents}
    obs, infos = env.reset(seed=0)
    for _ in range(1000):  # t = 10 s: in formation, 1 m apart, facing the cubes
        obs, _, _, _, infos = env.step({a: pol[a].act(obs[a], infos[a]) for a in env.agents})
    im = env.camera_images()
    return env, im["leader"].copy(), im["follower"].copy(), env.camera_pose("leader"), env.camera_pose("follower")


def test_pair_reconstruction_against_ground_truth(pair):
    env, left, right, pl, pf = pair
    baseline = float(np.linalg.norm(pf.position - pl.position))
    res = reconstruct_pair(left, right, env.intrinsics, env.distortion, baseline, pl)
    assert res.ok, res.reason
    true_R = pf.rotation.T @ pl.rotation
    rot, tdir = relative_pose_error(res.R, res.t, true_R, pf.rotation.T @ (pl.position - pf.position))
    assert rot <= 0.2 and tdir <= 1.0  # the targets for relative pose
    acc = map_accuracy(res.points, env.world)
    assert acc["points"] > 200
    # One pair over a 1 m baseline at 3-15 m: centimetres, not the map's final accuracy.
    assert acc["median"] < 0.1 and acc["precision_10cm"] > 0.5
    assert res.reprojection_rms_px < 0.5
    assert res.colors.shape == (len(res.points), 3) and res.colors.dtype == np.uint8


def test_scale_comes_from_the_odometry_baseline(pair):
    env, left, right, pl, pf = pair
    b = float(np.linalg.norm(pf.position - pl.position))
    r1 = reconstruct_pair(left, right, env.intrinsics, env.distortion, b, pl, adjust=False)
    r2 = reconstruct_pair(left, right, env.intrinsics, env.distortion, 2 * b, pl, adjust=False)
    assert np.linalg.norm(r1.t) == pytest.approx(b) and np.linalg.norm(r2.t) == pytest.approx(2 * b)
    local1 = (r1.points - pl.position) @ pl.rotation
    local2 = (r2.points - pl.position) @ pl.rotation
    # The map scales with the baseline (DLT minimises an algebraic error, which is not exactly
    # scale-covariant under noise: far, low-parallax points move by up to a few percent).
    ratio = np.linalg.norm(local2, axis=1) / np.linalg.norm(local1, axis=1)
    assert np.median(ratio) == pytest.approx(2.0, rel=1e-4)
    assert np.mean(np.abs(ratio - 2.0) < 0.02) > 0.95


@pytest.mark.parametrize("make, reason", [
    (lambda a, b: (np.zeros_like(a), b), "left frame: image is uniform"),
    (lambda a, b: (a, np.full_like(b, 90)), "right frame: image is uniform"),
    (lambda a, b: (a, b[:240]), "image sizes differ"),
    (lambda a, b: (a, b.astype(np.float32)), "dtype"),
    (lambda a, b: (a, a), "parallax"),  # zero baseline: the same image twice
])
def test_bad_pairs_are_skipped_with_a_reason(pair, make, reason):
    env, left, right, pl, _ = pair
    a, b = make(left, right)
    res = reconstruct_pair(a, b, env.intrinsics, env.distortion, 1.0, pl)
    assert not res.ok and reason in res.reason and len(res.points) == 0


def test_zero_odometry_baseline_is_rejected(pair):
    env, left, right, pl, _ = pair
    res = reconstruct_pair(left, right, env.intrinsics, env.distortion, 0.0, pl)
    assert not res.ok and "baseline" in res.reason


def test_completeness_counts_seen_cells_that_hold_points():
    from flexrig_env.perception.camera import CameraPose
    from flexrig_env.perception.evaluation import completeness, seen_cells, surface_cells
    from flexrig_env.scenario import Scenario, WorldSpec

    env = flexrig_env.parallel_env(scenario=Scenario(world=WorldSpec(columns=((5.0, 0.0, 1),))))
    env.reset(seed=0)
    cells = surface_cells(env.world, floor_extent=3.0)
    assert len(cells) == 5 * 16 + 24 * 24  # five visible cube faces (the bottom rests on the floor), 6 m of floor
    # A camera 3 m in front of the cube, looking at its -x face (OpenCV axes: z forward = +x world).
    pose = CameraPose(np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]]), np.array([1.5, 0.0, 0.5]))
    cam = env.scenario.camera
    seen = seen_cells(env.model, env.data, cells, [pose], env.intrinsics, cam.width, cam.height)
    face = np.isclose(cells[:, 0], 4.5)
    assert seen[face].all() and not seen[np.isclose(cells[:, 0], 5.5)].any()  # the back face is hidden
    # Points on half of the front face's cells: completeness is that share of what was seen.
    front = cells[face][:8] + [0.0, 0.01, 0.0]
    c = completeness(front, env.world, cells, seen)
    assert c == pytest.approx(8 / seen.sum())
    assert completeness(np.zeros((0, 3)), env.world, cells, seen) == 0.0


def test_stereo_seen_cells_need_both_cameras_of_a_pair():
    from flexrig_env.perception.camera import CameraPose
    from flexrig_env.perception.evaluation import seen_cells, stereo_seen_cells, surface_cells
    from flexrig_env.scenario import Scenario, WorldSpec

    env = flexrig_env.parallel_env(scenario=Scenario(world=WorldSpec(columns=((5.0, 0.0, 1),))))
    env.reset(seed=0)
    cells = surface_cells(env.world, floor_extent=3.0)
    cam = env.scenario.camera
    look_x = np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])  # OpenCV axes looking along +x
    left = CameraPose(look_x, np.array([1.5, 0.0, 0.5]))
    right = CameraPose(look_x, np.array([1.5, -1.0, 0.5]))
    away = CameraPose(np.diag([-1.0, -1.0, 1.0]) @ look_x, np.array([1.5, -1.0, 0.5]))  # turned round
    args = (env.intrinsics, cam.width, cam.height)
    l_only = seen_cells(env.model, env.data, cells, [left], *args)
    r_only = seen_cells(env.model, env.data, cells, [right], *args)
    both = stereo_seen_cells(env.model, env.data, cells, [(left, right)], *args)
    assert np.array_equal(both, l_only & r_only) and both.sum() < l_only.sum()
    assert not stereo_seen_cells(env.model, env.data, cells, [(left, away)], *args)[np.isclose(cells[:, 0], 4.5)].any()


def test_an_ambiguous_two_view_solution_restarts_from_odometry(pair):
    from flexrig_env.perception.bundle import rotation_matrix

    env, left, right, pl, pf = pair
    b = float(np.linalg.norm(pf.position - pl.position))
    true_R, true_t = pf.rotation.T @ pl.rotation, pf.rotation.T @ (pl.position - pf.position)
    odometry = (rotation_matrix(np.radians([0.3, -0.3, 0.2])) @ true_R, true_t)  # 0.47 degrees off
    agreed = reconstruct_pair(left, right, env.intrinsics, env.distortion, b, pl, odometry_pose=odometry)
    assert agreed.ok and not agreed.from_odometry  # the images' own solution
    # A tolerance of 0 treats every two-view solution as the ambiguous one: BA starts from odometry.
    forced = reconstruct_pair(left, right, env.intrinsics, env.distortion, b, pl, odometry_pose=odometry,
                              max_direction_error_deg=0.0)
    assert forced.ok and forced.from_odometry
    start = relative_pose_error(odometry[0], true_t, true_R, true_t)[0]
    rot = relative_pose_error(forced.R, forced.t, true_R, true_t)[0]
    assert rot < start / 2  # the images refined odometry's rotation...
    assert relative_pose_error(forced.R, forced.t, agreed.R, agreed.t)[0] < 0.01  # ...to the images' own minimum
    assert map_accuracy(forced.points, env.world)["median"] < 0.1
    # Odometry that points elsewhere: whatever the adjustment finds cannot agree with it, so no map.
    wrong = (true_R, np.cross(true_t, [0.0, 0.0, 1.0]))
    bad = reconstruct_pair(left, right, env.intrinsics, env.distortion, b, pl, odometry_pose=wrong)
    assert not bad.ok and "odometry" in bad.reason and len(bad.points) == 0


def test_bundle_adjustment_jacobian_is_the_derivative_of_its_residuals():
    from scipy.optimize._numdiff import approx_derivative

    from flexrig_env.perception.bundle import bundle_problem, rotation_matrix

    rng = np.random.default_rng(0)
    X = rng.uniform([-2, -1, 4], [2, 1, 8], (30, 3))
    Rs = [np.eye(3), rotation_matrix([0.01, 0.3, -0.02]), rotation_matrix([0.2, -0.1, 0.05])]
    ts = [np.zeros(3), np.array([-1.0, 0.1, 0.05]), np.array([0.3, -0.2, 0.5])]
    problem = bundle_problem(Rs, ts, X, np.repeat([0, 1, 2], 30), np.tile(np.arange(30), 3),
                             rng.normal(0, 0.01, (90, 2)), baseline_prior=[(0, 1, 1.0, 0.1), (1, 2, 0.8, 0.1)],
                             rotation_prior=(1, np.eye(3), 10.0), centre_prior=(2, np.array([0.1, 0.2, -0.4]), 3.0))
    numeric = approx_derivative(problem.residuals, problem.z0, method="3-point")
    np.testing.assert_allclose(problem.jacobian(problem.z0).toarray(), numeric, atol=1e-6)


def test_a_centre_prior_holds_the_translation_direction_the_views_leave_loose():
    # Two views over a narrow depth range: the forward part of the translation trades with every
    # depth, a long flat valley of the cost in which an adjustment started 1 degree off stalls
    # (the images do prefer the true direction: started there, it stays). A prior on the second
    # camera's centre (a positioning system's relative position, at the pipeline's
    # POSITION_WEIGHT) brings it to the prior's direction, and the residuals down with it.
    from flexrig_env.perception.bundle import bundle_adjust, rotation_matrix
    from flexrig_env.perception.relative_pose import POSITION_WEIGHT

    rng = np.random.default_rng(1)
    n = 300
    X = rng.uniform([-3, -2, 5.5], [3, 2, 6.5], (n, 3))
    R, c = rotation_matrix([0.0, 0.02, 0.0]), np.array([1.0, 0.0, 0.0])
    x1 = X[:, :2] / X[:, 2:] + rng.normal(0, 0.5 / 577, (n, 2))
    X2 = X @ R.T - R @ c
    x2 = X2[:, :2] / X2[:, 2:] + rng.normal(0, 0.5 / 577, (n, 2))
    wrong_c = rotation_matrix([0.0, np.radians(1.0), 0.0]) @ c  # 1 degree off, towards the scene
    start = dict(rotations=[np.eye(3), R], translations=[np.zeros(3), -R @ wrong_c], points=X,
                 cam_index=np.r_[np.zeros(n, int), np.ones(n, int)], point_index=np.r_[np.arange(n), np.arange(n)],
                 observed=np.vstack([x1, x2]), baseline_prior=(0, 1, 1.0, 0.1), rotation_prior=(1, R, 100.0),
                 max_nfev=200)

    def direction_error_deg(res):
        centre = -res.rotations[1].T @ res.translations[1]
        return np.degrees(np.arccos(np.clip(centre @ c / np.linalg.norm(centre), -1, 1)))

    free = bundle_adjust(**start)
    held = bundle_adjust(**start, centre_prior=(1, c, POSITION_WEIGHT))
    assert direction_error_deg(free) > 0.9  # the images alone do not bring it back...
    assert direction_error_deg(held) < 0.01  # ...the prior does
    assert held.final_rms < free.final_rms


def _true_relative_pose(pl, pf):
    return pf.rotation.T @ pl.rotation, pf.rotation.T @ (pl.position - pf.position)


def test_block_matching_with_the_true_pose_lies_on_the_true_surfaces(pair):
    env, left, right, pl, pf = pair
    R, t = _true_relative_pose(pl, pf)
    cloud = dense_points(left, right, env.intrinsics, env.distortion, R, t, pl, 3.0, 8.0)
    assert cloud.reason is None
    assert len(cloud) > 2000 and cloud.colors.shape == (len(cloud), 3) and cloud.colors.dtype == np.uint8
    acc = map_accuracy(cloud.points, env.world)
    assert acc["median"] < 0.01 and acc["precision_5cm"] > 0.9
    depth = (cloud.points - pl.position) @ pl.rotation[:, 2]
    assert depth.min() >= 2.9 and depth.max() <= 8.1  # the range asked for (rectified axis ~ the camera's)
    lo, span = cloud.disparity_range
    assert span % 16 == 0 and lo > 0


def test_block_matching_follows_the_pose_it_is_given(pair):
    # A 0.2 degree turn of the right camera about the vertical axis scales the depths: the same
    # images then give points off the true surfaces (what the pipeline's rotation fusion prevents).
    env, left, right, pl, pf = pair
    R, t = _true_relative_pose(pl, pf)
    good = map_accuracy(dense_points(left, right, env.intrinsics, env.distortion, R, t, pl, 3.0, 8.0).points,
                        env.world)
    turned = rotation_matrix(np.radians(0.2) * np.array([0.0, 1.0, 0.0])) @ R
    bad = map_accuracy(dense_points(left, right, env.intrinsics, env.distortion, turned, t, pl, 3.0, 8.0).points,
                       env.world)
    assert bad["median"] > 3 * good["median"] and bad["precision_5cm"] < good["precision_5cm"] - 0.2


def test_retriangulating_a_cloud_with_its_own_pose_returns_its_points(pair):
    env, left, right, pl, pf = pair
    R, t = _true_relative_pose(pl, pf)
    cloud = dense_points(left, right, env.intrinsics, env.distortion, R, t, pl, 3.0, 8.0)
    again = retriangulate(cloud, R, t, pl, 3.0, 8.0)
    assert len(again) == len(cloud) > 2000
    np.testing.assert_allclose(again.points, cloud.points, atol=1e-6)
    assert np.array_equal(again.colors, cloud.colors)


def test_retriangulating_with_a_corrected_pose_is_matching_again(pair):
    # Matched with the right camera turned 0.2 degrees about the vertical axis (the depths come out
    # scaled), then triangulated again with the true pose: as accurate as matching with the true pose.
    env, left, right, pl, pf = pair
    R, t = _true_relative_pose(pl, pf)
    turned = rotation_matrix(np.radians(0.2) * np.array([0.0, 1.0, 0.0])) @ R
    off = dense_points(left, right, env.intrinsics, env.distortion, turned, t, pl, 3.0, 8.0)
    fixed = retriangulate(off, R, t, pl, 3.0, 8.0)
    fresh = dense_points(left, right, env.intrinsics, env.distortion, R, t, pl, 3.0, 8.0)
    acc_off, acc_fixed, acc_fresh = (map_accuracy(c.points, env.world) for c in (off, fixed, fresh))
    assert acc_off["median"] > 3 * acc_fixed["median"]
    assert acc_fixed["median"] < 1.2 * acc_fresh["median"]
    assert acc_fixed["precision_5cm"] > acc_fresh["precision_5cm"] - 0.02
    assert len(fixed) > 0.9 * len(fresh)
    depth = (fixed.points - pl.position) @ pl.rotation[:, 2]
    assert depth.min() >= 3.0 and depth.max() <= 8.0
    assert "no rays" in retriangulate(type(off)(), R, t, pl, 3.0, 8.0).reason


def test_block_matching_covers_the_left_margin(pair):
    # OpenCV's matcher gives the left (min + number of disparities) columns no disparity; padded,
    # the pair is matched there too, and as accurately.
    env, left, right, pl, pf = pair
    R, t = _true_relative_pose(pl, pf)
    cloud = dense_points(left, right, env.intrinsics, env.distortion, R, t, pl, 3.0, 8.0)
    lo, span = cloud.disparity_range
    cam = (cloud.points - pl.position) @ pl.rotation
    u = env.intrinsics[0, 0] * cam[:, 0] / cam[:, 2] + env.intrinsics[0, 2]
    margin = u < lo + span - 10
    assert margin.sum() > 0.1 * len(cloud)
    assert map_accuracy(cloud.points[margin], env.world)["precision_5cm"] > 0.85


def test_block_matching_searches_beyond_the_depth_it_keeps(pair):
    # Surfaces just beyond max_depth, searched only within it, match at wrong, nearer disparities
    # along their silhouettes; searched further and then dropped, they leave no such points.
    env, left, right, pl, pf = pair
    R, t = _true_relative_pose(pl, pf)

    def gross(config):
        cloud = dense_points(left, right, env.intrinsics, env.distortion, R, t, pl, 2.5, 7.0, config)
        return float(np.mean(env.world.distance_to_surface(cloud.points) > 0.3)), len(cloud)

    clipped, _ = gross(DenseConfig(search_beyond=1.0))
    wider, n_wider = gross(DenseConfig())
    # On this pair: 21% of the points more than 30 cm off when searched to 7 m, 1% when to 10.5 m.
    assert clipped > 0.1 and wider < 0.3 * clipped and n_wider > 500, (clipped, wider)


def test_lone_edges_are_windows_of_one_vertical_edge():
    image = np.full((60, 90), 100, np.uint8)
    image[:, 45:] = 200  # one vertical step: a box's side against the sky
    image[40:, :] = 30  # one horizontal step across the bottom rows
    image[5:25, 5:25] = np.random.default_rng(0).integers(0, 255, (20, 20))  # texture
    mask = lone_edges(image, 9, 0.95)
    assert mask[20:32, 41:49].all()  # the vertical step, within half a window of it
    assert not mask[20:32, 30:38].any() and not mask[20:32, 52:60].any()  # flat: no gradient at all
    assert not mask[50:, :].any() and not mask[36:44, 28:38].any()  # the horizontal step: no horizontal energy
    assert not mask[8:22, 8:22].any()  # texture has gradients every way
    assert lone_edges(image, 9, 1.0).sum() == 0  # 1: off


def test_block_matching_without_lone_edges_drops_the_bleeding(pair):
    # The pixels beside an occluding contour take the near surface's depth (border bleeding):
    # left out, they are a few percent of the points and hold many times their share of the
    # points more than 5 cm off. On this pair: 4% of the points, 11% of them off against 0.8%.
    env, left, right, pl, pf = pair
    R, t = _true_relative_pose(pl, pf)
    every = dense_points(left, right, env.intrinsics, env.distortion, R, t, pl, 3.0, 8.0)
    kept = dense_points(left, right, env.intrinsics, env.distortion, R, t, pl, 3.0, 8.0, DenseConfig(lone_edge=0.95))
    assert np.all(cKDTree(every.points).query(kept.points)[0] < 1e-9)  # a subset: nothing re-matched
    dropped = every.points[cKDTree(kept.points).query(every.points)[0] > 1e-9]
    assert 0 < len(dropped) < 0.1 * len(every)
    off_dropped = float(np.mean(env.world.distance_to_surface(dropped) > 0.05))
    off_kept = float(np.mean(env.world.distance_to_surface(kept.points) > 0.05))
    assert off_dropped > 5 * off_kept, (off_dropped, off_kept)
    with pytest.raises(ValueError, match="lone_edge must be a fraction"):
        DenseConfig(lone_edge=0.3)


def test_slanted_windows_bring_the_floor_closer(pair):
    # The floor's disparity grows along the columns by baseline / height per row, which a square
    # window does not follow; refined with a slope, the floor's points come closer (on this pair
    # 1.7 cm at the median to 0.8), the cubes' stay as matched and no gross errors are added.
    env, left, right, pl, pf = pair
    R, t = _true_relative_pose(pl, pf)
    square = DenseConfig(lone_edge=0.95)
    slanted = DenseConfig(lone_edge=0.95, slanted=True)
    clouds = [dense_points(left, right, env.intrinsics, env.distortion, R, t, pl, 3.0, 8.0, config)
              for config in (square, slanted)]
    (d0, floor0), (d1, floor1) = [(env.world.distance_to_surface(c.points), c.points[:, 2] < 0.06) for c in clouds]
    assert floor0.sum() > 500 and abs(int(floor1.sum()) - int(floor0.sum())) < 0.05 * floor0.sum()
    assert np.median(d1[floor1]) < 0.6 * np.median(d0[floor0])
    assert np.median(d1[~floor1]) < 1.05 * np.median(d0[~floor0])
    assert np.mean(d1 > 0.05) < 1.3 * np.mean(d0 > 0.05)
    with pytest.raises(ValueError, match="slanted must be True or False"):
        DenseConfig(slanted=1)


def test_max_depth_bounds_the_block_matched_points_too(pair):
    env, left, right, pl, pf = pair
    baseline = float(np.linalg.norm(pf.position - pl.position))
    depths = []
    for max_depth in (12.0, 5.0):
        pipe = SfMPipeline(env.intrinsics, env.distortion, rotation_window=0, max_depth=max_depth)
        res = pipe.process(left, right, pl, baseline)
        assert res.keyframe and res.merged[0].dense_points > 0
        depths.append((pipe.map.points - pl.position) @ pl.rotation[:, 2])
    assert depths[0].max() > 6.0  # the block matcher's own reach, 8 m
    assert depths[1].max() <= 5.0  # nothing farther than max_depth, block-matched or not


def test_block_matching_reports_pairs_it_cannot_use(pair):
    env, left, right, pl, pf = pair
    K, d = env.intrinsics, env.distortion
    R, t = _true_relative_pose(pl, pf)
    cases = {
        "baseline": (left, right, R, np.zeros(3)),
        "not to the right": (left, right, R, -t),
        "not to the right ": (left, right, R, np.array([0.0, -1.0, 0.0])),  # a vertical baseline
        "shapes differ": (left, right[:240], R, t),
        "uniform": (np.full_like(left, 128), np.full_like(right, 128), R, t),
        "dtype": (left.astype(np.float32), right, R, t),
    }
    for expected, (a, b, R_, t_) in cases.items():
        cloud = dense_points(a, b, K, d, R_, t_, pl, 3.0, 8.0)
        assert len(cloud) == 0 and expected.strip() in cloud.reason
    assert "depth range" in dense_points(left, right, K, d, R, t, pl, 8.0, 3.0).reason


def test_dense_configuration_is_checked():
    with pytest.raises(ValueError, match="block_size"):
        DenseConfig(block_size=8)
    with pytest.raises(ValueError, match="step"):
        DenseConfig(step=0)
    with pytest.raises(ValueError, match="uniqueness"):
        DenseConfig(uniqueness=-1)
    with pytest.raises(ValueError, match="search_beyond"):
        DenseConfig(search_beyond=0.5)
    K = np.eye(3)
    with pytest.raises(ValueError, match="dense must be"):
        SfMPipeline(K, dense="yes")
    with pytest.raises(ValueError, match="dense_min_depth"):
        SfMPipeline(K, dense_min_depth=20.0)


def test_odometry_position_maps_its_held_pose_or_nothing(pair):
    # relative_pose="odometry_position" holds the translation at odometry's relative position:
    # with the true one the pair is mapped there; with a follower placed 0.15 m too
    # high (8.5 degrees of direction) the matches fit no held pose and the keyframe is left
    # out with its reason, not mapped with the images' own direction.
    from flexrig_env.perception.camera import CameraPose

    env, left, right, pl, pf = pair
    b = float(np.linalg.norm(pf.position - pl.position))
    good = SfMPipeline(env.intrinsics, env.distortion, relative_pose="odometry_position", dense=False)
    res = good.process(left, right, pl, b, right_pose=pf)
    assert res.keyframe and res.reason is None and good.keyframes == 1
    fused = res.merged[0]  # the keyframe as merged (res.reconstruction: the images' own two-view pose)
    centre, true_centre = -fused.R.T @ fused.t, pl.rotation.T @ (pf.position - pl.position)
    np.testing.assert_allclose(centre, true_centre, atol=1e-3)  # m: the follower's centre as odometry has it
    assert map_accuracy(good.map.points, env.world)["median"] < 0.05  # one pair's features, out to 12 m
    wrong = CameraPose(pf.rotation, pf.position - 0.15 * pl.rotation[:, 1])  # camera y is down: 0.15 m up
    bad = SfMPipeline(env.intrinsics, env.distortion, relative_pose="odometry_position", dense=False)
    res = bad.process(left, right, pl, b, right_pose=wrong)
    assert not res.keyframe and res.reason.startswith("odometry's relative position:")
    assert bad.keyframes == 0 and len(bad.map) == 0
