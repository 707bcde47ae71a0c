"""Scenarios are plain data: TOML round trip, clear errors, world layout and ground truth."""

import math

import numpy as np
import pytest

import flexrig_env
from flexrig_env.assets.world import world_geometry
from flexrig_env.perception.dense import DenseConfig
from flexrig_env.scenario import BUILTIN_SCENARIOS, Scenario, WorldSpec, builtin_scenario, resolve_scenario, tomllib


def test_toml_round_trip(tmp_path):
    sc = Scenario().replace(baseline=2.5, baseline_schedule=((10.0, 1.0), (20.0, 4.0)),
                            world=WorldSpec(columns=((5.0, 1.0, 2), (6.0, -1.0, 3))))
    path = tmp_path / "s.toml"
    path.write_text(sc.to_toml())
    assert Scenario.from_toml(path) == sc
    assert resolve_scenario(str(path)) == sc


@pytest.mark.parametrize(
    "text, match",
    [
        ("duration = 10.0\n[path]\nsped = 1.0\n", r"unknown key 'path.sped'; expected one of \['amplitude'"),
        ("[path]\nspeed = 'fast'\n", r"path.speed = 'fast': expected a speed in \[0, 30\] m/s"),
        ("[path]\naxis = 'diagonal'\n", r"path.axis = 'diagonal': expected one of \['lateral', 'vertical'\]"),
        ("[camera]\nwidth = 640.5\n", r"camera.width = 640.5: expected an integer"),
        ("[initial.leader]\nposition = [0.0, 1.0]\n",
         r"initial.leader.position = \[0.0, 1.0\]: expected 3 finite numbers"),
        ("[quadrotor]\nizz = 0.089\n", r"quadrotor: .*triangle inequality"),
        ("duration = -3.0\n", r"duration = -3.0: expected a finite duration in \(0, 86400\] seconds"),
        ("baseline_schedule = [[5.0, 1.0], [2.0, 2.0]]\n", r"strictly increasing times"),
        ("duration = \n", r"not valid TOML"),
        ("[sfm]\nmap_fusion = 'median'\n",
         r"sfm.map_fusion = 'median': expected 'mean' or 'inverse_variance' or 'information'"),
        ("[sfm]\nbias_trim = 0.5\n", r"sfm.bias_trim = 0.5: expected 0 \(off\) or a factor > 1"),
        ("[sfm]\nlone_edge = 0.2\n", r"sfm.lone_edge = 0.2: expected a fraction in \[0.5, 1\]"),
        ("[sfm]\nslanted = 1\n", r"sfm.slanted = 1: expected"),
        ("[sfm]\nmax_depth = 2.0\n", r"sfm.max_depth = 2.0: expected a depth in \(3, 100\] m"),
        ("[sfm]\nrelative_pose = 'truth'\n", r"sfm.relative_pose = 'truth': expected 'estimated' or"),
    ],
)
def test_bad_file_names_key_value_and_expectation(tmp_path, text, match):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ValueError, match=match) as err:
        Scenario.from_toml(path)
    assert "bad.toml" in str(err.value)


def test_the_sfm_table_reaches_the_pipeline(tmp_path):
    from flexrig_env.perception.options import SfMOptions

    assert Scenario().sfm == SfMOptions()  # the pipeline's own defaults: every README figure's
    path = tmp_path / "sfm.toml"
    path.write_text("duration = 2.0\n[sfm]\nmap_fusion = 'inverse_variance'\nrelative_pose = 'odometry_position'\n"
                    "bias_trim = 2.5\nlone_edge = 0.95\nslanted = true\nmax_depth = 8.0\n")
    sc = Scenario.from_toml(path)
    assert Scenario.from_toml(path) == Scenario.from_dict(tomllib.loads(sc.to_toml()))  # round trip
    env = flexrig_env.parallel_env(scenario=sc, perception="sfm")
    env.reset(seed=0)
    pipe = env.sfm  # the pipeline
    assert (pipe.map.fusion, pipe.relative_pose, pipe.bias_trim) == ("inverse_variance", "odometry_position", 2.5)
    assert (pipe.dense.lone_edge, pipe.dense.slanted, pipe.max_depth) == (0.95, True, 8.0)
    env.close()
    default = flexrig_env.parallel_env(scenario=Scenario().replace(duration=2.0), perception="sfm")
    default.reset(seed=0)
    pipe = default.sfm
    assert (pipe.map.fusion, pipe.relative_pose, pipe.bias_trim) == ("mean", "estimated", None)
    assert pipe.dense == DenseConfig() and pipe.max_depth == 12.0  # every README figure's
    default.close()


def test_missing_file():
    with pytest.raises(ValueError, match="does not exist"):
        Scenario.from_toml("/nonexistent/x.toml")


def test_builtins():
    assert "paper_sinusoid" in BUILTIN_SCENARIOS
    sc = builtin_scenario("paper_sinusoid")
    assert sc.baseline == 1.0
    assert sc.initial.follower.yaw == pytest.approx(math.pi / 2)
    assert sc.initial.leader.position[2] - sc.initial.follower.position[2] == pytest.approx(2.0)
    with pytest.raises(ValueError, match="unknown scenario"):
        builtin_scenario("nope")


def test_path_and_formation_offset():
    sc = Scenario()
    pos, vel, acc, yaw = sc.reference(0.0)
    np.testing.assert_allclose(pos, sc.initial.leader.position)
    # Velocity and acceleration are the derivatives of position.
    h = 1e-5
    for t in (1.0, 7.3):
        p1, p0 = sc.reference(t + h)[0], sc.reference(t - h)[0]
        np.testing.assert_allclose((p1 - p0) / (2 * h), sc.reference(t)[1], atol=1e-6)
        v1, v0 = sc.reference(t + h)[1], sc.reference(t - h)[1]
        np.testing.assert_allclose((v1 - v0) / (2 * h), sc.reference(t)[2], atol=1e-6)
    np.testing.assert_allclose(sc.formation_offset(0.0), [0.0, -1.0, 0.0], atol=1e-12)  # to the leader's right


def test_baseline_schedule_reaches_the_env():
    sc = builtin_scenario("hover").replace(baseline_schedule=((0.05, 2.0),))
    env = flexrig_env.parallel_env(scenario=sc)
    _, infos = env.reset(seed=0)
    assert infos["follower"]["baseline_reference"] == 1.0
    hover = env.actuation.action_from_inputs([sc.quadrotor.hover_thrust, 0, 0, 0])
    for _ in range(10):
        _, _, _, _, infos = env.step({a: hover for a in env.agents})
    assert infos["follower"]["baseline_reference"] == 2.0
    ref = infos["follower"]["reference"]["position"]
    lead = infos["leader"]["position"]
    np.testing.assert_allclose(ref - lead, [0, -2.0, 0], atol=1e-9)


def test_world_layout_from_seed_and_geometry():
    spec = WorldSpec(seed=3)
    assert spec.column_layout() == WorldSpec(seed=3).column_layout()
    assert spec.column_layout() != WorldSpec(seed=4).column_layout()
    env = flexrig_env.parallel_env(scenario=Scenario().replace(world=spec))
    geo = world_geometry(env.model)
    assert len(geo.boxes) == sum(h for _, _, h in spec.column_layout())
    # Stacked cubes: a column of height h has cubes centred at 0.5, 1.5, ...
    x, y, h = spec.column_layout()[0]
    zs = sorted(b.center[2] for b in geo.boxes if np.allclose(b.center[:2], (x, y)))
    np.testing.assert_allclose(zs, np.arange(h) + 0.5)
    b = geo.boxes[0]
    probes = np.array([b.center + [0, 0, 0.5 + 0.3], b.center + [0.5 + 0.2, 0, 0], b.center + [0.1, 0, 0]])
    d = geo.distance_to_surface(probes)
    np.testing.assert_allclose(d[:2], [0.3, 0.2], atol=1e-12)
    assert d[2] == pytest.approx(0.4)  # inside: distance to the nearest face


@pytest.mark.slow
def test_exported_scene_reloads_as_the_simulated_model(tmp_path):
    import mujoco

    from flexrig_env.assets.export import export_scene

    sc = Scenario()
    path = export_scene(sc, tmp_path)
    reloaded = mujoco.MjModel.from_xml_path(str(path))
    flown = flexrig_env.parallel_env(scenario=sc).model
    assert reloaded.ngeom == flown.ngeom and reloaded.nu == flown.nu and reloaded.ntex == flown.ntex
    np.testing.assert_array_equal(reloaded.tex_data, flown.tex_data)  # the textures: bit for bit
    # MuJoCo's XML writer prints 6 significant digits: numbers agree to that precision.
    for name in ("geom_pos", "geom_size", "body_mass", "body_inertia", "actuator_gear", "cam_quat", "cam_pos"):
        np.testing.assert_allclose(getattr(reloaded, name), getattr(flown, name), rtol=1e-5, atol=1e-9)
    assert reloaded.opt.timestep == flown.opt.timestep


@pytest.mark.parametrize("path", [
    dict(kind="circle", radius=1.5, speed=0.4),
    dict(kind="waypoints", waypoints=((2.0, 0.0, 0.0), (2.0, 1.0, 0.5)), speed=0.5),
    dict(kind="lawnmower", lanes=3, lane_length=2.0, lane_spacing=1.0, speed=0.5),
])
def test_path_kinds_start_at_the_leader_and_are_consistent(path):
    from flexrig_env.scenario import PathSpec

    sc = Scenario().replace(path=PathSpec(**path))
    pos0 = sc.reference(0.0)[0]
    np.testing.assert_allclose(pos0, sc.initial.leader.position, atol=1e-12)
    h = 1e-5
    for t in (0.7, 3.3):  # away from corners: velocity is the derivative of position
        v_fd = (sc.reference(t + h)[0] - sc.reference(t - h)[0]) / (2 * h)
        np.testing.assert_allclose(v_fd, sc.reference(t)[1], atol=1e-5)
        assert np.linalg.norm(sc.reference(t)[1]) == pytest.approx(path["speed"], rel=1e-6)
    # The TOML round trip keeps the path.
    assert Scenario.from_dict(tomllib.loads(sc.to_toml())) == sc


def test_waypoint_paths_end_and_hold():
    from flexrig_env.scenario import PathSpec

    sc = Scenario().replace(path=PathSpec(kind="lawnmower", lanes=2, lane_length=1.0, lane_spacing=0.5, speed=0.5))
    end = np.asarray(sc.initial.leader.position) + [0.0, -0.5, 0.0]  # out 1 m, right 0.5 m, back 1 m
    np.testing.assert_allclose(sc.reference(100.0)[0], end, atol=1e-12)
    np.testing.assert_allclose(sc.reference(100.0)[1], 0.0)
    with pytest.raises(ValueError, match=r"path\.waypoints"):
        PathSpec(kind="waypoints")


def test_reference_controller_flies_a_circle():
    from flexrig_env.controllers import ReferenceController
    from flexrig_env.scenario import PathSpec
    from helpers import fly

    sc = builtin_scenario("paper_in_formation").replace(path=PathSpec(kind="circle", radius=1.5, speed=0.3))
    env = flexrig_env.parallel_env(scenario=sc, perception=None, max_cycles=600)
    log = fly(env, {a: ReferenceController(env, a) for a in env.possible_agents}, 600)
    err = [np.linalg.norm(e["leader"]["position"] - e["leader"]["reference"]["position"]) for e in log[200:]]
    assert log[-1]["leader"]["termination_reason"] is None and max(err) < 0.05


def test_the_documented_default_scenario_is_the_default():
    import re
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "docs" / "scenarios.md").read_text()
    block = re.search(r"```toml\n(.*?)```", text, re.S).group(1)
    assert block == Scenario().to_toml()
    assert Scenario.from_dict(tomllib.loads(block)) == Scenario()


def test_a_held_translation_under_a_drifting_vio_warns():
    from flexrig_env.perception.options import SfMOptions
    from flexrig_env.sensors import Sensors

    with pytest.warns(UserWarning, match="holds each keyframe pair's translation at the VIO's relative position"):
        Scenario(name="held_under_vio", sfm=SfMOptions(relative_pose="odometry_position"), sensors=Sensors.typical())
