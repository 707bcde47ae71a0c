"""The multi-baseline step of a rig's SfM (flexrig_env.perception.multibaseline) on synthetic views.

Three cameras on a line (0, 0.6 and 2 m to the right, the line rig) look along +z at a textured
plane 9 m away, parallel to the image planes: each follower's image is the leader's shifted left
by its disparity f b / z. The leader-first-follower pair's points are given with the short pair's
imprecision (depth off by centimetres); the step must find them in the far follower's image and
triangulate them from all three views.
"""

import cv2
import numpy as np
import pytest

from flexrig_env.perception.camera import CameraPose
from flexrig_env.perception.dense import DenseCloud
from flexrig_env.perception.multibaseline import RigViews
from flexrig_env.perception.pipeline import SfMPipeline
from flexrig_env.perception.stereo import PairReconstruction

F, W, H = 400.0, 640, 480
K = np.array([[F, 0.0, W / 2], [0.0, F, H / 2], [0.0, 0.0, 1.0]])
CENTRES = (0.0, 0.6, 2.0)
DEPTH = 9.0
LEADER = CameraPose(np.eye(3), np.zeros(3))


def _texture(seed=0):
    rng = np.random.default_rng(seed)
    coarse = rng.integers(0, 255, (H // 4, (W + 400) // 4), dtype=np.uint8)
    img = cv2.resize(coarse, (W + 400, H), interpolation=cv2.INTER_CUBIC)
    return cv2.GaussianBlur(img, (3, 3), 0.8)


def _images(texture, depth=DEPTH):
    """Each camera's RGB image of the plane: the texture shifted by the camera's disparity."""
    out = []
    for c in CENTRES:
        shift = F * c / depth
        M = np.float32([[1, 0, -200 - shift], [0, 1, 0]])  # the texture's column 200 + x lands at x - shift
        gray = cv2.warpAffine(texture, M, (W, H), flags=cv2.INTER_CUBIC)
        out.append(cv2.cvtColor(gray, cv2.COLOR_GRAY2RGB))
    return out


def _pair_points(depth_error=0.05, seed=1):
    """The short pair's cloud: leader keypoints on a grid, their points' depth off by ``depth_error``
    (m, random), the first follower's observations exact."""
    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.arange(60, 560, 25.0), np.arange(40, 440, 25.0))
    y1 = np.column_stack([(u.ravel() - K[0, 2]) / F, (v.ravel() - K[1, 2]) / F])
    truth = np.column_stack([y1 * DEPTH, np.full(len(y1), DEPTH)])
    y2 = (truth[:, :2] - [CENTRES[1], 0.0]) / truth[:, 2:3]
    depth = DEPTH + rng.normal(0.0, depth_error, len(y1))
    points = np.column_stack([y1 * depth[:, None], depth])
    return y1, y2, points, truth


def _rig(**kwargs):
    pipelines = [SfMPipeline(K, rotation_window=0) for _ in CENTRES[1:]]  # no bias: odometry is exact here
    return pipelines, RigViews(K, None, pipelines, **kwargs)


def _record(views, images, frame=0):
    poses = {c: CameraPose(np.eye(3), np.array([x, 0.0, 0.0])) for c, x in enumerate(CENTRES)}
    views.record(frame, dict(enumerate(images)), poses, {1: CENTRES[1], 2: CENTRES[2]})


def _rec(y1, y2, points, baseline=CENTRES[1], frame=0):
    rec = PairReconstruction(True, None, points.copy(), np.full((len(points), 3), 128, np.uint8), np.eye(3),
                             np.array([-baseline, 0.0, 0.0]), observations=(y1.copy(), y2.copy()))
    rec.frame = frame
    return rec


def test_the_far_camera_fixes_the_short_pairs_depth():
    """Every point inside the far follower's image is found there and triangulated from three views:
    its depth error falls from the short pair's centimetres to a few millimetres."""
    pipelines, views = _rig()
    _record(views, _images(_texture()))
    y1, y2, points, truth = _pair_points()
    out = views(pipelines[0], _rec(y1, y2, points), LEADER)
    assert len(out.points) == len(points)  # none lost: the plane is everywhere in view
    three = out.views == 3
    u_far = y1[:, 0] * F + K[0, 2] - F * CENTRES[2] / DEPTH  # where the far camera sees each point
    inside = (u_far >= 15) & (u_far < W - 15)  # the following's window inside its image
    assert 0 < (~inside).sum() and (three == inside).all()
    before = np.abs(points[three, 2] - truth[three, 2])
    after = np.abs(out.points[three, 2] - truth[three, 2])
    assert np.median(before) > 0.02
    # 6 mm at 9 m over the 2 m baseline is 0.07 px of disparity: the following's precision on this texture
    assert np.median(after) < min(0.006, np.median(before) / 5), (np.median(before), np.median(after))
    assert views.points_seen[3] == int(three.sum())


def test_a_point_two_pairs_matched_is_merged_once():
    """The second pair's cloud with the same leader keypoints at the same frame: all of them owned by
    the first pair, which merged them, so the second merges none of them; a refit of the first
    pair's cloud keeps them all."""
    pipelines, views = _rig()
    _record(views, _images(_texture()))
    y1, y2, points, truth = _pair_points()
    first = views(pipelines[0], _rec(y1, y2, points), LEADER)
    y2_far = (truth[:, :2] - [CENTRES[2], 0.0]) / truth[:, 2:3]
    second = views(pipelines[1], _rec(y1, y2_far, truth, baseline=CENTRES[2]), LEADER)
    assert len(second.points) == 0
    again = views(pipelines[0], _rec(y1, y2, points), LEADER)
    assert len(again.points) == len(first.points)
    np.testing.assert_array_equal(again.points, first.points)


def test_two_pairs_sharing_some_keypoints_merge_each_once():
    """The second pair's cloud holds half of the first pair's leader keypoints and as many of its
    own: it leaves out the shared ones and keeps its own."""
    pipelines, views = _rig()
    _record(views, _images(_texture()))
    y1, y2, points, truth = _pair_points()
    views(pipelines[0], _rec(y1[::2], y2[::2], points[::2]), LEADER)
    y2_far = (truth[:, :2] - [CENTRES[2], 0.0]) / truth[:, 2:3]
    second = views(pipelines[1], _rec(y1, y2_far, truth, baseline=CENTRES[2]), LEADER)
    np.testing.assert_array_equal(second.observations[0], y1[1::2])


def test_a_point_left_out_unconfirmed_is_not_owned():
    """The first pair's points behind an occluder in the far follower's image are left out, so the
    far pair's own matches of those leader keypoints are merged (found in the first follower's)."""
    images = _images(_texture())
    images[2][100:300, 100:300] = _images(_texture(seed=7))[2][100:300, 100:300]
    pipelines, views = _rig()
    _record(views, images)
    y1, y2, points, truth = _pair_points()
    first = views(pipelines[0], _rec(y1, y2, points), LEADER)
    assert 0 < len(first.points) < len(points)
    y2_far = (truth[:, :2] - [CENTRES[2], 0.0]) / truth[:, 2:3]
    second = views(pipelines[1], _rec(y1, y2_far, truth, baseline=CENTRES[2]), LEADER)
    merged = {r.tobytes() for r in first.observations[0]} | {r.tobytes() for r in second.observations[0]}
    assert len(second.points) > 0 and len(merged) == len(first.points) + len(second.points)
    assert not {r.tobytes() for r in first.observations[0]} & {r.tobytes() for r in second.observations[0]}


def test_a_point_one_of_two_further_cameras_misses_is_left_out():
    """Four cameras (0, 0.6, 1.2 and 2 m): the 2 m camera's image occluded in a patch. The points
    behind it are found by the 1.2 m camera but missed by the 2 m one: left out, as a point any
    chosen camera should see and does not find is; the rest are triangulated from all four."""
    global CENTRES
    saved = CENTRES
    CENTRES = (0.0, 0.6, 1.2, 2.0)
    try:
        images = _images(_texture())
        images[3][100:300, 100:300] = _images(_texture(seed=7))[3][100:300, 100:300]
        pipelines = [SfMPipeline(K, rotation_window=0) for _ in CENTRES[1:]]
        views = RigViews(K, None, pipelines)
        poses = {c: CameraPose(np.eye(3), np.array([x, 0.0, 0.0])) for c, x in enumerate(CENTRES)}
        views.record(0, dict(enumerate(images)), poses, {c: x for c, x in enumerate(CENTRES) if c})
        y1, y2, points, _ = _pair_points()
        out = views(pipelines[0], _rec(y1, y2, points), LEADER)
        u_far = y1[:, 0] * F + K[0, 2] - F * 2.0 / DEPTH
        v = y1[:, 1] * F + K[1, 2]
        behind = (u_far > 100 + 8) & (u_far < 300 - 8) & (v > 100 + 8) & (v < 300 - 8)  # wholly inside the patch
        left = {r.tobytes() for r in out.observations[0]}
        # (following can land on the occluder's texture by chance and fit: 1 of 56 here; keeping the
        # points any further camera found would keep them all)
        assert behind.sum() > 50 and sum(r.tobytes() in left for r in y1[behind]) <= 2
        assert (out.views == 4).sum() > 0.5 * len(points)
    finally:
        CENTRES = saved


def test_a_point_the_far_camera_should_see_but_does_not_find_is_left_out():
    """A patch of the far follower's image replaced by other texture (an occluder there): the points
    behind it are not found where they should be, and are left out and counted; with
    ``drop_unconfirmed=False`` they stay as the pair gave them."""
    images = _images(_texture())
    images[2][100:300, 100:300] = _images(_texture(seed=7))[2][100:300, 100:300]
    y1, y2, points, _ = _pair_points()
    pipelines, views = _rig()
    _record(views, images)
    out = views(pipelines[0], _rec(y1, y2, points), LEADER)
    assert 0 < views.unconfirmed == len(points) - len(out.points)
    kept = _rig(drop_unconfirmed=False)
    _record(kept[1], images)
    out_kept = kept[1](kept[0][0], _rec(y1, y2, points), LEADER)
    assert len(out_kept.points) == len(points)
    assert kept[1].unconfirmed == 0 and (out_kept.views == 2).sum() >= views.unconfirmed


def test_views_too_far_apart_are_not_used():
    """The 2 m camera sees each point of the plane 8 to 12.7 degrees from the leader's ray to it:
    with views limited to 5 degrees it is not looked in, and the pair's points stay as they are."""
    pipelines, views = _rig(max_angle_deg=5.0)
    _record(views, _images(_texture()))
    y1, y2, points, _ = _pair_points()
    out = views(pipelines[0], _rec(y1, y2, points), LEADER)
    assert (out.views == 2).all() and views.unconfirmed == 0
    np.testing.assert_array_equal(out.points, points)


def test_a_pipeline_not_settled_lends_no_view():
    """The far pair's bias estimate has not settled: its camera is not looked in."""
    pipelines = [SfMPipeline(K, rotation_window=0), SfMPipeline(K)]  # the second: no measurement yet
    assert not pipelines[1].settled
    views = RigViews(K, None, pipelines)
    assert not views.settled
    _record(views, _images(_texture()))
    y1, y2, points, _ = _pair_points()
    out = views(pipelines[0], _rec(y1, y2, points), LEADER)
    assert (out.views == 2).all()


def test_a_lost_frame_of_the_far_camera_lends_no_view():
    """The far follower's frame of this tick never arrived (a sensor model's lost frame): the tick is
    recorded without it, and the pair's points stay as they are."""
    pipelines, views = _rig()
    images = _images(_texture())
    poses = {c: CameraPose(np.eye(3), np.array([x, 0.0, 0.0])) for c, x in enumerate(CENTRES)}
    del poses[2]
    views.record(0, {0: images[0], 1: images[1]}, poses, {1: CENTRES[1]})
    y1, y2, points, _ = _pair_points()
    out = views(pipelines[0], _rec(y1, y2, points), LEADER)
    assert (out.views == 2).all() and views.unconfirmed == 0
    np.testing.assert_array_equal(out.points, points)


def test_a_frame_a_provisional_keyframe_may_be_merged_again_from_is_kept():
    """finish() lets a tick's images go unless a pipeline holds a provisional keyframe of it, to be
    merged again (and so looked for in the other images again) once every pair has settled."""
    pipelines, views = _rig()
    y1, y2, points, _ = _pair_points()
    _record(views, _images(_texture()), frame=3)
    _record(views, _images(_texture()), frame=4)
    pipelines[1]._provisional.append((_rec(y1, y2, points, frame=3),))  # what provisional_frames reads
    assert pipelines[1].provisional_frames == [3]
    views.finish(4)
    assert views(pipelines[0], _rec(y1, y2, points, frame=3), LEADER).views is not None  # frame 3 kept
    rec4 = _rec(y1, y2, points, frame=4)
    assert views(pipelines[0], rec4, LEADER) is rec4  # frame 4 let go


def test_a_frame_not_recorded_or_forgotten_passes_the_cloud_through():
    pipelines, views = _rig()
    y1, y2, points, _ = _pair_points()
    rec = _rec(y1, y2, points, frame=5)
    assert views(pipelines[0], rec, LEADER) is rec
    _record(views, _images(_texture()), frame=5)
    views.finish(5)  # not provisional anywhere: its images are let go
    assert views(pipelines[0], rec, LEADER) is rec


def test_the_block_matched_points_go_through_the_step_when_asked():
    """``dense_step``: a pair's block-matched cloud (its rays in both cameras, its points off in depth)
    is triangulated from the three views as the features are; two pairs' dense points are not the
    same points, so none are taken as owned by another pair."""
    pipelines, views = _rig(dense_step=True)
    _record(views, _images(_texture()))
    y1, y2, points, truth = _pair_points()
    rays = (np.column_stack([y1, np.ones(len(y1))]), np.column_stack([y2, np.ones(len(y2))]))
    cloud = DenseCloud(points.copy(), np.full((len(points), 3), 128, np.uint8), None, (0, 16), rays)
    y2_far = (truth[:, :2] - [CENTRES[2], 0.0]) / truth[:, 2:3]
    owned = views(pipelines[1], _rec(y1, y2_far, truth, baseline=CENTRES[2]), LEADER)  # the other pair's features
    assert len(owned.points) == len(points)  # ... own these leader pixels
    out = views.dense(pipelines[0], _rec(y1, y2, points), cloud, LEADER)
    assert len(out) == len(cloud) and views.dense_points_seen[3] > 0.8 * len(cloud)
    three = np.abs(out.points[:, 2] - truth[:, 2])[np.abs(out.points[:, 2] - points[:, 2]) > 0]
    assert np.median(three) < 0.006
    np.testing.assert_array_equal(out.rays[0], rays[0])


@pytest.mark.parametrize("name", ["max_rms_px", "max_residual_px", "max_shift_px", "fb_px", "max_angle_deg"])
def test_bad_settings_are_refused_by_name(name):
    pipelines = [SfMPipeline(K, rotation_window=0)]
    for bad in (0.0, -1.0, float("nan"), "1"):
        with pytest.raises(ValueError, match=name):
            RigViews(K, None, pipelines, **{name: bad})
