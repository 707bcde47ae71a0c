"""Non-finite and nonsense values are refused where they enter, named by key, all at once.

Every case here was accepted (or failed deep inside NumPy, MuJoCo or the SfM) before the
hardening issue; each asserts the key, the value and the expectation of the message.
"""

import math
import re
import warnings

import gymnasium
import numpy as np
import pytest

import flexrig_env
from flexrig_env.envs.gym_views import FollowerEnv, PairEnv
from flexrig_env.params import CameraParams, QuadrotorParams
from flexrig_env.perception.camera import CameraPose
from flexrig_env.perception.pipeline import SfMPipeline
from flexrig_env.perception.stereo import reconstruct_pair
from flexrig_env.scenario import (BUILTIN_SCENARIOS, DronePose, InitialConditions, PathSpec, Scenario, WorldSpec,
                                  builtin_scenario)
from flexrig_env.validation import ConfigError

NAN, INF = math.nan, math.inf


@pytest.mark.parametrize(
    "table, match",
    [
        ({"path": {"heading": NAN}}, r"^path\.heading = nan: expected a finite angle in radians$"),
        ({"path": {"kind": "waypoints", "waypoints": [[1.0, NAN, 0.0]]}}, r"path\.waypoints = .*nan.*: expected"),
        ({"initial": {"leader": {"yaw": NAN}}}, r"initial\.leader\.yaw = nan: expected a finite angle"),
        ({"camera": {"offset": [NAN, 0.0, 0.0]}}, r"camera\.offset = \[nan, 0\.0, 0\.0\]: expected 3 finite"),
        ({"world": {"origin": [NAN, -3.0]}}, r"world\.origin = \[nan, -3\.0\]: expected 2 finite numbers"),
        ({"world": {"columns": [[NAN, 0.0, 2]]}}, r"world\.columns = .*nan.*: expected \(x, y, height\)"),
        ({"initial": {"position_noise": INF}}, r"initial\.position_noise = inf: expected a standard deviation"),
        ({"flight_volume": {"upper": [14.0, 6.0, INF]}}, r"flight_volume\.upper = .*inf.*: expected 3 finite numbers"),
        ({"quadrotor": {"body_half_extents": [NAN, 0.06, 0.03]}}, r"quadrotor\.body_half_extents = .*: expected 3 "
                                                                  r"numbers in \(0, 10\]"),
        ({"quadrotor": {"body_half_extents": [-0.06, 0.06, 0.03]}}, r"quadrotor\.body_half_extents = .*: expected 3 "
                                                                    r"numbers in \(0, 10\]"),
        ({"world": {"seed": -1}}, r"world\.seed = -1: expected an integer >= 0"),
        ({"quadrotor": {"max_rotor_speed": 1e308}}, r"quadrotor\.max_rotor_speed = 1e\+308: expected a number in "
                                                    r"\(0, 100000\] \(rad/s\)"),  # was a bare OverflowError
        ({"path": {"kind": "circle", "speed": 1e200}}, r"path\.speed = 1e\+200: expected a speed in \[0, 30\] m/s"),
        ({"baseline": 0.0}, r"baseline = 0\.0: expected a finite number > 0"),
        ({"baseline": 0.3}, r"baseline = 0\.3: expected more than 0\.5 m: two drones' rotor discs"),
        ({"baseline": 20.0}, r"baseline = 20\.0: the follower's formation slot leaves the flight volume"),
        ({"path": {"period": 1e-9}}, r"path: its peak reference speed is 6\.28e\+09 m/s"),
        ({"path": {"kind": "circle", "radius": 0.01, "speed": 1.0}}, r"peak reference acceleration is 100 m/s\^2"),
        ({"path": {"speed": 1.0}}, r"^path = 'sinusoid': the leader's reference path leaves the flight volume "
                                   r".* at t = 14\.\d\d s, at \(14\.05, -0\.956, 2\.0\)$"),
        ({"initial": {"leader": {"position": [30.0, 0.0, 2.0]}}}, r"initial\.leader\.position = \(30\.0, 0\.0, 2\.0\): "
                                                                  r"expected a start inside the flight volume"),
        ({"initial": {"follower": {"position": [10.0, -3.0, 0.0]}}}, r"initial\.follower\.position = .*: expected a "
                                                                     r"start clear of the cubes.*cube column 0"),
        ({"initial": {"follower": {"position": [0.1, 0.0, 2.0]}}}, r"initial\.follower\.position = .*: expected a "
                                                                   r"start more than 0\.5 m from the leader's"),
        ({"duration": "40"}, r"duration = '40': expected a finite duration"),
        ({"world": {"rows": "2"}}, r"world\.rows = '2': expected an integer"),
        ({"world": {"columns": [[5.0, 0.0, 1.7]]}}, r"world\.columns = .*1\.7.*integer height"),
        ({"path": {"kind": "waypoints", "waypoints": [[1.0, 2.0]]}}, r"path\.waypoints = \[\[1\.0, 2\.0\]\]: expected "
                                                                     r"\(x, y, z\) offsets"),
        ({"baseline_schedule": [[1.0, NAN]]}, r"baseline_schedule = .*nan.*: expected \(time >= 0 s, baseline > 0 m\)"),
    ],
)
def test_scenario_tables_refuse_bad_values_by_key(table, match):
    with pytest.raises(ValueError, match=match):
        Scenario.from_dict(table)


@pytest.mark.parametrize(
    "build, match",
    [
        (lambda: PathSpec(heading=INF), r"^path\.heading = inf: expected a finite angle in radians$"),
        (lambda: Scenario(duration="40"), r"^duration = '40': expected a finite duration"),
        (lambda: WorldSpec(rows="2"), r"^world\.rows = '2': expected an integer"),
        (lambda: WorldSpec(columns=((5, 0, 1.7),)), r"world\.columns = .*1\.7.*an integer height"),
        (lambda: WorldSpec(seed=-1), r"^world\.seed = -1: expected an integer >= 0"),
        (lambda: PathSpec(kind="waypoints", waypoints=((1.0, 2.0),)), r"^path\.waypoints = \(\(1\.0, 2\.0\),\): "),
        (lambda: QuadrotorParams(body_half_extents=(NAN, 0.06, 0.03)), r"^quadrotor\.body_half_extents = "),
        (lambda: CameraParams(offset=(0.1, NAN, 0.0)), r"^camera\.offset = \(0\.1, nan, 0\.0\): expected 3 finite"),
        (lambda: DronePose((0.0, 0.0, NAN)), r"^position = \(0\.0, 0\.0, nan\): expected 3 finite numbers"),
        (lambda: Scenario(baseline=True), r"^baseline = True: expected a finite number > 0"),
    ],
)
def test_python_objects_get_the_same_checks(build, match):
    with pytest.raises(ValueError, match=match):
        build()


def test_python_and_toml_give_the_same_message():
    with pytest.raises(ValueError) as from_python:
        Scenario(path=PathSpec(heading=NAN))
    with pytest.raises(ValueError) as from_table:
        Scenario.from_dict({"path": {"heading": NAN}})
    assert str(from_python.value) == str(from_table.value)


def test_numpy_numbers_are_numbers_and_bools_are_not():
    sc = Scenario(duration=np.float32(30.0), baseline=np.int64(2), world=WorldSpec(rows=np.int64(1), seed=np.uint8(3)))
    assert sc.duration == 30.0 and type(sc.duration) is float and type(sc.world.rows) is int
    assert Scenario.from_dict(sc.to_dict()) == sc
    with pytest.raises(ValueError, match=r"world\.rows = True: expected an integer"):
        WorldSpec(rows=True)


def test_a_partly_given_pose_keeps_the_rest_of_its_default():
    sc = Scenario.from_dict({"initial": {"leader": {"yaw": 0.3}, "follower": {"position": [-3.0, 0.0, 0.0]}}})
    assert sc.initial.leader == DronePose((0.0, 0.0, 2.0), 0.3)
    assert sc.initial.follower == DronePose((-3.0, 0.0, 0.0), math.pi / 2)


def test_every_problem_of_a_file_is_reported_at_once(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("duration = 'long'\nfolower = 1\n[path]\nheading = nan\n[world]\nseed = -1\n"
                    "[initial.leader]\nyaw = inf\n")
    with pytest.raises(ConfigError) as err:
        Scenario.from_toml(path)
    keys = sorted(p.key for p in err.value.problems)
    assert keys == ["duration", "folower", "initial.leader.yaw", "path.heading", "world.seed"]
    message = str(err.value)
    assert message.startswith(f"scenario file {str(path)!r}: 5 problems: ")
    for part in ("duration = 'long'", "unknown key 'folower'", "path.heading = nan", "world.seed = -1",
                 "initial.leader.yaw = inf"):
        assert part in message
    assert "\n" not in message  # one line for the CLI


def test_relations_are_not_checked_against_the_defaults_of_a_bad_table():
    # The volume is bad; the (valid) start must not also be reported as "outside" the default volume.
    with pytest.raises(ConfigError) as err:
        Scenario.from_dict({"flight_volume": {"upper": [14.0, 6.0, NAN]}, "initial": {"leader": {"position":
                                                                                                 [0.0, 0.0, 7.5]}}})
    assert [p.key for p in err.value.problems] == ["flight_volume.upper"]


def test_a_path_through_a_cube_warns_once_naming_it():
    world = WorldSpec(columns=((3.0, 0.0, 3),))
    with pytest.warns(UserWarning, match=r"the leader's reference passes through cube column 0 at \(3, 0\), 3 m "
                                          r"high at t = \d+\.\d\d s") as record:
        sc = Scenario(name="through_a_cube", world=world, path=PathSpec(amplitude=0.0))
    assert len([w for w in record if "through_a_cube" in str(w.message)]) == 1
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sc.replace(duration=30.0)  # the same hazard again: said once
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        Scenario()  # the paper's path passes no cube


def test_builtin_scenarios_are_valid_and_quiet():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for name in BUILTIN_SCENARIOS:
            builtin_scenario(name)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(control_rate=np.int64(100), safe_distance=np.float32(0.4), max_cycles=np.int64(5)), None),
        (dict(max_cycles=True), r"^max_cycles = True: expected None or an integer >= 1"),
        (dict(reward_weights=[1, 2]), r"^reward_weights = \[1, 2\]: expected a RewardWeights or a dict"),
        (dict(reward_weights={"formation": NAN}), r"reward_weights\.formation = nan: expected a finite number"),
        (dict(overlap_grid=(12,)), r"^overlap_grid = \(12,\): expected \(columns, rows\)"),
        (dict(overlap_grid=None), r"^overlap_grid = None: expected \(columns, rows\)"),
        (dict(overlap_grid=("a", "b")), r"^overlap_grid = \('a', 'b'\): expected \(columns, rows\)"),
        (dict(overlap_grid=(12.5, 9)), r"^overlap_grid = \(12\.5, 9\): expected \(columns, rows\)"),
        (dict(safe_distance=NAN), r"^safe_distance = nan: expected a finite distance"),
        (dict(control_rate=INF), r"^control_rate = inf: expected a rate"),
        (dict(scenario=Scenario(duration=1e-9)), r"^duration = 1e-09: expected a scenario duration of at least one "
                                                 r"control period \(0\.01 s at control_rate = 100 Hz\)"),
        (dict(obs_type="depth", step_kernel="fortran"), r"^2 problems: obs_type = 'depth'.*; step_kernel = 'fortran'"),
    ],
)
def test_env_arguments(kwargs, match):
    if match is None:
        env = flexrig_env.parallel_env(**kwargs)
        assert env.control_rate == 100.0 and env.max_cycles == 5 and env.safe_distance == pytest.approx(0.4)
        env.close()
        return
    with pytest.raises(ValueError, match=match):
        flexrig_env.parallel_env(**kwargs)


@pytest.mark.parametrize("view", [FollowerEnv, PairEnv])
def test_views_built_directly_need_reset_like_gymnasium_make(view):
    env = view()
    with pytest.raises(gymnasium.error.ResetNeeded, match="before reset"):
        env.step(np.zeros(env.action_space.shape, np.float32))
    made = gymnasium.make("FlexRig/Follower-v0")
    with pytest.raises(gymnasium.error.ResetNeeded):
        made.step(np.zeros(4, np.float32))
    env.close()
    made.close()


def test_action_with_both_infinities_or_a_huge_longdouble_raises_without_a_numpy_warning(env_each_kernel):
    env = env_each_kernel
    env.reset(seed=0)
    ok = np.zeros(4)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a RuntimeWarning would win over the ValueError
        with pytest.raises(ValueError, match=r"'leader' contains NaN or Inf"):
            env.step({"leader": np.array([np.inf, -np.inf, 0.0, 0.0]), "follower": ok})
        with pytest.raises(ValueError, match=r"'follower' holds values beyond float64's range"):
            env.step({"leader": ok, "follower": np.array([np.longdouble("1e4000"), 0, 0, 0], dtype=np.longdouble)})
        env.step({"leader": np.array([0.5, 0, 0, 0], dtype=np.longdouble), "follower": ok})  # in range: flies


def test_sb3_checkpoint_missing_is_said_before_anything_else(tmp_path):
    from flexrig_env.policies import SB3Policy

    with pytest.raises(ValueError, match=r"SB3 checkpoint '.*nope\.zip' does not exist"):
        SB3Policy.load(tmp_path / "nope.zip")
    with pytest.raises(ValueError, match="is a directory"):
        SB3Policy.load(tmp_path)


@pytest.fixture(scope="module")
def pair():
    env = flexrig_env.parallel_env(scenario="paper_in_formation", perception=None)
    env.reset(seed=0)
    images = env.camera_images()
    out = (images["leader"], images["follower"], env.camera_pose("leader"), env.camera_pose("follower"),
           env.intrinsics, env.distortion)
    env.close()
    return out


@pytest.mark.parametrize(
    "change, match",
    [
        (lambda pl, pf, b: (CameraPose(pl.rotation, np.array([NAN, 0.0, 0.0])), pf, b),
         "left camera's pose not finite"),
        (lambda pl, pf, b: (pl, CameraPose(pf.rotation * NAN, pf.position), b), "right camera's pose not finite"),
        (lambda pl, pf, b: (CameraPose(2.0 * pl.rotation, pl.position), pf, b), "rotation is not a rotation matrix"),
        (lambda pl, pf, b: (pl, pf, 1e6), r"baseline 1000000\.0 m is not a length in \(0, max_depth = 12\] m"),
        (lambda pl, pf, b: (pl, pf, NAN), r"baseline nan m is not a length"),
    ],
)
def test_sfm_refuses_bad_odometry_with_a_reason(pair, change, match):
    left, right, pl, pf, K, dist = pair
    sfm = SfMPipeline(K, dist)
    bad_left, bad_right, baseline = change(pl, pf, 1.0)
    res = sfm.process(left, right, bad_left, baseline, right_pose=bad_right)
    assert not res.keyframe and res.reason.startswith("frame skipped: odometry: ")
    assert re.search(match, res.reason), res.reason
    assert sfm.keyframes == 0 and len(sfm.map) == 0
    good = sfm.process(left, right, pl, 1.0, right_pose=pf)  # the pipeline is unharmed
    assert good.keyframe and good.map_points > 100


def test_pair_reconstruction_refuses_a_non_finite_pose(pair):
    left, right, pl, _, K, dist = pair
    res = reconstruct_pair(left, right, K, dist, 1.0, CameraPose(pl.rotation, np.full(3, NAN)))
    assert not res.ok and res.reason == "left camera pose not finite"


def test_initial_conditions_noise_refused_when_infinite():
    with pytest.raises(ValueError, match=r"initial\.position_noise = inf"):
        InitialConditions(position_noise=INF)
