"""The perception's processing time per stage (flexrig_env.perception.timing) and its budgets."""

import numpy as np
import pytest
from helpers import hover_action

import flexrig_env
from flexrig_env.perception.timing import StageTimes


def test_stage_times_hold_each_frames_seconds_against_the_budgets():
    times = StageTimes()
    for frame in range(10):
        times.add("render", 0.02)
        times.add("tracking", 0.01)
        if frame % 5 == 0:
            times.add("matching", 0.3)
            times.add("map_merge", 0.05)
            times.end_frame(keyframe=frame)
        else:
            times.end_frame()
    s = times.summary(camera_period=0.05)
    assert s["keyframe_interval_ms"] == pytest.approx(250.0)  # keyframes 5 frames of 50 ms apart
    stages = s["stages"]
    assert stages["render"]["samples"] == 10 and stages["render"]["median_ms"] == pytest.approx(20.0)
    assert stages["frame_total"]["median_ms"] == pytest.approx(30.0) and stages["frame_total"]["within_budget"]
    assert stages["keyframe_total"]["samples"] == 2 and stages["keyframe_total"]["median_ms"] == pytest.approx(350.0)
    assert stages["keyframe_total"]["budget_ms"] == pytest.approx(250.0)
    assert not stages["keyframe_total"]["within_budget"]
    with times.stage("tracking"):
        sum(range(1000))
    times.end_frame()
    assert times.samples["tracking"][-1] > 0


def test_an_sfm_flight_times_every_stage_of_its_pipeline():
    env = flexrig_env.parallel_env(scenario="paper_in_formation", perception="sfm", max_cycles=60)
    env.reset(seed=0)
    hover = hover_action(env)
    while env.agents:
        env.step({"leader": hover, "follower": hover})
    stages = env.sfm.times.summary(0.05)["stages"]
    ticks = 60 // env.camera_period + 1
    assert stages["render"]["samples"] == ticks  # every camera tick renders, the first at the reset
    for name in ("tracking", "matching", "two_view", "adjustment", "block_matching", "map_merge"):
        assert stages[name]["samples"] >= 1 and stages[name]["median_ms"] > 0, name
    assert stages["matching"]["samples"] >= env.sfm.keyframes  # every keyframe attempt matches
    assert np.isfinite(stages["keyframe_total"]["p99_ms"])
