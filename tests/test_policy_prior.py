"""Tests of gps_idg.policies.prior: GMM prior over [x, pi(x)] and the policy linearisation."""

from __future__ import annotations

import numpy as np
import pytest

from gps_idg.maths.priors import GMMPriorConfig
from gps_idg.policies.prior import PolicyLinearization, PolicyPriorConfig, PolicyPriorGMM


def visited_states(rng, N, T, dX):
    """Random-walk states [N, T, dX] (what rollouts of a stochastic controller would visit)."""
    x0 = rng.standard_normal((N, 1, dX))
    return x0 + np.cumsum(0.3 * rng.standard_normal((N, T, dX)), axis=1)


def test_recovers_time_varying_linear_policy_without_prior():
    rng = np.random.default_rng(0)
    N, T, dX, dU = 60, 7, 4, 2
    K = rng.standard_normal((T, dU, dX))
    k = rng.standard_normal((T, dU))
    X = visited_states(rng, N, T, dX)
    pol_mean = np.einsum("tux,ntx->ntu", K, X) + k
    S = np.diag([0.3, 0.1])
    pol_sig = np.broadcast_to(S, (N, T, dU, dU))
    lin = PolicyPriorGMM(PolicyPriorConfig(), np.random.default_rng(0)).fit(X, pol_mean, pol_sig)  # no mixture yet: ridge least squares
    assert isinstance(lin, PolicyLinearization)
    pol_K, pol_k, pol_S = lin
    assert pol_K.shape == (T, dU, dX) and pol_k.shape == (T, dU) and pol_S.shape == (T, dU, dU)
    np.testing.assert_allclose(pol_K, K, atol=1e-6)
    np.testing.assert_allclose(pol_k, k, atol=1e-6)
    np.testing.assert_allclose(pol_S, np.broadcast_to(S, (T, dU, dU)), atol=1e-6)


def test_strength_zero_prior_is_least_squares():
    rng = np.random.default_rng(1)
    N, T, dX, dU = 40, 5, 3, 2
    X = visited_states(rng, N, T, dX)
    pol_mean = np.tanh(X[..., :dU]) + 0.1 * rng.standard_normal((N, T, dU))  # not linear
    cfg = PolicyPriorConfig(gmm=GMMPriorConfig(max_clusters=3, min_samples_per_cluster=20, strength=0.0),
                            regularization=0.0)
    prior = PolicyPriorGMM(cfg, rng=np.random.default_rng(0))
    prior.update(X, lambda x: np.tanh(x[..., :dU]))
    assert prior.mixture.fitted
    pol_K, pol_k, pol_S = prior.fit(X, pol_mean, np.zeros((dU, dU)))
    for t in range(T):
        A = np.c_[X[:, t], np.ones(N)]
        coef, *_ = np.linalg.lstsq(A, pol_mean[:, t], rcond=None)
        np.testing.assert_allclose(pol_K[t], coef[:-1].T, atol=1e-10)
        np.testing.assert_allclose(pol_k[t], coef[-1], atol=1e-10)
        r = pol_mean[:, t] - A @ coef
        np.testing.assert_allclose(pol_S[t], r.T @ r / N, atol=1e-10)


def test_prior_recovers_linear_policy_from_fewer_samples_than_dimensions():
    """N = 5 < dX = 12: least squares is ill-posed, the mixture prior over [x, pi(x)] fixes it."""
    rng = np.random.default_rng(2)
    T, dX, dU = 30, 12, 3
    K = rng.standard_normal((dU, dX))
    k = rng.standard_normal(dU)

    def policy_mean(x):
        return x @ K.T + k

    cfg = PolicyPriorConfig(gmm=GMMPriorConfig(max_clusters=4, min_samples_per_cluster=40, max_samples=20))
    prior = PolicyPriorGMM(cfg, rng=np.random.default_rng(0))
    X_old = visited_states(rng, 15, T, dX)
    X = visited_states(rng, 5, T, dX)
    prior.update(X_old, policy_mean)
    diag = prior.update(X, policy_mean)
    assert prior.buffer_size == 20 and diag.clusters == 4 and not diag.cold_start
    pol_mean = policy_mean(X)
    with_prior = prior.fit(X, pol_mean, np.zeros((dU, dU)))
    without = PolicyPriorGMM(cfg, np.random.default_rng(0)).fit(X, pol_mean, np.zeros((dU, dU)))
    err_prior = np.abs(with_prior.pol_K - K).max()
    err_ls = np.abs(without.pol_K - K).max()
    assert err_prior < 1e-4, err_prior
    assert err_ls > 0.1, err_ls  # min-norm least squares cannot recover 12 gains from 5 samples
    np.testing.assert_allclose(with_prior.pol_k, np.broadcast_to(k, (T, dU)), atol=1e-4)


def test_update_reevaluates_policy_on_whole_buffer_and_obs():
    rng = np.random.default_rng(3)
    T, dX, dU = 10, 3, 1
    seen = []

    def policy_a(o):
        seen.append(o.shape)
        return o[..., :1] * 2.0

    cfg = PolicyPriorConfig(gmm=GMMPriorConfig(max_clusters=2, min_samples_per_cluster=10, max_samples=6))
    prior = PolicyPriorGMM(cfg, rng=np.random.default_rng(0))
    X1, X2 = visited_states(rng, 4, T, dX), visited_states(rng, 4, T, dX)
    obs1, obs2 = X1[..., :2] + 1.0, X2[..., :2] + 1.0  # the policy reads observations, not states
    prior.update(X1, policy_a, obs=obs1)
    prior.update(X2, policy_a, obs=obs2)
    assert seen == [(4, T, 2), (6, T, 2)]  # the second refit re-evaluates the 6 kept trajectories
    np.testing.assert_array_equal(prior.X, np.concatenate([X1, X2])[-6:])
    np.testing.assert_array_equal(prior.obs, np.concatenate([obs1, obs2])[-6:])
    # the mixture is over [x, pi(obs)]: its means satisfy the policy's relation u = 2 (x_0 + 1)
    means = prior.mixture.gmm.means_
    np.testing.assert_allclose(means[:, dX], 2.0 * (means[:, 0] + 1.0), atol=1e-8)
    with pytest.raises(ValueError):
        prior.update(X1, policy_a)  # obs given before, not now
