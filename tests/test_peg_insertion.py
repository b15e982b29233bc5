"""Peg insertion: model facts, hole geometry, state layout, and a scripted insertion."""

import os

os.environ.setdefault('MUJOCO_GL', 'egl')

import mujoco
import numpy as np
import pytest

from gps_idg import envs
from gps_idg.envs import peg_insertion as pi

REFERENCE_JOINTS = {  # axis, range (None: unlimited), damping
    'shoulder_pan': ((0, 0, 1), (-2.2854, 1.7146), 10.0),
    'shoulder_lift': ((0, 1, 0), (-0.5236, 1.3963), 10.0),
    'upper_arm_roll': ((1, 0, 0), (-3.9, 0.8), 0.1),
    'elbow_flex': ((0, 1, 0), (-2.3213, 0.0), 1.0),
    'forearm_roll': ((1, 0, 0), None, 0.1),
    'wrist_flex': ((0, 1, 0), (-2.094, 0.0), 0.1),
    'wrist_roll': ((1, 0, 0), None, 0.1),
}


@pytest.fixture(scope='module')
def env():
    return envs.make('peg_insertion', 0)


def _geom(model, name):
    return model.geom(name)


# ------------------------------------------------------------------------ model facts
def test_model_facts(env):
    model = env.physics.model.ptr
    assert model.opt.timestep == pytest.approx(0.01)
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
    np.testing.assert_array_equal(model.opt.gravity, 0.0)
    assert env.n_sub_steps == 5 and env.T == 100
    for i, (name, (axis, limits, damping)) in enumerate(REFERENCE_JOINTS.items()):
        joint = model.joint(name)
        assert joint.id == i and model.jnt_type[i] == mujoco.mjtJoint.mjJNT_HINGE
        np.testing.assert_allclose(joint.axis, axis)
        assert bool(joint.limited[0]) == (limits is not None)
        if limits is not None:
            np.testing.assert_allclose(joint.range, limits)
        assert model.dof_damping[i] == pytest.approx(damping)
        assert model.dof_armature[i] == pytest.approx(0.04)
        # the action motor and the disturbance motor both drive joint i
        for actuator, limited in ((name, True), (f'{name}_disturbance', False)):
            act = model.actuator(actuator)
            assert act.trnid[0] == i and act.gear[0] == 1.0
            assert bool(act.ctrllimited[0]) == limited
        np.testing.assert_allclose(model.actuator(name).ctrlrange, (-100, 100))
    # link lengths: elbow 0.4 m past the shoulder, wrist 0.321 m past the elbow, tool 0.18 m
    assert model.nu == 14 and env.physics.substep_feedback.indices.size == 0  # it sets no control
    np.testing.assert_allclose(model.body('elbow_flex_link').pos, (0.4, 0, 0))
    np.testing.assert_allclose(model.body('wrist_flex_link').pos, (0.321, 0, 0))
    np.testing.assert_allclose(model.body('tool_frame').pos, (0.18, 0, 0))
    # peg: 0.30 m cylinder, radius 0.028 m, density 2000 kg/m^3, its ends are the EE sites
    peg = _geom(model, 'peg')
    np.testing.assert_allclose(peg.size[:2], (pi.PEG_RADIUS, pi.PEG_LENGTH / 2))
    expected_mass = 2000.0 * np.pi * pi.PEG_RADIUS ** 2 * pi.PEG_LENGTH
    assert model.body('tool_frame').mass[0] == pytest.approx(expected_mass)
    np.testing.assert_allclose(model.site('peg_bottom').pos, (0, 0, -0.15))
    np.testing.assert_allclose(model.site('peg_top').pos, (0, 0, 0.15))


# ------------------------------------------------------------------------ fast motion
def _native(env, x, us):
    """The trajectory [qpos, qvel] of MuJoCo's own mj_step on the same model: one 0.01 s RK4
    step per physics step, whatever the speed (the integration before the subdivided steps)."""
    model = env.physics.model.ptr
    data = mujoco.MjData(model)
    data.qpos[:], data.qvel[:] = x[:7], x[7:14]
    out = []
    for u in us:
        data.ctrl[:] = 0.0
        data.ctrl[:7] = u
        mujoco.mj_step(model, data, env.n_sub_steps)
        out.append(np.concatenate([data.qpos, data.qvel]))
    return np.array(out), data


def test_motion_below_150_rad_s_is_mujocos_own_step_to_the_last_bit(env):
    """Below 1.5 rad per RK4 step (150 rad/s) on every joint, step_state is MuJoCo's own single
    0.01 s RK4 step, bit for bit, on trajectories of random torques up to a fifth of the range
    (joint speeds up to about 90 rad/s, so the comparison is not vacuous)."""
    rng = np.random.default_rng(4)
    fastest = 0.0
    for scale in (0.02, 0.2):
        us = scale * rng.uniform(-100, 100, (60, 7))
        x, ours = env.x0, []
        for u in us:
            x = env.step_state(x, u)
            ours.append(x[:14])
        ours = np.array(ours)
        assert np.abs(ours[:, 7:]).max() < 150.0
        np.testing.assert_array_equal(ours, _native(env, env.x0, us)[0])
        fastest = max(fastest, np.abs(ours[:, 7:]).max())
    assert fastest > 50.0


def test_fast_motion_is_integrated_in_shorter_rk4_steps(env):
    """From 150 rad/s on, a physics step is n = ceil(max |qdot| dt / 1.5 rad) RK4 steps of
    dt / n: at 400 rad/s on the wrist roll, three steps of dt / 3; the timestep is restored."""
    substeps = env.physics.substep_feedback
    model = env.physics.model.ptr
    x = env.x0.copy()
    x[13] = 400.0  # wrist roll
    data = mujoco.MjData(model)
    data.qpos[:], data.qvel[:] = x[:7], x[7:14]
    assert substeps.substeps(model, data) == 3
    data.qvel[6] = 149.0
    assert substeps.substeps(model, data) == 1
    data.qvel[6] = -151.0
    assert substeps.substeps(model, data) == 2
    u = np.full(7, 30.0)
    got = env.step_state(x, u)
    assert model.opt.timestep == 0.01
    # the same by hand: MuJoCo's RK4 with the timestep divided, the rule evaluated per step
    data.qpos[:], data.qvel[:] = x[:7], x[7:14]
    data.ctrl[:] = 0.0
    data.ctrl[:7] = u
    counts = []
    for _ in range(env.n_sub_steps):
        n = int(np.ceil(np.abs(data.qvel).max() * 0.01 / pi.MAX_TURN_PER_STEP))
        counts.append(n)
        model.opt.timestep = 0.01 / n
        mujoco.mj_step(model, data, n)
        model.opt.timestep = 0.01
    np.testing.assert_array_equal(got[:14], np.concatenate([data.qpos, data.qvel]))
    assert counts[0] == 3


def test_held_maximum_torque_diverges_in_single_steps_and_not_in_short_ones():
    """The full torque held on every joint: with one 0.01 s RK4 step per physics step the roll
    joints spin up to several radians per step and MuJoCo raises its instability warning within
    20 control steps (the old divergence); integrated in shorter steps the episode stays finite,
    with the wrist near tau / damping = 1000 rad/s."""
    env = envs.make('peg_insertion', 2)
    for u in (np.full(7, 100.0), np.full(7, -100.0)):
        _, data = _native(env, env.x0, np.tile(u, (20, 1)))
        assert data.warning.number.sum() > 0
        x, fastest = env.x0, 0.0
        for _ in range(env.T):
            x = env.step_state(x, u)
            fastest = max(fastest, np.abs(x[7:14]).max())
        assert np.all(np.isfinite(x)) and fastest > 500.0


def test_only_the_peg_collides(env):
    model = env.physics.model.ptr
    peg = _geom(model, 'peg').id
    pairs = 0
    for a in range(model.ngeom):
        for b in range(a + 1, model.ngeom):
            if model.geom_bodyid[a] == model.geom_bodyid[b]:
                continue
            if (model.geom_contype[a] & model.geom_conaffinity[b]
                    or model.geom_contype[b] & model.geom_conaffinity[a]):
                assert peg in (a, b)
                pairs += 1
    assert pairs == 9  # 4 table slabs, the hole floor, 4 guide plates


@pytest.mark.parametrize('condition', range(8))
def test_conditions_move_the_arm_base_only(condition):
    env = envs.make('peg_insertion', condition)
    assert env.num_conditions == 4 and env.held_out_conditions == (4, 5, 6, 7)
    env.reset()
    base = env.physics.named.data.xpos['arm_base']
    np.testing.assert_allclose(base, [*pi.BASE_OFFSETS[condition] + (0, -0.188), 0])
    np.testing.assert_allclose(env.state()[:7], pi.X0_JOINTS)
    np.testing.assert_allclose(env.physics.named.data.site_xpos['target_bottom'],
                               pi.EE_TARGET[:3])
    assert env.physics.data.ncon == 0  # the peg starts clear of the table
    if condition < 4:
        np.testing.assert_allclose(np.abs(pi.BASE_OFFSETS[condition]), 0.08)
    custom = envs.make('peg_insertion', base_offset=(0.01, -0.02))
    np.testing.assert_allclose(custom.base_offset, (0.01, -0.02))


# ------------------------------------------------------------------------ hole geometry
def _box_extent(model, name):
    """Axis-aligned extent (lo, hi) [2, 3] of an untilted box geom."""
    geom = _geom(model, name)
    return np.stack([geom.pos - geom.size, geom.pos + geom.size])


def test_hole_position_depth_and_walls(env):
    model = env.physics.model.ptr
    px, nx = _box_extent(model, 'table_px'), _box_extent(model, 'table_nx')
    py, ny = _box_extent(model, 'table_py'), _box_extent(model, 'table_ny')
    floor = _box_extent(model, 'hole_floor')
    # the four slabs frame a 0.066 m square around (0, 0.3)
    assert px[0, 0] == pytest.approx(0.033) and nx[1, 0] == pytest.approx(-0.033)
    assert py[0, 1] == pytest.approx(0.333) and ny[1, 1] == pytest.approx(0.267)
    hole_x = (nx[1, 0] + px[0, 0]) / 2, px[0, 0] - nx[1, 0]
    hole_y = (ny[1, 1] + py[0, 1]) / 2, py[0, 1] - ny[1, 1]
    np.testing.assert_allclose([hole_x[0], hole_y[0]], pi.HOLE_CENTRE, atol=1e-12)
    np.testing.assert_allclose([hole_x[1], hole_y[1]], pi.HOLE_SIZE)
    # the y slabs close the gap between the x slabs exactly
    np.testing.assert_allclose(py[:, 0], [-0.033, 0.033])
    np.testing.assert_allclose(ny[:, 0], [-0.033, 0.033])
    for slab in (px, nx, py, ny):
        np.testing.assert_allclose(slab[:, 2], [pi.HOLE_FLOOR_Z, pi.TABLE_TOP_Z])
    assert floor[1, 2] == pytest.approx(pi.HOLE_FLOOR_Z)
    assert pi.TABLE_TOP_Z - pi.HOLE_FLOOR_Z == pytest.approx(0.10)
    # targets: peg upright on the hole floor
    np.testing.assert_allclose(pi.EE_TARGET[:3], [*pi.HOLE_CENTRE, pi.HOLE_FLOOR_Z])
    np.testing.assert_allclose(pi.EE_TARGET[3:] - pi.EE_TARGET[:3], [0, 0, pi.PEG_LENGTH])


def _peg_contacts(env, bottom_xy, bottom_z=-0.499):
    """Names of the geoms the upright peg touches with its bottom at (x, y, z)."""
    targets = np.array([*bottom_xy, bottom_z, *bottom_xy, bottom_z + pi.PEG_LENGTH])
    q = pi.inverse_kinematics(env, targets, iterations=400, tol=1e-9)
    env.set_state(np.concatenate([q, np.zeros(7)]))
    np.testing.assert_allclose(env.state()[pi.EE_POINTS], targets, atol=1e-7)
    data, model = env.physics.data.ptr, env.physics.model.ptr
    names = set()
    for contact in data.contact[:data.ncon]:
        if contact.dist < 0:
            names.update(model.geom(g).name for g in (contact.geom1, contact.geom2))
    return names - {'peg'}


def test_guide_plates_leave_3mm_clearance(env):
    """Upright peg at the floor: free with 2.5 mm offset, touching the plate at 3.5 mm."""
    centre = pi.HOLE_CENTRE
    assert _peg_contacts(env, centre) == set()
    for axis, plate in ((0, 'px'), (1, 'py')):
        for sign, side in ((1, 'p'), (-1, 'n')):
            offset = np.zeros(2)
            offset[axis] = sign * 0.0025
            assert _peg_contacts(env, centre + offset) == set()
            offset[axis] = sign * 0.0035
            assert _peg_contacts(env, centre + offset) == {f'guide_{side}{plate[1]}'}
    # funnel: 8 cm up the plates the same 3.5 mm offset is free (plates tilt 0.05 rad outwards)
    assert _peg_contacts(env, centre + (0.0035, 0), bottom_z=-0.42) == set()
    # and the peg at the hole floor touches the floor when pushed 1 mm into it
    assert _peg_contacts(env, centre, bottom_z=-0.501) == {'hole_floor'}


# ------------------------------------------------------------------------ GPS state
def test_state_layout_and_jacobian(env):
    rng = np.random.default_rng(0)
    p = np.concatenate([pi.X0_JOINTS + 0.1 * rng.standard_normal(7), rng.standard_normal(7)])
    env.set_state(p)
    x = env.state()
    assert x.shape == (26,)
    np.testing.assert_array_equal(x[:14], p)
    named = env.physics.named.data
    np.testing.assert_allclose(x[14:17], named.site_xpos['peg_bottom'])
    np.testing.assert_allclose(x[17:20], named.site_xpos['peg_top'])
    np.testing.assert_allclose(env.ee_points(x), x[env.ee_slice])
    # peg points stay 0.30 m apart; their velocities are the time derivative of the points
    assert np.linalg.norm(x[17:20] - x[14:17]) == pytest.approx(pi.PEG_LENGTH)
    h = 1e-6
    ahead = p.copy()
    ahead[:7] += h * p[7:]
    env.set_state(ahead)
    np.testing.assert_allclose((env.state()[14:20] - x[14:20]) / h, x[20:26], atol=1e-5)
    # dx_dp against central differences of the whole state map
    lin = env.linearize(x[None], np.zeros((1, 7)))
    fd = np.empty((26, 14))
    for i in range(14):
        dp = np.zeros(14)
        dp[i] = 1e-6
        env.set_state(p + dp)
        plus = env.state()
        env.set_state(p - dp)
        fd[:, i] = (plus - env.state()) / 2e-6
    np.testing.assert_allclose(lin.dx_dp[0], fd, atol=1e-6)
    np.testing.assert_allclose(env.ee_target, [0, 0.3, -0.5, 0, 0.3, -0.2])


def test_metrics_on_the_peg_bottom(env):
    xs = np.broadcast_to(env.x0, (env.T + 1, 26)).copy()
    xs[50, 14:17] = pi.EE_TARGET[:3] + (0.05, 0, 0)
    xs[-1, 14:17] = pi.EE_TARGET[:3] + (0, 0.04, 0)
    m = env.metrics(xs)
    assert m['distance'] == pytest.approx(0.04) and m['min_distance'] == pytest.approx(0.04)
    assert m['success'] and m['success_closest']
    strict = envs.make('peg_insertion', success_threshold=0.03)
    assert not strict.metrics(xs)['success']


# ------------------------------------------------------------------------ solvability
def _scripted_insertion(env, target_xy=pi.HOLE_CENTRE, omega=5.0):
    """Joint PD (scaled by the mass matrix) along IK waypoints: above the hole, then down."""
    zs = np.linspace(-0.30, -0.50, 21)  # peg-bottom heights of the waypoints (m)
    waypoints, q = [], pi.X0_JOINTS
    for z in zs:
        q = pi.inverse_kinematics(env, np.array([*target_xy, z, *target_xy, z + 0.3]), q)
        waypoints.append(q)
    waypoints = np.array(waypoints)
    t_move, t_down = 1.5, 3.0  # (s) reach the first waypoint, then descend

    def reference(t):
        if t < t_move:
            s = t / t_move
            s = 10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5
            return pi.X0_JOINTS + s * (waypoints[0] - pi.X0_JOINTS)
        f = min(1.0, (t - t_move) / t_down) * (len(zs) - 1)
        i = min(int(f), len(zs) - 2)
        return waypoints[i] + (f - i) * (waypoints[i + 1] - waypoints[i])

    model, data = env.physics.model.ptr, env.physics.data.ptr
    mass = np.zeros((7, 7))
    env.reset()
    xs = [env.state()]
    for t in range(env.T):
        q, qd = xs[-1][:7], xs[-1][7:14]
        q_ref = reference(t * env.dt)
        qd_ref = (reference((t + 1) * env.dt) - q_ref) / env.dt
        mujoco.mj_fullM(model, data, mass)
        u = mass @ (omega ** 2 * (q_ref - q) + 2 * omega * (qd_ref - qd))
        u += model.dof_damping * qd
        env.step(np.clip(u, -100, 100))
        xs.append(env.state())
    return np.array(xs)


@pytest.mark.parametrize('condition', range(4))
def test_scripted_controller_inserts_the_peg(condition):
    env = envs.make('peg_insertion', condition)
    xs = _scripted_insertion(env)
    m = env.metrics(xs)
    assert m['distance'] < 0.02 and m['success']
    assert xs[-1, 16] < pi.TABLE_TOP_Z - 0.09  # the bottom is down in the hole
    top = xs[-1, 17:20]
    np.testing.assert_allclose(top, pi.EE_TARGET[3:], atol=0.02)


def test_misaligned_peg_is_stopped_by_the_table():
    env = envs.make('peg_insertion', 0)
    xs = _scripted_insertion(env, target_xy=pi.HOLE_CENTRE + (0.06, 0.0))
    assert xs[:, 16].min() > pi.TABLE_TOP_Z - 0.01  # never below the table top
    assert not env.metrics(xs)['success']
