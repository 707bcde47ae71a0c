"""perception="sfm": the pipeline runs inside the env at the camera rate and feeds the reward."""

import numpy as np
import pytest

import flexrig_env
from flexrig_env.controllers import ReferenceController
from flexrig_env.perception.evaluation import map_accuracy
from flexrig_env.perception.map import VoxelMap, read_ply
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


def test_voxel_map_remove_takes_back_exactly_one_add():
    rng = np.random.default_rng(0)
    a, b = rng.uniform(0, 1, (200, 3)), rng.uniform(0.5, 1.5, (200, 3))
    ca, cb = rng.integers(0, 255, (200, 3)), rng.integers(0, 255, (200, 3))
    both, only_b = VoxelMap(0.1), VoxelMap(0.1)
    both.add(a, ca)
    both.add(b, cb)
    only_b.add(b, cb)
    assert both.remove(a, ca) > 0  # voxels only a filled are gone
    order = np.lexsort(both.points.T), np.lexsort(only_b.points.T)
    np.testing.assert_allclose(both.points[order[0]], only_b.points[order[1]], atol=1e-12)
    np.testing.assert_array_equal(both.colors[order[0]], only_b.colors[order[1]])
    np.testing.assert_array_equal(both.counts[order[0]], only_b.counts[order[1]])
    before = both.points.copy()
    with pytest.raises(ValueError, match="only a cloud that was added"):
        both.remove(a + 10.0, ca)  # never added: refused, the map untouched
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
