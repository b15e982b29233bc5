"""Tests of gps_idg.maths.cstep: the KL-constrained step, its dual search, the step-size rule."""

from types import SimpleNamespace

import numpy as np
import pytest
from scipy.optimize import minimize

from gps_idg.maths import cstep, lqr
from gps_idg.maths.linear_gaussian import LinearGaussianPolicy

import precise_lq


def lq_problem(seed, M=3, T=20, dX=4, dU=2):
    """Random stable-ish linear-Gaussian dynamics, a convex quadratic cost and a reference controller."""
    rng = np.random.default_rng(seed)
    A = np.eye(dX) + 0.05 * rng.standard_normal((M, T, dX, dX))
    B = 0.2 * rng.standard_normal((M, T, dX, dU))
    dyn = SimpleNamespace(
        Fm=np.concatenate([A, B], axis=-1),
        fv=0.05 * rng.standard_normal((M, T, dX)),
        dyn_covar=np.broadcast_to(1e-3 * np.eye(dX), (M, T, dX, dX)).copy(),
        x0mu=rng.standard_normal((M, dX)),
        x0sigma=np.broadcast_to(1e-2 * np.eye(dX), (M, dX, dX)).copy(),
    )
    G = rng.standard_normal((M, T, dX + dU, dX + dU))
    Cm = 0.1 * G @ np.swapaxes(G, -1, -2) / (dX + dU)
    Cm[..., :dX, :dX] += np.eye(dX)
    Cm[..., dX:, dX:] += 0.1 * np.eye(dU)
    cv = rng.standard_normal((M, T, dX + dU))
    W = 0.5 * rng.standard_normal((M, T, dU, dU))
    ref = LinearGaussianPolicy(
        0.1 * rng.standard_normal((M, T, dU, dX)),
        0.1 * rng.standard_normal((M, T, dU)),
        W @ np.swapaxes(W, -1, -2) + 0.5 * np.eye(dU),
    )
    return dyn, Cm, cv, ref


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_dual_search_meets_the_kl_bound(seed):
    dyn, Cm, cv, ref = lq_problem(seed)
    eps = np.array([0.5, 5.0, 40.0])  # conditions converge at different iterations
    res = cstep.kl_constrained_step(dyn, Cm, cv, ref, eps, eta0=1.0)
    assert res.converged.all() and not res.inactive.any()
    assert np.all(np.abs(res.kl - eps) < 0.1 * eps)
    # The reported KL is the KL of the returned controller under its own marginals.
    xu_mean, xu_cov = lqr.forward_gaussian(res.policy.K, res.policy.k, res.policy.pol_covar,
                                     dyn.Fm, dyn.fv, dyn.dyn_covar, dyn.x0mu, dyn.x0sigma)
    np.testing.assert_allclose(lqr.traj_kl(res.policy, ref, xu_mean, xu_cov).sum(-1), res.kl, rtol=1e-8)
    kl_alt = lqr.traj_kl_closed_form(res.policy, ref, xu_mean[..., :4], xu_cov[..., :4, :4]).sum(-1)
    np.testing.assert_allclose(kl_alt, res.kl, rtol=1e-6)
    np.testing.assert_allclose(res.xu_mean, xu_mean)
    # A looser bound needs a smaller multiplier.
    assert res.eta[0] > res.eta[1] > res.eta[2]
    assert len(set(res.iterations.tolist())) > 1 or res.iterations.max() > 1


def test_batched_equals_one_condition_at_a_time():
    dyn, Cm, cv, ref = lq_problem(3)
    eps = np.array([1.0, 3.0, 10.0])
    eta0 = np.array([1.0, 0.1, 100.0])
    res = cstep.kl_constrained_step(dyn, Cm, cv, ref, eps, eta0=eta0)
    for m in range(3):
        names = ("Fm", "fv", "dyn_covar", "x0mu", "x0sigma")
        dyn_m = SimpleNamespace(**{k: getattr(dyn, k)[m] for k in names})
        one = cstep.kl_constrained_step(dyn_m, Cm[m], cv[m], ref[m], eps[m], eta0=eta0[m])
        assert one.iterations == res.iterations[m]
        np.testing.assert_allclose(one.eta, res.eta[m], rtol=1e-12)
        np.testing.assert_allclose(one.policy.K, res.policy.K[m], atol=1e-10)
        np.testing.assert_allclose(one.policy.pol_covar, res.policy.pol_covar[m], atol=1e-12)


def test_new_controller_solves_the_lagrangian():
    """For the final eta, the controller equals the max-entropy LQR of cost/eta - log pbar."""
    dyn, Cm, cv, ref = lq_problem(4, M=2)
    res = cstep.kl_constrained_step(dyn, Cm, cv, ref, np.array([2.0, 8.0]))
    fCm, fcv = cstep.kl_augmented_cost(Cm, cv, ref, res.eta)
    PKLm = cstep._kl_terms(ref.K, ref.k, ref.inv_pol_covar)[0]
    np.testing.assert_allclose(fCm, Cm / res.eta[:, None, None, None] + PKLm)
    back = lqr.lqr_backward(dyn.Fm, dyn.fv, fCm, fcv)
    np.testing.assert_allclose(res.policy.K, back.K, atol=1e-10)
    np.testing.assert_allclose(res.policy.inv_pol_covar, back.Quu, rtol=1e-8, atol=1e-10)


def confident_problem(seed, K_max, precision, T=10):
    """``lq_problem`` (one condition) with the action in units s times smaller and a confident
    reference: gains of largest entry K_max, precision ``precision`` I (the late-MDGPS regime)."""
    dyn, Cm, cv, ref = lq_problem(seed, M=1, T=T)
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


@pytest.mark.parametrize("K_max, precision, eta", [(30.0, 1e4, 1e6), (100.0, 1e6, 1e10), (1e3, 1e2, 1e6)])
def test_large_eta_matches_a_high_precision_reference(K_max, precision, eta):
    """At large eta a confident reference puts K'PK blocks into the augmented cost that are many
    orders above Cm / eta. The controller at that eta (the bound inactive at min_eta = eta)
    equals the LQR of the augmented cost solved in 60-digit arithmetic, rounded: within one
    unit in the last place (the absolute-coordinate form is tens of units off)."""
    dyn, Cm, cv, ref = confident_problem(0, K_max, precision)
    res = cstep.kl_constrained_step(dyn, Cm, cv, ref, 1e9, config=cstep.CStepConfig(min_eta=eta))
    assert res.inactive and res.eta == eta
    T = Cm.shape[1]
    cost = [precise_lq.augmented_cost(Cm[0, t], cv[0, t], ref.K[0, t], ref.k[0, t],
                                      ref.inv_pol_covar[0, t], eta, Cm.shape[-1]) for t in range(T)]
    exact = precise_lq.backward(dyn.Fm[0], dyn.fv[0], None, None, 2, decimal_cost=cost)
    assert exact["u_ok"].all()
    for ours, want in ((res.policy.K[0], exact["Ku"]), (res.policy.k[0], exact["ku"])):
        assert np.all(np.abs(ours - want) <= np.spacing(np.abs(want)))


def test_asymmetric_cost_counts_by_its_symmetric_part():
    """0.5 xu'Cm xu sees only sym(Cm); the C-step with an asymmetric Cm is the C-step of sym(Cm)
    (the change to relative coordinates uses Cm c0, which differs from sym(Cm) c0)."""
    dyn, Cm, cv, ref = lq_problem(9)
    A = np.random.default_rng(9).standard_normal(Cm.shape)
    asym = Cm + 0.3 * (A - np.swapaxes(A, -1, -2))
    eps = np.array([0.5, 2.0, 10.0])
    res = cstep.kl_constrained_step(dyn, asym, cv, ref, eps)
    want = cstep.kl_constrained_step(dyn, Cm, cv, ref, eps)
    np.testing.assert_array_equal(res.iterations, want.iterations)
    np.testing.assert_allclose(res.eta, want.eta, rtol=1e-12)
    np.testing.assert_allclose(res.policy.K, want.policy.K, atol=1e-12)
    np.testing.assert_allclose(res.policy.k, want.policy.k, atol=1e-12)
    np.testing.assert_allclose(res.kl, want.kl, rtol=1e-10)


# ------------------------------------------------------------------ brute force on a tiny 1-D system
A1, B1, F1, W1 = 0.9, 0.5, 0.1, 0.01  # x' = A x + B u + F + w, w ~ N(0, W)
M0, S0 = 1.0, 0.1  # x0 ~ N(M0, S0)
CXX, CUU, CXU, CX, CU = 2.0, 0.3, 0.1, -0.5, 0.2  # cost 0.5 y' C y + y' c, y = [x, u]
T1 = 3
KB, kB, SB = np.array([-0.2, 0.1, 0.0]), np.array([0.3, -0.1, 0.2]), np.array([0.5, 0.8, 1.2])


def tiny_problem():
    Fm = np.broadcast_to([[A1, B1]], (T1, 1, 2)).copy()
    dyn = SimpleNamespace(Fm=Fm, fv=np.full((T1, 1), F1), dyn_covar=np.full((T1, 1, 1), W1),
                          x0mu=np.array([M0]), x0sigma=np.array([[S0]]))
    Cm = np.broadcast_to([[CXX, CXU], [CXU, CUU]], (T1, 2, 2)).copy()
    cv = np.broadcast_to([CX, CU], (T1, 2)).copy()
    ref = LinearGaussianPolicy(KB[:, None, None], kB[:, None], SB[:, None, None])
    return dyn, Cm, cv, ref


def cost_and_kl(theta):
    """Expected cost and KL to the reference of u_t ~ N(K_t x + k_t, s_t), written out in scalars."""
    K, k, s = theta[:T1], theta[T1:2 * T1], np.exp(theta[2 * T1:])
    m, v = M0, S0
    cost = kl = 0.0
    for t in range(T1):
        mu_u = K[t] * m + k[t]
        v_u = K[t] ** 2 * v + s[t]
        c_xu = K[t] * v
        quad = CXX * (v + m * m) + CUU * (v_u + mu_u**2) + 2 * CXU * (c_xu + m * mu_u)
        cost += 0.5 * quad + CX * m + CU * mu_u
        dK, dk = K[t] - KB[t], k[t] - kB[t]
        mean_term = (dK**2 * (v + m * m) + 2 * dK * dk * m + dk**2) / SB[t]
        kl += 0.5 * (s[t] / SB[t] - 1 + np.log(SB[t] / s[t]) + mean_term)
        m, v = A1 * m + B1 * mu_u + F1, A1**2 * v + B1**2 * v_u + 2 * A1 * B1 * c_xu + W1
    return cost, kl


def brute_force(eps):
    theta0 = np.r_[KB, kB, np.log(SB)]
    out = minimize(lambda th: cost_and_kl(th)[0], theta0, method="SLSQP",
                   constraints=[{"type": "ineq", "fun": lambda th: eps - cost_and_kl(th)[1]}],
                   options={"ftol": 1e-14, "maxiter": 500})
    assert out.success
    return out.x


@pytest.mark.parametrize("eps", [0.05, 0.3, 1.5])
def test_matches_a_generic_constrained_optimiser(eps):
    dyn, Cm, cv, ref = tiny_problem()
    res = cstep.kl_constrained_step(dyn, Cm, cv, ref, eps)
    assert res.converged and abs(res.kl - eps) < 0.1 * eps
    theta_c = np.r_[res.policy.K[:, 0, 0], res.policy.k[:, 0], np.log(res.policy.pol_covar[:, 0, 0])]
    cost_c, kl_c = cost_and_kl(theta_c)
    np.testing.assert_allclose(kl_c, res.kl, rtol=1e-8)  # independent KL formula agrees
    # The constrained optimum at the KL level the dual search reached is the C-step's controller.
    theta_b = brute_force(float(res.kl))
    cost_b, kl_b = cost_and_kl(theta_b)
    np.testing.assert_allclose(theta_c, theta_b, atol=1e-5)
    assert cost_c <= cost_b + 1e-7
    # And the expected cost from the Gaussian marginals matches the scalar formula.
    np.testing.assert_allclose(cstep.estimate_cost(Cm, cv, res.xu_mean, res.xu_cov).sum(), cost_c, rtol=1e-10)


def test_kl_decreases_along_a_fine_eta_scan():
    """Scan eta finely on the 1-D problem: KL(eta) is decreasing, and the C-step's eta sits where
    the scanned KL crosses epsilon."""
    dyn, Cm, cv, ref = tiny_problem()
    etas = np.logspace(-3, 3, 400)
    def tile(a):
        return np.broadcast_to(a, (400,) + a.shape)

    refs = LinearGaussianPolicy(tile(ref.K), tile(ref.k), tile(ref.pol_covar))
    fCm, fcv = cstep.kl_augmented_cost(tile(Cm), tile(cv), refs, etas)
    back = lqr.lqr_backward(dyn.Fm, dyn.fv, fCm, fcv)
    xu_mean, xu_cov = lqr.forward_gaussian(back.K, back.k, back.pol_covar,
                                     dyn.Fm, dyn.fv, dyn.dyn_covar, dyn.x0mu, dyn.x0sigma)
    kl = lqr.traj_kl(back, ref, xu_mean, xu_cov).sum(-1)
    assert np.all(np.diff(kl) < 0)
    eps = 0.3
    eta_cross = np.interp(np.log(eps), np.log(kl[::-1]), np.log(etas[::-1]))
    res = cstep.kl_constrained_step(dyn, Cm, cv, ref, eps)
    kl_scan_at_eta = np.interp(np.log(res.eta), np.log(etas), kl)
    assert abs(kl_scan_at_eta - eps) < 0.1 * eps
    assert abs(np.log(res.eta) - eta_cross) < 0.5


def test_constraint_inactive_at_min_eta():
    dyn, Cm, cv, ref = lq_problem(5, M=2)
    res = cstep.kl_constrained_step(dyn, Cm, cv, ref, np.array([1e9, 2.0]))
    assert res.inactive.tolist() == [True, False]
    assert res.converged.all()
    assert res.eta[0] == cstep.CStepConfig().min_eta and res.kl[0] < 1e9
    assert abs(res.kl[1] - 2.0) < 0.2


def test_non_pd_raises_eta_until_pd():
    """A concave action cost (Cuu = -2) needs eta > about 2 for Q~_uu = Cuu / eta + P > 0."""
    dyn, Cm, cv, _ = tiny_problem()
    Cm = Cm.copy()
    Cm[:, 1, 1] = -2.0
    Cm[:, 0, 1] = Cm[:, 1, 0] = 0.0
    ref = LinearGaussianPolicy(np.zeros((T1, 1, 1)), np.zeros((T1, 1)), np.ones((T1, 1, 1)))
    loose = cstep.kl_constrained_step(dyn, Cm, cv, ref, 1e6, eta0=1e-3)
    assert loose.converged and loose.inactive  # the bound cannot bind below the PD threshold
    assert 2.0 < loose.eta < 8.0
    assert np.all(np.linalg.eigvalsh(loose.policy.inv_pol_covar) > 0)
    tight = cstep.kl_constrained_step(dyn, Cm, cv, ref, 0.05, eta0=1e-3)
    assert tight.converged and not tight.inactive and abs(tight.kl - 0.05) < 0.005
    assert tight.eta > loose.eta


def test_non_pd_past_the_bound_is_a_clear_error():
    dyn, Cm, cv, ref = lq_problem(6, M=3)
    Cm = Cm.copy()
    Cm[2, :, 4:, 4:] = -1e30 * np.eye(2)  # condition 2: Q~_uu stays indefinite for every eta <= 1e16
    with pytest.raises(cstep.NonPositiveDefiniteError, match="condition 2") as err:
        cstep.kl_constrained_step(dyn, Cm, cv, ref, np.ones(3))
    assert err.value.condition == 2 and err.value.eta >= 1e16
    dyn.Fm[1, 3] = np.nan
    with pytest.raises(ValueError, match="Fm is not finite for condition 1"):
        cstep.kl_constrained_step(dyn, lq_problem(6, M=3)[1], cv, ref, np.ones(3))


def test_input_checks():
    dyn, Cm, cv, ref = lq_problem(7, M=2)
    with pytest.raises(ValueError, match="epsilon"):
        cstep.kl_constrained_step(dyn, Cm, cv, ref, np.array([1.0, 0.0]))
    with pytest.raises(ValueError, match="reference K"):
        cstep.kl_constrained_step(dyn, Cm, cv, ref[0], 1.0)


# ------------------------------------------------------------------ cost estimate and step size
def test_laplace_cost_matches_monte_carlo():
    dyn, Cm, cv, ref = lq_problem(8, M=1, T=10)
    est = cstep.laplace_cost(ref, dyn, Cm, cv, cc=0.5)
    rng = np.random.default_rng(0)
    n = 40_000
    x = dyn.x0mu[0] + rng.standard_normal((n, 4)) @ np.linalg.cholesky(dyn.x0sigma[0]).T
    total = np.zeros(n)
    for t in range(10):
        u = ref[0].act(t, x, rng.standard_normal((n, 2)))
        y = np.concatenate([x, u], axis=1)
        total += 0.5 * np.einsum("ni,ij,nj->n", y, Cm[0, t], y) + y @ cv[0, t] + 0.5
        w = rng.standard_normal((n, 4)) @ np.linalg.cholesky(dyn.dyn_covar[0, t]).T
        x = y @ dyn.Fm[0, t].T + dyn.fv[0, t] + w
    se = total.std() / np.sqrt(n)
    assert abs(total.mean() - est[0]) < 4 * se


def test_step_size_rule_values():
    f = cstep.new_step_mult
    assert f(1.0, 10.0, 10.0) == 3.0  # actual = predicted: 10 / 2e-4 -> clipped to 5 -> max_step_mult 3
    assert f(1.0, 10.0, 5.0) == pytest.approx(1.0)  # 10 / (2 * 5)
    assert f(1.0, 10.0, 8.0) == pytest.approx(2.5)  # 10 / (2 * 2)
    assert f(2.0, 10.0, -10.0) == pytest.approx(0.5)  # 10 / 40 = 0.25 -> 0.5 = min_step_mult
    assert f(1.2, 10.0, 0.0) == pytest.approx(0.6)  # 10 / 20 = 0.5
    assert f(2.0, -1.0, -3.0) == pytest.approx(0.5)  # negative -> clipped 0.1 -> 0.2 -> 0.5
    cfg = cstep.StepSizeConfig(min_step_mult=0.01, max_step_mult=10.0)
    assert f(1.0, 10.0, 10.0, cfg) == pytest.approx(5.0)  # max_mult 5
    assert f(1.0, -1.0, 0.0, cfg) == pytest.approx(0.1)  # min_mult 0.1
    vec = f(np.array([1.0, 1.0]), np.array([10.0, 10.0]), np.array([5.0, 8.0]))
    np.testing.assert_allclose(vec, [1.0, 2.5])
    pred, act = cstep.step_improvements(np.array([10.0]), np.array([7.0]), np.array([8.0]))
    assert pred == 3.0 and act == 2.0
    assert cstep.kl_epsilon(1.0, 2.0, 100) == 200.0
