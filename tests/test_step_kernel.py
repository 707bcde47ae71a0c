"""The compiled step kernel (envs/step_kernel.c) computes what the pure-Python step computes.

The Python path is the reference: each test puts both on the same state (or the same actions)
and compares their outputs, so that an error in either shows up as a difference.
"""

import ctypes
import dataclasses

import mujoco
import numpy as np
import pytest

import flexrig_env
from flexrig_env import native
from flexrig_env.envs import kernel as kernel_module
from flexrig_env.envs.layout import INFO_LAYOUT
from flexrig_env.scenario import PathSpec, Scenario, builtin_scenario
from helpers import hover_action


def _pair(**kwargs):
    envs = flexrig_env.parallel_env(step_kernel="c", **kwargs), flexrig_env.parallel_env(step_kernel="python", **kwargs)
    assert envs[0].step_kernel == "c" and envs[0]._kernel is not None, envs[0].step_kernel_status
    assert envs[1].step_kernel == "python" and envs[1]._kernel is None
    return envs


def _put_state(env, qpos, qvel, time):
    env.data.qpos[:] = qpos
    env.data.qvel[:] = qvel
    env.data.time = time
    mujoco.mj_forward(env.model, env.data)


def _assert_same_outputs(c_env, py_env):
    obs_c, info_c, flags_c = c_env._compute()
    obs_p, info_p, flags_p = py_env._compute()
    assert flags_c == flags_p
    # float32 observations: at most a rounding step apart where the double results differ in the last bit
    np.testing.assert_allclose(obs_c, obs_p, rtol=3e-7, atol=1e-7)
    np.testing.assert_allclose(info_c, info_p, rtol=1e-12, atol=1e-12)


SCENARIOS = {
    "paper": builtin_scenario("paper_in_formation"),
    "baseline_schedule": dataclasses.replace(builtin_scenario("paper_in_formation"),
                                             baseline_schedule=((0.3, 2.0), (1.2, 0.6))),
    "circle": dataclasses.replace(builtin_scenario("paper_in_formation"),
                                  path=PathSpec(kind="circle", radius=3.0, speed=1.0)),
    "waypoints": dataclasses.replace(builtin_scenario("paper_in_formation"),
                                     path=PathSpec(kind="waypoints", waypoints=((2.0, 0.0, 0.5), (2.0, 2.0, 0.5)),
                                                   speed=1.5)),
}


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_observations_rewards_and_infos_agree_state_by_state(name):
    c_env, py_env = _pair(scenario=SCENARIOS[name], reward_weights={"overlap": 0.7, "safety": 3.0},
                          safe_distance=1.5)
    c_env.reset(seed=1)
    py_env.reset(seed=1)
    rng = np.random.default_rng(0)
    compared = 0
    for _ in range(250):  # the Python env flies; the compiled one is put on each of its states
        act = {a: hover_action(py_env) + 0.2 * rng.uniform(-1, 1, 4).astype(np.float32) for a in py_env.agents}
        py_env.step(act)
        if not py_env.agents:
            py_env.reset()
        _put_state(c_env, py_env.data.qpos, py_env.data.qvel, py_env.data.time)
        py_env._overlap_value = c_env._overlap_value = float(rng.uniform())
        _assert_same_outputs(c_env, py_env)
        compared += 1
    assert compared == 250
    # the reward terms' proximity part is exercised: the drones come closer than 1.5 m
    assert py_env._compute()[1][INFO_LAYOUT["leader_proximity"]] <= 0.0


def test_failure_flags_agree_on_bad_states():
    c_env, py_env = _pair()
    c_env.reset(seed=2)
    py_env.reset(seed=2)
    base_q, base_v, t = py_env.data.qpos.copy(), py_env.data.qvel.copy(), py_env.data.time
    hi = py_env.scenario.flight_volume.upper
    lead = py_env.sim.handles["leader"].qpos.start
    follow = py_env.sim.handles["follower"].qpos.start
    cases = {"leader above": (lead + 2, hi[2] + 1.0), "follower beyond x": (follow, hi[0] + 3.0),
             "leader NaN": (lead + 1, np.nan), "follower inf": (follow + 2, np.inf)}
    expected = {"leader above": 2, "follower beyond x": 4, "leader NaN": None, "follower inf": None}
    for name, (index, value) in cases.items():
        for e in (c_env, py_env):
            q = base_q.copy()
            q[index] = value
            e.data.qpos[:] = q
            e.data.qvel[:] = base_v
            e.data.time = t
        flags = [e._compute()[2] for e in (c_env, py_env)]
        assert flags[0] == flags[1], name
        if expected[name] is None:
            assert flags[0] & 1, name  # not finite: diverged
        else:
            assert flags[0] == expected[name], name


def test_a_mujoco_warning_is_seen_by_the_kernel():
    c_env, _ = _pair()
    c_env.reset(seed=0)
    assert c_env._compute()[2] == 0
    c_env.data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number += 1
    assert c_env._compute()[2] & 1
    assert c_env._compute()[2] == 0  # counted once


@pytest.mark.parametrize("action_type", ["thrust_torque", "rotor_speeds", "thrust_rates"])
def test_rotor_thrusts_agree(action_type):
    c_env, _ = _pair(action_type=action_type)
    c_env.reset(seed=4)
    kernel, sim = c_env._kernel, c_env.sim
    rng = np.random.default_rng(1)
    for _ in range(50):
        sim.data.qvel[sim.qvel_index[:, 3:]] = rng.normal(0, 3.0, (2, 3))  # the rate loop reads these
        actions = rng.uniform(-1.5, 1.5, (2, 4))  # beyond the box too: both clip
        kernel.actions[:] = actions
        assert kernel.actuate()
        rates = sim.data.qvel[sim.qvel_index[:, 3:]]
        expected = c_env.actuation.rotor_thrusts(np.clip(actions, -1, 1), rates)
        np.testing.assert_allclose(sim.data.ctrl[sim.ctrl_index].reshape(2, 4), expected, rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(kernel.actions, np.clip(actions, -1, 1))


def test_non_finite_actions_write_nothing():
    c_env, _ = _pair()
    c_env.reset(seed=0)
    kernel, sim = c_env._kernel, c_env.sim
    before = sim.data.ctrl.copy()
    kernel.actions[:] = 0.1
    kernel.actions[1, 2] = np.nan
    assert not kernel.actuate()
    np.testing.assert_array_equal(sim.data.ctrl, before)


@pytest.mark.parametrize("action_type", ["thrust_torque", "thrust_rates"])
def test_rollouts_agree(action_type):
    envs = _pair(scenario="paper_in_formation", action_type=action_type)
    runs = []
    for e in envs:
        e.reset(seed=7)
        rng = np.random.default_rng(3)
        states, rewards, ends = [], [], None
        for k in range(300):
            act = {a: hover_action(e) + 0.1 * rng.uniform(-1, 1, 4).astype(np.float32) for a in e.agents}
            _, r, term, trunc, infos = e.step(act)
            states.append(e.state())
            rewards.append([r[a] for a in e.possible_agents])
            if not e.agents:
                ends = (k, {a: infos[a]["termination_reason"] for a in e.possible_agents}, term, trunc)
                break
        runs.append((np.array(states), np.array(rewards), ends))
    (s_c, r_c, end_c), (s_p, r_p, end_p) = runs
    assert end_c == end_p
    assert len(s_c) == len(s_p) > 100
    # the thrusts may differ in the last bit (a different summation order), so the flights agree closely, not bitwise
    np.testing.assert_allclose(s_c, s_p, atol=1e-5)
    np.testing.assert_allclose(r_c, r_p, atol=1e-5)


def test_reference_table_follows_the_clock():
    env = flexrig_env.parallel_env(step_kernel="c", scenario="paper_in_formation", perception=None)
    env.reset(seed=0)
    table = env._reference_table
    hover = {a: hover_action(env) for a in env.agents}
    fills = table.fills
    for _ in range(1200):
        env.step(hover)
    assert table.fills - fills == 1200 // table.block  # the clock never left the table
    # Someone sets the clock: the reference is evaluated at the new time.
    env.data.time = 3.21
    _, info, _ = env._compute()
    pos, vel, acc, _ = env.scenario.reference(3.21)
    np.testing.assert_allclose(info[INFO_LAYOUT["leader_reference_position"]], pos, atol=1e-12)
    np.testing.assert_allclose(info[INFO_LAYOUT["path_velocity"]], vel, atol=1e-12)
    np.testing.assert_allclose(info[INFO_LAYOUT["path_acceleration"]], acc, atol=1e-12)


def test_without_a_compiler_auto_falls_back_and_c_fails(monkeypatch, tmp_path):
    monkeypatch.setattr(kernel_module, "_LIBRARIES", {})
    monkeypatch.setattr(native, "find_compiler", lambda: None)
    monkeypatch.setenv("FLEXRIG_CACHE", str(tmp_path))
    env = flexrig_env.parallel_env()
    assert env.step_kernel == "python"
    assert "no C compiler" in env.step_kernel_status
    obs, _ = env.reset(seed=0)
    env.step({a: hover_action(env) for a in env.agents})
    monkeypatch.setattr(kernel_module, "_LIBRARIES", {})
    with pytest.raises(RuntimeError, match=r"step_kernel='c'.*no C compiler"):
        flexrig_env.parallel_env(step_kernel="c")


def test_step_kernel_argument_is_checked():
    with pytest.raises(ValueError, match="step_kernel = 'fortran': expected one of"):
        flexrig_env.parallel_env(step_kernel="fortran")


def test_baselines_at_matches_baseline_at():
    sc = Scenario(baseline_schedule=((1.0, 2.0), (2.5, 0.6)))
    times = np.array([0.0, 0.99, 1.0, 1.7, 2.5, 9.0])
    np.testing.assert_array_equal(sc.baselines_at(times), [sc.baseline_at(t) for t in times])
    assert Scenario().baselines_at(np.zeros((2, 3))).shape == (2, 3)


def test_overlap_fraction_agrees():
    env = flexrig_env.parallel_env(step_kernel="c", scenario="paper_in_formation")
    env.reset(seed=0)
    rng = np.random.default_rng(5)
    values = []
    for _ in range(600):  # wide random attitudes: overlaps from none to most
        act = {a: hover_action(env) + 0.3 * rng.uniform(-1, 1, 4).astype(np.float32) for a in env.agents}
        env.step(act)
        if not env.agents:
            env.reset()
        compiled = env._kernel.overlap_fraction()
        python = env.overlap.fraction(env.data, env.sim.camera_pose("leader"), env.sim.camera_pose("follower"))
        assert compiled == python
        values.append(compiled)
    assert min(values) < 0.2 and max(values) > 0.5  # the comparison covered a range of overlaps


def test_every_c_source_is_package_data():
    # The C files are compiled where the package is installed: a wheel without them falls back to
    # Python silently, so pyproject.toml must list each one's package.
    from fnmatch import fnmatch
    from pathlib import Path

    from flexrig_env.scenario import tomllib

    root = Path(flexrig_env.__file__).parent
    data = tomllib.loads((root.parent / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    sources = sorted(root.rglob("*.c"))
    assert len(sources) >= 2
    for src in sources:
        package = ".".join(("flexrig_env", *src.parent.relative_to(root).parts))
        assert any(fnmatch(src.name, pattern) for pattern in data.get(package, [])), f"{src} is not package data"


def test_weights_replaced_mid_episode_apply_at_once():
    from flexrig_env.envs.rewards import RewardWeights

    rewards = []
    for env in _pair(scenario="paper_in_formation"):
        env.reset(seed=0)
        hover = {a: hover_action(env) for a in env.agents}
        env.step(hover)
        env.reward_weights, env.safe_distance = RewardWeights(formation=3.0, overlap=2.0), 2.0
        _, r, _, _, infos = env.step(hover)
        terms = infos["leader"]["reward_terms"]
        assert terms["safety"] < 0  # the drones are 1 m apart: within the new 2 m safe distance
        assert r["leader"] == pytest.approx(env.reward_weights.total(terms), abs=1e-12)
        rewards.append(r["leader"])
    assert rewards[0] == pytest.approx(rewards[1], abs=1e-12)


def test_the_config_struct_and_the_layouts_have_one_definition():
    lib, status = kernel_module.load_library()
    assert lib is not None, status
    assert kernel_module.config_mismatch(lib) is None  # size and every field offset, C against ctypes

    class Shifted(kernel_module.FrConfig):  # a mirror whose fields moved: the check names the first
        _fields_ = [("extra", ctypes.c_int)]

    assert kernel_module.FrConfig.info.offset != Shifted.extra.offset
    from flexrig_env.envs import layout

    defines = dict(d[2:].split("=") for d in layout.c_defines())
    # every field of every layout reaches the compiler, at its offset
    for prefix, lay in (("OBS", layout.OBS_LAYOUT), ("INFO", layout.INFO_LAYOUT), ("REF", layout.REF_LAYOUT)):
        for name, sl in lay.items():
            assert int(defines[f"FR_{prefix}_{name.upper()}"]) == sl.start
    assert int(defines["FR_INFO"]) == layout.INFO_SIZE == kernel_module.INFO_N
    # the C source uses no literal offsets into the info vector or the observation any more
    source = kernel_module.SOURCE.read_text()
    import re

    assert not re.search(r"inf\[\d+|inf \+ \d+|row\[\d+", source)


def test_a_kernel_compiled_without_the_layout_macros_is_refused(tmp_path):
    from flexrig_env.native import compile_shared, find_compiler

    compiler = find_compiler()
    if compiler is None:
        pytest.skip("no C compiler on this machine: nothing to compile")
    src = tmp_path / "k.c"
    src.write_text(kernel_module.SOURCE.read_text())
    failure = compile_shared(compiler, src, tmp_path / "k.so", ["-O0"])
    assert failure is not None and "layout macros" in failure


def _fly(env, steps, at=None, set_by_hand=None):
    """Hover actions for ``steps`` steps; ``set_by_hand(env)`` is called before the step ``at``."""
    hover = {a: hover_action(env) for a in env.agents}
    out = []
    for k in range(steps):
        if set_by_hand is not None and k == at:
            set_by_hand(env)
        obs, rewards, _, _, infos = env.step(hover)
        out.append((obs, rewards, infos))
    return out


@pytest.mark.parametrize("kernel", ["c", "python"])
def test_a_schedule_and_the_same_baselines_set_by_hand_fly_the_same_episode(kernel):
    base = builtin_scenario("paper_in_formation")
    scheduled = flexrig_env.parallel_env(step_kernel=kernel, perception=None,
                                         scenario=base.replace(baseline_schedule=((0.5, 2.0), (1.2, 0.8))))
    by_hand = flexrig_env.parallel_env(step_kernel=kernel, perception=None, scenario=base)
    scheduled.reset(seed=5)
    by_hand.reset(seed=5)
    by_hand.formation.set_baseline(2.0, start=0.5)  # before the first step: the look-ahead sees it coming

    def later(env):  # mid-episode (t = 0.15 s), more than the 1 s reference horizon ahead of the change
        env.formation.set_baseline(0.8, start=1.2)

    a, b = _fly(scheduled, 200), _fly(by_hand, 200, at=15, set_by_hand=later)
    for (oa, ra, ia), (ob, rb, ib) in zip(a, b):
        for agent in oa:
            assert np.array_equal(oa[agent], ob[agent]) and ra[agent] == rb[agent]
            assert ia[agent]["baseline_reference"] == ib[agent]["baseline_reference"]
    seen = {info["follower"]["baseline_reference"] for _, _, info in b}
    assert seen == {1.0, 2.0, 0.8}


def test_the_kernels_agree_when_the_formation_changes_mid_episode():
    c_env, py_env = _pair(scenario="paper_in_formation", perception=None)
    for env in (c_env, py_env):
        env.reset(seed=3)
    hover = {a: hover_action(c_env) for a in c_env.agents}
    for k in range(150):
        if k == 40:  # from now on, then a later change replaced by an earlier one
            for env in (c_env, py_env):
                env.formation.set_baseline(1.7)
                env.formation.set_baseline(0.9, start=env.sim.time + 0.75)
                env.formation.set_baseline(2.5, start=env.sim.time + 0.25)
        for env in (c_env, py_env):
            env.step(hover)
        _put_state(c_env, py_env.data.qpos, py_env.data.qvel, py_env.data.time)
        _assert_same_outputs(c_env, py_env)
    assert py_env.formation.schedule[-1] == (pytest.approx(0.4 + 0.25), 2.5)
    assert py_env._compute()[1][INFO_LAYOUT["baseline"]] == 2.5
    # a new episode starts from the scenario's formation again
    c_env.reset(seed=3)
    assert c_env.formation.baseline_at(100.0) == 1.0 and not c_env.formation.changes


def test_set_baseline_refuses_what_cannot_be_flown():
    env = flexrig_env.parallel_env(perception=None, scenario="paper_in_formation")
    env.reset(seed=0)
    env.step({a: hover_action(env) for a in env.agents})
    for bad, match in ((0.4, r"baseline = 0\.4: expected a finite number more than 0\.5 m"),
                       (float("nan"), "baseline = nan"), (True, "baseline = True")):
        with pytest.raises(ValueError, match=match):
            env.formation.set_baseline(bad)
    with pytest.raises(ValueError, match=r"start = 0\.0: expected a time at or after now \(0\.01 s\)"):
        env.formation.set_baseline(2.0, start=0.0)
    assert env.formation.baseline_at(50.0) == 1.0 and env.formation.schedule == ()
