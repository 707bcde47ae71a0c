"""Policies see what the interface promises (issue 15, section 4): built from ``env.description``,
acting on ``(observation, info)``; the plan board belongs to the env; solver bugs raise while
solver failures stay values; the env's applied inputs; the one episode loop."""

import dataclasses
import pickle
import types

import gymnasium
import numpy as np
import pytest

import flexrig_env
from flexrig_env.controllers import CascadeMPCPolicy, MPCConfig, MPCPolicy, MPCProblem, ReferenceController
from flexrig_env.controllers.cascade import CascadeConfig, OuterProblem
from flexrig_env.controllers.commands import ActionEncoder
from flexrig_env.envs.actuation import ACTION_TYPES, Actuation
from flexrig_env.envs.description import EnvDescription, PlanBoard
from flexrig_env.envs.gym_views import FollowerEnv, PairEnv
from flexrig_env.params import QuadrotorParams
from flexrig_env.policies import episode, rollout


def _actions(env, policies, steps, seed=0):
    """The actions chosen along an episode (one array per step, agents in order)."""
    return [np.concatenate([s.actions[a] for a in env.possible_agents])
            for s in episode(env, policies, seed, max_steps=steps) if s.index]


def test_the_description_names_what_a_policy_may_know():
    env = flexrig_env.parallel_env(action_type="thrust_rates", control_rate=200.0, perception=None)
    d = env.description
    assert d is env.description  # one object per env
    assert d.agents == ("leader", "follower") and d.action_type == "thrust_rates"
    assert d.control_rate == 200.0 and d.control_dt == env.control_dt
    assert d.quadrotor == env.scenario.quadrotor and d.formation is env.formation
    np.testing.assert_array_equal(d.path(1.3)[0], env.scenario.reference(1.3)[0])
    with pytest.raises(dataclasses.FrozenInstanceError):
        d.action_type = "rotor_speeds"
    assert d.check_agent("follower") == "follower"
    with pytest.raises(ValueError, match="unknown agent 'wingman'"):
        d.check_agent("wingman")
    for view in (FollowerEnv(perception=None), PairEnv(perception=None)):
        assert view.description is view.parallel_env.description
    made = gymnasium.make("FlexRig/Follower-v0", perception=None)
    assert EnvDescription.of(made) is made.unwrapped.parallel_env.description  # through the wrappers
    assert EnvDescription.of(d) is d
    with pytest.raises(TypeError, match="no env description"):
        MPCPolicy(object(), "leader")


def test_policies_need_nothing_but_the_description():
    """An object that offers only ``description`` builds the same policies as the env itself."""
    env = flexrig_env.parallel_env(perception=None, action_type="rotor_speeds")
    bare = types.SimpleNamespace(description=env.description)
    for make in (ReferenceController, MPCPolicy):
        ours = {a: make(bare, a) for a in env.possible_agents}
        theirs = {a: make(env, a) for a in env.possible_agents}
        for a, b in zip(_actions(env, ours, 30), _actions(env, theirs, 30)):
            np.testing.assert_array_equal(a, b)


def test_the_plan_board_belongs_to_the_env_and_travels_with_it():
    env, other = (flexrig_env.parallel_env(scenario="paper_in_formation", perception=None) for _ in range(2))
    assert isinstance(env.description.plans, PlanBoard) and env.description.plans is not other.description.plans
    pol = {a: MPCPolicy(env, a) for a in env.possible_agents}
    assert pol["follower"].board is env.description.plans
    _actions(env, pol, 12)
    plan = env.description.plans.plans["leader"]
    assert plan is pol["leader"]._plan and not other.description.plans.plans  # nothing leaks to another env
    copy = pickle.loads(pickle.dumps(env))
    kept = copy.description.plans.plans["leader"]
    np.testing.assert_array_equal(kept.states, plan.states)
    assert copy.description.formation is copy.formation  # the copy's own formation, not the original's
    assert MPCPolicy(copy, "follower").board is copy.description.plans
    pol["leader"].reset()
    assert "leader" not in env.description.plans.plans  # a reset policy withdraws its plan


def test_applied_inputs_are_the_rotor_thrusts_through_the_mixer():
    env = flexrig_env.parallel_env(scenario="hover", perception=None)
    env.reset(seed=0)
    p = env.description.quadrotor
    act = Actuation(p, "thrust_torque")
    u = np.array([p.hover_thrust, 0.01, -0.02, 0.005])
    action = act.action_from_inputs(u).astype(np.float32)
    env.step({"leader": action, "follower": action})
    np.testing.assert_allclose(env.applied_inputs("leader"), act.inputs_from_action(action.astype(float)), atol=1e-12)
    np.testing.assert_allclose(env.applied_inputs("follower"), u, atol=1e-6)  # the action is float32
    with pytest.raises(ValueError, match="unknown agent"):
        env.applied_inputs("wingman")


@pytest.mark.parametrize("action_type", ACTION_TYPES)
def test_the_action_encoder_inverts_the_env_actuation(action_type):
    p = QuadrotorParams()
    enc, act = ActionEncoder(p, action_type), Actuation(p, action_type)
    rng = np.random.default_rng(3)
    rates = np.zeros(3)  # the rate loop's torques are zero at the commanded rates
    for _ in range(20):
        thrusts = rng.uniform(0.3, 0.9, 4) * p.max_rotor_thrust
        action = enc.from_thrusts(thrusts, rates)
        assert action.dtype == np.float32 and action.shape == (4,)
        back = act.rotor_thrusts(action.astype(float), rates)
        if action_type == "thrust_rates":  # only the total thrust is commanded directly
            assert back.sum() == pytest.approx(thrusts.sum(), rel=1e-6)
        else:
            np.testing.assert_allclose(back, thrusts, rtol=1e-6)
        np.testing.assert_array_equal(enc.from_inputs(p.mixer @ thrusts, rates), action)
    if action_type == "thrust_rates":
        action = enc.from_thrusts(np.full(4, p.hover_thrust / 4), np.array([1.0, -2.0, 100.0]))
        np.testing.assert_allclose(action[1:], [1.0 / p.max_body_rate, -2.0 / p.max_body_rate, 1.0], rtol=1e-6)


def test_solver_bugs_raise_and_solver_failures_are_values():
    p = QuadrotorParams()
    cfg = MPCConfig(horizon=5)
    prob = MPCProblem(p, cfg)
    x0 = np.array([0, 0, 2.0, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0])
    params = prob.pack(x0, np.tile(x0[:3], (5, 1)), np.zeros((5, 3)), np.tile([1.0, 0, 0, 0], (5, 1)),
                       np.full(4, p.hover_thrust / 4), 40.0, np.ones(3))
    assert prob.solve(params, prob.initial_guess(x0)).success
    with pytest.raises(RuntimeError, match="mismatching shape"):  # a programming error is not a failed solve
        prob.solve(params[:-1], prob.initial_guess(x0))
    bad = params.copy()
    bad[0] = np.nan  # a non-finite measured state: CasADi would refuse the bounds; a failure, as a value
    res = prob.solve(bad, prob.initial_guess(x0))
    assert not res.success and "non-finite" in res.status and res.states.shape == (6, 13)
    outer = OuterProblem(CascadeConfig())
    ok, status, *_ = outer.solve(np.array([np.nan, 0, 2.0]), np.zeros(3), np.array([0, 0, 9.81]),
                                 np.zeros((4, 3)), np.zeros((4, 3)))
    assert not ok and "non-finite" in status


def _moving(info):
    """The info of a drone moving at 1 m/s: hover in place is then not a trajectory of the model."""
    return dict(info, velocity=np.array([1.0, 0.0, 0.0]))


def test_centralized_mpc_falls_back_to_hover_then_to_its_previous_plans():
    from flexrig_env.controllers import CentralizedMPC

    env = flexrig_env.parallel_env(scenario="paper_in_formation", perception=None)
    obs, infos = env.reset(seed=0)
    hover = ActionEncoder(env.description.quadrotor, "thrust_torque").from_thrusts(
        np.full(4, env.description.quadrotor.hover_thrust / 4))
    stuck = CentralizedMPC(env, MPCConfig(max_iter=0)).policies()  # nothing is ever solved
    moving = {a: dict(_moving(infos[a]), partner=_moving(infos[a]["partner"])) for a in env.possible_agents}
    for a in env.possible_agents:
        np.testing.assert_allclose(stuck[a].act(obs[a], moving[a]), hover, atol=1e-6)
    assert stuck["leader"].last_info["success"] is False and stuck["leader"].last_info["fallback"] == "hover"

    pol = CentralizedMPC(env).policies()
    first = {a: pol[a].act(obs[a], infos[a]) for a in env.possible_agents}
    assert pol["leader"].last_info["success"]
    t = infos["leader"]["time"] + pol["leader"].owner.config.dt
    bad = {a: dict(infos[a], position=np.array([np.nan, 0.0, 2.0]), time=t) for a in env.possible_agents}
    for a in env.possible_agents:
        action = pol[a].act(obs[a], bad[a])
        assert np.isfinite(action).all() and not np.array_equal(action, first[a])  # the plan's next stage
    info = pol["follower"].last_info
    assert info["success"] is False and info["fallback"] == "previous_plan" and "non-finite" in info["status"]


def test_cascade_keeps_its_outer_plan_when_the_outer_qp_fails_and_holds_position_without_one():
    env = flexrig_env.parallel_env(scenario="hover", perception=None)
    obs, infos = env.reset(seed=0)
    pol = CascadeMPCPolicy(env, "leader")
    real = pol.outer.solve
    failing = lambda *args: (False, "forced failure", None, None, None, 0.0)  # noqa: E731

    pol.outer.solve = failing  # the outer QP never succeeds: the inner loop holds the position
    action = pol.act(obs["leader"], infos["leader"])
    assert np.isfinite(action).all() and pol._outer_plan is None
    assert pol.last_info["outer_status"] == "forced failure" and pol.last_info["success"]

    pol.reset()
    pol.outer.solve = real
    pol.act(obs["leader"], infos["leader"])
    kept = pol._outer_plan
    assert kept is not None and kept.inputs.shape == (4, 3)  # thrust accelerations, m/s²
    assert env.description.plans.plans["leader"] is kept  # what the follower reads
    pol.outer.solve = failing
    later = dict(infos["leader"], time=infos["leader"]["time"] + pol.cascade.dt)
    assert np.isfinite(pol.act(obs["leader"], later)).all()
    assert pol._outer_plan is kept and pol.last_info["outer_status"] == "forced failure"

    inner = CascadeMPCPolicy(env, "leader", CascadeConfig(inner=dataclasses.replace(CascadeConfig().inner,
                                                                                    max_iter=0)))
    inner.act(obs["leader"], _moving(infos["leader"]))  # the inner NMPC solves nothing: hover, as MPCPolicy
    assert inner.last_info["success"] is False and inner.last_info["fallback"] == "hover"


def test_follower_env_flies_the_leader_with_the_given_policy():
    """A factory or an instance as ``leader_policy``: the leader flies exactly as that policy would in
    the parallel env; a class is built on the view's env, and an MPC leader's plan then reaches an MPC
    follower built on the view through the env's board."""
    kw = {"perception": None, "max_cycles": 60}
    par = flexrig_env.parallel_env(**kw)
    p = par.description.quadrotor
    idle = ActionEncoder(p, par.description.action_type).from_thrusts(np.full(4, p.hover_thrust / 4))

    class Idle:  # the learner's stand-in: hover thrust whatever happens
        def reset(self, seed=None):
            pass

        def act(self, observation, info):
            return idle

    def factory(env, agent):
        return ReferenceController(env, agent, position_gain=3.0)  # not the default gains

    flown = episode(par, {"leader": factory(par, "leader"), "follower": Idle()}, 0)
    expected = [s.observations["follower"] for s in flown]
    for leader_policy in (factory, factory(par, "leader")):
        view = FollowerEnv(leader_policy=leader_policy, **kw)
        obs, _ = view.reset(seed=0)
        seen, done = [obs], False
        while not done:
            obs, _, terminated, truncated, _ = view.step(idle)
            seen.append(obs)
            done = terminated or truncated
        assert len(seen) == len(expected) == 61
        for a, b in zip(seen, expected):
            np.testing.assert_array_equal(a, b)

    view = FollowerEnv(leader_policy=MPCPolicy, **kw)
    assert isinstance(view.leader_policy, MPCPolicy)
    follower = MPCPolicy(view, "follower")
    obs, info = view.reset(seed=0)
    follower.reset(0)
    for _ in range(10):
        obs, _, _, _, info = view.step(follower.act(obs, info))
    assert view.description.plans.plans["leader"] is view.leader_policy._plan
    assert follower.board is view.description.plans and follower.last_info["success"]


def test_one_episode_loop_yields_the_start_and_every_step():
    env = flexrig_env.parallel_env(scenario="hover", perception=None, max_cycles=20)
    pol = {a: ReferenceController(env, a) for a in env.possible_agents}
    steps = list(episode(env, pol, 4))
    assert [s.index for s in steps] == list(range(21))
    assert steps[0].rewards is None and steps[0].actions is None
    assert all(set(s.compute_s) == {"leader", "follower"} for s in steps[1:])
    assert steps[-1].truncations == {"leader": True, "follower": True} and not env.agents
    assert len(list(episode(env, pol, 4, max_steps=5))) == 6
    (r,) = rollout(env, pol, [4])
    assert r["steps"] == 20 and r["return"]["leader"] == pytest.approx(sum(s.rewards["leader"] for s in steps[1:]),
                                                                      rel=1e-12)
    with pytest.raises(ValueError, match="no policy for agent"):
        episode(env, {"leader": pol["leader"]}, 0)  # at once, not at the first step


def _hover_problem(prob, p, target=(0.0, 0.0, 2.0), speed=0.2):
    n = prob.config.horizon
    x0 = np.array([0, 0, 2.0, speed, 0, 0, 1, 0, 0, 0, 0, 0, 0])
    params = prob.pack(x0, np.tile(target, (n, 1)), np.zeros((n, 3)), np.tile([1.0, 0, 0, 0], (n, 1)),
                       np.full(4, p.hover_thrust / 4), 40.0, np.ones(3))
    return params, prob.initial_guess(x0)


@pytest.mark.slow
def test_codegen_compiles_the_solver_and_falls_back_without_a_compiler(tmp_path, monkeypatch):
    """``MPCConfig(codegen=True)``: the generated, compiled SQP solver gives the interpreted solver's
    plan (qrqp: to 1e-9; HPIPM: compiled against CasADi's bundled headers and solving); cached by the
    problem's hash; without a compiler, or when compiling fails, the interpreted solver with the reason."""
    from flexrig_env.controllers import codegen

    monkeypatch.setenv("FLEXRIG_CACHE", str(tmp_path))
    p = QuadrotorParams()
    cfg = MPCConfig(horizon=3, qp_solver="qrqp", codegen=True)
    compiled = MPCProblem(p, cfg)
    assert compiled.codegen_status.startswith("compiled (") and str(tmp_path) in compiled.codegen_status
    assert len(list((tmp_path / "mpc").glob("mpc_*.so"))) == 1
    interpreted = MPCProblem(p, dataclasses.replace(cfg, codegen=False))
    assert interpreted.codegen_status == "off"
    for target in ((0.0, 0.0, 2.0), (0.5, -0.3, 2.2)):
        a = compiled.solve(*_hover_problem(compiled, p, target))
        b = interpreted.solve(*_hover_problem(interpreted, p, target))
        assert a.success and b.success
        assert a.status == "unknown" and a.iterations == -1  # a compiled solver reports no statistics
        np.testing.assert_allclose(a.thrusts, b.thrusts, atol=1e-9)
        np.testing.assert_allclose(a.states, b.states, atol=1e-9)
    assert MPCProblem(p, cfg).codegen_status == compiled.codegen_status  # from the cache, same library

    hpipm = MPCProblem(p, dataclasses.replace(cfg, qp_solver="hpipm"))
    assert hpipm.codegen_status.startswith("compiled (")
    # At rest on the reference (cost 0). Moving at 0.2 m/s, the first solve of the compiled HPIPM solver
    # in a process ends with a dynamics gap of 0.16 while later ones agree with the interpreted solver
    # (docs/decisions.md, "The formation NMPC"): codegen stays off by default.
    res = hpipm.solve(*_hover_problem(hpipm, p, speed=0.0))
    assert res.success and res.cost == pytest.approx(0.0, abs=1e-12)

    monkeypatch.setattr(codegen, "find_compiler", lambda: None)
    fresh = dataclasses.replace(cfg, horizon=2)  # not in the cache
    none = MPCProblem(p, fresh)
    assert none.codegen_status.startswith("unavailable: no C compiler")
    res = none.solve(*_hover_problem(none, p))
    assert res.success and res.status != "unknown"  # the interpreted solver, with its statistics
    monkeypatch.setattr(codegen, "find_compiler", lambda: "false")  # a "compiler" that always fails
    assert MPCProblem(p, fresh).codegen_status.startswith("unavailable: compiling failed")
