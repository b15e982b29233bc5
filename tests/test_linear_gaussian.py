"""Tests of gps_idg.maths.linear_gaussian: the controller object and the LQR initialisation."""

import numpy as np
import pytest

from gps_idg.maths.linear_gaussian import (
    InitLQRConfig,
    LinearGaussianPolicy,
    guess_dynamics,
    init_lqr,
)

PR2_GAINS = np.array([3.09, 1.08, 0.393, 0.674, 0.111, 0.152, 0.098])
X0_JOINTS = np.array([0.1, 0.1, -1.54, -1.7, 1.54, -0.2, 0.0])


def random_policy(rng, lead=(3,), T=4, dU=2, dX=5):
    K = rng.standard_normal(lead + (T, dU, dX))
    k = rng.standard_normal(lead + (T, dU))
    A = rng.standard_normal(lead + (T, dU, dU))
    S = A @ np.swapaxes(A, -1, -2) + 0.5 * np.eye(dU)
    return LinearGaussianPolicy(K, k, S)


def test_cached_factors_are_consistent():
    pol = random_policy(np.random.default_rng(0))
    L = pol.chol_pol_covar
    np.testing.assert_allclose(L @ np.swapaxes(L, -1, -2), pol.pol_covar, atol=1e-12)
    assert np.allclose(np.triu(L, 1), 0.0)
    np.testing.assert_allclose(pol.inv_pol_covar @ pol.pol_covar, np.broadcast_to(np.eye(2), L.shape), atol=1e-10)
    assert (pol.T, pol.dU, pol.dX, pol.batch_shape) == (4, 2, 5, (3,))
    with pytest.raises(ValueError):
        pol.K[0, 0, 0, 0] = 1.0  # read-only: the cached factors cannot go stale


def test_shape_checks_and_non_pd():
    rng = np.random.default_rng(1)
    K, k = rng.standard_normal((4, 2, 5)), rng.standard_normal((4, 2))
    S = np.broadcast_to(np.eye(2), (4, 2, 2))
    with pytest.raises(ValueError, match="k must have shape"):
        LinearGaussianPolicy(K, k[:3], S)
    with pytest.raises(ValueError, match="pol_covar must have shape"):
        LinearGaussianPolicy(K, k, np.broadcast_to(np.eye(3), (4, 3, 3)))
    with pytest.raises(ValueError, match="K must be"):
        LinearGaussianPolicy(K[0], k, S)
    bad = np.array(S)
    bad[2] = -np.eye(2)
    with pytest.raises(np.linalg.LinAlgError):
        LinearGaussianPolicy(K, k, bad)


def test_act_matches_per_sample_loop():
    rng = np.random.default_rng(2)
    pol = random_policy(rng)
    x = rng.standard_normal((3, 6, 5))
    noise = rng.standard_normal((3, 6, 2))
    t = 2
    u = pol.act(t, x, noise)
    u_mean = pol.act(t, x)
    for m in range(3):
        for n in range(6):
            expected_mean = pol.K[m, t] @ x[m, n] + pol.k[m, t]
            np.testing.assert_allclose(u_mean[m, n], expected_mean, atol=1e-12)
            np.testing.assert_allclose(u[m, n], expected_mean + pol.chol_pol_covar[m, t] @ noise[m, n], atol=1e-12)
    with pytest.raises(ValueError):
        pol.act(t, x[:2])


def test_mean_actions_along_trajectories():
    rng = np.random.default_rng(6)
    pol = random_policy(rng)
    X = rng.standard_normal((3, 2, 4, 5))
    U = pol.mean_actions(X)
    assert U.shape == (3, 2, 4, 2)
    for t in range(4):
        np.testing.assert_allclose(U[:, :, t], pol.act(t, X[:, :, t]), atol=1e-12)
    with pytest.raises(ValueError):
        pol.mean_actions(X[:, :, :3])


def test_act_noise_has_the_policy_covariance():
    rng = np.random.default_rng(3)
    pol = random_policy(rng, lead=(), T=2)
    x = np.zeros((200_000, 5))
    u = pol.act(1, x, rng.standard_normal((200_000, 2)))
    np.testing.assert_allclose(np.cov(u.T), pol.pol_covar[1], rtol=0.03, atol=0.02)
    np.testing.assert_allclose(u.mean(0), pol.k[1], atol=0.02)


def test_index_and_stack_roundtrip():
    pol = random_policy(np.random.default_rng(4))
    parts = [pol[m] for m in range(3)]
    assert parts[1].batch_shape == ()
    back = LinearGaussianPolicy.stack(parts)
    for name in ("K", "k", "pol_covar", "chol_pol_covar", "inv_pol_covar"):
        np.testing.assert_allclose(getattr(back, name), getattr(pol, name))


def test_guess_dynamics_is_a_double_integrator():
    dU, dX, dt = 2, 6, 0.05
    gains = np.array([2.0, 0.5])
    Fd, fc = guess_dynamics(gains, np.array([0.1, -0.2]), dX, dU, dt)
    x = np.array([1.0, 2.0, 0.3, -0.4, 9.0, 9.0])
    u = np.array([1.0, -1.0])
    xn = Fd @ np.concatenate([x, u]) + fc
    acc = gains * u + np.array([0.1, -0.2])
    np.testing.assert_allclose(xn[:2], x[:2] + dt * x[2:4] + dt**2 * acc)
    np.testing.assert_allclose(xn[2:4], x[2:4] + dt * acc)
    np.testing.assert_allclose(xn[4:], 0.0)


def reference_init_lqr(x0, dU, T, dt, gains, cfg):
    """A slow, readable GPS-style init_lqr: explicit loop, explicit inverses."""
    dX = x0.size
    Fd, fc = guess_dynamics(gains, np.zeros(dU), dX, dU, dt)
    Ltt = np.diag(np.r_[cfg.stiffness * np.ones(dU), cfg.stiffness * cfg.stiffness_vel * np.ones(dU),
                        np.zeros(dX - 2 * dU), np.ones(dU)]) / cfg.init_var
    lt = -Ltt @ np.r_[x0, np.zeros(dU)]
    K, k, S = np.zeros((T, dU, dX)), np.zeros((T, dU)), np.zeros((T, dU, dU))
    Vxx, vx = np.zeros((dX, dX)), np.zeros(dX)
    for t in range(T - 1, -1, -1):
        w = cfg.final_weight if t == T - 1 else 1.0
        Qtt = w * Ltt + Fd.T @ Vxx @ Fd
        qt = w * lt + Fd.T @ (vx + Vxx @ fc)
        Quu_inv = np.linalg.inv(Qtt[dX:, dX:])
        S[t] = Quu_inv
        K[t] = -Quu_inv @ Qtt[dX:, :dX]
        k[t] = -Quu_inv @ qt[dX:]
        Vxx = Qtt[:dX, :dX] + Qtt[:dX, dX:] @ K[t]
        vx = qt[:dX] + Qtt[:dX, dX:] @ k[t]
        Vxx = 0.5 * (Vxx + Vxx.T)
    return K, k, S


def peg_x0():
    x0 = np.zeros(26)
    x0[:7] = X0_JOINTS
    x0[14:20] = [0.1, 0.2, -0.3, 0.1, 0.2, 0.0]  # end-effector entries: ignored by the cost
    return x0


def test_init_lqr_matches_reference_loop():
    cfg = InitLQRConfig()
    x0 = peg_x0()
    pol = init_lqr(x0, 7, 100, 0.05, 1.0 / PR2_GAINS, cfg)
    K, k, S = reference_init_lqr(x0, 7, 100, 0.05, 1.0 / PR2_GAINS, cfg)
    np.testing.assert_allclose(pol.K, K, atol=1e-9)
    np.testing.assert_allclose(pol.k, k, atol=1e-9)
    np.testing.assert_allclose(pol.pol_covar, S, atol=1e-12)


def test_init_lqr_holds_x0_and_has_analytic_last_step():
    cfg = InitLQRConfig(init_var=1.0, final_weight=50.0)
    x0 = peg_x0()
    pol = init_lqr(x0, 7, 100, 0.05, 1.0 / PR2_GAINS, cfg)
    # Zero action at x0 (it is an equilibrium of the guessed dynamics and the cost's minimum).
    for t in (0, 50, 99):
        np.testing.assert_allclose(pol.act(t, x0), 0.0, atol=1e-10)
    # Only [q, qdot] get gains; the end-effector entries do not.
    np.testing.assert_allclose(pol.K[:, :, 14:], 0.0)
    # At the last step the value ahead is zero: Q_uu = final_weight / init_var * I.
    np.testing.assert_allclose(pol.pol_covar[-1], np.eye(7) * cfg.init_var / cfg.final_weight, atol=1e-14)
    np.testing.assert_allclose(pol.K[-1], 0.0, atol=1e-14)
    # The feedback pushes a displaced joint back (negative position and velocity gains).
    diag_q = np.diagonal(pol.K[0, :, :7])
    diag_qd = np.diagonal(pol.K[0, :, 7:14])
    assert np.all(diag_q < 0) and np.all(diag_qd < 0)
    # Closed loop on the guessed dynamics returns towards x0 from a displaced start.
    Fd, fc = guess_dynamics(1.0 / PR2_GAINS, np.zeros(7), 26, 7, 0.05)
    x = x0.copy()
    x[:7] += 0.2
    for t in range(60):
        x = Fd @ np.r_[x, pol.act(t, x)] + fc
        x[14:] = x0[14:]
    assert np.linalg.norm(x[:7] - x0[:7]) < 0.5 * np.linalg.norm(np.full(7, 0.2))


def test_init_lqr_batched_over_conditions():
    x0s = np.stack([peg_x0(), peg_x0() + 0.05])
    pol = init_lqr(x0s, 7, 20, 0.05, 1.0 / PR2_GAINS)
    assert pol.batch_shape == (2,)
    for m in range(2):
        single = init_lqr(x0s[m], 7, 20, 0.05, 1.0 / PR2_GAINS)
        np.testing.assert_allclose(pol.K[m], single.K, atol=1e-12)
        np.testing.assert_allclose(pol.k[m], single.k, atol=1e-12)
