"""perception="sfm": the pipeline runs inside the env at the camera rate and feeds the reward."""

import numpy as np
import pytest

import flexrig_env
from flexrig_env.controllers import ReferenceController
from flexrig_env.perception.evaluation import map_accuracy
from flexrig_env.perception.map import VoxelMap
from flexrig_env.perception.ply import read_ply
from helpers import fly


@pytest.fixture(scope="module")
def flown():
    env = flexrig_env.parallel_env(perception="sfm", max_cycles=700)
    pol = {a: ReferenceController(env, a) for a in env.possible_agents}
    log = fly(env, pol, 700)
    return env, log


@pytest.mark.slow
def test_map_grows_once_in_formation_and_is_near_the_true_surfaces(flown):
    env, log = flown
    reasons = [entry["leader"]["map"]["last_reason"] for entry in log]
    assert reasons[0] == "waiting for formation"  # the follower starts on the floor, facing away
    assert env.sfm.keyframes >= 3
    acc = map_accuracy(env.sfm.map.points, env.world)
    assert acc["points"] > 500
    assert acc["median"] < 0.15 and acc["precision_10cm"] > 0.4
    assert log[-1]["leader"]["map"]["points"] == len(env.sfm.map)


@pytest.mark.slow
def test_map_terms_are_in_the_reward(flown):
    env, log = flown
    gained = False
    for entry in log:
        terms = entry["follower"]["reward_terms"]
        assert set(terms) == {"formation", "attitude", "overlap", "safety", "coverage", "match_overlap"}
        assert 0 <= terms["coverage"] <= 1 and 0 <= terms["match_overlap"] <= 1
        gained |= terms["coverage"] > 0
    assert gained
    # The reward is the weighted sum of all six terms.
    env2 = flexrig_env.parallel_env(perception="sfm", scenario="hover", max_cycles=30)
    env2.reset(seed=0)
    hover = env2.actuation.action_from_inputs([env2.scenario.quadrotor.hover_thrust, 0, 0, 0])
    for _ in range(10):
        _, rewards, _, _, infos = env2.step({a: hover for a in env2.agents})
    w = env2.reward_weights
    terms = infos["leader"]["reward_terms"]
    assert rewards["leader"] == pytest.approx(sum(getattr(w, k) * v for k, v in terms.items()), rel=1e-12)
    assert len(terms) == 6


def test_voxel_map_merges_and_writes_a_readable_ply(tmp_path):
    m = VoxelMap(voxel_size=0.1)
    pts = np.array([[0.01, 0.01, 0.01], [0.02, 0.03, 0.04], [1.0, 1.0, 1.0]])
    cols = np.array([[255, 0, 0], [0, 0, 255], [0, 255, 0]], np.uint8)
    assert m.add(pts, cols) == 2 and len(m) == 2
    assert m.add(pts[:1], cols[:1]) == 0
    np.testing.assert_array_equal(m.counts, [2, 1])  # keyframes (add calls), not points
    np.testing.assert_array_equal(m.confirmed(2), [True, False])
    np.testing.assert_allclose(m.points[0], np.mean(pts[[0, 1, 0]], axis=0))  # the mean of all 3 points
    path = m.write_ply(tmp_path / "map.ply")
    xyz, rgb = read_ply(path)
    np.testing.assert_allclose(xyz, m.points, atol=1e-6)
    np.testing.assert_array_equal(rgb, m.colors)
    assert path.read_bytes().startswith(b"ply\nformat binary_little_endian 1.0\n")


def test_a_voxel_carries_its_points_uncertainty_and_observations_into_the_ply(tmp_path):
    """The plain mean of n independent points of standard deviations s_i is uncertain by
    sqrt(sum s_i^2) / n: measured on 4000 synthetic voxels, its scatter about the truth is what
    uncertainty() says (within 5%); map.ply holds the uncertainty and the points merged per voxel
    beside the keyframe count; remove() takes a look's variance back exactly."""
    from flexrig_env.perception.map import stereo_sigma
    from flexrig_env.perception.ply import read_ply_vertices

    rng = np.random.default_rng(3)
    centres = (np.arange(4000)[:, None] * np.array([1.0, 0.0, 0.0]) + 0.5)  # one 1 m voxel each
    sigmas = [rng.uniform(0.02, 0.1, 4000) for _ in range(3)]
    looks = [centres + rng.normal(size=(4000, 3)) * s[:, None] / np.sqrt(3) for s in sigmas]  # |error| ~ s
    m = VoxelMap(1.0)
    for look, s in zip(looks, sigmas):
        m.add(look, np.zeros((4000, 3)), sigma=s)
    predicted = np.sqrt(sum(s ** 2 for s in sigmas)) / 3
    np.testing.assert_allclose(m.uncertainty(), predicted, rtol=1e-12)
    ratio = np.sqrt(np.mean(np.sum((m.points - centres) ** 2, axis=1) / predicted ** 2))
    assert abs(ratio - 1.0) < 0.05, ratio
    np.testing.assert_array_equal(m.observations, 3)
    m.add(centres[:1] + 0.01, np.zeros((1, 3)), sigma=[0.05])  # a second point in one voxel, one keyframe
    m.remove(centres[:1] + 0.01, np.zeros((1, 3)), sigma=[0.05])
    np.testing.assert_allclose(m.uncertainty(), predicted, rtol=1e-9)
    v = read_ply_vertices(m.write_ply(tmp_path / "map.ply"))
    assert list(v) == ["x", "y", "z", "red", "green", "blue", "count", "uncertainty", "observations"]
    np.testing.assert_allclose(v["uncertainty"], predicted, rtol=1e-6)
    np.testing.assert_array_equal(v["observations"], m.observations)
    np.testing.assert_array_equal(v["count"], m.counts)
    # a point merged without a sigma leaves its voxel's uncertainty unknown, not made up
    m.add(centres[:1], np.zeros((1, 3)))
    assert np.isnan(m.uncertainty()[0]) and np.isfinite(m.uncertainty()[1:]).all()
    with pytest.raises(ValueError, match="one value per point"):
        m.add(centres[:2], np.zeros((2, 3)), sigma=[0.1])
    with pytest.raises(ValueError, match="finite and > 0"):
        m.add(centres[:1], np.zeros((1, 3)), sigma=[np.nan])
    # the stereo model: z^2 sigma_d / (f b), 2.7 cm at 6 m over 1 m at 0.6 px and f = 800 px
    np.testing.assert_allclose(stereo_sigma(np.array([[0.0, 0.0, 6.0]]), np.zeros(3), np.array([0.0, 0.0, 1.0]),
                                            800.0, 1.0, 0.6), [36 * 0.6 / 800])


def test_an_inverse_variance_voxel_is_the_weighted_mean_and_stays_on_its_plane():
    """fusion="inverse_variance": a voxel's point is sum(x_i / s_i^2) / sum(1 / s_i^2), uncertain by
    sum(1 / s_i^2)^-1/2; points spread over a plane (a surface patch) fuse to a point on it, whatever
    their weights; a remove() takes one back exactly; a point without its sigma is refused."""
    rng = np.random.default_rng(5)
    patch = np.column_stack([rng.uniform(0.0, 0.5, 6), rng.uniform(0.0, 0.5, 6), np.full(6, 0.25)])  # z = 0.25
    sigma = rng.uniform(0.005, 0.05, 6)
    m = VoxelMap(0.5, fusion="inverse_variance")
    m.add(patch, np.zeros((6, 3)), sigma=sigma)
    w = 1.0 / sigma ** 2
    np.testing.assert_allclose(m.points[0], (w[:, None] * patch).sum(axis=0) / w.sum(), atol=1e-12)
    np.testing.assert_allclose(m.uncertainty(), [w.sum() ** -0.5], rtol=1e-12)
    assert abs(m.points[0, 2] - 0.25) < 1e-12  # on the plane
    assert np.linalg.norm(m.points[0] - patch[np.argmin(sigma)]) < np.linalg.norm(patch.mean(axis=0) -
                                                                                 patch[np.argmin(sigma)])
    m.remove(patch[3:], np.zeros((3, 3)), sigma=sigma[3:])
    np.testing.assert_allclose(m.points[0], (w[:3, None] * patch[:3]).sum(axis=0) / w[:3].sum(), atol=1e-9)
    with pytest.raises(ValueError, match="needs each point's sigma"):
        m.add(patch, np.zeros((6, 3)))


def test_an_information_fused_voxel_is_uncertain_by_its_summed_information():
    """With fusion="information" the uncertainty is the square root of the largest eigenvalue of
    (sum L_i)^-1: one look is uncertain by its depth's sigma, z^2 sigma_d / (f b); two looks from
    directions 30 degrees apart less than either, since each pins the other's depth."""
    from flexrig_env.perception.map import stereo_information, stereo_sigma

    true = np.array([5.24, 0.26, 1.23])
    origins = [np.array([0.0, 0.0, 1.0]), np.array([0.5, 2.9, 1.0])]
    rays = [(true - o) / np.linalg.norm(true - o) for o in origins]
    infos = [stereo_information(true[None], o, r, 500.0, 1.0, 0.6)[0] for o, r in zip(origins, rays)]
    sig = [stereo_sigma(true[None], o, r, 500.0, 1.0, 0.6)[0] for o, r in zip(origins, rays)]
    one, two = VoxelMap(0.5, fusion="information"), VoxelMap(0.5, fusion="information")
    one.add(true[None], np.zeros((1, 3)), information=infos[:1])
    np.testing.assert_allclose(one.uncertainty(), [sig[0]], rtol=1e-9)
    two.add(np.array([true, true]), np.zeros((2, 3)), information=np.array(infos))
    assert two.uncertainty()[0] < 0.5 * min(sig)


@pytest.mark.parametrize("fusion", ["mean", "inverse_variance"])
def test_voxel_map_remove_takes_back_exactly_one_add(fusion):
    """Also the voxels' uncertainty and observations, when the removal drops and renumbers voxels."""
    rng = np.random.default_rng(0)
    a, b = rng.uniform(0, 1, (200, 3)), rng.uniform(0.5, 1.5, (200, 3))
    ca, cb = rng.integers(0, 255, (200, 3)), rng.integers(0, 255, (200, 3))
    sa, sb = rng.uniform(0.01, 0.1, 200), rng.uniform(0.01, 0.1, 200)
    both, only_b = VoxelMap(0.1, fusion=fusion), VoxelMap(0.1, fusion=fusion)
    both.add(a, ca, sigma=sa)
    both.add(b, cb, sigma=sb)
    only_b.add(b, cb, sigma=sb)
    assert both.remove(a, ca, sigma=sa) > 0  # voxels only a filled are gone
    order = np.lexsort(both.points.T), np.lexsort(only_b.points.T)
    np.testing.assert_allclose(both.points[order[0]], only_b.points[order[1]], atol=1e-12)
    np.testing.assert_array_equal(both.colors[order[0]], only_b.colors[order[1]])
    np.testing.assert_array_equal(both.counts[order[0]], only_b.counts[order[1]])
    np.testing.assert_array_equal(both.observations[order[0]], only_b.observations[order[1]])
    np.testing.assert_allclose(both.uncertainty()[order[0]], only_b.uncertainty()[order[1]], rtol=1e-9)
    before = both.points.copy()
    with pytest.raises(ValueError, match="only a cloud that was added"):
        both.remove(a + 10.0, ca, sigma=sa)  # never added: refused, the map untouched
    np.testing.assert_array_equal(both.points, before)


def test_a_point_further_along_its_ray_joins_the_voxel_there():
    m = VoxelMap(0.05)
    origin = np.zeros(3)
    surface = np.array([[0.025, 0.025, 5.025]])  # a voxel on the camera's axis, 5 m away
    m.add(surface, [[10, 20, 30]])
    behind = np.array([[0.025, 0.025, 5.125]])  # the same ray, 10 cm further: two voxels behind
    codes = m.assign(behind, origin, reach=0.2)
    assert m.add(behind, [[30, 20, 10]], codes) == 0  # no voxel of its own
    assert len(m) == 1 and m.counts[0] == 2
    np.testing.assert_allclose(m.points[0], [0.025, 0.025, 5.075])  # the mean of both looks
    np.testing.assert_array_equal(m.assign(behind, origin, reach=0.05), m._codes(behind))  # beyond a 5 cm reach
    np.testing.assert_array_equal(m.assign(behind, None, reach=0.2), m._codes(behind))  # no ray without an origin
    beside = np.array([[0.125, 0.025, 5.025]])  # 10 cm across the ray: a voxel of its own
    assert m.add(beside, [[0, 0, 0]], m.assign(beside, origin, reach=0.2)) == 1
    m.remove(behind, [[30, 20, 10]], codes)  # taken back with the voxel it joined
    assert m.counts[0] == 1
    np.testing.assert_allclose(m.points[0], surface[0])
    with pytest.raises(ValueError, match="only a cloud that was added"):
        m.remove(behind, [[30, 20, 10]])  # its own voxel never held it


def test_icp_recovers_a_known_offset():
    rng = np.random.default_rng(0)
    # A structured cloud: three faces of a box, as the cubes give.
    a = rng.uniform(0, 2, (3000, 2))
    cloud = np.vstack([np.column_stack([a[:1000], np.zeros(1000)]),
                       np.column_stack([np.zeros(1000), a[1000:2000]]),
                       np.column_stack([a[2000:, 0], np.zeros(1000), a[2000:, 1]])])
    m = VoxelMap(0.02)
    m.add(cloud, np.zeros((len(cloud), 3)))
    offset = np.array([0.05, -0.04, 0.03])
    pose = m.align(cloud + offset)
    np.testing.assert_allclose(pose[:3, 3], -offset, atol=5e-3)
    np.testing.assert_allclose(pose[:3, :3], np.eye(3), atol=5e-3)


@pytest.mark.slow
def test_rollout_reports_the_map_with_perception_on():
    from flexrig_env.policies import rollout

    env = flexrig_env.parallel_env(scenario="paper_in_formation", perception="sfm", max_cycles=200)
    res = rollout(env, {a: ReferenceController(env, a) for a in env.possible_agents}, seeds=[0])
    assert res[0]["map"]["points"] == len(env.sfm.map) > 100 and res[0]["map"]["keyframes"] >= 1
    assert set(res[0]["map"]) >= {"median", "precision_5cm", "precision_10cm"}


def test_an_information_fused_voxel_is_the_inverse_variance_mean_of_its_points():
    """Two looks at one surface point from directions 30 degrees apart, each exact across its ray and
    off along it: the fused point is (sum L_i)^-1 sum L_i x_i, nearer the truth than either look or
    their plain mean; a remove() takes one look back exactly."""
    from flexrig_env.perception.map import stereo_information

    true = np.array([5.24, 0.26, 1.23])  # both looks stay in its 0.5 m voxel
    origins = [np.array([0.0, 0.0, 1.0]), np.array([0.5, 2.9, 1.0])]
    looks, infos = [], []
    for origin, error in zip(origins, (0.08, -0.06)):
        ray = (true - origin) / np.linalg.norm(true - origin)
        looks.append(true + error * ray)  # a depth error only
        infos.append(stereo_information(true[None], origin, ray, 500.0, 1.0)[0])
    fused, plain = VoxelMap(0.5, fusion="information"), VoxelMap(0.5)
    fused.add(np.array(looks), np.zeros((2, 3)), information=np.array(infos))
    plain.add(np.array(looks), np.zeros((2, 3)))
    expected = np.linalg.solve(infos[0] + infos[1], infos[0] @ looks[0] + infos[1] @ looks[1])
    np.testing.assert_allclose(fused.points[0], expected, atol=1e-12)
    error = np.linalg.norm(fused.points[0] - true)  # 4.7 mm, where the looks are 6 and 8 cm off
    assert error < 0.25 * np.linalg.norm(plain.points[0] - true) and error < 0.1 * 0.06
    # along the ray the information is (z/b)^2 times smaller than across it
    axis = (true - origins[0]) / np.linalg.norm(true - origins[0])
    z = float((true - origins[0]) @ axis)
    eig = np.linalg.eigvalsh(infos[0])
    np.testing.assert_allclose(eig[-1] / eig[0], z ** 2, rtol=1e-9)
    fused.remove(np.array(looks[1:]), np.zeros((1, 3)), information=np.array(infos[1:]))
    np.testing.assert_allclose(fused.points[0], looks[0], atol=1e-9)
    with pytest.raises(ValueError, match="information matrix"):
        fused.add(np.array(looks), np.zeros((2, 3)))  # a fusing map needs them
    with pytest.raises(ValueError, match="fusion must be one of"):
        VoxelMap(0.05, fusion="median")
