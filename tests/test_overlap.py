"""Geometric field-of-view overlap by ray casting against the world."""

import numpy as np
import pytest

import flexrig_env
from flexrig_env.perception.camera import CameraPose
from flexrig_env.scenario import DronePose, InitialConditions, Scenario


def _hover_env(follower_offset=(0.0, -1.0, 0.0), follower_yaw=0.0):
    p = np.array([0.0, 0.0, 2.0]) + follower_offset
    sc = Scenario(name="t", initial=InitialConditions(follower=DronePose(tuple(p), follower_yaw),
                                                     position_noise=0.0, yaw_noise=0.0))
    env = flexrig_env.parallel_env(scenario=sc)
    _, infos = env.reset(seed=0)
    return env, infos


def test_same_pose_overlaps_fully():
    env, _ = _hover_env()
    pose = env.camera_pose("leader")
    assert env.overlap.fraction(env.data, pose, pose) == pytest.approx(1.0)


def test_opposite_heading_does_not_overlap():
    env, infos = _hover_env(follower_yaw=np.pi)
    assert infos["leader"]["overlap"] == 0.0


def test_overlap_shrinks_as_the_baseline_grows():
    values = [_hover_env(follower_offset=(0.0, -b, 0.0))[1]["leader"]["overlap"] for b in (1.0, 2.0, 4.0)]
    # A 0.25 m rig cannot be flown (the rotors touch; the scenario refuses it), but its cameras can be cast from.
    env, _ = _hover_env()
    lead = env.camera_pose("leader")
    values.insert(0, env.overlap.fraction(env.data, lead, CameraPose(lead.rotation, lead.position + [0, -0.25, 0])))
    assert values[0] > 0.9
    assert all(a > b for a, b in zip(values, values[1:])), values


def test_sky_only_view_has_zero_overlap():
    env, _ = _hover_env()
    up = CameraPose(np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]), np.array([0.0, 0.0, 2.0]))  # optical axis +z
    assert env.overlap.fraction(env.data, up, env.camera_pose("follower")) == 0.0


def test_occlusion_counts():
    # Follower right behind a cube column: it sees the cube, not what lies behind it.
    env, _ = _hover_env()
    box = env.world.boxes[0]
    lead = env.camera_pose("leader")
    behind = CameraPose(lead.rotation, box.center - np.array([box.half_extents[0] + 0.3, 0, 0]))
    open_view = env.overlap.fraction(env.data, lead, CameraPose(lead.rotation, lead.position + [0.3, 0, 0]))
    assert env.overlap.fraction(env.data, lead, behind) < 0.5 * open_view


def test_grid_is_validated():
    env = flexrig_env.parallel_env()
    with pytest.raises(ValueError, match="overlap grid"):
        type(env.overlap)(env.model, env.sim.camera_model, grid=(0, 4))
