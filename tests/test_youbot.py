"""Youbot mecanum base: B(theta) against wheel kinematics, mass matrix, friction, goals."""

import os

os.environ.setdefault('MUJOCO_GL', 'egl')

import mujoco
import numpy as np
import pytest

from gps_idg import envs
from gps_idg.envs import youbot as yb

FORWARD = np.array([-1.0, -1.0, 1.0, 1.0])  # wheel torque patterns (paper's wheel numbering)
SIDEWAYS = np.array([-1.0, 1.0, 1.0, -1.0])
ROTATION = np.array([1.0, 1.0, 1.0, 1.0])


def _geometric_wheel_speeds(q, qdot):
    """Wheel spin rates from the wheel layout alone: no slip along each roller axis.

    The contact point of wheel i moves with the hub velocity minus r phi'_i (n_i x z), n_i the
    spin axis; the roller lets it slide freely except along the roller axis e_i, so
    e_i . (v_hub - r phi'_i n_i x z) = 0.
    """
    theta = q[2]
    rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    out = np.empty(4)
    for i in range(4):
        p = rot @ yb.WHEEL_POSITIONS[i]
        v_hub = qdot[:2] + qdot[2] * np.array([-p[1], p[0]])
        n = rot @ yb.SPIN_AXES[i]
        e = rot @ yb.ROLLER_AXES[i]
        n_cross_z = np.array([n[1], -n[0]])
        out[i] = (e @ v_hub) / (yb.WHEEL_RADIUS * (e @ n_cross_z))
    return out


def test_constants_follow_the_reference():
    assert yb.M11 == pytest.approx(22 + 4 * (0.4 + 0.0152 / 0.05 ** 2))
    l = np.hypot(0.19, 0.145)
    zeta = np.pi / 4 - np.arctan2(0.145, 0.19)
    assert yb.M33 == pytest.approx(3.683 + 8 * (0.4 + 0.0152 / 0.05 ** 2) * l ** 2
                                   * np.sin(zeta) ** 2)
    assert yb.YAW_COLUMN == pytest.approx(-np.sqrt(2) * l * np.sin(zeta))
    assert yb.YAW_COLUMN == pytest.approx(-(0.19 - 0.145))


def test_mass_matrix_in_mujoco():
    env = envs.make('youbot')
    model, data = env.physics.model.ptr, env.physics.data.ptr
    rng = np.random.default_rng(0)
    for _ in range(3):
        env.set_state(np.concatenate([rng.uniform(-2, 2, 3), rng.standard_normal(3)]))
        mass = np.zeros((3, 3))
        mujoco.mj_fullM(model, data, mass)
        np.testing.assert_allclose(mass, yb.MASS_MATRIX, atol=1e-12)
        np.testing.assert_allclose(data.qfrc_bias, 0.0, atol=1e-12)  # C = 0, no gravity term


def test_B_agrees_with_wheel_speed_kinematics():
    rng = np.random.default_rng(1)
    for theta in rng.uniform(-np.pi, np.pi, 20):
        q = np.array([*rng.standard_normal(2), theta])
        qdot = rng.standard_normal(3)
        np.testing.assert_allclose(yb.wheel_speeds(q, qdot), _geometric_wheel_speeds(q, qdot),
                                   atol=1e-12)
        np.testing.assert_allclose(yb.wheel_speeds(q, qdot),
                                   yb.mecanum_matrix(theta) @ qdot / yb.WHEEL_RADIUS)
    h = 1e-6
    for theta in rng.uniform(-np.pi, np.pi, 5):
        fd = (yb.mecanum_matrix(theta + h) - yb.mecanum_matrix(theta - h)) / (2 * h)
        np.testing.assert_allclose(yb.mecanum_matrix_derivative(theta), fd, atol=1e-8)
    thetas = rng.uniform(-3, 3, (2, 3))
    assert yb.mecanum_matrix(thetas).shape == (2, 3, 4, 3)


def test_mujoco_transmission_is_B_and_conserves_power():
    """MuJoCo's actuator velocities are phi' = B q' / r, its forces B^T tau / r, and
    tau . phi' = Q . q' at random headings."""
    env = envs.make('youbot', friction=0.0)
    model, data = env.physics.model.ptr, env.physics.data.ptr
    rng = np.random.default_rng(2)
    for theta in rng.uniform(-np.pi, np.pi, 10):
        q = np.array([*rng.uniform(-1, 1, 2), theta])
        qdot = rng.standard_normal(3)
        tau = rng.uniform(-2, 2, 4)
        env.set_state(np.concatenate([q, qdot]))
        data.ctrl[:] = 0.0
        data.ctrl[:4] = tau
        mujoco.mj_forward(model, data)
        phi_dot = data.actuator_velocity[:4]
        np.testing.assert_allclose(phi_dot, _geometric_wheel_speeds(q, qdot), atol=1e-10)
        np.testing.assert_allclose(data.qfrc_actuator, yb.generalised_forces(theta, tau),
                                   atol=1e-10)
        assert tau @ phi_dot == pytest.approx(data.qfrc_actuator @ qdot, abs=1e-10)
        for group in ('', '_disturbance', '_friction'):
            ids = [model.actuator(f'{w}{group}').id for w in yb.WHEELS]
            np.testing.assert_allclose(data.actuator_velocity[ids], phi_dot, atol=1e-12)


@pytest.mark.parametrize('pattern, direction', [(FORWARD, 'forward'), (SIDEWAYS, 'sideways'),
                                                (ROTATION, 'rotation')])
@pytest.mark.parametrize('friction', [0.0, yb.WHEEL_FRICTION])
def test_wheel_torque_patterns_give_pure_motions(pattern, direction, friction):
    env = envs.make('youbot', friction=friction)
    theta0 = 0.4
    x = np.array([0.2, -0.1, theta0, 0, 0, 0])
    torque = 0.5  # (N m)
    steps = 10
    for _ in range(steps):
        x = env.step_state(x, torque * pattern)
    heading = np.array([np.cos(theta0), np.sin(theta0)])
    left = np.array([-np.sin(theta0), np.cos(theta0)])
    t = steps * env.dt
    if direction == 'rotation':
        np.testing.assert_allclose(x[[0, 1, 3, 4]], [0.2, -0.1, 0, 0], atol=1e-12)
        expected_rate = 4 * yb.YAW_COLUMN * torque / yb.WHEEL_RADIUS / yb.M33 * t
        assert np.sign(x[5]) == np.sign(expected_rate)
        if friction == 0.0:
            assert x[5] == pytest.approx(expected_rate, rel=1e-9)
    else:
        axis = heading if direction == 'forward' else left
        other = left if direction == 'forward' else heading
        assert x[2] == pytest.approx(theta0, abs=1e-12) and abs(x[5]) < 1e-12
        assert abs(x[3:5] @ other) < 1e-12 and x[3:5] @ axis > 0
        if friction == 0.0:
            assert x[3:5] @ axis == pytest.approx(4 * torque / yb.WHEEL_RADIUS / yb.M11 * t,
                                                  rel=1e-9)
    # mecanum kinematics: the wheel speeds follow the torque pattern
    phi_dot = yb.wheel_speeds(x[:3], x[3:])
    np.testing.assert_allclose(phi_dot / np.abs(phi_dot).max(), pattern, atol=1e-9)


def test_friction_decelerates_a_coasting_base():
    env = envs.make('youbot')
    free = envs.make('youbot', friction=0.0)
    x = np.array([0, 0, 0.3, 0.3 * np.cos(0.3), 0.3 * np.sin(0.3), 0])
    coast, glide = x.copy(), x.copy()
    speeds = [np.linalg.norm(x[3:5])]
    for _ in range(10):
        coast = env.step_state(coast, np.zeros(4))
        glide = free.step_state(glide, np.zeros(4))
        speeds.append(np.linalg.norm(coast[3:5]))
    np.testing.assert_allclose(glide[3:], x[3:], atol=1e-12)
    # four saturated wheels (|phi'| = 6 rad/s) resist with B^T S f: 4 f along the motion
    assert speeds[0] - speeds[-1] == pytest.approx(4 * yb.WHEEL_FRICTION / yb.M11 * 1.0, rel=0.01)
    assert np.all(np.diff(speeds) < 0)
    for _ in range(100):
        coast = env.step_state(coast, np.zeros(4))
    assert np.linalg.norm(coast[3:5]) < 0.02  # comes (nearly) to rest, never reverses
    assert coast[3:5] @ x[3:5] >= 0


def test_friction_feedback_jacobian():
    env = envs.make('youbot')
    model = env.physics.model.ptr
    data = mujoco.MjData(model)
    friction = env.physics.substep_feedback
    rng = np.random.default_rng(3)
    p = np.concatenate([rng.standard_normal(3), 0.05 * rng.standard_normal(3)])

    def ctrl(pp):
        data.qpos[:], data.qvel[:] = pp[:3], pp[3:]
        friction.apply(model, data)
        return data.ctrl[friction.indices].copy()

    fd = np.stack([(ctrl(p + 1e-7 * e) - ctrl(p - 1e-7 * e)) / 2e-7 for e in np.eye(6)], -1)
    ctrl(p)
    np.testing.assert_allclose(friction.jacobian(model, data), fd, atol=1e-7)
    np.testing.assert_allclose(ctrl(p), yb.friction_torques(yb.wheel_speeds(p[:3], p[3:])))


def test_make_model_writes_the_constants():
    env = envs.make('youbot', 4, friction=0.5, friction_smoothing=2.0)
    model = env.physics.model.ptr
    rows = yb.mecanum_matrix(0.0) / yb.WHEEL_RADIUS
    for i, wheel in enumerate(yb.WHEELS):
        for group in ('', '_disturbance', '_friction'):
            np.testing.assert_allclose(model.actuator(f'{wheel}{group}').gear,
                                       [rows[i, 0], rows[i, 1], 0, 0, 0, rows[i, 2]])
    np.testing.assert_allclose(model.geom('goal').pos[:2], yb.GOALS[4])
    np.testing.assert_allclose(model.numeric('wheel_friction').data, 0.5)
    assert env.physics.substep_feedback.smoothing == 2.0
    assert model.opt.timestep == pytest.approx(0.02) and env.n_sub_steps == 5


def test_conditions_and_goal_option():
    two = envs.make('youbot', 1)
    assert two.num_conditions == 2 and two.held_out_conditions == (2, 3, 4, 5)
    np.testing.assert_allclose(two.goal, [1.5, -1.5, 0])
    np.testing.assert_allclose(two.target_state, [1.5, -1.5, 0, 0, 0, 0])
    np.testing.assert_allclose(two.reset().observation['goal'], two.goal)
    np.testing.assert_allclose(two.x0, 0.0)  # centre of the arena, at rest
    assert yb.GOAL_NAMES[:2] == ('far-left', 'far-right') and yb.GOALS[0, 1] > 0
    four = envs.make('youbot', 3, conditions='four')
    assert four.num_conditions == 4 and four.held_out_conditions == (4, 5)
    custom = envs.make('youbot', goal=(-0.5, 1.0))
    np.testing.assert_allclose(custom.goal, [-0.5, 1.0, 0])
    xs = np.zeros((151, 6))
    xs[-1, :2] = (-0.5, 0.95)
    m = custom.metrics(xs)
    assert m['success'] and m['distance'] == pytest.approx(0.05)
    with pytest.raises(ValueError):
        envs.make('youbot', conditions='three')


def _drive_to_goal(env, omega=0.7):
    """World-frame PD force, mapped to wheel torques with the pseudo-inverse of B^T / r."""
    ts = env.reset()
    xs, us = [env.state()], []
    while not ts.last():
        x = xs[-1]
        force = yb.M11 * (omega ** 2 * (env.goal[:2] - x[:2]) - 2 * omega * x[3:5])
        torque_z = yb.M33 * (omega ** 2 * (0.0 - x[2]) - 2 * omega * x[5])
        q_des = np.array([*force, torque_z])
        tau = yb.WHEEL_RADIUS * np.linalg.pinv(yb.mecanum_matrix(x[2]).T) @ q_des
        u = np.clip(tau, -yb.TORQUE_LIMIT, yb.TORQUE_LIMIT)
        ts = env.step(u)
        xs.append(env.state())
        us.append(u)
    return np.array(xs), np.array(us)


@pytest.mark.parametrize('condition', range(4))
def test_goals_are_reachable_in_T_steps(condition):
    env = envs.make('youbot', condition, conditions='four')
    xs, us = _drive_to_goal(env)
    assert xs.shape == (env.T + 1, 6)
    m = env.metrics(xs)
    assert m['success'] and m['distance'] < yb.GOAL_RADIUS
    assert np.abs(us).max() < 0.5 * yb.TORQUE_LIMIT  # reasonable torques, well inside bounds
