"""Tests of gps_idg.maths.priors and gps_idg.maths.dynamics: GMM NIW prior and per-step MAP
linear-Gaussian fits."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
from scipy import stats
from sklearn.mixture import GaussianMixture

from gps_idg.maths.dynamics import DynamicsConfig, DynamicsModel, fit_dynamics, fit_initial_state, prediction_error
from gps_idg.maths.priors import (
    GaussianMixturePrior,
    GMMPrior,
    GMMPriorConfig,
    NIWPrior,
    cluster_count,
    condition_gaussian,
    niw_map,
    transitions,
)


def tv_linear_system(rng, N, T, dX, dU, noise=None, u_std=3.0):
    """Rollouts of x' = A_t x + B_t u + c_t + w_t with random u; returns (X [N,T+1,dX], U, Fm, fv, W)."""
    A = 0.9 * np.eye(dX) + 0.1 * rng.standard_normal((T, dX, dX))
    B = rng.standard_normal((T, dX, dU))
    c = rng.standard_normal((T, dX))
    if noise is None:
        W = np.zeros((T, dX, dX))
    else:
        L = noise * rng.standard_normal((T, dX, dX))
        W = L @ np.swapaxes(L, -1, -2) + noise**2 * np.eye(dX)
    X = np.zeros((N, T + 1, dX))
    X[:, 0] = 2.0 * rng.standard_normal((N, dX))
    U = u_std * rng.standard_normal((N, T, dU))
    for t in range(T):
        w = rng.multivariate_normal(np.zeros(dX), W[t], size=N) if noise is not None else 0.0
        X[:, t + 1] = X[:, t] @ A[t].T + U[:, t] @ B[t].T + c[t] + w
    return X, U, np.concatenate([A, B], axis=-1), c, W


def small_prior_config(**kw):
    base = dict(max_clusters=4, min_samples_per_cluster=30, max_samples=20)
    base.update(kw)
    return GMMPriorConfig(**base)


# ----------------------------------------------------------------------------- known systems


def test_recovers_noise_free_tv_linear_system():
    rng = np.random.default_rng(0)
    X, U, Fm, fv, _ = tv_linear_system(rng, N=200, T=8, dX=4, dU=2)
    dyn = fit_dynamics(X, U)  # default regularisation 1e-6 on the [x, u] block
    assert dyn.Fm.shape == (8, 4, 6) and dyn.fv.shape == (8, 4) and dyn.dyn_covar.shape == (8, 4, 4)
    np.testing.assert_allclose(dyn.Fm, Fm, atol=1e-6)
    np.testing.assert_allclose(dyn.fv, fv, atol=1e-6)
    assert np.abs(dyn.dyn_covar).max() < 1e-4
    exact = fit_dynamics(X, U, config=DynamicsConfig(regularization=0.0))
    np.testing.assert_allclose(exact.Fm, Fm, atol=1e-10)
    np.testing.assert_allclose(exact.fv, fv, atol=1e-10)
    assert prediction_error(exact, X, U) < 1e-20


def test_gps_time_convention_leaves_last_step_zero():
    rng = np.random.default_rng(1)
    X, U, Fm, fv, _ = tv_linear_system(rng, N=100, T=6, dX=3, dU=2)
    dyn = fit_dynamics(X[:, :6], U, config=DynamicsConfig(regularization=0.0))  # X [N, T, dX]
    assert dyn.Fm.shape == (6, 3, 5)
    np.testing.assert_allclose(dyn.Fm[:5], Fm[:5], atol=1e-10)
    assert not dyn.Fm[5].any() and not dyn.fv[5].any() and not dyn.dyn_covar[5].any()
    assert transitions(X[:, :6], U).shape == (100, 5, 8)
    with pytest.raises(ValueError):
        fit_dynamics(X[:, :4], U)


def test_dyn_covar_within_sampling_error():
    rng = np.random.default_rng(2)
    N, T, dX, dU = 4000, 5, 3, 2
    X, U, Fm, fv, W = tv_linear_system(rng, N=N, T=T, dX=dX, dU=dU, noise=0.3)
    dyn = fit_dynamics(X, U)
    # Entry-wise standard error of a sample covariance: sqrt((W_ii W_jj + W_ij^2) / N).
    se = np.sqrt((np.einsum("tii,tjj->tij", W, W) + W**2) / N)
    z = np.abs(dyn.dyn_covar - W) / se
    assert z.max() < 5.0, z.max()
    assert np.abs(dyn.Fm - Fm).max() < 0.05  # regression error ~ 0.3 / sqrt(N) / input std
    # and the estimator is not trivially loose: a wrong covariance fails the same check
    assert (np.abs(1.1 * W - dyn.dyn_covar) / se).max() > 5.0


def test_strength_zero_equals_least_squares():
    rng = np.random.default_rng(3)
    N, T, dX, dU = 60, 6, 4, 2
    X, U, *_ = tv_linear_system(rng, N=N, T=T, dX=dX, dU=dU, noise=0.5)
    config = DynamicsConfig(regularization=0.0, prior=small_prior_config(strength=0.0))
    model = DynamicsModel(config, rng=np.random.default_rng(0))
    dyn = model.update(X, U)
    assert model.prior.fitted
    for t in range(T):
        A = np.c_[X[:, t], U[:, t], np.ones(N)]
        coef, *_ = np.linalg.lstsq(A, X[:, t + 1], rcond=None)
        np.testing.assert_allclose(dyn.Fm[t], coef[:-1].T, atol=1e-10)
        np.testing.assert_allclose(dyn.fv[t], coef[-1], atol=1e-10)
        resid = X[:, t + 1] - A @ coef
        np.testing.assert_allclose(dyn.dyn_covar[t], resid.T @ resid / N, atol=1e-10)
    # With a ridge term it is ridge regression on centred data with lambda = N * reg.
    reg = 0.1
    ridge = fit_dynamics(X, U, model.prior, DynamicsConfig(regularization=reg, prior=config.prior))
    no_prior = fit_dynamics(X, U, None, DynamicsConfig(regularization=reg))
    for t in (0, T - 1):
        xu = np.c_[X[:, t], U[:, t]]
        xc, yc = xu - xu.mean(0), X[:, t + 1] - X[:, t + 1].mean(0)
        F = np.linalg.solve(xc.T @ xc + N * reg * np.eye(dX + dU), xc.T @ yc).T
        np.testing.assert_allclose(ridge.Fm[t], F, atol=1e-10)
        np.testing.assert_allclose(no_prior.Fm[t], F, atol=1e-10)


# ----------------------------------------------------------------------------- NIW maths


def _random_spd(rng, D, scale=1.0):
    L = rng.standard_normal((D, D))
    return scale * (L @ L.T / D + np.eye(D))


def test_map_matches_closed_form_niw_posterior():
    """The MAP (mean="posterior") is the joint mode of the NIW posterior computed independently."""
    rng = np.random.default_rng(4)
    D, N = 4, 7
    mean0 = rng.standard_normal(D)
    kappa0, nu0 = 2.5, D + 5.0
    Psi0 = _random_spd(rng, D, 2.0)
    pts = rng.standard_normal((N, D)) * 1.5 + 0.7
    # Posterior by sequential one-point Bayesian updates (a different algebraic route).
    k, mean, nu, Psi = kappa0, mean0.copy(), nu0, Psi0.copy()
    for x in pts:
        d = x - mean
        Psi = Psi + k / (k + 1) * np.outer(d, d)
        mean = (k * mean + x) / (k + 1)
        k, nu = k + 1, nu + 1
    mode_mean, mode_sigma = mean, Psi / (nu + D + 2)  # joint posterior mode of NIW(mean, k, Psi, nu)

    prior = NIWPrior(mean0=mean0, Phi=Psi0, m=np.asarray(kappa0), n0=np.asarray(nu0 + D + 2))
    got_mean, got_sigma = niw_map(pts, prior, mean="posterior")
    np.testing.assert_allclose(got_mean, mode_mean, atol=1e-12)
    np.testing.assert_allclose(got_sigma, mode_sigma, atol=1e-12)
    emp_mean, emp_sigma = niw_map(pts, prior, mean="empirical")  # GPS: same sigma, sample mean
    np.testing.assert_allclose(emp_mean, pts.mean(0), atol=1e-14)
    np.testing.assert_allclose(emp_sigma, mode_sigma, atol=1e-12)

    def log_post(m_, S_):
        return (stats.multivariate_normal.logpdf(pts, m_, S_).sum()
                + stats.multivariate_normal.logpdf(m_, mean0, S_ / kappa0)
                + stats.invwishart.logpdf(S_, df=nu0, scale=Psi0))

    best = log_post(got_mean, got_sigma)
    for _ in range(30):  # the mode is a local maximum of the exact log posterior
        dm = 1e-3 * rng.standard_normal(D)
        dS = 1e-3 * rng.standard_normal((D, D))
        assert log_post(got_mean + dm, got_sigma + dS + dS.T) < best


def test_niw_map_batched_and_zero_prior():
    rng = np.random.default_rng(5)
    pts = rng.standard_normal((3, 5, 9, 4))  # [M, T, N, D]
    mean0 = rng.standard_normal((3, 5, 4))
    Phi = np.stack([np.stack([_random_spd(rng, 4) for _ in range(5)]) for _ in range(3)])
    m = rng.uniform(0.5, 2, (3, 5))
    n0 = rng.uniform(0.5, 2, (3, 5))
    mean, sigma = niw_map(pts, NIWPrior(mean0, Phi, m, n0))
    i, t = 2, 3
    x = pts[i, t]
    xbar = x.mean(0)
    S = (x - xbar).T @ (x - xbar) / 9
    ref = (Phi[i, t] + 9 * S + 9 * m[i, t] / (9 + m[i, t]) * np.outer(xbar - mean0[i, t], xbar - mean0[i, t])) / (9 + n0[i, t])
    np.testing.assert_allclose(sigma[i, t], ref, atol=1e-12)
    zero = NIWPrior(mean0, np.zeros_like(Phi), np.zeros((3, 5)), np.zeros((3, 5)))
    np.testing.assert_allclose(niw_map(pts, zero)[1], niw_map(pts, None)[1], atol=1e-14)
    # conditioning equals the textbook formula
    F, f, cov = condition_gaussian(mean, sigma, 3)
    s = sigma[i, t]
    np.testing.assert_allclose(F[i, t], s[3:, :3] @ np.linalg.inv(s[:3, :3]), atol=1e-10)
    np.testing.assert_allclose(f[i, t], mean[i, t, 3:] - F[i, t] @ mean[i, t, :3], atol=1e-10)
    np.testing.assert_allclose(cov[i, t], s[3:, 3:] - s[3:, :3] @ np.linalg.solve(s[:3, :3], s[:3, 3:]), atol=1e-10)


# ----------------------------------------------------------------------------- mixture prior


def test_prior_evaluation_matches_per_step_reference():
    rng = np.random.default_rng(6)
    X, U, *_ = tv_linear_system(rng, N=20, T=10, dX=3, dU=2, noise=0.2)
    cfg = small_prior_config(strength=2.5)
    prior = GMMPrior(cfg, rng=np.random.default_rng(0))
    prior.update(X, U)
    niw = prior.evaluate(X[:5], U[:5])
    g = prior.mixture.gmm
    P, D = 200, 8
    assert niw.mean0.shape == (10, D) and niw.Phi.shape == (10, D, D)
    for t in range(10):  # slow readable reference
        z = np.c_[X[:5, t], U[:5, t], X[:5, t + 1]]
        w = g.predict_proba(z).mean(0)
        mean = sum(w[k] * g.means_[k] for k in range(g.n_components))
        cov = sum(w[k] * (g.covariances_[k] + np.outer(g.means_[k] - mean, g.means_[k] - mean))
                  for k in range(g.n_components))
        np.testing.assert_allclose(niw.mean0[t], mean, atol=1e-10)
        np.testing.assert_allclose(niw.Phi[t], 2.5 * cov, atol=1e-10)
        assert niw.m[t] == 2.5
        np.testing.assert_allclose(niw.n0[t], 2.5 * (P - D - 2) / P)


def test_cluster_count_rule():
    cfg = GMMPriorConfig(max_clusters=40, min_samples_per_cluster=40)
    assert [cluster_count(p, cfg) for p in (2, 79, 80, 495, 990, 1485, 1599, 1600, 1980, 5000)] == [
        2, 2, 2, 12, 24, 37, 39, 40, 40, 40]
    rng = np.random.default_rng(7)
    X, U, *_ = tv_linear_system(rng, N=30, T=10, dX=2, dU=1, noise=0.2)
    cfg = GMMPriorConfig(max_clusters=5, min_samples_per_cluster=25, max_samples=15)
    prior = GMMPrior(cfg, rng=np.random.default_rng(0))
    for i, (n, k) in enumerate(((5, 2), (10, 4), (15, 5), (15, 5))):
        diag = prior.update(X[5 * i : 5 * i + 5], U[5 * i : 5 * i + 5])  # 5 trajectories x 10 steps
        assert prior.buffer_size == n and diag.points == 10 * n
        assert diag.clusters == prior.mixture.gmm.n_components == cluster_count(diag.points, cfg)
        assert diag.clusters == k


@pytest.mark.filterwarnings("ignore::sklearn.exceptions.ConvergenceWarning")  # the reference's max_iter=1
def test_warm_start_continues_from_previous_parameters():
    rng = np.random.default_rng(8)
    pts = np.concatenate([rng.standard_normal((300, 3)) + c for c in ([0, 0, 0], [5, 0, 0], [0, 5, 0])])
    cfg = GMMPriorConfig(max_clusters=3, min_samples_per_cluster=10, max_iter=1)
    mix = GaussianMixturePrior(cfg, rng=np.random.default_rng(0))
    assert mix.fit(pts).cold_start
    prev = mix.gmm
    w, means, prec = prev.weights_.copy(), prev.means_.copy(), prev.precisions_.copy()
    new = pts + 0.3 * rng.standard_normal(pts.shape)
    diag = mix.fit(new)
    assert not diag.cold_start and mix.gmm is prev and diag.em_iterations == 1
    # one EM step from exactly the previous parameters
    ref = GaussianMixture(3, covariance_type="full", weights_init=w, means_init=means,
                          precisions_init=prec, max_iter=1, reg_covar=cfg.reg_covar).fit(new)
    np.testing.assert_allclose(mix.gmm.means_, ref.means_, atol=1e-8)
    np.testing.assert_allclose(mix.gmm.covariances_, ref.covariances_, atol=1e-8)
    # a warm refit on converged parameters stops almost at once
    mix2 = GaussianMixturePrior(GMMPriorConfig(max_clusters=3, min_samples_per_cluster=10, tol=1e-6, max_iter=100),
                                np.random.default_rng(1))
    cold = mix2.fit(pts)
    warm = mix2.fit(pts)
    assert cold.cold_start and not warm.cold_start and warm.em_iterations <= 2 < cold.em_iterations


def test_refit_from_scratch_when_cluster_count_changes():
    rng = np.random.default_rng(9)
    X, U, *_ = tv_linear_system(rng, N=20, T=10, dX=2, dU=1, noise=0.2)
    cfg = GMMPriorConfig(max_clusters=6, min_samples_per_cluster=20, max_samples=20)
    prior = GMMPrior(cfg, rng=np.random.default_rng(0))
    d1 = prior.update(X[:5], U[:5])  # 50 points -> K = 2
    g1 = prior.mixture.gmm
    d2 = prior.update(X[5:10], U[5:10])  # 100 points -> K = 5: fresh estimator
    assert d1.cold_start and d2.cold_start and (d1.clusters, d2.clusters) == (2, 5)
    assert prior.mixture.gmm is not g1
    g2 = prior.mixture.gmm
    d3 = prior.update(X[10:12], U[10:12])  # 120 points -> K = 6: fresh again
    assert d3.cold_start and prior.mixture.gmm is not g2
    d4 = prior.update(X[12:14], U[12:14])  # 140 points -> K = 6: warm
    assert not d4.cold_start and d4.clusters == 6


def test_buffer_keeps_last_max_samples():
    rng = np.random.default_rng(10)
    X, U, *_ = tv_linear_system(rng, N=24, T=5, dX=2, dU=1, noise=0.1)
    prior = GMMPrior(GMMPriorConfig(max_clusters=2, min_samples_per_cluster=5, max_samples=10),
                     rng=np.random.default_rng(0))
    for i in range(3):
        prior.update(X[8 * i : 8 * (i + 1)], U[8 * i : 8 * (i + 1)])
    np.testing.assert_array_equal(prior.X, X[14:])
    np.testing.assert_array_equal(prior.U, U[14:])
    assert prior.mixture.points == 10 * 5
    with pytest.raises(ValueError):
        prior.update(X[:2, :4], U[:2, :3])


def test_same_seed_same_numbers():
    rng = np.random.default_rng(11)
    X, U, *_ = tv_linear_system(rng, N=30, T=10, dX=3, dU=2, noise=0.3)
    cfg = DynamicsConfig(prior=small_prior_config(max_clusters=5, min_samples_per_cluster=20))

    def run(seed):
        model = DynamicsModel(cfg, rng=np.random.default_rng(seed))
        out = [model.update(X[10 * i : 10 * (i + 1)], U[10 * i : 10 * (i + 1)]) for i in range(3)]
        return out, model

    a, ma = run(123)
    b, _ = run(123)
    for da, db in zip(a, b):
        for name in ("Fm", "fv", "dyn_covar", "x0mu", "x0sigma"):
            np.testing.assert_array_equal(getattr(da, name), getattr(db, name))
    c, mc = run(7)
    assert not np.array_equal(ma.prior.mixture.gmm.means_, mc.prior.mixture.gmm.means_)


def test_batched_over_conditions_equals_per_condition():
    rng = np.random.default_rng(12)
    Xs, Us = zip(*[tv_linear_system(rng, N=25, T=8, dX=3, dU=2, noise=0.3)[:2] for _ in range(3)])
    X, U = np.stack(Xs), np.stack(Us)  # [M, N, T+1, dX]
    cfg = DynamicsConfig(prior=small_prior_config(max_clusters=3, min_samples_per_cluster=30))
    priors = [GMMPrior(cfg.prior, rng=np.random.default_rng(m)) for m in range(3)]
    for m in range(3):
        priors[m].update(X[m], U[m])
    batched = fit_dynamics(X[:, :5], U[:, :5], priors, cfg)
    assert batched.Fm.shape == (3, 8, 3, 5) and batched.x0sigma.shape == (3, 3, 3)
    for m in range(3):
        single = fit_dynamics(X[m, :5], U[m, :5], priors[m], cfg)
        for name in ("Fm", "fv", "dyn_covar", "x0mu", "x0sigma"):
            np.testing.assert_allclose(getattr(batched, name)[m], getattr(single, name), atol=1e-10)
    no_prior = fit_dynamics(X, U)  # leading M axis without priors
    np.testing.assert_allclose(no_prior.Fm[1], fit_dynamics(X[1], U[1]).Fm, atol=1e-12)


def test_initial_state_distribution():
    rng = np.random.default_rng(13)
    X0 = rng.standard_normal((5, 3)) * [1.0, 0.1, 0.0]
    x0mu, x0sigma = fit_initial_state(X0, None, 1e-4)
    np.testing.assert_allclose(x0mu, X0.mean(0))
    np.testing.assert_allclose(x0sigma, np.diag(np.maximum(X0.var(0), 1e-4)))
    prior = NIWPrior(mean0=np.ones(3), Phi=np.diag([2.0, 0.5, 0.0]), m=np.asarray(4.0), n0=np.asarray(3.0))
    x0mu, x0sigma = fit_initial_state(X0, prior, 1e-4)
    d = X0.mean(0) - 1.0
    ref = (prior.Phi + 5 * np.diag(X0.var(0)) + 5 * 4 / 9 * np.outer(d, d)) / 8
    ref[np.diag_indices(3)] = np.maximum(np.diag(ref), 1e-4)
    np.testing.assert_allclose(x0sigma, ref, atol=1e-14)
    # the model's x0 prior is the buffer's: identical x0 everywhere gives the floor
    Xs, Us, *_ = tv_linear_system(rng, N=10, T=5, dX=3, dU=1, noise=0.1)
    Xs[:, 0] = 0.5
    model = DynamicsModel(DynamicsConfig(prior=small_prior_config(min_samples_per_cluster=10)), np.random.default_rng(0))
    dyn = model.update(Xs, Us)
    np.testing.assert_allclose(dyn.x0mu, 0.5)
    np.testing.assert_allclose(dyn.x0sigma, 1e-6 * np.eye(3), atol=1e-18)


def test_prediction_error_and_diagnostics():
    rng = np.random.default_rng(14)
    X, U, Fm, fv, W = tv_linear_system(rng, N=400, T=6, dX=3, dU=2, noise=0.2)
    model = DynamicsModel(DynamicsConfig(prior=small_prior_config(max_clusters=6, max_samples=400,
                                                                       min_samples_per_cluster=200)),
                          rng=np.random.default_rng(0))
    dyn = model.update(X[:200], U[:200])
    held = prediction_error(dyn, X[200:], U[200:])
    ref = np.mean([(X[n, t + 1] - Fm[t] @ np.r_[X[n, t], U[n, t]] - fv[t]) ** 2
                   for n in range(200, 400) for t in range(6)])
    assert abs(held - ref) < 0.05 * ref  # close to the noise floor (mean of diag(W) / dX)
    assert abs(ref - np.trace(W, axis1=1, axis2=2).mean() / 3) < 0.1 * ref
    diag = model.diagnostics(X[200:], U[200:])
    assert diag.prediction_error == held and diag.buffer_trajectories == 200
    d = diag.as_dict()
    assert d["clusters"] == 6 and d["points"] == 1200 and d["em_iterations"] >= 1
    assert np.isfinite(d["log_likelihood"]) and d["cold_start"] == 1.0
    assert np.isnan(model.diagnostics().prediction_error)


# ----------------------------------------------------------------------------- peg task

PD_KP = np.array([30.0, 30.0, 5.0, 10.0, 2.0, 2.0, 2.0])  # N m / rad: PD hold around x0
PD_KD = 0.3 * PD_KP  # N m s / rad
NOISE_STD = np.array([6.0, 6.0, 2.0, 3.0, 0.6, 0.8, 0.5])  # N m, smoothed torque noise


def peg_rollouts(make, condition, n, seed):
    """n rollouts X [n, T, dX], U [n, T, dU] of a noisy PD hold around x0 (GPS time convention)."""
    from gps_idg.sampling import NoiseConfig, sample

    env = make("peg_insertion", condition=condition, seed=seed)
    x0 = np.asarray(env.x0, dtype=float)

    def act(t, x, noise):
        return PD_KP * (x0[:7] - x[..., :7]) - PD_KD * x[..., 7:14] + NOISE_STD * noise

    s = sample([env], act, n, np.random.default_rng(seed), NoiseConfig())
    return s.X[0], s.U[0]


def test_prior_beats_ridge_least_squares_on_peg_with_few_samples():
    if importlib.util.find_spec("gps_idg.envs.peg_insertion") is None:
        pytest.skip("gps_idg.envs.peg_insertion does not exist yet")
    from gps_idg.envs import make

    X_old, U_old = peg_rollouts(make, 0, 15, seed=100)  # earlier iterations' rollouts in the buffer
    X, U = peg_rollouts(make, 0, 5, seed=101)  # this iteration: N = 5 < dX = 26
    X_held, U_held = peg_rollouts(make, 0, 5, seed=102)
    assert X.shape[1:] == (100, 26) and U.shape[1:] == (100, 7)
    # least squares with only a ridge term (GPS's 1e-6, up to one so large it predicts the mean)
    ridges = [fit_dynamics(X, U, None, DynamicsConfig(regularization=r)) for r in (1e-6, 1e-2, 1.0, 1e2)]
    model = DynamicsModel(DynamicsConfig(prior=GMMPriorConfig(max_clusters=40)), rng=np.random.default_rng(0))
    model.prior.update(X_old, U_old)
    dyn = model.update(X, U)
    assert np.all(np.isfinite(dyn.Fm)) and np.all(np.linalg.eigvalsh(dyn.dyn_covar[:-1]) > 0)
    # well-posed: the [x, u] block of the MAP covariance has full rank 33; the sample one has rank 4
    z = np.swapaxes(transitions(X, U), 0, 1)

    def rank(sigma):
        xu = sigma[:, :33, :33]
        return (np.linalg.eigvalsh(xu) > 1e-12 * np.abs(xu).max()).sum(-1)

    assert rank(niw_map(z, model.prior.evaluate(X, U))[1]).min() == 33
    assert rank(niw_map(z, None)[1]).max() <= 4
    e_prior = prediction_error(dyn, X_held, U_held)
    e_ridge = [prediction_error(r, X_held, U_held) for r in ridges]
    assert e_prior < 0.2 * min(e_ridge), (e_prior, e_ridge)
    diag = model.diagnostics(X_held, U_held)
    assert diag.mixture.clusters == 40 and diag.buffer_trajectories == 20
