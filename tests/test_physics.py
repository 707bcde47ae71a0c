"""The MuJoCo model matches the parameters: mixer, Eq. 11 bounds, hover, sensors, terminations."""

import math

import mujoco
import numpy as np
import pytest

import flexrig_env
from flexrig_env.assets.drone import build_drone
from flexrig_env.params import GRAVITY, CameraParams, QuadrotorParams
from flexrig_env.rotations import quat_to_mat


@pytest.fixture
def env(env_each_kernel):
    """Every test here runs with the compiled step kernel and with the pure-Python step."""
    return env_each_kernel


def test_paper_table_one_izz_is_rejected_with_a_reason():
    with pytest.raises(ValueError, match="triangle inequality"):
        QuadrotorParams(izz=8.9e-2)
    # MuJoCo itself refuses it too, which is why the value had to change.
    spec = mujoco.MjSpec()
    body = spec.worldbody.add_body(name="b")
    body.add_freejoint()
    body.explicitinertial = True
    body.mass, body.inertia = 0.51, [5e-3, 5e-3, 8.9e-2]
    with pytest.raises(ValueError):
        spec.compile()


def test_input_bounds_follow_from_omega_max():
    p = QuadrotorParams()
    lo, hi = p.input_bounds
    bw = p.thrust_coefficient * p.max_rotor_speed**2
    assert hi[0] == pytest.approx(4 * bw) and lo[0] == 0
    assert hi[1] == pytest.approx(p.arm_length * bw) and lo[1] == pytest.approx(-p.arm_length * bw)
    assert hi[3] == pytest.approx(2 * p.drag_coefficient * p.max_rotor_speed**2)
    assert p.max_thrust / (p.mass * GRAVITY) == pytest.approx(4.1, abs=0.05)


def test_rotor_thrusts_produce_the_mixer_wrench_in_mujoco():
    p = QuadrotorParams()
    model = build_drone(p, CameraParams()).compile()
    model.opt.gravity[:] = (0, 0, -GRAVITY)
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    for _ in range(10):
        mujoco.mj_resetData(model, data)
        q = rng.normal(size=4)
        data.qpos[:3] = (0, 0, 2)
        data.qpos[3:7] = q / np.linalg.norm(q)
        f = rng.uniform(0, p.max_rotor_thrust, 4)
        data.ctrl[:] = f
        mujoco.mj_forward(model, data)
        u = p.mixer @ f
        rot = quat_to_mat(data.qpos[3:7])
        lin = rot[:, 2] * u[0] / p.mass - np.array([0, 0, GRAVITY])
        ang = u[1:] / np.array([p.ixx, p.iyy, p.izz])  # at rest: no gyroscopic term
        np.testing.assert_allclose(data.qacc[:3], lin, atol=1e-9)
        np.testing.assert_allclose(data.qacc[3:], ang, atol=1e-7)


def test_thrust_torque_action_commands_its_inputs():
    env = flexrig_env.parallel_env()
    act = env.actuation
    u = np.array([6.0, 0.05, -0.03, 0.01])
    a = act.action_from_inputs(u)
    np.testing.assert_allclose(act.inputs_from_action(a), u, atol=1e-12)
    np.testing.assert_allclose(env.scenario.quadrotor.mixer @ act.rotor_thrusts(a, None), u, atol=1e-12)


def test_standalone_drone_hover_keyframe_holds():
    model = build_drone(QuadrotorParams(), CameraParams()).compile()
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("hover").id)
    start = data.qpos.copy()
    mujoco.mj_step(model, data, nstep=int(2.0 / model.opt.timestep))
    np.testing.assert_allclose(data.qpos, start, atol=1e-9)


def test_imu_sensors_read_the_state(env):
    env.reset(seed=0)
    env.data.qvel[env.sim.handles["leader"].qvel] = [0, 0, 0, 0.1, -0.2, 0.3]
    mujoco.mj_forward(env.model, env.data)
    gyro = env.data.sensor("leader/gyro").data
    np.testing.assert_allclose(gyro, [0.1, -0.2, 0.3], atol=1e-12)
    quat = env.data.sensor("leader/orientation").data
    np.testing.assert_allclose(quat, env.sim.state("leader").quaternion, atol=1e-12)


@pytest.mark.parametrize("kernel", ["c", "python"])
@pytest.mark.parametrize("action_type", ["thrust_torque", "rotor_speeds", "thrust_rates"])
def test_random_actions_never_raise_a_mujoco_warning_unnoticed(action_type, kernel):
    env = flexrig_env.parallel_env(action_type=action_type, max_cycles=300, perception=None, step_kernel=kernel)
    for seed in range(4):
        env.reset(seed=seed)
        for a in env.possible_agents:
            env.action_space(a).seed(seed)
        t_prev = env.data.time
        while env.agents:
            _, _, term, _, infos = env.step({a: env.action_space(a).sample() for a in env.agents})
            assert env.data.time == pytest.approx(t_prev + env.control_dt)  # no silent reset
            t_prev = env.data.time
            warned = any(w.number for w in env.data.warning)
            if warned:
                assert term["leader"] and infos["leader"]["termination_reason"] == "diverged"


def _place(env, agent, pos, quat=(1, 0, 0, 0), vel=(0, 0, 0)):
    h = env.sim.handles[agent]
    env.data.qpos[h.qpos] = [*pos, *quat]
    env.data.qvel[h.qvel] = [*vel, 0, 0, 0]
    mujoco.mj_forward(env.model, env.data)


def _step_zero(env):
    return env.step({a: np.array([-1, 0, 0, 0], np.float32) for a in env.agents})


def test_divergence_is_detected_not_silently_reset(env):
    env.reset(seed=0)
    _place(env, "leader", (0, 0, 2), vel=(1e11, 0, 0))
    _, _, term, _, infos = _step_zero(env)
    assert term["leader"] and term["follower"]
    assert infos["leader"]["termination_reason"] == "diverged"


def test_collision_with_a_cube(env):
    env.reset(seed=0)
    box = env.world.boxes[0]
    _place(env, "follower", box.center - np.array([box.half_extents[0] + 0.05, 0, 0]))
    _, _, term, _, infos = _step_zero(env)
    assert infos["follower"]["termination_reason"] == "collision_with_world"
    assert infos["leader"]["termination_reason"] == "partner_terminated"
    assert infos["follower"]["reward_terms"]["safety"] <= -1.0
    assert infos["leader"]["reward_terms"]["safety"] == 0.0


def test_collision_between_drones(env):
    env.reset(seed=0)
    _place(env, "leader", (0, 0, 2))
    _place(env, "follower", (0.3, 0, 2))
    _, _, term, _, infos = _step_zero(env)
    assert infos["leader"]["termination_reason"] == "collision_with_partner"


def test_floor_impact_is_a_crash_but_resting_is_not(env):
    env.reset(seed=0)  # the follower starts on the floor: no termination while it rests
    for _ in range(20):
        _, _, term, _, infos = _step_zero(env)
        assert not term["follower"]
    _place(env, "leader", (0, 0, 0.1), vel=(0, 0, -3.0))
    for _ in range(10):
        _, _, term, _, infos = _step_zero(env)
        if term["leader"]:
            break
    assert infos["leader"]["termination_reason"] == "crash_on_floor"


def test_leaving_the_flight_volume(env):
    env.reset(seed=0)
    _place(env, "leader", (0, 0, env.scenario.flight_volume.upper[2] + 0.5))
    _, _, term, _, infos = _step_zero(env)
    assert infos["leader"]["termination_reason"] == "out_of_bounds"


def test_camera_is_pitched_five_degrees_down(env):
    env.reset(seed=0)
    _place(env, "leader", (0, 0, 2))
    pose = env.camera_pose("leader")
    axis = pose.rotation[:, 2]  # OpenCV z: the optical axis
    np.testing.assert_allclose(axis, [math.cos(math.radians(5)), 0, -math.sin(math.radians(5))], atol=1e-9)
