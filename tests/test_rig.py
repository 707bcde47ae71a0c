"""Rigs of more than two drones (issue 20): the scenario's slots, the N-agent env behind the official
checkers, its determinism and layouts, the formation NMPC flying every follower, and the named errors."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import api_test, parallel_api_test

import flexrig_env
from flexrig_env.controllers import MPCPolicy, ReferenceController
from flexrig_env.envs.gym_views import FollowerEnv, PairEnv
from flexrig_env.envs.layout import INFO_FIELDS, OBS_FIELDS, STATE_SIZE, info_fields, obs_fields
from flexrig_env.missions import FOUR_DRONE_LINE, THREE_DRONE_LINE
from flexrig_env.scenario import Scenario, builtin_scenario
from flexrig_env.validation import ConfigError


def rig(offsets, in_formation: bool = False, **changes) -> Scenario:
    """A rig flying the paper's path with ``offsets`` (path frame), its followers on the floor
    behind (the paper's take-off), or in their slots from the start."""
    table = {"followers": len(offsets), "formation": {"offsets": [list(o) for o in offsets]}, **changes}
    if in_formation:
        table["initial"] = {"follower": {"position": [offsets[0][0], offsets[0][1], 2.0], "yaw": 0.0}}
    return Scenario.from_dict(table)


def short_pair(duration: float) -> Scenario:
    """Two drones from formation at the line rig's first baseline, 0.6 m: its first pair alone."""
    from flexrig_env.scenario import DronePose

    pair = builtin_scenario("paper_in_formation")
    return pair.replace(duration=duration, baseline=0.6,
                        initial=pair.initial.__class__(follower=DronePose((0.0, -0.6, 2.0), 0.0)))


def fly_reference(sc: Scenario, perception: str | None):
    """A whole flight of ``sc`` by the reference controllers from seed 0: the env and the last infos."""
    env = flexrig_env.parallel_env(scenario=sc, perception=perception)
    policies = {a: ReferenceController(env, a) for a in env.possible_agents}
    obs, infos = env.reset(seed=0)
    while env.agents:
        obs, _, _, _, infos = env.step({a: policies[a].act(obs[a], infos[a]) for a in env.agents})
    return env, infos


def test_two_drone_layouts_are_unchanged():
    """The layouts of two drones are what they were (the compiled kernel and every fixture read them)."""
    assert info_fields(("leader", "follower")) == INFO_FIELDS
    assert obs_fields(2) == OBS_FIELDS
    assert Scenario().agents == ("leader", "follower")


@pytest.mark.parametrize("offsets", [THREE_DRONE_LINE, FOUR_DRONE_LINE], ids=["3 drones", "4 drones"])
def test_rig_env_passes_the_official_checkers(offsets):
    sc = rig(offsets, duration=2.0)
    env = flexrig_env.parallel_env(scenario=sc)
    assert env.possible_agents == ["leader", *(f"follower_{k}" for k in range(1, len(offsets) + 1))]
    parallel_api_test(env, num_cycles=60)
    api_test(flexrig_env.env(scenario=sc), num_cycles=30)
    check_env(PairEnv(scenario=sc, perception=None), skip_render_check=True)


@pytest.mark.parametrize("offsets", [THREE_DRONE_LINE, FOUR_DRONE_LINE], ids=["3 drones", "4 drones"])
def test_rig_env_is_deterministic(offsets):
    """Same seed, same actions: every observation, reward and state bit for bit; another seed differs."""
    def roll(seed):
        env = flexrig_env.parallel_env(scenario=rig(offsets, in_formation=True), perception="geometric")
        obs, _ = env.reset(seed=seed)
        hover = env.actuation.action_from_inputs(np.array([env.scenario.quadrotor.hover_thrust, 0.0, 0.0, 0.0]))
        rng = np.random.default_rng(7)
        out = [np.concatenate([obs[a] for a in env.possible_agents])]
        for _ in range(120):
            actions = {a: (hover + rng.uniform(-0.01, 0.01, 4)).astype(np.float32) for a in env.agents}
            obs, rewards, *_ = env.step(actions)
            out.append(np.concatenate([obs[a] for a in env.possible_agents] + [[rewards[a] for a in rewards]]))
        assert env.agents, "the rig crashed: the test compares flights, not their ends"
        return np.concatenate(out + [env.state()])

    first, again, other = roll(3), roll(3), roll(4)
    assert first.tobytes() == again.tobytes()
    assert not np.array_equal(first, other)


def test_rig_observation_means_what_the_layout_says():
    """Each field of every drone's observation against the simulator's state: the leader's relative
    pose, the nearest neighbour's, the reference ahead (the leader's path plus each follower's slot)."""
    env = flexrig_env.parallel_env(scenario=rig(FOUR_DRONE_LINE), perception=None)
    obs, infos = env.reset(seed=1)
    for _ in range(30):
        obs, _, _, _, infos = env.step({a: np.zeros(4, np.float32) for a in env.agents})
    layout = env.obs_layout
    positions = np.array([env.sim.state(a).position for a in env.possible_agents])
    t = env.sim.time
    path = [env.description.path(t + h)[0] for h in (0.0, 0.5, 1.0)]
    for k, agent in enumerate(env.possible_agents):
        o = obs[agent]
        np.testing.assert_allclose(o[layout["position"]], positions[k], atol=1e-6)
        np.testing.assert_allclose(o[layout["leader_relative_position"]], positions[0] - positions[k], atol=1e-6)
        others = [j for j in range(len(positions)) if j != k]
        nearest = min(others, key=lambda j: np.linalg.norm(positions[j] - positions[k]))
        np.testing.assert_allclose(o[layout["neighbour_relative_position"]], positions[nearest] - positions[k],
                                   atol=1e-6)
        slot = np.zeros(3) if k == 0 else env.formation.offset(t, k - 1)
        base = path[0] if k == 0 else positions[0]
        for i, (s, p) in enumerate(zip(layout["reference_relative_position"].start + 3 * np.arange(3), path)):
            ref = (p if k == 0 else base + (p - path[0]) + env.formation.offset(t + 0.5 * i, k - 1))
            np.testing.assert_allclose(o[s:s + 3], ref - positions[k], atol=1e-5)
        np.testing.assert_allclose(infos[agent]["reference"]["position"], (path[0] if k == 0 else base + slot),
                                   atol=1e-9)
        if k:
            assert infos[agent]["partner"]["agent"] == "leader"
            assert infos[agent]["baseline"] == pytest.approx(np.linalg.norm(positions[k] - positions[0]))
    assert env.observation_space("follower_3").contains(obs["follower_3"])


def test_the_mpc_holds_a_three_drone_line():
    """The formation NMPC flies both followers of the line rig: within 5 cm of their slots after the
    first second, on the paper's path; the rig's baselines are the slots' (0.6 and 2 m)."""
    env = flexrig_env.parallel_env(scenario=rig(THREE_DRONE_LINE, in_formation=True, duration=10.0), perception=None)
    policies = {a: MPCPolicy(env, a) for a in env.possible_agents}
    obs, infos = env.reset(seed=5)
    errors = {a: [] for a in env.possible_agents[1:]}
    while env.agents:
        obs, _, _, _, infos = env.step({a: policies[a].act(obs[a], infos[a]) for a in env.agents})
        if infos["leader"]["time"] > 1.0:
            for a in errors:
                errors[a].append(np.linalg.norm(infos[a]["position"] - infos[a]["reference"]["position"]))
    assert all(info["termination_reason"] is None for info in infos.values())
    assert infos["follower_1"]["time"] == pytest.approx(10.0)
    for a, e in errors.items():
        assert max(e) < 0.05, (a, max(e))
    assert infos["follower_1"]["baseline"] == pytest.approx(0.6, abs=0.05)
    assert infos["follower_2"]["baseline"] == pytest.approx(2.0, abs=0.05)
    assert policies["follower_1"].config.neighbours == 1 and policies["leader"].config.neighbours == 0


def test_followers_whose_joins_cross_keep_clear_of_each_other():
    """Two followers that take off where the other's slot is fly straight through each other's
    path; with the NMPC's avoidance (the neighbours' published plans) they stay apart, without it
    (the plans withheld) they come closer than the rotor discs allow."""
    sc = rig(((0.0, -0.8, 0.0), (0.0, -2.0, 0.0)), duration=8.0).replace(
        initial=Scenario().initial.__class__(
            leader=Scenario().initial.leader,
            followers=(flexrig_env.scenario.DronePose((0.0, -2.0, 1.2), 0.0),
                       flexrig_env.scenario.DronePose((0.0, -0.8, 2.8), 0.0)),
            position_noise=0.0, yaw_noise=0.0))

    def closest(avoid: bool) -> float:
        env = flexrig_env.parallel_env(scenario=sc, perception=None)
        policies = {a: MPCPolicy(env, a) for a in env.possible_agents}
        if not avoid:  # every follower's plan kept off the board: nothing to keep clear of
            for a in ("follower_1", "follower_2"):
                policies[a]._publish = lambda plan, t: None
        obs, infos = env.reset(seed=0)
        gaps = []
        while env.agents:
            obs, _, _, _, infos = env.step({a: policies[a].act(obs[a], infos[a]) for a in env.agents})
            gaps.append(np.linalg.norm(infos["follower_1"]["position"] - infos["follower_2"]["position"]))
        return min(gaps)

    with_avoidance, without = closest(True), closest(False)
    assert with_avoidance > 0.5, with_avoidance  # the rotor discs touch at 0.5 m
    assert without < 0.5, without


def test_paper_three_drones_is_built_in():
    sc = builtin_scenario("paper_three_drones")
    assert sc.agents == ("leader", "follower_1", "follower_2")
    np.testing.assert_allclose(sc.slot_offsets, [[0.0, -0.6, 0.0], [0.0, -2.0, 0.0]])
    starts = [p.position for p in flexrig_env.rig.follower_starts(sc)]
    assert starts == [(-4.0, 0.0, 0.0), (-4.0, -1.4, 0.0)]


def test_a_scenario_file_of_three_drones_round_trips(tmp_path):
    path = tmp_path / "three.toml"
    path.write_text("followers = 2\n[formation]\noffsets = [[0.0, -0.6, 0.0], [0.0, -2.0, 0.0]]\n"
                    "[[initial.followers]]\nposition = [-4.0, 0.0, 0.0]\n"
                    "[[initial.followers]]\nposition = [-4.0, -1.4, 0.0]\nyaw = 0.5\n")
    sc = Scenario.from_toml(path)
    assert sc.baseline == 2.0  # from the farthest slot
    assert sc.initial.followers[1].yaw == 0.5
    again = tmp_path / "again.toml"
    again.write_text(sc.to_toml())
    assert Scenario.from_toml(again) == sc


@pytest.mark.parametrize("table, key", [
    ({"followers": 2}, "formation.offsets = (): expected 2 slots"),
    ({"followers": 2, "formation": {"offsets": [[0, -0.3, 0], [0, -2, 0]]}}, "the leader and slot 1 are 0.3 m apart"),
    ({"followers": 2, "formation": {"offsets": [[0, -1.0, 0], [0, -1.3, 0]]}}, "slot 1 and slot 2 are 0.3 m apart"),
    ({"followers": 2, "baseline": 1.0, "formation": {"offsets": [[0, -0.6, 0], [0, -2, 0]]}},
     "baseline = 1.0: expected 2 m, the distance from the leader to the farthest slot"),
    ({"followers": 2, "formation": {"offsets": [[0, -0.6, 0], [0, -9, 0]]}}, "initial.follower.position"),
    ({"followers": 2, "formation": {"offsets": [[0, -0.6, 0], [0, -5.5, 0]]},
      "initial": {"follower": {"position": [0.0, -0.6, 2.0]}}}, "the follower_2's formation slot leaves the flight"),
    ({"followers": 0}, "followers = 0: expected an integer in [1, 7]"),
    ({"followers": 8}, "followers = 8: expected an integer in [1, 7]"),
    ({"formation": {"offsets": [[0, -2, 0]]}}, "expected no slots with one follower"),
    ({"followers": 2, "formation": {"offsets": [[0, -0.6, 0], [0, -2, 0]]},
      "initial": {"followers": [{"position": [0, 0, 2]}]}}, "initial.followers"),
    ({"followers": 2, "formation": {"offsets": [[0, -0.6, 0], [0, "x", 0]]}}, "formation.offsets"),
])
def test_bad_formation_tables_give_named_errors(table, key):
    with pytest.raises(ConfigError, match=None) as info:
        Scenario.from_dict(table)
    assert key in str(info.value), str(info.value)


@pytest.mark.parametrize("agent", ["follower_1", "follower_2"])
def test_the_follower_view_of_a_rig_passes_gymnasium_checks(agent):
    view = FollowerEnv(scenario=rig(THREE_DRONE_LINE, duration=2.0), perception=None, agent=agent)
    par = view.parallel_env
    assert view.observation_space == par.observation_space(agent) and view.action_space == par.action_space(agent)
    assert list(view.follower_policies) == [a for a in ("follower_1", "follower_2") if a != agent]
    check_env(view, skip_render_check=True)
    made = gymnasium.make("FlexRig/Follower-v0", scenario=rig(THREE_DRONE_LINE, duration=2.0), perception=None,
                          agent=agent)
    _, info = made.reset(seed=0)
    assert set(info["followers_info"]) == set(view.follower_policies) and "leader_info" in info


def test_the_follower_view_flies_the_follower_it_names():
    """The learner's action reaches its own drone, and the others fly as their controllers would:
    the view of ``follower_2``, flown by the reference controller on the view's own observations
    and infos, is the parallel env flown by the reference controllers, bit for bit."""
    sc = rig(THREE_DRONE_LINE, duration=1.5)
    view = FollowerEnv(scenario=sc, perception=None, agent="follower_2")
    mine = ReferenceController(view.parallel_env, "follower_2")
    par = flexrig_env.parallel_env(scenario=sc, perception=None)
    policies = {a: ReferenceController(par, a) for a in par.possible_agents}
    obs, info = view.reset(seed=4)
    mine.reset(seed=4)
    all_obs, all_infos = par.reset(seed=4)
    for policy in policies.values():
        policy.reset(seed=4)
    steps = 0
    while par.agents:
        assert np.array_equal(obs, all_obs["follower_2"])
        assert np.array_equal(info["followers_info"]["follower_1"]["position"], all_infos["follower_1"]["position"])
        obs, reward, terminated, truncated, info = view.step(mine.act(obs, info))
        all_obs, rewards, terms, truncs, all_infos = par.step(
            {a: policies[a].act(all_obs[a], all_infos[a]) for a in par.agents})
        assert reward == rewards["follower_2"] and (terminated, truncated) == (terms["follower_2"],
                                                                             truncs["follower_2"])
        steps += 1
    assert steps == 150 and truncated and np.array_equal(obs, all_obs["follower_2"])


def test_the_follower_view_refuses_what_it_cannot_fly_by_name():
    three = rig(THREE_DRONE_LINE, duration=2.0)
    with pytest.raises(ValueError, match=r"agent must be one of this rig's followers \['follower_1', "
                                         r"'follower_2'\], got 'leader'"):
        FollowerEnv(scenario=three, perception=None, agent="leader")
    with pytest.raises(ValueError, match="got 'follower'"):
        FollowerEnv(scenario=three, perception=None, agent="follower")
    with pytest.raises(ValueError, match="this rig has none besides 'follower'"):
        FollowerEnv(perception=None, follower_policy=ReferenceController)
    four = rig(FOUR_DRONE_LINE, duration=2.0)
    par = flexrig_env.parallel_env(scenario=four, perception=None)
    with pytest.raises(ValueError, match="one policy object cannot fly the 2 other followers"):
        FollowerEnv(scenario=four, perception=None, follower_policy=ReferenceController(par, "follower_2"))
    view = FollowerEnv(scenario=four, perception=None, agent="follower_3", follower_policy=MPCPolicy)
    assert [type(p).__name__ for p in view.follower_policies.values()] == ["MPCPolicy", "MPCPolicy"]


def test_a_rig_followers_checkpoint_flies_only_its_follower():
    """Described for ``follower_2``, a policy is refused for ``follower_1``, in the view and in the
    parallel env, naming both; it fits its own."""
    from types import SimpleNamespace

    from flexrig_env import checkpoint

    sc = rig(THREE_DRONE_LINE, duration=2.0)
    trained = FollowerEnv(scenario=sc, perception=None, agent="follower_2")
    description = checkpoint.describe(trained, "follower_2", env_id="FlexRig/Follower-v0", algorithm="ppo")
    model = SimpleNamespace(observation_space=trained.observation_space, action_space=trained.action_space)
    assert checkpoint.problems(description, model, trained, "follower_2") == []
    assert checkpoint.problems(description, model, trained.parallel_env, "follower_2") == []
    other = FollowerEnv(scenario=sc, perception=None, agent="follower_1")
    refusal = ["checkpoint flies 'follower_2', asked to fly 'follower_1'"]
    assert checkpoint.problems(description, model, other, "follower") == refusal
    assert checkpoint.problems(description, model, other.parallel_env, "follower_1") == refusal


@pytest.mark.parametrize("offsets", [THREE_DRONE_LINE, FOUR_DRONE_LINE], ids=["3 drones", "4 drones"])
def test_compiled_and_python_rig_steps_agree(offsets):
    """The rig's compiled kernel against its Python step (the reference) over 500 steps of the
    paper's take-off and join, flown by the reference controllers on the Python env's infos (both
    envs get the same actions): observations equal, rewards and infos to rounding, the states
    within 1e-11 m."""
    sc = rig(offsets)
    compiled, python = (flexrig_env.parallel_env(scenario=sc, step_kernel=k) for k in ("c", "python"))
    assert compiled.step_kernel == "c" and python.step_kernel == "python"
    compiled.reset(seed=2)
    _, infos = python.reset(seed=2)
    policies = {a: ReferenceController(python, a) for a in python.possible_agents}
    for _ in range(500):
        actions = {a: policies[a].act(None, infos[a]) for a in python.agents}
        (oc, rc, tc, _, ic), (op, rp, tp, _, ip) = compiled.step(actions), python.step(actions)
        infos = ip
        assert tc == tp
        for a in compiled.possible_agents:
            np.testing.assert_allclose(oc[a], op[a], rtol=1e-6, atol=1e-6)
            assert rc[a] == pytest.approx(rp[a], abs=1e-10)
            for key in ("baseline", "baseline_reference", "overlap"):
                assert ic[a][key] == pytest.approx(ip[a][key], abs=1e-10)
            np.testing.assert_allclose(ic[a]["reference"]["position"], ip[a]["reference"]["position"], atol=1e-10)
            assert ic[a]["partner"].get("agent") == ip[a]["partner"].get("agent")
    assert compiled.agents, "the rig crashed: the comparison needs a whole flight"
    np.testing.assert_allclose(compiled.data.qpos, python.data.qpos, atol=1e-11)


def test_a_collision_between_two_followers_names_them():
    """Two followers started side by side and pushed into each other: both report the collision,
    the leader is ended by it."""
    sc = rig(((0.0, -0.8, 0.0), (0.0, -2.0, 0.0)), in_formation=True).replace(
        initial=Scenario().initial.__class__(
            leader=Scenario().initial.leader,
            followers=(flexrig_env.scenario.DronePose((0.0, -1.0, 2.0), 0.0),
                       flexrig_env.scenario.DronePose((0.0, -1.6, 2.0), 0.0)),
            position_noise=0.0, yaw_noise=0.0))
    env = flexrig_env.parallel_env(scenario=sc, perception=None, action_type="thrust_torque")
    env.reset(seed=0)
    hover = env.actuation.action_from_inputs(np.array([sc.quadrotor.hover_thrust, 0.0, 0.0, 0.0]))
    push = {"leader": hover, "follower_1": hover, "follower_2": hover}
    infos = {}
    for _ in range(300):
        qvel = env.sim.data.qvel
        qvel[env.sim.handles["follower_1"].qvel.start + 1] = -0.5  # toward each other along y
        qvel[env.sim.handles["follower_2"].qvel.start + 1] = 0.5
        _, _, terms, _, infos = env.step({a: push[a].astype(np.float32) for a in env.agents})
        if any(terms.values()):
            break
    assert infos["follower_1"]["termination_reason"] == "collision_with_partner"
    assert infos["follower_2"]["termination_reason"] == "collision_with_partner"
    assert infos["leader"]["termination_reason"] == "partner_terminated"
    assert len(infos["leader"]["position"]) == 3 and STATE_SIZE == 13


def test_flexrig_fly_flies_a_three_drone_rig(tmp_path):
    """``flexrig fly --scenario paper_three_drones``: every drone in the run folder (trajectory,
    figures, every onboard stream in cameras.mp4, the Rerun recording), per-follower metrics, and
    ``flexrig evaluate`` recomputing them from the files alone."""
    import json

    import cv2

    from flexrig_env.cli import main

    out = tmp_path / "run"
    assert main(["fly", "--scenario", "paper_three_drones", "--duration", "4", "--out", str(out), "--video",
                 "--rerun", "--quiet"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert (out / "run.rrd").stat().st_size > 0 and metrics["rerun_image_frames"] == 21  # t = 0, 0.2, .., 4 s
    assert metrics["outcome"] == "completed" and set(metrics["followers"]) == {"follower_1", "follower_2"}
    assert metrics["time_to_formation"] == max(m["time_to_formation"] for m in metrics["followers"].values())
    for m in metrics["followers"].values():
        assert m["baseline_rmse"] < 0.01 and m["follower_position_rmse"] < 0.05
    header = (out / "trajectory.csv").read_text().splitlines()[0].split(",")
    assert "follower_2_position_2" in header and "follower_2_baseline_reference" in header
    video = cv2.VideoCapture(str(out / "cameras.mp4"))
    assert int(video.get(cv2.CAP_PROP_FRAME_WIDTH)) == 3 * 640
    for name in ("trajectory_3d.png", "baseline.png", "overlap.png", "attitude_difference.png"):
        assert (out / "figures" / name).stat().st_size > 0
    before = {k: metrics[k] for k in ("time_to_formation", "baseline_rmse", "yaw_mad")}
    assert main(["evaluate", str(out)]) == 0
    again = json.loads((out / "metrics.json").read_text())
    assert {k: again[k] for k in before} == before
    assert again["followers"]["follower_2"] == metrics["followers"]["follower_2"]


def test_the_centralized_mpc_plans_a_three_drone_line():
    """The centralized NMPC with every drone of the rig in one problem (the followers' states from the
    leader's info): the line held within 5 cm of the slots after the first second."""
    from flexrig_env.controllers.centralized import CentralizedMPC

    env = flexrig_env.parallel_env(scenario=rig(THREE_DRONE_LINE, in_formation=True, duration=6.0), perception=None)
    central = CentralizedMPC(env)
    assert central.problem.followers == 2
    policies = central.policies()
    obs, infos = env.reset(seed=5)
    assert set(infos["leader"]["followers"]) == {"follower_1", "follower_2"}
    worst = 0.0
    while env.agents:
        obs, _, _, _, infos = env.step({a: policies[a].act(obs[a], infos[a]) for a in env.agents})
        if infos["leader"]["time"] > 1.0:
            worst = max(worst, *(np.linalg.norm(infos[a]["position"] - infos[a]["reference"]["position"])
                                 for a in ("follower_1", "follower_2")))
    assert all(info["termination_reason"] is None for info in infos.values())
    assert worst < 0.05 and central.last_info["success"]


def test_the_predicted_map_of_a_rig_takes_every_pair():
    """perception="predicted" on the line rig: each keyframe integrates the leader's pair with each
    follower. The leader and the first follower fly exactly as the 0.6 m pair does (the same reset
    draws, controllers that do not see the third drone), so the rig's map holds the pair's and the
    second pair's besides: more expected covered cells, the same keyframes, counted once each."""
    rig_env, infos = fly_reference(rig(THREE_DRONE_LINE, in_formation=True, duration=8.0), "predicted")
    pair_env, _ = fly_reference(short_pair(8.0), "predicted")
    three, two = rig_env.predicted.summary(), pair_env.predicted.summary()
    assert three["keyframes"] == two["keyframes"] > 0 and three["failed_keyframes"] == two["failed_keyframes"]
    assert three["expected_cells_covered"] > two["expected_cells_covered"] + 1.0
    assert three["cells_stereo_seen"] >= two["cells_stereo_seen"]
    assert infos["follower_2"]["map"]["keyframes"] == three["keyframes"]
    assert "predicted_coverage" in infos["follower_2"]["reward_terms"]


@pytest.mark.slow
def test_the_sfm_of_a_rig_maps_from_every_pair():
    """perception="sfm" on the line rig from formation: a pipeline per leader-follower pair, both
    keyframing on the leader's images, merging into one map near the true surfaces; the first pair's
    pipeline sees the images a 0.6 m pair would (the same reset draws and trajectories). Once both
    pairs' bias estimates have settled (ten keyframes), the multi-view step triangulates points
    from all three cameras and leaves out those the far camera should see and does not find, so
    that the rig's map is more precise than the 0.6 m pair's alone (measured 1.15 cm median and
    0.94 within 5 cm, against 1.26 cm and 0.92)."""
    from flexrig_env.perception.evaluation import map_report

    rig_env, infos = fly_reference(rig(THREE_DRONE_LINE, in_formation=True, duration=12.0), "sfm")
    pair_env, _ = fly_reference(short_pair(12.0), "sfm")
    first, second = rig_env._sfm.pipelines
    assert first.map is second.map is rig_env.sfm.map
    assert first.keyframes == second.keyframes == pair_env.sfm.keyframes > 10
    assert infos["follower_2"]["map"]["points"] == len(rig_env.sfm.map)
    report = map_report(rig_env.sfm.map, rig_env.world, rig_env.sfm.keyframes)
    alone = map_report(pair_env.sfm.map, pair_env.world, pair_env.sfm.keyframes)
    assert report["median"] < 0.03, report["median"]
    assert report["median"] < alone["median"] and report["precision_5cm"] > alone["precision_5cm"]
    assert rig_env._sfm.views.settled and rig_env._sfm.views.points_seen.get(3, 0) > 500
