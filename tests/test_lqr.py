"""Tests for gps_idg.maths.lqr against analytic and independent answers."""

import numpy as np
import pytest
import scipy.linalg as sl

from gps_idg.maths import reference
from gps_idg.maths.backward import BACKENDS
from gps_idg.maths.lqr import (
    LinearGaussianGains,
    forward_gaussian,
    lqr_backward,
    traj_kl,
    traj_kl_closed_form,
)


def random_lq(rng, lead, T, dX, dU, scale=0.4):
    """Random time-varying LQ problem with PD cost Hessians."""
    dXU = dX + dU
    Fm = rng.normal(size=lead + (T, dX, dXU)) * scale
    Fm[..., :dX] += np.eye(dX)
    fv = rng.normal(size=lead + (T, dX)) * 0.1
    W = rng.normal(size=lead + (T, dXU, dXU))
    Cm = W @ np.swapaxes(W, -1, -2) / dXU + 0.1 * np.eye(dXU)
    cv = rng.normal(size=lead + (T, dXU))
    return Fm, fv, Cm, cv


def rollout_cost(Fm, fv, Cm, cv, K, k, x0):
    x, J = x0, 0.0
    for t in range(Fm.shape[0]):
        xu = np.r_[x, K[t] @ x + k[t]]
        J += 0.5 * xu @ Cm[t] @ xu + xu @ cv[t]
        x = Fm[t] @ xu + fv[t]
    return J


@pytest.mark.parametrize("backend", BACKENDS)
def test_long_horizon_matches_dare(backend):
    rng = np.random.default_rng(0)
    dX, dU, T = 4, 2, 400
    A = rng.normal(size=(dX, dX)) * 0.5
    B = rng.normal(size=(dX, dU))
    Q = np.diag(rng.uniform(0.5, 2.0, dX))
    R = np.diag(rng.uniform(0.1, 1.0, dU))
    Fm = np.broadcast_to(np.c_[A, B], (T, dX, dX + dU))
    Cm = np.broadcast_to(sl.block_diag(Q, R), (T, dX + dU, dX + dU))
    res = lqr_backward(Fm, np.zeros((T, dX)), Cm, np.zeros((T, dX + dU)), Vxx_final=Q,
                       backend=backend)
    P = sl.solve_discrete_are(A, B, Q, R)
    Kd = -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    assert res.pd_ok
    np.testing.assert_allclose(res.Vxx[0], P, atol=1e-8 * np.abs(P).max())
    np.testing.assert_allclose(res.K[0], Kd, atol=1e-8 * np.abs(Kd).max())
    np.testing.assert_allclose(res.pol_covar[0], np.linalg.inv(R + B.T @ P @ B), atol=1e-10)
    L = res.chol_pol_covar
    np.testing.assert_allclose(L @ np.swapaxes(L, -1, -2), res.pol_covar, atol=1e-12)
    assert np.allclose(np.triu(L[0], 1), 0.0)


def test_dm_control_lqr_domain_gain():
    """Our gain on MuJoCo's own linearisation of dm-control's lqr_2_1 matches lqr_solver."""
    import mujoco
    from dm_control import suite
    from dm_control.suite import lqr_solver

    env = suite.load("lqr", "lqr_2_1", task_kwargs={"random": 0})
    env.reset()
    p_ref, k_ref, _ = lqr_solver.solve(env)
    m, d = env.physics.model.ptr, env.physics.data.ptr
    n, nu = 2 * m.nv, m.nu
    A, B = np.zeros((n, n)), np.zeros((n, nu))
    mujoco.mjd_transitionFD(m, d, 1e-6, True, A, B, None, None)
    q = np.diag(np.r_[np.ones(m.nv), np.zeros(m.nv)])
    r = env.task.control_cost_coef * np.eye(nu)
    T = 2000
    res = lqr_backward(
        np.broadcast_to(np.c_[A, B], (T, n, n + nu)), np.zeros((T, n)),
        np.broadcast_to(sl.block_diag(q, r), (T, n + nu, n + nu)), np.zeros((T, n + nu)),
    )
    # dm-control's A treats joint damping explicitly, MuJoCo's Euler integrator implicitly: the
    # two linearisations differ at O(dt * damping * dt), hence 1e-3 rather than 1e-8.
    assert np.abs(res.K[0] - k_ref).max() < 1e-3 * np.abs(k_ref).max()
    assert np.abs(res.Vxx[0] - p_ref).max() < 1e-3 * np.abs(p_ref).max()
    # Roll the gain out in MuJoCo: the cost over the horizon is 0.5 x0' P x0.
    x0 = np.r_[env.physics.data.qpos, env.physics.data.qvel].copy()
    J = 0.0
    for t in range(T):
        x = np.r_[env.physics.data.qpos, env.physics.data.qvel]
        u = res.K[t] @ x
        J += 0.5 * (x @ q @ x + u @ r @ u)
        env.physics.set_control(u)
        env.physics.step()
    np.testing.assert_allclose(J, 0.5 * x0 @ res.Vxx[0] @ x0, rtol=1e-4)


def test_matches_reference_and_value_is_cost_to_go():
    rng = np.random.default_rng(1)
    Fm, fv, Cm, cv = random_lq(rng, (), 20, 5, 3)
    res = lqr_backward(Fm, fv, Cm, cv)
    ref = reference.backward_pass(Fm, fv, Cm, cv, 3)  # the LQR: the game with dV = 0
    assert ref.solved.all() and ref.K.shape == res.K.shape
    for name in ("K", "k", "Vxx", "Vx"):
        np.testing.assert_allclose(getattr(res, name), getattr(ref, name), atol=1e-10)
    x0 = rng.normal(size=5)
    J = rollout_cost(Fm, fv, Cm, cv, res.K, res.k, x0)
    value = 0.5 * x0 @ res.Vxx[0] @ x0 + x0 @ res.Vx[0] + res.Vc[0]
    np.testing.assert_allclose(J, value, rtol=1e-10)
    # Optimality: perturbing the controls can only increase the cost.
    for _ in range(5):
        J_p = rollout_cost(Fm, fv, Cm, cv, res.K, res.k + 0.1 * rng.normal(size=res.k.shape), x0)
        assert J_p > J


def test_batched_matches_single():
    rng = np.random.default_rng(2)
    Fm, fv, Cm, cv = random_lq(rng, (3, 2), 15, 4, 2)
    res = lqr_backward(Fm, fv, Cm, cv, reg=0.3)
    assert res.K.shape == (3, 2, 15, 2, 4) and res.Vxx.shape == (3, 2, 16, 4, 4)
    for i in range(3):
        for j in range(2):
            one = lqr_backward(Fm[i, j], fv[i, j], Cm[i, j], cv[i, j], reg=0.3)
            for name in ("K", "k", "Vxx", "Vx", "Vc", "Qtt", "Qt", "dJ", "pol_covar"):
                np.testing.assert_allclose(getattr(res, name)[i, j], getattr(one, name), atol=1e-12)


def test_regularised_value_is_value_of_returned_gain():
    rng = np.random.default_rng(3)
    Fm, fv, Cm, cv = random_lq(rng, (), 12, 3, 2)
    res = lqr_backward(Fm, fv, Cm, cv, reg=2.0)
    x0 = rng.normal(size=3)
    J = rollout_cost(Fm, fv, Cm, cv, res.K, res.k, x0)
    value = 0.5 * x0 @ res.Vxx[0] @ x0 + x0 @ res.Vx[0] + res.Vc[0]
    np.testing.assert_allclose(J, value, rtol=1e-10)


def test_indefinite_quu_is_reported_not_raised():
    rng = np.random.default_rng(4)
    Fm, fv, Cm, cv = random_lq(rng, (2,), 6, 3, 2)
    Cm = Cm.copy()
    Cm[1, 3, 3:, 3:] = -5.0 * np.eye(2)  # second problem: Q_uu indefinite at t = 3
    res = lqr_backward(Fm, fv, Cm, cv)
    assert res.pd_ok.tolist() == [True, False]
    assert not res.pd[1, 3] and res.pd[1, 4:].all()
    assert np.isfinite(res.K).all()
    np.testing.assert_allclose(res.K[0], lqr_backward(Fm[0], fv[0], Cm[0], cv[0]).K, atol=1e-12)
    assert lqr_backward(Fm[1], fv[1], Cm[1], cv[1], reg=10.0).pd_ok


def random_controller(rng, T, dU, dX):
    W = rng.normal(size=(T, dU, dU))
    return (rng.normal(size=(T, dU, dX)) * 0.3, rng.normal(size=(T, dU)),
            W @ np.swapaxes(W, -1, -2) + 0.5 * np.eye(dU))


def test_forward_gaussian_matches_monte_carlo():
    rng = np.random.default_rng(5)
    T, dX, dU, N = 6, 3, 2, 200_000
    Fm, fv, _, _ = random_lq(rng, (), T, dX, dU, scale=0.3)
    K, k, S = random_controller(rng, T, dU, dX)
    W = rng.normal(size=(T, dX, dX)) * 0.1
    dyn_covar = W @ np.swapaxes(W, -1, -2) + 0.01 * np.eye(dX)
    x0mu, x0sigma = rng.normal(size=dX), 0.2 * np.eye(dX)
    xu_mean, xu_cov = forward_gaussian(K, k, S, Fm, fv, dyn_covar, x0mu, x0sigma)
    x = rng.multivariate_normal(x0mu, x0sigma, size=N)
    for t in range(T):
        u = x @ K[t].T + k[t] + rng.multivariate_normal(np.zeros(dU), S[t], size=N)
        xu = np.c_[x, u]
        np.testing.assert_allclose(xu.mean(0), xu_mean[t], atol=0.03)
        np.testing.assert_allclose(np.cov(xu.T), xu_cov[t], atol=0.05 * np.abs(xu_cov[t]).max())
        x = xu @ Fm[t].T + fv[t] + rng.multivariate_normal(np.zeros(dX), dyn_covar[t], size=N)


def test_traj_kl_matches_closed_form_and_is_zero_for_equal():
    rng = np.random.default_rng(6)
    T, dX, dU = 8, 4, 2
    Fm, fv, _, _ = random_lq(rng, (), T, dX, dU, scale=0.3)
    new, prev = random_controller(rng, T, dU, dX), random_controller(rng, T, dU, dX)
    xu_mean, xu_cov = forward_gaussian(*new, Fm, fv, np.broadcast_to(0.01 * np.eye(dX), (T, dX, dX)),
                                 np.zeros(dX), 0.1 * np.eye(dX))
    kl = traj_kl(new, prev, xu_mean, xu_cov, clip=False)
    ref = traj_kl_closed_form(new, prev, xu_mean[:, :dX], xu_cov[:, :dX, :dX])
    np.testing.assert_allclose(kl, ref, rtol=1e-10)
    assert (kl > 0).all()
    # Given by precision instead of covariance: same numbers.
    by_prec = LinearGaussianGains(new[0], new[1], inv_pol_covar=np.linalg.inv(new[2]))
    np.testing.assert_allclose(traj_kl(by_prec, prev, xu_mean, xu_cov), kl, rtol=1e-10)
    np.testing.assert_allclose(traj_kl(new, new, xu_mean, xu_cov, clip=False), 0.0, atol=1e-10)
    # Batched over a leading axis.
    stack = tuple(np.stack([a, b]) for a, b in zip(new, prev))
    kl_b = traj_kl(stack, (prev[0][None], prev[1][None], prev[2][None]), np.stack([xu_mean, xu_mean]),
                   np.stack([xu_cov, xu_cov]))
    np.testing.assert_allclose(kl_b[0], kl, rtol=1e-10)
    np.testing.assert_allclose(kl_b[1], 0.0, atol=1e-10)


def test_lqr_result_feeds_traj_kl():
    rng = np.random.default_rng(7)
    Fm, fv, Cm, cv = random_lq(rng, (), 10, 3, 2)
    res = lqr_backward(Fm, fv, Cm, cv)
    dyn_covar = np.broadcast_to(1e-3 * np.eye(3), (10, 3, 3))
    xu_mean, xu_cov = forward_gaussian(res.K, res.k, res.pol_covar, Fm, fv, dyn_covar, np.zeros(3),
                                 np.eye(3))
    prev = (res.K, res.k + 0.1, res.pol_covar)
    kl = traj_kl(res, prev, xu_mean, xu_cov)
    P = res.Quu
    np.testing.assert_allclose(kl, 0.5 * 0.01 * P.sum(axis=(-1, -2)), rtol=1e-10)


@pytest.mark.parametrize("bad", ["Fm", "Cm"])
def test_shape_errors(bad):
    rng = np.random.default_rng(8)
    Fm, fv, Cm, cv = random_lq(rng, (), 5, 3, 2)
    if bad == "Fm":
        Fm = Fm[..., :3]
    else:
        Cm = Cm[..., :4, :4]
    with pytest.raises(ValueError):
        lqr_backward(Fm, fv, Cm, cv)
