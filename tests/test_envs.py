"""Contract tests shared by every gps_idg task: dm_env conformance, state, disturbance, derivatives."""

import os

os.environ.setdefault('MUJOCO_GL', 'egl')  # headless rendering; must precede dm_control's import

import unittest

import dm_env
import mujoco
import numpy as np
import pytest
from dm_control.rl import control
from dm_env import specs, test_utils

from gps_idg import envs
from gps_idg.envs import derivatives, peg_insertion, youbot

TASKS = ('peg_insertion', 'youbot')
# Action sequences of the conformance suite: `random` draws every action uniformly from the whole
# action_spec(); `default` is dm_env's own sequence (20 steps of spec.generate_value(), the
# minimum); `minimum` and `maximum` hold that end of the range for T + 3 steps (across an
# episode end). Integrated in single 0.01 s RK4 steps whatever the speed, 20 steps of the peg's
# minimum made its physics diverge after 7 control steps (mjWARN_BADQVEL), the maximum after 16
# (docs/envs.md).
SEQUENCES = ('random', 'default', 'minimum', 'maximum')


def _conditions(name):
    env = envs.make(name)
    return list(range(env.num_conditions)) + list(env.held_out_conditions)


def _conformance_case(name, condition, options, sequence):
    class Case(test_utils.EnvironmentTestMixin, unittest.TestCase):
        def make_object_under_test(self):
            return envs.make(name, condition, seed=0, **options)

        def make_action_sequence(self):
            if sequence == 'default':
                yield from super().make_action_sequence()
                return
            spec = self.environment.action_spec()
            rng = np.random.default_rng(condition)
            for _ in range(self.environment.T + 3):  # crosses an episode end
                if sequence == 'random':
                    yield rng.uniform(spec.minimum, spec.maximum)
                else:
                    yield np.array(spec.minimum if sequence == 'minimum' else spec.maximum)

    Case.__name__ = f'TestConformance_{name}_{condition}_{sequence}{"_" if options else ""}' + '_'.join(
        f'{k}_{v}' for k, v in options.items())
    Case.__qualname__ = Case.__name__
    return Case


for _sequence in SEQUENCES:
    for _name in TASKS:
        for _condition in _conditions(_name):
            _case = _conformance_case(_name, _condition, {}, _sequence)
            globals()[_case.__name__] = _case
    _case = _conformance_case('youbot', 3, {'conditions': 'four'}, _sequence)
    globals()[_case.__name__] = _case
del _case


def test_default_conformance_sequence_is_the_minimum():
    """dm_env's own sequence holds spec.generate_value(), the minimum torque of every joint."""
    for name in TASKS:
        case = _conformance_case(name, 0, {}, 'default')('test_reset')
        case.setUp()
        actions = list(case.make_action_sequence())
        case.tearDown()
        spec = envs.make(name).action_spec()
        assert len(actions) == 20
        for a in actions:
            np.testing.assert_array_equal(a, spec.minimum)


# ------------------------------------------------------------------------ helpers
def _random_state(env, rng):
    """A state away from contacts and limits: x0 plus small joint noise and random rates."""
    p = env.x0[:env.physics_dim].copy()
    nq = env.physics.model.nq
    p[:nq] += 0.05 * rng.standard_normal(nq)
    p[nq:] = 0.3 * rng.standard_normal(nq)
    env.set_state(p)
    return env.state()


def _random_action(env, rng, scale=0.3):
    spec = env.action_spec()
    return scale * rng.uniform(spec.minimum, spec.maximum)


# ------------------------------------------------------------------------ registry and sizes
def test_registry():
    assert envs.names() == ['peg_insertion', 'youbot']
    with pytest.raises(ValueError, match='unknown task'):
        envs.make('cartpole')
    with pytest.raises(ValueError):
        envs.make('peg_insertion', condition=8)
    with pytest.raises(TypeError):
        envs.make('youbot', not_an_option=1)


@pytest.mark.parametrize('name, dX, dU, dV, T, dt, num', [
    ('peg_insertion', 26, 7, 7, 100, 0.05, 4),
    ('youbot', 6, 4, 4, 150, 0.1, 2),
])
def test_sizes_and_specs(name, dX, dU, dV, T, dt, num):
    env = envs.make(name)
    assert isinstance(env, control.Environment) and isinstance(env, envs.GpsEnvironment)
    assert (env.dX, env.dU, env.dV, env.T, env.num_conditions) == (dX, dU, dV, T, num)
    assert env.dt == pytest.approx(dt)
    assert env.control_timestep() == pytest.approx(dt)
    model = env.physics.model
    assert env.physics_dim == model.nq + model.nv
    assert set(env.held_out_conditions).isdisjoint(range(num)) and env.held_out_conditions
    assert env.x0.shape == (dX,)
    spec = env.action_spec()
    assert isinstance(spec, specs.BoundedArray) and spec.shape == (dU,)
    assert np.all(spec.minimum < 0) and np.all(spec.maximum > 0)
    assert env.disturbance_spec().shape == (dV,)
    ts = env.reset()
    np.testing.assert_allclose(env.state(), env.x0)
    np.testing.assert_allclose(np.concatenate([ts.observation[k] for k in ts.observation])[:dX],
                               env.x0)


@pytest.mark.parametrize('name', TASKS)
def test_episode_has_T_steps(name):
    env = envs.make(name)
    ts = env.reset()
    steps = 0
    while not ts.last():
        ts = env.step(np.zeros(env.dU))
        steps += 1
    assert steps == env.T


# ------------------------------------------------------------------------ determinism and state
@pytest.mark.parametrize('name', TASKS)
def test_same_seed_same_trajectory(name):
    def run(seed):
        env = envs.make(name, 1, seed=seed, init_noise=0.05)
        rng = np.random.default_rng(7)
        out = []
        for _ in range(2):  # two episodes: the reset noise keeps being drawn from the seed
            env.reset()
            out.append(env.state())
            for _ in range(15):
                env.step(_random_action(env, rng, 1.0), 0.1 * rng.standard_normal(env.dV))
                out.append(env.state())
        return np.array(out)

    a, b, c = run(3), run(3), run(4)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a[0], c[0])
    assert not np.allclose(a[0], a[16])  # the second episode starts from a new draw


@pytest.mark.parametrize('name', TASKS)
def test_step_state_matches_step(name):
    env = envs.make(name, 0)
    rng = np.random.default_rng(0)
    env.reset()
    for _ in range(10):
        x = env.state()
        u, v = _random_action(env, rng), 0.1 * rng.standard_normal(env.dV)
        predicted = env.step_state(x, u, v)
        env.step(u, v)
        np.testing.assert_allclose(env.state(), predicted, rtol=0, atol=1e-12)
    # step_state leaves the episode alone and is batched over leading axes
    before = env.state()
    xs = np.stack([before, env.x0])
    us = np.stack([_random_action(env, rng) for _ in range(2)])
    batch = env.step_state(xs, us)
    np.testing.assert_array_equal(env.state(), before)
    for i in range(2):
        np.testing.assert_allclose(batch[i], env.step_state(xs[i], us[i]), atol=1e-12)


@pytest.mark.parametrize('name', TASKS)
def test_set_state_recomputes_derived_entries(name):
    env = envs.make(name)
    rng = np.random.default_rng(1)
    x = _random_state(env, rng)
    garbage = x.copy()
    garbage[env.physics_dim:] = 123.0
    env.set_state(garbage)
    np.testing.assert_allclose(env.state(), x, atol=1e-12)
    with pytest.raises(ValueError):
        env.set_state(np.zeros(env.dX + 1))


# ------------------------------------------------------------------------ extreme actions
@pytest.mark.parametrize('name', TASKS)
def test_held_extreme_actions_stay_finite(name):
    """Any action inside action_spec() held for a full episode keeps the simulation finite: both
    ends of the range and random corners of it, on every condition, through step_state and
    (for the two ends) dm_env's step."""
    rng = np.random.default_rng(11)
    for condition in _conditions(name):
        env = envs.make(name, condition)
        spec = env.action_spec()
        corners = [spec.minimum, spec.maximum] + [
            np.where(rng.random(env.dU) < 0.5, spec.minimum, spec.maximum) for _ in range(6)]
        for i, u in enumerate(corners):
            x = env.x0
            for _ in range(env.T):
                x = env.step_state(x, u)  # raises PhysicsError on a MuJoCo warning
                assert np.all(np.isfinite(x))
            if i < 2:
                env.reset()
                for _ in range(env.T):
                    ts = env.step(u)
                assert ts.last()
                np.testing.assert_array_equal(env.state(), x)  # step and step_state agree


@pytest.mark.parametrize('name', TASKS)
def test_step_state_reports_divergence_as_step_does(name):
    """A diverging step (here a huge disturbance, which is not bounded) raises dm-control's
    PhysicsError from step_state and linearize as from step, instead of returning the rest
    state MuJoCo resets to; a non-finite state does too; the next step is unaffected."""
    env = envs.make(name)
    x, u = env.x0, np.zeros(env.dU)
    v = np.full(env.dV, 1e12)
    env.reset()
    with pytest.raises(control.PhysicsError, match='mjWARN_BAD'):
        env.step(u, v)
    with pytest.raises(control.PhysicsError, match='mjWARN_BAD'):
        env.step_state(x, u, v)
    with pytest.raises(control.PhysicsError, match='mjWARN_BAD'):
        env.step_state(np.stack([x, x]), u, np.stack([np.zeros(env.dV), v]))
    with pytest.raises(control.PhysicsError, match='mjWARN_BAD'):
        env.linearize(x[None], u[None], v[None])
    bad = x.copy()
    bad[0] = np.nan
    with pytest.raises(control.PhysicsError):
        env.step_state(bad, u)
    # the counters are cleared per step: an ordinary step afterwards is the same as on a fresh env
    np.testing.assert_array_equal(env.step_state(x, u), envs.make(name).step_state(x, u))


# ------------------------------------------------------------------------ disturbance
@pytest.mark.parametrize('name', TASKS)
def test_disturbance_channel(name):
    env = envs.make(name)
    rng = np.random.default_rng(2)
    x = _random_state(env, rng)
    u = _random_action(env, rng)
    v = 0.2 * _random_action(env, rng)
    nominal = env.step_state(x, u)
    np.testing.assert_array_equal(env.step_state(x, u, np.zeros(env.dV)), nominal)
    disturbed = env.step_state(x, u, v)
    assert np.linalg.norm(disturbed - nominal) > 1e-4
    # v acts through the same transmission as u: adding it to the action is the same
    # (u + v stays inside the action bounds here).
    np.testing.assert_allclose(disturbed, env.step_state(x, u + v), atol=1e-10)

    # Through dm_env: v = 0 is the nominal system, v != 0 changes the trajectory, and the
    # disturbance lasts one control step only.
    def run(vs):
        env.reset()
        out = []
        for t in range(8):
            env.step(np.full(env.dU, 0.2) * env.action_spec().maximum, vs[t])
            out.append(env.state())
        return np.array(out)

    zero = run([None] * 8)
    np.testing.assert_array_equal(run([np.zeros(env.dV)] * 8), zero)
    kicked = run([v] + [None] * 7)
    assert np.linalg.norm(kicked[0] - zero[0]) > 1e-4
    assert not np.any(env.physics.data.ctrl[env.dU:env.dU + env.dV])
    with pytest.raises(ValueError):
        env.step(np.zeros(env.dU), np.zeros(env.dV + 1))


# ------------------------------------------------------------------------ derivatives
@pytest.mark.parametrize('name', TASKS)
def test_linearize_is_first_order_accurate(name):
    """||f(x+e dx, u+e du, v+e dv) - f - J [dx; du; dv] e|| shrinks as e^2 (halving e: / 4)."""
    env = envs.make(name)
    rng = np.random.default_rng(3)
    x = _random_state(env, rng)
    u = _random_action(env, rng)
    v = 0.1 * _random_action(env, rng)
    lin = env.linearize(x[None], u[None], v[None])
    dP = env.physics_dim
    dx = np.zeros(env.dX)
    dx[:dP] = rng.standard_normal(dP)
    du, dv = rng.standard_normal(env.dU), rng.standard_normal(env.dV)
    nominal = env.step_state(x, u, v)
    np.testing.assert_allclose(lin.x_next[0], nominal, atol=1e-12)
    errors = []
    for eps in (1e-2, 5e-3, 2.5e-3):
        actual = env.step_state(x + eps * dx, u + eps * du, v + eps * dv) - nominal
        linear = eps * (lin.dfdx_full[0] @ dx + lin.dfdu_full[0] @ du + lin.dfdv_full[0] @ dv)
        errors.append(np.linalg.norm(actual - linear))
        assert errors[-1] < 0.05 * np.linalg.norm(actual)
        # the physics-state Jacobians predict the physics part just as well
        linear_p = eps * (lin.dfdx[0] @ dx[:dP] + lin.dfdu[0] @ du + lin.dfdv[0] @ dv)
        assert np.linalg.norm(actual[:dP] - linear_p) <= errors[-1] + 1e-12
    ratios = np.array(errors[:-1]) / np.array(errors[1:])
    assert np.all((ratios > 3.0) & (ratios < 5.0)), ratios


@pytest.mark.parametrize('name', TASKS)
def test_linearize_batch_and_affine_term(name):
    env = envs.make(name)
    rng = np.random.default_rng(4)
    xs = np.stack([np.stack([_random_state(env, rng) for _ in range(3)]) for _ in range(2)])
    us = np.stack([np.stack([_random_action(env, rng) for _ in range(3)]) for _ in range(2)])
    lin = env.linearize(xs, us)
    dX, dP, dU, dV = env.dX, env.physics_dim, env.dU, env.dV
    assert lin.dfdx.shape == (2, 3, dP, dP) and lin.dfdu.shape == (2, 3, dP, dU)
    assert lin.dfdv.shape == (2, 3, dP, dV) and lin.dx_dp.shape == (2, 3, dX, dP)
    assert lin.dfdx_full.shape == (2, 3, dX, dX) and lin.fc_full.shape == (2, 3, dX)
    # vs=None is the zero disturbance; the affine model reproduces the simulated next state
    zero = env.linearize(xs[0, :1], us[0, :1], np.zeros((1, dV)))
    np.testing.assert_allclose(zero.dfdx[0], lin.dfdx[0, 0], atol=1e-12)
    x_full = xs.copy()
    x_full[..., dP:] = 0.0
    predicted = (np.einsum('...ij,...j', lin.dfdx_full, x_full)
                 + np.einsum('...ij,...j', lin.dfdu_full, us) + lin.fc_full)
    np.testing.assert_allclose(predicted, lin.x_next, atol=1e-9)
    np.testing.assert_allclose(lin.x_next, env.step_state(xs, us), atol=1e-12)
    # the full-state Jacobians chain the physics ones through dx_dp at the next state
    np.testing.assert_allclose(lin.dfdx_full[..., :dP, :dP], lin.dfdx, atol=1e-12)
    np.testing.assert_array_equal(lin.dfdx_full[..., dP:], 0.0)
    np.testing.assert_array_equal(lin.dx_dp[..., :dP, :], np.broadcast_to(np.eye(dP),
                                                                           (2, 3, dP, dP)))


def test_fd_routes_agree_and_rk4_is_refused():
    """Chained mjd_transitionFD (+ friction feedback) equals FD of the whole control step."""
    env = envs.make('youbot')
    rng = np.random.default_rng(5)
    model = env.physics.model.ptr
    data = mujoco.MjData(model)
    feedback = env.physics.substep_feedback
    p = np.concatenate([rng.standard_normal(3), 0.5 * rng.standard_normal(3)])
    ctrl = np.zeros(model.nu)
    ctrl[:8] = rng.uniform(-1, 1, 8)
    chained = derivatives.chained_transition_fd(model, data, p, ctrl, env.n_sub_steps,
                                                feedback=feedback)
    whole = derivatives.control_step_fd(model, data, p, ctrl, env.n_sub_steps, centered=True,
                                        feedback=feedback)
    np.testing.assert_allclose(chained.p_next, whole.p_next, atol=1e-12)
    np.testing.assert_allclose(chained.A, whole.A, atol=1e-6)
    np.testing.assert_allclose(chained.B[:, :8], whole.B[:, :8], atol=1e-6)
    # without the friction term the chain would miss the velocity dependence of friction
    plain = derivatives.chained_transition_fd(model, data, p, ctrl, env.n_sub_steps)
    assert np.abs(plain.A - whole.A).max() > 1e-4
    peg = envs.make('peg_insertion')
    with pytest.raises(ValueError, match='RK4'):
        derivatives.chained_transition_fd(peg.physics.model.ptr,
                                          mujoco.MjData(peg.physics.model.ptr),
                                          np.zeros(14), np.zeros(14), 5)


# ------------------------------------------------------------------------ metrics, rendering
@pytest.mark.parametrize('name', TASKS)
def test_metrics_shapes(name):
    env = envs.make(name)
    xs = np.broadcast_to(env.x0, (2, 3, env.T + 1, env.dX))
    m = env.metrics(xs)
    for key in ('distance', 'min_distance', 'success'):
        assert m[key].shape == (2, 3)
    assert m['success'].dtype == bool and not m['success'].any()
    assert np.all(m['min_distance'] <= m['distance'])
    with pytest.raises(ValueError):
        env.metrics(np.zeros((3, env.dX + 1)))


@pytest.mark.parametrize('name', TASKS)
def test_render_returns_a_frame(name):
    env = envs.make(name)
    env.reset()
    frame = env.render(height=60, width=80)
    assert frame.shape == (60, 80, 3) and frame.dtype == np.uint8
    assert frame.std() > 5.0  # an actual image, not a blank buffer
    cameras = [env.physics.model.id2name(i, 'camera') for i in range(env.physics.model.ncam)]
    for camera in cameras:
        assert env.render(height=30, width=40, camera_id=camera).shape == (30, 40, 3)


def test_timestep_type_is_dm_env():
    env = envs.make('youbot')
    assert env.step(np.zeros(4)).step_type is dm_env.StepType.FIRST
    ts = env.step(np.zeros(4))
    assert ts.step_type is dm_env.StepType.MID and isinstance(ts.reward, float)
    assert set(ts.observation) == {'pose', 'velocity', 'goal'}
    assert set(envs.make('peg_insertion').reset().observation) == {
        'joint_angles', 'joint_velocities', 'ee_points', 'ee_velocities'}
    assert peg_insertion.PegInsertion.state_dim == 26 and youbot.Youbot.state_dim == 6
