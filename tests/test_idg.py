"""Tests for gps_idg.maths.idg: the LQ game backward pass and the critical gamma."""

import numpy as np
import pytest
import scipy.linalg as sl

from gps_idg.maths import reference
from gps_idg.maths.backward import BACKENDS
from gps_idg.maths.idg import closed_loop_hinf_sq, critical_gamma, game_backward
from gps_idg.maths.lqr import lqr_backward


def random_game(rng, lead, T, dX, dU, dV, gamma, scale=0.3):
    """Random time-varying LQ game; the v block of the cost is -gamma I plus a small PSD part."""
    dZ = dX + dU + dV
    Fm = rng.normal(size=lead + (T, dX, dZ)) * scale
    Fm[..., :dX] += 0.7 * np.eye(dX)
    Fm[..., dX + dU :] *= 0.3
    fv = rng.normal(size=lead + (T, dX)) * 0.1
    W = rng.normal(size=lead + (T, dX + dU, dX + dU))
    Cm = np.zeros(lead + (T, dZ, dZ))
    Cm[..., : dX + dU, : dX + dU] = W @ np.swapaxes(W, -1, -2) / (dX + dU) + 0.1 * np.eye(dX + dU)
    Cm[..., dX + dU :, dX + dU :] = -gamma * np.eye(dV)
    cv = rng.normal(size=lead + (T, dZ))
    return Fm, fv, Cm, cv


def rollout(Fm, fv, Cm, cv, policy, x0):
    """Cost of a rollout where policy(t, x) returns the joint action [u; v]."""
    x, J = x0, 0.0
    for t in range(Fm.shape[0]):
        z = np.r_[x, policy(t, x)]
        J += 0.5 * z @ Cm[t] @ z + z @ cv[t]
        x = Fm[t] @ z + fv[t]
    return J


def test_matches_the_reference_and_the_schur_formulas():
    """The compiled pass (elimination) against the reference (the joint stationarity system),
    and both against the explicit Schur-complement formulas of docs/idg.md at every step."""
    rng = np.random.default_rng(0)
    dX, dU = 5, 3
    Fm, fv, Cm, cv = random_game(rng, (), 25, dX, dU, 2, gamma=5.0)
    res = game_backward(Fm, fv, Cm, cv, dU)
    assert res.bounded_all
    ref = reference.backward_pass(Fm, fv, Cm, cv, dU)
    assert ref.u_ok.all() and ref.v_ok.all() and ref.solved.all()
    np.testing.assert_allclose(res.K, ref.K, atol=1e-9)
    np.testing.assert_allclose(res.k, ref.k, atol=1e-9)
    np.testing.assert_allclose(res.Vxx, ref.Vxx, atol=1e-9)
    np.testing.assert_allclose(res.Vx, ref.Vx, atol=1e-9)
    x, u, v = slice(0, dX), slice(dX, dX + dU), slice(dX + dU, None)
    for t, (Q, q) in enumerate(zip(res.Qtt, res.Qt)):
        Quu, Quv, Qvv = Q[u, u], Q[u, v], Q[v, v]
        Su = Quu - Quv @ np.linalg.solve(Qvv, Quv.T)
        Sv = Qvv - Quv.T @ np.linalg.solve(Quu, Quv)
        Ru = np.c_[Q[u, x], q[u]] - Quv @ np.linalg.solve(Qvv, np.c_[Q[v, x], q[v]])
        Rv = np.c_[Q[v, x], q[v]] - Quv.T @ np.linalg.solve(Quu, np.c_[Q[u, x], q[u]])
        np.testing.assert_allclose(np.c_[res.Ku[t], res.ku[t]], -np.linalg.solve(Su, Ru), atol=1e-9)
        np.testing.assert_allclose(np.c_[res.Kv[t], res.kv[t]], -np.linalg.solve(Sv, Rv), atol=1e-9)


def test_saddle_inequalities_and_value():
    rng = np.random.default_rng(1)
    Fm, fv, Cm, cv = random_game(rng, (), 20, 4, 2, 2, gamma=4.0)
    res = game_backward(Fm, fv, Cm, cv, 2)
    assert res.bounded_all
    x0 = rng.normal(size=4)

    def saddle(t, x, du=0.0, dv=0.0):
        return np.r_[res.Ku[t] @ x + res.ku[t] + du, res.Kv[t] @ x + res.kv[t] + dv]

    J_star = rollout(Fm, fv, Cm, cv, saddle, x0)
    np.testing.assert_allclose(J_star, 0.5 * x0 @ res.Vxx[0] @ x0 + x0 @ res.Vx[0] + res.Vc[0],
                               rtol=1e-10)
    for _ in range(10):
        du = rng.normal(size=(20, 2)) * rng.uniform(0.01, 1.0)
        dv = rng.normal(size=(20, 2)) * rng.uniform(0.01, 1.0)
        J_v = rollout(Fm, fv, Cm, cv, lambda t, x: saddle(t, x, dv=dv[t]), x0)
        J_u = rollout(Fm, fv, Cm, cv, lambda t, x: saddle(t, x, du=du[t]), x0)
        assert J_v < J_star < J_u


@pytest.mark.parametrize("mu", [0.0, 0.3, 5.0])
def test_large_gamma_reduces_to_lqr(mu):
    """At a large gamma the game's pass is the LQR pass, regularised alike (mu on Quu, and on
    Qvv for the maximiser): the iDG peg stall of docs/idg.md is not the game's pass."""
    rng = np.random.default_rng(2)
    dX, dU, dV = 4, 2, 3
    Fm, fv, Cm, cv = random_game(rng, (), 15, dX, dU, dV, gamma=1e9)
    cv[..., dX + dU :] = 0.0
    res = game_backward(Fm, fv, Cm, cv, dU, mu_u=mu, mu_v=mu)
    n = dX + dU
    ref = lqr_backward(Fm[..., :n], fv, Cm[..., :n, :n], cv[..., :n], reg=mu)
    np.testing.assert_allclose(res.Ku, ref.K, atol=1e-6)
    np.testing.assert_allclose(res.ku, ref.k, atol=1e-6)
    np.testing.assert_allclose(res.Vxx, ref.Vxx, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(res.expected_change, ref.dJ.sum(axis=0), rtol=1e-6, atol=1e-6)
    assert np.abs(res.Kv).max() < 1e-6


def test_batched_matches_single_and_regularised_value():
    rng = np.random.default_rng(3)
    Fm, fv, Cm, cv = random_game(rng, (2, 3), 10, 3, 2, 2, gamma=6.0)
    res = game_backward(Fm, fv, Cm, cv, 2, mu_u=0.5, mu_v=0.7)
    for i in range(2):
        for j in range(3):
            one = game_backward(Fm[i, j], fv[i, j], Cm[i, j], cv[i, j], 2, mu_u=0.5, mu_v=0.7)
            for name in ("Ku", "ku", "Kv", "kv", "Vxx", "Vx", "Vc", "dJ", "u_ok", "v_ok"):
                np.testing.assert_allclose(getattr(res, name)[i, j], getattr(one, name), atol=1e-12)
    # With regularisation the gains change, and the value is still the exact value of that pair.
    r = game_backward(Fm[0, 0], fv[0, 0], Cm[0, 0], cv[0, 0], 2, mu_u=0.5, mu_v=0.7)
    x0 = rng.normal(size=3)
    J = rollout(Fm[0, 0], fv[0, 0], Cm[0, 0], cv[0, 0],
                lambda t, x: np.r_[r.Ku[t] @ x + r.ku[t], r.Kv[t] @ x + r.kv[t]], x0)
    np.testing.assert_allclose(J, 0.5 * x0 @ r.Vxx[0] @ x0 + x0 @ r.Vx[0] + r.Vc[0], rtol=1e-10)
    assert np.abs(r.Ku - game_backward(Fm[0, 0], fv[0, 0], Cm[0, 0], cv[0, 0], 2).Ku).max() > 1e-4


def lti_example():
    rng = np.random.default_rng(4)
    dX, dU, dV = 4, 2, 2
    A = rng.normal(size=(dX, dX)) * 0.5
    B = rng.normal(size=(dX, dU))
    E = rng.normal(size=(dX, dV)) * 0.3
    Q, R = np.eye(dX), np.eye(dU)
    P = sl.solve_discrete_are(A, B, Q, R)
    K = -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    return A, B, E, Q, R, K


def test_hinf_sweep_on_analytic_first_order_system():
    a, e, c = 0.6, 0.5, 2.0  # G(z) = c e / (z - a): peak at z = 1
    h = closed_loop_hinf_sq(np.array([[a]]), np.array([[e]]), np.array([[c]]))
    np.testing.assert_allclose(h, (c * e / (1 - a)) ** 2, rtol=1e-10)
    h = closed_loop_hinf_sq(np.array([[-a]]), np.array([[e]]), np.array([[c]]))  # peak at z = -1
    np.testing.assert_allclose(h, (c * e / (1 - a)) ** 2, rtol=1e-10)


def test_critical_gamma_tends_to_hinf_norm_squared():
    A, B, E, Q, R, K = lti_example()
    Acl = A + B @ K
    assert np.abs(np.linalg.eigvals(Acl)).max() < 1
    C = np.linalg.cholesky(Q + K.T @ R @ K).T  # C'C = Q + K'RK
    h = closed_loop_hinf_sq(Acl, E, C)
    errors = []
    for T in (5, 50, 300):
        g = critical_gamma(A, B, E, Q, R, K, T, rtol=1e-8)
        assert g.gamma > g.lower and g.gamma / g.lower - 1 <= 1e-8
        errors.append(abs(g.gamma - h) / h)
    assert errors[-1] < 1e-3 and errors[1] < 0.05
    assert errors[0] > errors[1] >= errors[2]
    # The saddle (u also optimising against v) needs less attenuation than the fixed LQR gain.
    g_game = critical_gamma(A, B, E, Q, R, None, 300)
    assert g_game.gamma < h


def test_flags_gamma_below_critical_as_unbounded():
    A, B, E, Q, R, _ = lti_example()
    T = 60
    g = critical_gamma(A, B, E, Q, R, None, T, rtol=1e-6).gamma
    dX, dU, dV = 4, 2, 2
    dZ = dX + dU + dV
    Fm = np.broadcast_to(np.c_[A, B, E], (T, dX, dZ))
    gammas = np.array([0.5 * g, 0.99 * g, 1.01 * g, 2.0 * g])
    Cm = np.zeros((4, T, dZ, dZ))
    Cm[..., :dX, :dX] = Q
    Cm[..., dX : dX + dU, dX : dX + dU] = R
    Cm[..., dX + dU :, dX + dU :] = -gammas[:, None, None, None] * np.eye(dV)
    res = game_backward(Fm, np.zeros((T, dX)), Cm, np.zeros((T, dZ)), dU)
    assert res.bounded_all.tolist() == [False, False, True, True]
    assert res.u_ok.all()  # the minimiser is fine; it is the adversary that becomes unbounded
    assert not res.v_ok[0, 0] and res.v_ok[0, -1]  # unboundedness appears going back in time
    assert np.isfinite(res.Ku).all() and np.isfinite(res.Vxx).all()


def test_shape_errors():
    rng = np.random.default_rng(5)
    Fm, fv, Cm, cv = random_game(rng, (), 4, 3, 2, 2, gamma=1.0)
    with pytest.raises(ValueError):
        game_backward(Fm, fv, Cm, cv, 4)
    with pytest.raises(ValueError):
        game_backward(Fm, fv, Cm[..., :5, :5], cv, 2)
    with pytest.raises(ValueError):
        critical_gamma(*lti_example(), 10, bracket=(1e3, 1e4))


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("B", [2, 9])  # rows and lanes layouts of the compiled pass
def test_saddle_flags_are_those_of_the_unregularised_game(backend, B):
    """One step, Q_vv = diag(+0.05, -1) in problem 1: that game has no saddle. mu_v = 0.1 makes
    Q_vv - mu_v I negative definite, so the regularised solve goes through, but the flags (and
    ``bounded``) still report the game's own, unregularised condition."""
    rng = np.random.default_rng(6)
    dX, dU, dV = 3, 2, 2
    Fm, fv, Cm, cv = random_game(rng, (B,), 1, dX, dU, dV, gamma=1.0)
    Cm[1, 0, dX + dU:, dX + dU:] = np.diag([0.05, -1.0])
    plain = game_backward(Fm, fv, Cm, cv, dU, backend=backend)
    assert plain.bounded_all.tolist() == [i != 1 for i in range(B)]
    assert not plain.v_ok[1, 0] and plain.u_ok[1, 0]
    reg = game_backward(Fm, fv, Cm, cv, dU, mu_u=0.1, mu_v=0.1, backend=backend)
    assert reg.bounded_all.tolist() == [i != 1 for i in range(B)]
    assert not reg.v_ok[1, 0] and reg.u_ok.all()
    assert reg.solved_all.all() and not plain.solved[1, 0]
    # The gains are those of the regularised stage game, Q_uu + 0.1 I and Q_vv - 0.1 I.
    Q, q = Cm[1, 0], cv[1, 0]
    Qr = Q.copy()
    Qr[dX:dX + dU, dX:dX + dU] += 0.1 * np.eye(dU)
    Qr[dX + dU:, dX + dU:] -= 0.1 * np.eye(dV)
    gains = -np.linalg.solve(Qr[dX:, dX:], np.c_[Qr[dX:, :dX], q[dX:]])
    np.testing.assert_allclose(reg.Ku[1, 0], gains[:dU, :dX], atol=1e-12)
    np.testing.assert_allclose(reg.kv[1, 0], gains[dU:, dX], atol=1e-12)
