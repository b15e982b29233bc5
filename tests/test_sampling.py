"""Tests of gps_idg.sampling: smoothed noise, batched rollouts, the disturbance input."""

import numpy as np
import pytest

from gps_idg.maths.linear_gaussian import LinearGaussianPolicy
from gps_idg.sampling import NoiseConfig, Samples, sample, sample_noiseless, smoothed_noise


class LinearSystem:
    """A known linear system x' = A x + B u + E v + c with the environment's stepping interface.

    An analytic oracle for the sampler (its rollouts can be recomputed exactly), not a stand-in
    for the MuJoCo tasks; those are exercised in tests/test_envs.py and the GPS loop tests.
    """

    def __init__(self, seed, dX=4, dU=2, dV=2, T=12):
        rng = np.random.default_rng(seed)
        self.dX, self.dU, self.dV, self.T = dX, dU, dV, T
        self.A = np.eye(dX) + 0.1 * rng.standard_normal((dX, dX))
        self.B = rng.standard_normal((dX, dU))
        self.E = rng.standard_normal((dX, dV))
        self.c = 0.1 * rng.standard_normal(dX)
        self.x0 = rng.standard_normal(dX)
        self.calls = 0

    def step_state(self, x, u, v=None):
        self.calls += 1
        xn = self.A @ x + self.B @ u + self.c
        return xn if v is None else xn + self.E @ v


def lg_policy(rng, M, T, dU, dX, scale=0.3):
    K = scale * rng.standard_normal((M, T, dU, dX))
    k = rng.standard_normal((M, T, dU))
    A = 0.3 * rng.standard_normal((M, T, dU, dU))
    return LinearGaussianPolicy(K, k, A @ np.swapaxes(A, -1, -2) + 0.1 * np.eye(dU))


def test_smoothed_noise_is_unit_variance_and_smooth():
    rng = np.random.default_rng(0)
    cfg = NoiseConfig()
    eps = smoothed_noise((3, 4, 100, 5), rng, cfg)
    assert eps.shape == (3, 4, 100, 5)
    np.testing.assert_allclose(eps.var(axis=2), 1.0, atol=1e-12)  # renormalised per series
    lag1 = np.mean(eps[:, :, 1:] * eps[:, :, :-1])
    assert lag1 > 0.85  # kernel sigma = 2 steps: lag-1 correlation about exp(-1/16) = 0.94
    white = smoothed_noise((3, 4, 100, 5), rng, NoiseConfig(smooth=False))
    assert abs(np.mean(white[:, :, 1:] * white[:, :, :-1])) < 0.05
    assert abs(white.var() - 1.0) < 0.05
    again = smoothed_noise((3, 4, 100, 5), np.random.default_rng(0), cfg)
    np.testing.assert_array_equal(eps, again)
    scaled = smoothed_noise((3, 4, 100, 5), np.random.default_rng(0), NoiseConfig(scale=0.5))
    np.testing.assert_allclose(scaled, 0.5 * eps)


def test_smoothing_follows_gaussian_filter_per_series():
    from scipy.ndimage import gaussian_filter

    rng = np.random.default_rng(1)
    eps = smoothed_noise((2, 30, 3), rng, NoiseConfig(smooth_noise_renormalize=False))
    raw = np.random.default_rng(1).standard_normal((2, 30, 3))
    for n in range(2):
        for i in range(3):
            np.testing.assert_allclose(eps[n, :, i], gaussian_filter(raw[n, :, i], 2.0), atol=1e-12)


def test_rollout_matches_the_recursion():
    M, N = 3, 4
    envs = [LinearSystem(seed=m) for m in range(M)]
    T, dX, dU = envs[0].T, envs[0].dX, envs[0].dU
    pol = lg_policy(np.random.default_rng(5), M, T, dU, dX)
    s = sample(envs, pol, N, np.random.default_rng(7))
    assert isinstance(s, Samples)
    assert s.X.shape == (M, N, T, dX) and s.U.shape == (M, N, T, dU) and s.X_final.shape == (M, N, dX)
    np.testing.assert_array_equal(s.V, 0.0)
    assert s.X_all.shape == (M, N, T + 1, dX)
    for m, env in enumerate(envs):
        for n in range(N):
            x = env.x0.copy()
            for t in range(T):
                np.testing.assert_allclose(s.X[m, n, t], x, atol=1e-10)
                u = pol.K[m, t] @ x + pol.k[m, t] + pol.chol_pol_covar[m, t] @ s.noise[m, n, t]
                np.testing.assert_allclose(s.U[m, n, t], u, atol=1e-10)
                x = env.A @ x + env.B @ u + env.c
            np.testing.assert_allclose(s.X_final[m, n], x, atol=1e-9)
    # The noise is the smoothed noise of the generator (drawn first, nothing else drawn).
    expected = smoothed_noise((M, N, T, dU), np.random.default_rng(7), NoiseConfig())
    np.testing.assert_array_equal(s.noise, expected)


def test_same_seed_same_samples_and_callable_policy_agrees():
    envs = [LinearSystem(seed=m) for m in range(2)]
    T, dX, dU = envs[0].T, envs[0].dX, envs[0].dU
    pol = lg_policy(np.random.default_rng(3), 2, T, dU, dX)
    a = sample(envs, pol, 3, np.random.default_rng(11))
    b = sample(envs, pol, 3, np.random.default_rng(11))
    c = sample(envs, lambda t, x, noise: pol.act(t, x, noise), 3, np.random.default_rng(11))
    for name in ("X", "U", "X_final", "noise"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        np.testing.assert_allclose(getattr(a, name), getattr(c, name), atol=1e-12)
    d = sample(envs, pol, 3, np.random.default_rng(12))
    assert not np.allclose(a.U, d.U)


def test_adversary_disturbs_through_the_same_state():
    M, N = 2, 3
    envs = [LinearSystem(seed=10 + m) for m in range(M)]
    T, dX, dU, dV = envs[0].T, envs[0].dX, envs[0].dU, envs[0].dV
    pol = lg_policy(np.random.default_rng(1), M, T, dU, dX)
    adv = lg_policy(np.random.default_rng(2), M, T, dV, dX)
    s = sample(envs, pol, N, np.random.default_rng(4), adversary=adv, adversary_noise=NoiseConfig(scale=0.5))
    plain = sample(envs, pol, N, np.random.default_rng(4))
    # Control noise is drawn first: the same with or without the adversary.
    np.testing.assert_array_equal(s.noise, plain.noise)
    assert np.abs(s.v_noise).max() > 0
    for m, env in enumerate(envs):
        for n in range(N):
            x = env.x0.copy()
            for t in range(T):
                u = pol.K[m, t] @ x + pol.k[m, t] + pol.chol_pol_covar[m, t] @ s.noise[m, n, t]
                v = adv.K[m, t] @ x + adv.k[m, t] + adv.chol_pol_covar[m, t] @ s.v_noise[m, n, t]
                np.testing.assert_allclose(s.V[m, n, t], v, atol=1e-10)
                x = env.A @ x + env.B @ u + env.E @ v + env.c
            np.testing.assert_allclose(s.X_final[m, n], x, atol=1e-9)
    assert not np.allclose(s.X_final, plain.X_final)


def test_noiseless_rollout_is_the_mean():
    M = 2
    envs = [LinearSystem(seed=m) for m in range(M)]
    T, dX, dU, dV = envs[0].T, envs[0].dX, envs[0].dU, envs[0].dV
    pol = lg_policy(np.random.default_rng(8), M, T, dU, dX)
    adv = lg_policy(np.random.default_rng(9), M, T, dV, dX)
    s = sample_noiseless(envs, pol, adversary=adv)
    assert s.X.shape == (M, 1, T, dX)
    np.testing.assert_array_equal(s.noise, 0.0)
    for m, env in enumerate(envs):
        x = env.x0.copy()
        for t in range(T):
            u = pol.K[m, t] @ x + pol.k[m, t]
            v = adv.K[m, t] @ x + adv.k[m, t]
            np.testing.assert_allclose(s.U[m, 0, t], u, atol=1e-10)
            x = env.A @ x + env.B @ u + env.E @ v + env.c
        np.testing.assert_allclose(s.X_final[m, 0], x, atol=1e-9)
    # A callable gets zero noise.
    seen = []

    def act(t, x, noise):
        seen.append(np.abs(noise).max())
        return pol.act(t, x)

    s2 = sample_noiseless(envs, act, T=5)
    assert s2.X.shape == (M, 1, 5, dX) and max(seen) == 0.0


def test_bad_policy_shape_is_rejected():
    envs = [LinearSystem(seed=m) for m in range(2)]
    pol = lg_policy(np.random.default_rng(0), 3, 12, 2, 4)
    with pytest.raises(ValueError, match="batched"):
        sample(envs, pol, 2, np.random.default_rng(0))


def test_controllers_are_evaluated_once_per_step_for_all_samples():
    """The sampler's cost beyond the physics is one batched call of each controller per step:
    4 conditions x 5 samples x 100 steps make 100 policy and 100 adversary calls on all 20
    states at once, and 2000 physics steps."""
    M, N, T = 4, 5, 100
    envs = [LinearSystem(seed=m, dX=26, dU=7, dV=7, T=T) for m in range(M)]
    rng = np.random.default_rng(0)
    pol, adv = lg_policy(rng, M, T, 7, 26, scale=0.01), lg_policy(rng, M, T, 7, 26, scale=0.01)
    calls = {"policy": [], "adversary": []}

    def counted(name, controller):
        def act(t, x, noise):
            calls[name].append((t, x.shape))
            return controller.act(t, x, noise)
        return act

    s = sample(envs, counted("policy", pol), N, np.random.default_rng(1),
               adversary=counted("adversary", adv))
    for name in calls:
        assert calls[name] == [(t, (M, N, 26)) for t in range(T)], name
    assert sum(env.calls for env in envs) == M * N * T
    # The same rollouts as the LinearGaussianPolicy objects themselves.
    direct = sample(envs, pol, N, np.random.default_rng(1), adversary=adv)
    np.testing.assert_array_equal(s.X_all, direct.X_all)
    np.testing.assert_array_equal(s.V, direct.V)


def test_peg_insertion_rollouts_of_the_initial_controller():
    """The real task: LQR initial controllers, a replay through step_state, reproducibility."""
    from gps_idg import envs as gps_envs
    from gps_idg.maths.linear_gaussian import init_lqr

    pr2_gains = np.array([3.09, 1.08, 0.393, 0.674, 0.111, 0.152, 0.098])
    envs = [gps_envs.make("peg_insertion", condition=c, seed=0) for c in range(2)]
    env = envs[0]
    T = 20
    pol = init_lqr(np.stack([e.x0 for e in envs]), env.dU, env.T, env.dt, 1.0 / pr2_gains)
    s = sample(envs, pol, 2, np.random.default_rng(0), T=T)
    assert s.X.shape == (2, 2, T, env.dX) and np.isfinite(s.X_all).all()
    np.testing.assert_allclose(s.X[:, :, 0], np.stack([e.x0 for e in envs])[:, None].repeat(2, 1))
    for m in range(2):
        np.testing.assert_allclose(envs[m].step_state(s.X[m, 1, 5], s.U[m, 1, 5]), s.X[m, 1, 6], atol=1e-12)
    # Holding x0 with unit-variance smoothed noise: the joints stay within about a radian.
    assert np.abs(s.X[..., :7] - s.X[:, :, :1, :7]).max() < 1.5
    again = sample(envs, pol, 2, np.random.default_rng(0), T=T)
    np.testing.assert_array_equal(s.X_all, again.X_all)
    mean = sample_noiseless(envs, pol, T=T)
    assert np.isfinite(env.metrics(mean.X_all[0])["distance"]).all()
