"""Tests of gps_idg.maths.game_cstep: the KL-constrained LQ game step of robust GPS."""

from types import SimpleNamespace

import numpy as np
import pytest
from scipy.optimize import root

from gps_idg.maths import cstep, game_cstep, idg, lqr
from gps_idg.maths.linear_gaussian import LinearGaussianPolicy

import precise_lq

DYN = ("Fm", "fv", "dyn_covar", "x0mu", "x0sigma")


def lq_game(seed, M=3, T=20, dX=4, dU=2, dV=2, gamma=10.0):
    """Random linear-Gaussian dynamics over [x, u, v], a game cost with -gamma I on the v block
    (and small x-v, u-v cross terms), and a reference controller for u."""
    rng = np.random.default_rng(seed)
    dXU, dZ = dX + dU, dX + dU + dV
    A = 0.9 * np.eye(dX) + 0.05 * rng.standard_normal((M, T, dX, dX))
    B = 0.3 * rng.standard_normal((M, T, dX, dU))
    E = 0.2 * rng.standard_normal((M, T, dX, dV))
    dyn = SimpleNamespace(
        Fm=np.concatenate([A, B, E], axis=-1),
        fv=0.05 * rng.standard_normal((M, T, dX)),
        dyn_covar=np.broadcast_to(1e-3 * np.eye(dX), (M, T, dX, dX)).copy(),
        x0mu=rng.standard_normal((M, dX)),
        x0sigma=np.broadcast_to(1e-2 * np.eye(dX), (M, dX, dX)).copy(),
    )
    G = rng.standard_normal((M, T, dXU, dXU))
    Cm = np.zeros((M, T, dZ, dZ))
    Cm[..., :dXU, :dXU] = 0.1 * G @ np.swapaxes(G, -1, -2) / dXU
    Cm[..., :dX, :dX] += np.eye(dX)
    Cm[..., dX:dXU, dX:dXU] += 0.1 * np.eye(dU)
    H = 0.05 * rng.standard_normal((M, T, dXU, dV))
    Cm[..., :dXU, dXU:] = H
    Cm[..., dXU:, :dXU] = np.swapaxes(H, -1, -2)
    Cm[..., dXU:, dXU:] = -gamma * np.eye(dV)
    cv = rng.standard_normal((M, T, dZ))
    W = 0.5 * rng.standard_normal((M, T, dU, dU))
    ref = LinearGaussianPolicy(
        0.1 * rng.standard_normal((M, T, dU, dX)),
        0.1 * rng.standard_normal((M, T, dU)),
        W @ np.swapaxes(W, -1, -2) + 0.5 * np.eye(dU),
    )
    return dyn, Cm, cv, ref


def entry(dyn, m):
    return SimpleNamespace(**{k: getattr(dyn, k)[m] for k in DYN})


def tile(a, n):
    return np.broadcast_to(a, (n,) + np.shape(a))


def eta_scan(dyn, Cm, cv, ref, etas, config=game_cstep.GameCStepConfig()):
    """KL(eta) of one problem at many etas (one batched pass); inf where the game is unbounded."""
    n = etas.size
    dyn_n = SimpleNamespace(**{k: tile(getattr(dyn, k), n) for k in DYN})
    ref_n = LinearGaussianPolicy(tile(ref.K, n), tile(ref.k, n), tile(ref.pol_covar, n))
    s = game_cstep.game_step_at_eta(dyn_n, tile(Cm, n), tile(cv, n), ref_n, etas, config)
    return np.where(s.bounded, s.kl, np.inf)


# ------------------------------------------------------------------ (1) gamma -> infinity
@pytest.mark.parametrize("u_covariance", ["stage", "schur"])
def test_large_gamma_equals_the_kl_constrained_lqr_step(u_covariance):
    dX, dU = 4, 2
    dyn, Cm, cv, ref = lq_game(1, gamma=1e9)
    eps = np.array([0.5, 5.0, 40.0])
    cfg = game_cstep.GameCStepConfig(u_covariance=u_covariance, adversary_covar=1e-12)
    res = game_cstep.kl_constrained_game_step(dyn, Cm, cv, ref, eps, config=cfg)
    xu = slice(0, dX + dU)
    dyn_xu = SimpleNamespace(Fm=dyn.Fm[..., xu], fv=dyn.fv, dyn_covar=dyn.dyn_covar,
                             x0mu=dyn.x0mu, x0sigma=dyn.x0sigma)
    one = cstep.kl_constrained_step(dyn_xu, Cm[..., xu, xu], cv[..., xu], ref, eps)
    assert res.converged.all() and res.bounded.all() and one.converged.all()
    np.testing.assert_array_equal(res.iterations, one.iterations)
    np.testing.assert_allclose(res.eta, one.eta, rtol=1e-6)
    np.testing.assert_allclose(res.kl, one.kl, rtol=1e-6)
    np.testing.assert_allclose(res.policy.K, one.policy.K, atol=1e-6)
    np.testing.assert_allclose(res.policy.k, one.policy.k, atol=1e-6)
    np.testing.assert_allclose(res.policy.pol_covar, one.policy.pol_covar, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(res.z_mean[..., xu], one.xu_mean, atol=1e-6)
    np.testing.assert_allclose(res.z_cov[..., xu, xu], one.xu_cov, atol=1e-6)
    assert np.abs(res.adversary.K).max() < 1e-6 and np.abs(res.adversary.k).max() < 1e-6
    assert np.isinf(res.unbounded_eta).all()


# ------------------------------------------------------------------ (2) brute-force saddle, 1-D
A1, B1, E1, F1, W1 = 0.9, 0.5, 0.4, 0.1, 0.01  # x' = A x + B u + E v + F + w, w ~ N(0, W)
M0, S0 = 1.0, 0.1  # x0 ~ N(M0, S0)
C1 = np.array([[2.0, 0.1, 0.2], [0.1, 0.3, -0.05], [0.2, -0.05, -1.5]])  # over z = [x, u, v]
c1 = np.array([-0.5, 0.2, 0.3])
KB, kB, SB = np.array([-0.2, 0.1, 0.0]), np.array([0.3, -0.1, 0.2]), np.array([0.5, 0.8, 1.2])
ETA, SV = 0.7, 1e-3  # fixed multiplier, adversary exploration variance


def tiny_game(T):
    dyn = SimpleNamespace(Fm=np.broadcast_to([[A1, B1, E1]], (T, 1, 3)).copy(),
                          fv=np.full((T, 1), F1), dyn_covar=np.full((T, 1, 1), W1),
                          x0mu=np.array([M0]), x0sigma=np.array([[S0]]))
    ref = LinearGaussianPolicy(KB[:T, None, None], kB[:T, None], SB[:T, None, None])
    return dyn, np.broadcast_to(C1, (T, 3, 3)).copy(), np.broadcast_to(c1, (T, 3)).copy(), ref


def lagrangian(theta, T, eta=ETA):
    """E[sum_t c] + eta sum_t E KL(p(u|x) || pbar(u|x)) for u ~ N(K x + k, exp(s)),
    v ~ N(Kv x + kv, SV), written out in scalars (complex-safe, for complex-step derivatives)."""
    K, k, s, Kv, kv = (theta[i * T:(i + 1) * T] for i in range(5))
    m, P = M0 + 0j, S0 + 0j  # state mean and variance
    J = 0.0
    for t in range(T):
        mz = np.array([m, K[t] * m + k[t], Kv[t] * m + kv[t]])
        g = np.array([1.0, K[t], Kv[t]])
        Sz = np.outer(g, g) * P + np.diag([0.0, np.exp(s[t]), SV])
        J = J + 0.5 * np.sum(C1 * Sz) + 0.5 * mz @ C1 @ mz + c1 @ mz
        dK, dk = K[t] - KB[t], k[t] - kB[t]
        mean_term = (dK**2 * (P + m * m) + 2 * dK * dk * m + dk**2) / SB[t]
        J = J + eta * 0.5 * (np.exp(s[t]) / SB[t] - 1 + np.log(SB[t]) - s[t] + mean_term)
        Fz = np.array([A1, B1, E1])
        m, P = Fz @ mz + F1, Fz @ Sz @ Fz + W1
    return J


def gradient(theta, T, h=1e-30):
    """Exact gradient of the Lagrangian by complex steps."""
    eye = np.eye(theta.size)
    return np.array([lagrangian(theta + 1j * h * eye[i], T).imag / h for i in range(theta.size)])


@pytest.mark.parametrize("T", [1, 2, 3])
def test_fixed_eta_saddle_matches_brute_force_stationary_point(T):
    dyn, Cm, cv, ref = tiny_game(T)
    cfg = game_cstep.GameCStepConfig(adversary_covar=SV)
    sad = game_cstep.game_step_at_eta(dyn, Cm, cv, ref, ETA, cfg)
    assert sad.bounded
    # Joint stationarity of the Lagrangian over both players' parameters, from a zero start.
    sol = root(gradient, np.zeros(5 * T), args=(T,), tol=1e-13)
    assert sol.success
    ours = np.r_[sad.policy.K[:, 0, 0], sad.policy.k[:, 0], np.log(sad.policy.pol_covar[:, 0, 0]),
                 sad.adversary.K[:, 0, 0], sad.adversary.k[:, 0]]
    np.testing.assert_allclose(ours, sol.x, atol=1e-9)
    # It is a saddle: convex in the u player's parameters, concave in the v player's.
    n, h = 5 * T, 1e-6
    eye = np.eye(n)
    H = np.array([(gradient(sol.x + h * eye[i], T) - gradient(sol.x - h * eye[i], T)) / (2 * h)
                  for i in range(n)])
    assert np.linalg.eigvalsh(H[:3 * T, :3 * T]).min() > 1e-3
    assert np.linalg.eigvalsh(H[3 * T:, 3 * T:]).max() < -1e-3
    # The KL reported is the one in the Lagrangian: (L(eta) - L(0)) / eta at the same controllers.
    J, cost = lagrangian(sol.x, T).real, lagrangian(sol.x, T, eta=0.0).real
    np.testing.assert_allclose(sad.kl, (J - cost) / ETA, rtol=1e-10)
    np.testing.assert_allclose(cstep.estimate_cost(Cm, cv, sad.z_mean, sad.z_cov).sum(), cost, rtol=1e-10)
    # The "schur" option: the same gains, precision S~_u = Q~uu - Q~uv Q~vv^-1 Q~vu (> Q~uu).
    schur = game_cstep.game_step_at_eta(dyn, Cm, cv, ref, ETA,
                                        game_cstep.GameCStepConfig(u_covariance="schur", adversary_covar=SV))
    Q = sad.game.Qtt
    Su = Q[:, 1, 1] - Q[:, 1, 2] ** 2 / Q[:, 2, 2]
    np.testing.assert_allclose(schur.policy.inv_pol_covar[:, 0, 0], Su, rtol=1e-12)
    np.testing.assert_allclose(sad.policy.inv_pol_covar[:, 0, 0], Q[:, 1, 1], rtol=1e-12)
    np.testing.assert_allclose(schur.policy.K, sad.policy.K, atol=1e-14)
    assert np.all(schur.policy.pol_covar < sad.policy.pol_covar)


# ------------------------------------------------------------------ (3) dual search, both players
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_dual_search_meets_the_bound_with_both_players_acting(seed):
    dX, dU = 4, 2
    dyn, Cm, cv, ref = lq_game(seed)
    eps = np.array([0.5, 5.0, 40.0])
    res = game_cstep.kl_constrained_game_step(dyn, Cm, cv, ref, eps)
    assert res.converged.all() and res.bounded.all() and not res.inactive.any()
    assert np.all(np.abs(res.kl - eps) < 0.1 * eps)
    assert res.eta[0] > res.eta[1] > res.eta[2]
    # The adversary acts: its mean disturbance is not small, and the u controller differs from
    # the single-player C-step's at the same eta.
    assert np.abs(res.z_mean[..., dX + dU:]).max(axis=(-1, -2)).min() > 0.1
    xu = slice(0, dX + dU)
    dyn_xu = SimpleNamespace(Fm=dyn.Fm[..., xu], fv=dyn.fv, dyn_covar=dyn.dyn_covar,
                             x0mu=dyn.x0mu, x0sigma=dyn.x0sigma)
    fCm, fcv = cstep.kl_augmented_cost(Cm[..., xu, xu], cv[..., xu], ref, res.eta)
    lq = lqr.lqr_backward(dyn_xu.Fm, dyn_xu.fv, fCm, fcv)
    assert np.abs(res.policy.k - lq.k).max() > 0.05
    # The returned pair is the saddle point of the augmented game at the returned eta.
    sad = game_cstep.game_step_at_eta(dyn, Cm, cv, ref, res.eta)
    np.testing.assert_allclose(res.policy.K, sad.policy.K, atol=1e-12)
    np.testing.assert_allclose(res.adversary.k, sad.adversary.k, atol=1e-12)
    np.testing.assert_allclose(res.kl, sad.kl, rtol=1e-12)
    # The z marginals follow the full joint dynamics x' = Fm z + fv + w.
    m_next = np.einsum("...ij,...j->...i", dyn.Fm[:, :-1], res.z_mean[:, :-1]) + dyn.fv[:, :-1]
    np.testing.assert_allclose(res.z_mean[:, 1:, :dX], m_next, atol=1e-10)
    S_next = dyn.Fm[:, :-1] @ res.z_cov[:, :-1] @ np.swapaxes(dyn.Fm[:, :-1], -1, -2) + dyn.dyn_covar[:, :-1]
    np.testing.assert_allclose(res.z_cov[:, 1:, :dX, :dX], S_next, atol=1e-10)
    # An independent KL formula on the closed-loop state marginals.
    kl_alt = lqr.traj_kl_closed_form(res.policy, ref, res.z_mean[..., :dX], res.z_cov[..., :dX, :dX])
    np.testing.assert_allclose(kl_alt.sum(-1), res.kl, rtol=1e-6)
    # The "schur" covariance option is searched the same way.
    schur = game_cstep.kl_constrained_game_step(
        dyn, Cm, cv, ref, eps, config=game_cstep.GameCStepConfig(u_covariance="schur"))
    assert schur.converged.all() and np.all(np.abs(schur.kl - eps) < 0.1 * eps)


def test_marginals_match_monte_carlo_rollouts():
    """Sampling both returned controllers on the fitted dynamics reproduces z_mean, z_cov and the cost."""
    dyn, Cm, cv, ref = lq_game(3, M=1, T=10)
    cfg = game_cstep.GameCStepConfig(adversary_covar=0.05)
    res = game_cstep.kl_constrained_game_step(dyn, Cm, cv, ref, 5.0, config=cfg)
    assert res.converged.all()
    rng = np.random.default_rng(0)
    n, dX = 20_000, 4
    x = dyn.x0mu + rng.standard_normal((1, n, dX)) @ np.linalg.cholesky(dyn.x0sigma[0]).T
    total = np.zeros((1, n))
    for t in range(10):
        u = res.policy.act(t, x, rng.standard_normal((1, n, 2)))
        v = res.adversary.act(t, x, rng.standard_normal((1, n, 2)))
        z = np.concatenate([x, u, v], axis=-1)
        se = z.std(axis=1) / np.sqrt(n)
        assert np.all(np.abs(z.mean(axis=1) - res.z_mean[:, t]) < 5 * se + 1e-12)
        total += 0.5 * np.einsum("mni,mij,mnj->mn", z, Cm[:, t], z) + z @ cv[0, t]
        w = rng.standard_normal((1, n, dX)) @ np.linalg.cholesky(dyn.dyn_covar[0, t]).T
        x = np.einsum("mij,mnj->mni", dyn.Fm[:, t], z) + dyn.fv[:, t, None] + w
    est = cstep.estimate_cost(Cm, cv, res.z_mean, res.z_cov).sum(-1)
    assert abs(total.mean() - est[0]) < 5 * total.std() / np.sqrt(n)
    np.testing.assert_allclose(np.cov(z[0].T), res.z_cov[0, -1], atol=0.05)


def test_kl_rising_below_the_unbounded_eta_is_handled():
    """KL(eta) of a game falls, then rises again below the eta where the adversary becomes
    unbounded. The search meets the bound on the falling branch where it can, and otherwise stops
    at the smallest KL of a bounded game."""
    dyn, Cm, cv, ref = lq_game(1, gamma=5.0)
    etas = np.logspace(-2, 2, 200)
    kl1 = eta_scan(entry(dyn, 1), Cm[1], cv[1], ref[1], etas)
    i_min = int(np.argmin(kl1))
    assert np.isinf(kl1[-1]) and np.all(np.diff(kl1[:i_min]) < 0) and kl1[i_min + 5] > kl1[i_min]
    assert kl1.min() < 5.0 < kl1[i_min + 1:][np.isfinite(kl1[i_min + 1:])].max()
    # From any start: below the falling branch, on the rising one, and in the unbounded region.
    eta0 = np.array([0.01, 1.0, 12.0, 100.0])
    dyn4 = SimpleNamespace(**{k: tile(getattr(dyn, k)[1], 4) for k in DYN})
    ref4 = LinearGaussianPolicy(tile(ref.K[1], 4), tile(ref.k[1], 4), tile(ref.pol_covar[1], 4))
    res = game_cstep.kl_constrained_game_step(dyn4, tile(Cm[1], 4), tile(cv[1], 4), ref4, 5.0, eta0=eta0)
    assert res.converged.all() and res.bounded.all() and np.all(np.abs(res.kl - 5.0) < 0.5)
    assert np.all(res.eta < etas[i_min]) and np.isfinite(res.unbounded_eta[3])
    # Infeasible: the smallest bounded KL of condition 0 is above 0.5.
    kl0 = eta_scan(entry(dyn, 0), Cm[0], cv[0], ref[0], etas)
    res = game_cstep.kl_constrained_game_step(entry(dyn, 0), Cm[0], cv[0], ref[0], 0.5)
    assert kl0.min() > 0.5 and not res.converged and res.bounded
    assert res.kl <= kl0.min() * (1 + 1e-3) and res.eta < res.unbounded_eta


# ------------------------------------------------------------------ (3b) large eta, confident reference
def confident_game(seed, K_max, precision, T=10):
    """``lq_game`` (one condition) with the action u in units s times smaller and a confident
    reference: gains of largest entry K_max, precision ``precision`` I (the late-MDGPS regime)."""
    dyn, Cm, cv, ref = lq_game(seed, M=1, T=T)
    rng = np.random.default_rng(100 + seed)
    dX, dU = 4, 2
    K0, k0 = 0.3 * rng.standard_normal(ref.K.shape), 0.3 * rng.standard_normal(ref.k.shape)
    s = K_max / np.abs(K0).max()
    u = slice(dX, dX + dU)
    dyn.Fm[..., u] /= s
    Cm[..., u, :] /= s
    Cm[..., :, u] /= s
    cv[..., u] /= s
    S = np.broadcast_to(np.eye(dU) / precision, ref.pol_covar.shape)
    return dyn, Cm, cv, LinearGaussianPolicy(s * K0, s * k0, S)


@pytest.mark.parametrize("K_max, precision, eta", [(30.0, 1e4, 1e6), (100.0, 1e6, 1e10)])
def test_large_eta_matches_a_high_precision_reference(K_max, precision, eta):
    """At large eta a confident reference puts K'PK blocks into the augmented cost that are many
    orders above Cm / eta, and in absolute coordinates the pass subtracts them to round-off (the
    adversary's gains then come out 1e-3 off, or Q~_vv loses definiteness and the game is
    reported unbounded). The saddle point at that eta equals the game solved in 60-digit
    arithmetic: the adversary and the u player's change to the reference to 1e-10, the u gains
    within one unit in the last place; the same through the dual search (bound inactive at
    min_eta = eta)."""
    dX, dU = 4, 2
    dyn, Cm, cv, ref = confident_game(0, K_max, precision)
    T = Cm.shape[1]
    cost = [precise_lq.augmented_cost(Cm[0, t], cv[0, t], ref.K[0, t], ref.k[0, t],
                                      ref.inv_pol_covar[0, t], eta, dX + dU) for t in range(T)]
    exact = precise_lq.backward(dyn.Fm[0], dyn.fv[0], None, None, dU, decimal_cost=cost,
                                reference=(ref.K[0], ref.k[0]))
    assert exact["u_ok"].all() and exact["v_ok"].all()

    def rel(a, b):
        return np.abs(a - b).max() / np.abs(b).max()

    sad = game_cstep.game_step_at_eta(dyn, Cm, cv, ref, eta)
    assert sad.bounded.all() and sad.v_ok.all()
    assert rel(sad.adversary.K[0], exact["Kv"]) < 1e-10 and rel(sad.adversary.k[0], exact["kv"]) < 1e-10
    assert rel(sad.game.Ku[0], exact["dKu"]) < 1e-10 and rel(sad.game.ku[0], exact["dku"]) < 1e-10
    for ours, want in ((sad.policy.K[0], exact["Ku"]), (sad.policy.k[0], exact["ku"])):
        assert np.all(np.abs(ours - want) <= np.spacing(np.abs(want)))
    res = game_cstep.kl_constrained_game_step(dyn, Cm, cv, ref, 1e9,
                                              config=game_cstep.GameCStepConfig(min_eta=eta))
    assert res.inactive.all() and res.bounded.all() and np.all(res.eta == eta)
    for a, b in ((res.policy.K, sad.policy.K), (res.policy.k, sad.policy.k),
                 (res.adversary.K, sad.adversary.K), (res.adversary.k, sad.adversary.k)):
        np.testing.assert_array_equal(a, b)


def test_asymmetric_cost_counts_by_its_symmetric_part():
    """0.5 z'Cm z sees only sym(Cm): the game step with an asymmetric Cm is that of sym(Cm)."""
    dyn, Cm, cv, ref = lq_game(10)
    A = np.random.default_rng(10).standard_normal(Cm.shape)
    asym = Cm + 0.3 * (A - np.swapaxes(A, -1, -2))
    eps = np.array([0.5, 5.0, 40.0])
    res = game_cstep.kl_constrained_game_step(dyn, asym, cv, ref, eps)
    want = game_cstep.kl_constrained_game_step(dyn, Cm, cv, ref, eps)
    assert want.converged.all() and want.bounded.all()
    np.testing.assert_array_equal(res.iterations, want.iterations)
    np.testing.assert_allclose(res.eta, want.eta, rtol=1e-12)
    for a, b in ((res.policy.K, want.policy.K), (res.policy.k, want.policy.k),
                 (res.adversary.K, want.adversary.K), (res.adversary.k, want.adversary.k)):
        np.testing.assert_allclose(a, b, atol=1e-12)


# ------------------------------------------------------------------ (4) gamma below critical
def stationary_game(gammas, T=15):
    """Double-integrator-like system with cost x'x + 0.1 u^2 - gamma v^2 and pbar = N(0, 1)."""
    A = np.array([[1.0, 0.1], [0.0, 0.95]])
    B = np.array([[0.0], [0.1]])
    E = np.array([[0.05], [0.1]])
    G = len(gammas)
    Cm = np.zeros((G, T, 4, 4))
    Cm[..., :2, :2] = np.eye(2)
    Cm[..., 2, 2] = 0.1
    Cm[..., 3, 3] = -np.asarray(gammas)[:, None]
    cv = np.zeros((G, T, 4))
    cv[..., 0] = -1.0
    dyn = SimpleNamespace(Fm=np.broadcast_to(np.c_[A, B, E], (G, T, 2, 4)).copy(), fv=np.zeros((G, T, 2)),
                          dyn_covar=np.broadcast_to(1e-4 * np.eye(2), (G, T, 2, 2)).copy(),
                          x0mu=np.broadcast_to([1.0, 0.0], (G, 2)).copy(),
                          x0sigma=np.broadcast_to(1e-2 * np.eye(2), (G, 2, 2)).copy())
    ref = LinearGaussianPolicy(np.zeros((G, T, 1, 2)), np.zeros((G, T, 1)), np.ones((G, T, 1, 1)))
    return dyn, Cm, cv, ref, (A, B, E)


def test_gamma_below_the_critical_value_is_flagged_unbounded():
    T = 15
    _, _, _, _, (A, B, E) = stationary_game([1.0], T)
    Q, R = np.eye(2), 0.1 * np.eye(1)
    g_game = idg.critical_gamma(A, B, E, Q, R, None, T).gamma  # u free (eta -> 0)
    g_open = idg.critical_gamma(A, B, E, Q, R, np.zeros((1, 2)), T).gamma  # u pinned to pbar = 0
    assert g_open > 2 * g_game
    # The two limits: eta -> 0 is the free game, eta -> infinity the adversary against pbar (u = 0).
    factors = np.array([0.9, 1.1])
    for g_crit, eta in ((g_game, 1e-8), (g_open, 1e8)):
        dyn, Cm, cv, ref, _ = stationary_game(factors * g_crit, T)
        assert game_cstep.game_step_at_eta(dyn, Cm, cv, ref, eta).bounded.tolist() == [False, True]
    gammas = [0.5 * g_game, 0.95 * g_game, 1.2 * g_game, 2.0 * g_open]
    dyn, Cm, cv, ref, _ = stationary_game(gammas, T)
    res = game_cstep.kl_constrained_game_step(dyn, Cm, cv, ref, 0.1)
    assert res.bounded.tolist() == [False, False, True, True]
    assert res.converged.tolist() == [False, False, False, True]
    assert np.all(res.iterations < game_cstep.GameCStepConfig().max_iterations)
    # Below the critical gamma of the free game: unbounded down to min_eta; pbar and v = 0 returned.
    assert np.all(res.unbounded_eta[:2] == game_cstep.GameCStepConfig().min_eta)
    np.testing.assert_array_equal(res.policy.K[:2], ref.K[:2])
    np.testing.assert_allclose(res.policy.pol_covar[:2], ref.pol_covar[:2])
    assert np.all(res.adversary.K[:2] == 0) and np.all(res.adversary.k[:2] == 0) and np.all(res.kl[:2] == 0)
    # Between the two critical values: bounded only for small eta, where the KL is above 0.1.
    assert res.eta[2] < res.unbounded_eta[2] < np.inf and res.kl[2] > 0.1
    # The game is bounded at the returned eta and the adversary unbounded at unbounded_eta.
    assert game_cstep.game_step_at_eta(dyn, Cm, cv, ref, np.full(4, res.eta[2])).bounded[2]
    sad_hi = game_cstep.game_step_at_eta(dyn, Cm, cv, ref, np.full(4, res.unbounded_eta[2]))
    assert not sad_hi.bounded[2] and not sad_hi.v_ok[2].all()
    # Above the critical gamma against pbar itself the step is an ordinary converged C-step.
    assert abs(res.kl[3] - 0.1) < 0.01 and np.isinf(res.unbounded_eta[3])
    with pytest.raises(game_cstep.UnboundedAdversaryError, match="condition 0") as err:
        game_cstep.kl_constrained_game_step(dyn, Cm, cv, ref, 0.1,
                                            config=game_cstep.GameCStepConfig(raise_unbounded=True))
    assert err.value.condition == 0


# ------------------------------------------------------------------ (5) batched = per problem
def test_batched_equals_one_problem_at_a_time():
    dyn, Cm, cv, ref = lq_game(4, M=4, gamma=5.0)
    Cm[3, ..., 6:, 6:] = -0.05 * np.eye(2)  # condition 3: unbounded at every eta
    eps = np.array([1.0, 3.0, 10.0, 1.0])
    eta0 = np.array([1.0, 0.1, 100.0, 1.0])
    res = game_cstep.kl_constrained_game_step(dyn, Cm, cv, ref, eps, eta0=eta0)
    assert not res.bounded[3] and res.bounded[:3].all()
    assert len(set(res.iterations.tolist())) > 1
    for m in range(4):
        one = game_cstep.kl_constrained_game_step(entry(dyn, m), Cm[m], cv[m], ref[m], eps[m], eta0=eta0[m])
        assert one.iterations == res.iterations[m]
        assert one.converged == res.converged[m] and one.bounded == res.bounded[m]
        np.testing.assert_allclose(one.eta, res.eta[m], rtol=1e-12)
        np.testing.assert_allclose(one.kl, res.kl[m], rtol=1e-10)
        np.testing.assert_allclose(one.policy.K, res.policy.K[m], atol=1e-10)
        np.testing.assert_allclose(one.policy.pol_covar, res.policy.pol_covar[m], atol=1e-12)
        np.testing.assert_allclose(one.adversary.K, res.adversary.K[m], atol=1e-10)
        np.testing.assert_allclose(one.z_cov, res.z_cov[m], atol=1e-10)


# ------------------------------------------------------------------ eta raising, cost, errors
def test_non_pd_raises_eta_until_pd():
    """A concave action cost (Cuu = -2) needs eta > about 2 for Q~_uu = Cuu / eta + P > 0."""
    dyn, Cm, cv, _ = tiny_game(3)
    Cm = Cm.copy()
    Cm[:, 1, 1] = -2.0
    Cm[:, 0, 1] = Cm[:, 1, 0] = Cm[:, 1, 2] = Cm[:, 2, 1] = 0.0
    ref = LinearGaussianPolicy(np.zeros((3, 1, 1)), np.zeros((3, 1)), np.ones((3, 1, 1)))
    loose = game_cstep.kl_constrained_game_step(dyn, Cm, cv, ref, 1e6, eta0=1e-3)
    assert loose.converged and loose.inactive and loose.bounded
    assert 2.0 < loose.eta < 8.0
    assert np.all(np.linalg.eigvalsh(loose.policy.inv_pol_covar) > 0)
    tight = game_cstep.kl_constrained_game_step(dyn, Cm, cv, ref, 0.05, eta0=1e-3)
    assert tight.converged and not tight.inactive and abs(tight.kl - 0.05) < 0.005
    assert tight.eta > loose.eta


def test_augmented_cost_matches_the_single_player_one_on_the_xu_block():
    dyn, Cm, cv, ref = lq_game(5)
    eta = np.array([0.3, 2.0, 50.0])
    fCm, fcv = cstep.kl_augmented_cost(Cm, cv, ref, eta, max_ent_weight=0.5)  # over [x; u; v]
    gCm, gcv = cstep.kl_augmented_cost(Cm[..., :6, :6], cv[..., :6], ref, eta, max_ent_weight=0.5)
    np.testing.assert_allclose(fCm[..., :6, :6], gCm, rtol=1e-12)
    np.testing.assert_allclose(fcv[..., :6], gcv, rtol=1e-12)
    scale = (eta + 0.5)[:, None, None, None]
    np.testing.assert_allclose(fCm[..., 6:, :], Cm[..., 6:, :] / scale, rtol=1e-12)
    np.testing.assert_allclose(fcv[..., 6:], cv[..., 6:] / scale[..., 0], rtol=1e-12)


def test_errors_are_clear():
    dyn, Cm, cv, ref = lq_game(6)
    bad = Cm.copy()
    bad[2, :, 4:6, 4:6] = -1e30 * np.eye(2)  # condition 2: Q~_uu indefinite for every eta <= 1e16
    with pytest.raises(cstep.NonPositiveDefiniteError, match="condition 2"):
        game_cstep.kl_constrained_game_step(dyn, bad, cv, ref, np.ones(3))
    nan_dyn = SimpleNamespace(**{k: getattr(dyn, k).copy() for k in DYN})
    nan_dyn.Fm[1, 3] = np.nan
    with pytest.raises(ValueError, match="Fm is not finite for condition 1"):
        game_cstep.kl_constrained_game_step(nan_dyn, Cm, cv, ref, np.ones(3))
    with pytest.raises(ValueError, match="epsilon"):
        game_cstep.kl_constrained_game_step(dyn, Cm, cv, ref, np.array([1.0, 0.0, 1.0]))
    no_v = SimpleNamespace(**{k: getattr(dyn, k) for k in DYN})
    no_v.Fm = dyn.Fm[..., :6]
    with pytest.raises(ValueError, match="no v input"):
        game_cstep.kl_constrained_game_step(no_v, Cm[..., :6, :6], cv[..., :6], ref, 1.0)
    with pytest.raises(ValueError, match="reference K"):
        game_cstep.kl_constrained_game_step(dyn, Cm, cv, ref[0], 1.0)
    with pytest.raises(ValueError, match="u_covariance"):
        game_cstep.GameCStepConfig(u_covariance="quu")


def test_step_errors_survive_a_trip_to_a_worker_process():
    """Sweep workers send these errors back pickled; they must keep their fields and message."""
    import pickle

    for err in (game_cstep.UnboundedAdversaryError(3, 0.5), cstep.NonPositiveDefiniteError(1, 1e16)):
        back = pickle.loads(pickle.dumps(err))
        assert type(back) is type(err) and (back.condition, back.eta) == (err.condition, err.eta)
        assert str(back) == str(err)
