"""Tests of gps_idg.policies.neural: the Gaussian MLP policy and its S-step."""

import io

import numpy as np
import pytest
import torch

from gps_idg.policies.neural import GaussianMLPPolicy, normalise_weights
from gps_idg.policies.neural_config import PolicyNetConfig, SStepConfig

FAST = SStepConfig(iterations=1500)


def linear_data(seed, M=2, N=5, T=40, dX=6, dU=3):
    rng = np.random.default_rng(seed)
    X = 3.0 + 2.0 * rng.standard_normal((M, N, T, dX))  # off-centre, wide: needs the normaliser
    W = rng.standard_normal((dU, dX))
    b = rng.standard_normal(dU)
    U = X @ W.T + b
    P = np.broadcast_to(np.eye(dU), (M, N, T, dU, dU))
    return X, U, P, W, b


def test_regression_recovers_a_linear_policy():
    X, U, P, W, b = linear_data(0)
    pol = GaussianMLPPolicy(6, 3, seed=0)
    res = pol.fit(X, U, P, seed=0, config=SStepConfig(iterations=3000))
    Xt = 3.0 + 2.0 * np.random.default_rng(1).standard_normal((500, 6))
    Ut = Xt @ W.T + b
    mean, covar = pol.prob(Xt)
    rel = np.sqrt(np.mean((mean - Ut) ** 2) / np.mean((Ut - Ut.mean(0)) ** 2))
    assert rel < 0.1
    assert res.losses[-1] < 0.05 * res.losses[0]
    assert covar.shape == (500, 3, 3)
    np.testing.assert_allclose(pol.obs_mean.numpy(), X.reshape(-1, 6).mean(0), rtol=1e-5)


def conflicting_targets(n=400, seed=0):
    """The same states, two target sets with different precisions."""
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((n, 3))
    X2 = np.stack([X, X])  # [2 "conditions", n, dX]
    uA, uB = np.array([1.0, 0.0]), np.array([0.0, 0.0])
    U = np.stack([np.broadcast_to(uA, (n, 2)), np.broadcast_to(uB, (n, 2))])
    PA, PB = np.array([[2.0, 1.0], [1.0, 2.0]]), np.eye(2)
    P = np.stack([np.broadcast_to(PA, (n, 2, 2)), np.broadcast_to(PB, (n, 2, 2))])
    best = np.linalg.solve(PA + PB, PA @ uA + PB @ uB)  # (0.625, 0.125)
    return X2, U, P, best


def test_precision_weighting_gives_the_precision_weighted_mean():
    X, U, P, best = conflicting_targets()
    # Large batches: the two target sets are mixed in every minibatch, so little minibatch noise.
    cfg = SStepConfig(iterations=2000, batch_size=100, weight_decay=0.0)
    pol = GaussianMLPPolicy(3, 2, seed=1)
    pol.fit(X, U, P, seed=2, config=cfg)
    mean, _ = pol.prob(X[0])
    np.testing.assert_allclose(mean.mean(0), best, atol=0.02)  # unweighted would give (0.5, 0)
    assert mean[:, 1].mean() > 0.08  # the coupled precision pulls a dimension both targets agree on
    # With equal precisions the same data gives the plain mean.
    pol2 = GaussianMLPPolicy(3, 2, seed=1)
    pol2.fit(X, U, np.broadcast_to(np.eye(2), P.shape), seed=2, config=cfg)
    np.testing.assert_allclose(pol2.prob(X[0])[0].mean(0), [0.5, 0.0], atol=0.02)


def test_high_precision_dimension_is_fit_better():
    rng = np.random.default_rng(3)
    X = rng.standard_normal((4, 200, 4))
    target = np.repeat(np.sin(2.0 * X[..., :1]), 2, axis=-1)  # both dimensions: the same function
    P = np.broadcast_to(np.diag([100.0, 0.01]), (4, 200, 2, 2))  # dimension 0 matters, 1 barely
    pol = GaussianMLPPolicy(4, 2, seed=0)
    pol.fit(X, target, P, seed=0, config=SStepConfig(iterations=1500))
    err = np.mean((pol.prob(X)[0] - target) ** 2, axis=(0, 1))
    assert err[0] < 0.25 * err[1]


def test_closed_form_variance():
    X, U, _, _, _ = linear_data(2, M=2, N=2, T=10, dU=3)
    rng = np.random.default_rng(4)
    A = rng.standard_normal((2, 1, 10, 3, 3))
    P = A @ np.swapaxes(A, -1, -2) + np.eye(3)
    P = np.broadcast_to(P, (2, 2, 10, 3, 3))
    pol = GaussianMLPPolicy(6, 3, seed=0)
    res = pol.fit(X, U, P, seed=0, config=SStepConfig(iterations=10))
    expected = 1.0 / np.diagonal(P.reshape(-1, 3, 3).mean(0))
    np.testing.assert_allclose(res.var, expected, rtol=1e-12)
    np.testing.assert_allclose(pol.var.numpy(), expected, rtol=1e-12)
    np.testing.assert_allclose(pol.prob(X[0, 0])[1][3], np.diag(expected), rtol=1e-12)
    res2 = pol.fit(X, U, P, seed=0, config=SStepConfig(iterations=10, ent_reg=0.5))
    np.testing.assert_allclose(res2.var, 1.0 / (1.0 / expected + 1.0), rtol=1e-12)  # + 2 ent_reg


def test_normalise_weights():
    np.testing.assert_allclose(normalise_weights(np.full(6, 0.3)), 1.0)
    np.testing.assert_allclose(normalise_weights(np.array([1.0, 1.0, 1.0, 10.0])), [1.0, 1.0, 1.0, 2.0])


def test_same_seed_same_weights_and_state_dict_roundtrip():
    X, U, P, _, _ = linear_data(5)
    a, b = GaussianMLPPolicy(6, 3, seed=7), GaussianMLPPolicy(6, 3, seed=7)
    ra = a.fit(X, U, P, seed=3, config=FAST)
    rb = b.fit(X, U, P, seed=3, config=FAST)
    for (na, ta), (nb, tb) in zip(a.state_dict().items(), b.state_dict().items()):
        assert na == nb and torch.equal(ta, tb), na
    np.testing.assert_array_equal(ra.losses, rb.losses)
    c = GaussianMLPPolicy(6, 3, seed=7)
    c.fit(X, U, P, seed=4, config=FAST)
    assert not torch.equal(a.net[0].weight, c.net[0].weight)
    w7, w8 = (GaussianMLPPolicy(6, 3, seed=s).net[0].weight for s in (7, 8))
    assert not torch.equal(w7, w8)

    buf = io.BytesIO()
    torch.save(a.state_dict(), buf)
    buf.seek(0)
    loaded = GaussianMLPPolicy(6, 3, seed=99)
    loaded.load_state_dict(torch.load(buf, weights_only=True))
    assert bool(loaded.normaliser_set)
    x = np.random.default_rng(0).standard_normal((4, 5, 6))
    noise = np.random.default_rng(1).standard_normal((4, 5, 3))
    np.testing.assert_array_equal(loaded.act(0, x, noise), a.act(0, x, noise))
    for p, q in zip(loaded.prob(x), a.prob(x)):
        np.testing.assert_array_equal(p, q)
    # The normaliser is kept: a later S-step on shifted data does not recompute it.
    mean_before = loaded.obs_mean.clone()
    loaded.fit(X + 5.0, U, P, seed=0, config=SStepConfig(iterations=5))
    assert torch.equal(loaded.obs_mean, mean_before)


def test_act_and_prob_interfaces():
    pol = GaussianMLPPolicy(6, 3, PolicyNetConfig(hidden=(8,), init_var=0.25), seed=0)
    assert len([m for m in pol.net if isinstance(m, torch.nn.Linear)]) == 2
    x = np.random.default_rng(0).standard_normal((4, 5, 6))
    noise = np.random.default_rng(1).standard_normal((4, 5, 3))
    mean, covar = pol.prob(x)
    assert mean.dtype == np.float64 and mean.shape == (4, 5, 3) and covar.shape == (4, 5, 3, 3)
    np.testing.assert_allclose(covar[2, 3], 0.25 * np.eye(3))
    np.testing.assert_allclose(pol.act(7, x), mean)
    np.testing.assert_allclose(pol.act(7, x, noise), mean + 0.5 * noise, rtol=1e-12)
    with pytest.raises(ValueError):
        pol.act(0, x[..., :5])


def test_training_restores_the_thread_setting():
    before = torch.get_num_threads()
    X, U, P, _, _ = linear_data(6, M=1, N=1, T=30)
    GaussianMLPPolicy(6, 3, seed=0).fit(X, U, P, config=SStepConfig(iterations=5, num_threads=1))
    assert torch.get_num_threads() == before


def test_hand_written_gradients_match_autograd():
    from gps_idg.policies.neural import minibatch_loss_and_grad

    pol = GaussianMLPPolicy(6, 3, PolicyNetConfig(hidden=(9, 7, 5)), seed=3)
    g = torch.Generator().manual_seed(0)
    x, u = torch.randn(25, 6, generator=g), torch.randn(25, 3, generator=g)
    A = torch.randn(25, 3, 3, generator=g)
    P = A @ A.transpose(1, 2) + torch.eye(3)
    r = u - pol.net(x)
    loss = (r.unsqueeze(1) @ P @ r.unsqueeze(2)).sum() / 50.0
    loss.backward()
    expected = [p.grad.clone() for p in pol.net.parameters()]
    for p in pol.net.parameters():
        p.grad = torch.full_like(p, 123.0)  # overwritten, not accumulated
    with torch.no_grad():
        got_loss = minibatch_loss_and_grad(pol._linears(), x, u, P)
    torch.testing.assert_close(got_loss, loss.detach())
    for p, e in zip(pol.net.parameters(), expected):
        torch.testing.assert_close(p.grad, e, rtol=1e-5, atol=1e-6)


def test_jacobian_matches_autograd():
    """The analytic ReLU-MLP Jacobian (used by the adversary's cost model) equals torch's."""
    import torch

    from gps_idg.policies.neural import GaussianMLPPolicy

    pol = GaussianMLPPolicy(5, 3, seed=1)
    rng = np.random.default_rng(0)
    X = rng.standard_normal((4, 6, 5))
    pol.fit(X, rng.standard_normal((4, 6, 3)), np.broadcast_to(np.eye(3), (4, 6, 3, 3)), seed=0,
            config=SStepConfig(iterations=20))
    J = pol.jacobian(X)
    assert J.shape == (4, 6, 3, 5)
    flat = torch.from_numpy(X.reshape(-1, 5)).float()
    ref = torch.func.vmap(torch.func.jacrev(pol.forward))(flat).detach().numpy().reshape(4, 6, 3, 5)
    np.testing.assert_allclose(J, ref, rtol=1e-4, atol=1e-5)


def test_fused_adam_steps_bit_identically_to_torch_adam():
    """The S-step's FusedAdam is torch.optim.Adam(fused=True) without its wrapper: after hundreds
    of steps on the real minibatch gradients every weight, and every moment, is the same bits."""
    from gps_idg.policies.neural import FusedAdam, minibatch_loss_and_grad

    runs = []
    for use_torch in (True, False):
        pol = GaussianMLPPolicy(6, 3, PolicyNetConfig(hidden=(40, 40)), seed=5)
        linears = pol._linears()
        params = [p for layer in linears for p in (layer.weight, layer.bias)]
        for p in params:
            p.grad = torch.zeros_like(p)
        if use_torch:
            opt = torch.optim.Adam(params, lr=1e-3, weight_decay=5e-3, fused=True)
        else:
            opt = FusedAdam(params, lr=1e-3, weight_decay=5e-3)
        g = torch.Generator().manual_seed(1)
        with torch.no_grad():
            for _ in range(300):
                x, u = torch.randn(25, 6, generator=g), torch.randn(25, 3, generator=g)
                minibatch_loss_and_grad(linears, x, u, torch.eye(3).expand(25, 3, 3))
                opt.step()
        if use_torch:
            moments = [t for p in params for t in (opt.state[p]["exp_avg"], opt.state[p]["exp_avg_sq"])]
        else:
            moments = [t for pair in zip(opt.exp_avgs, opt.exp_avg_sqs) for t in pair]
        runs.append(([p.detach().clone() for p in params], [m.clone() for m in moments]))
    (w_ref, m_ref), (w_got, m_got) = runs
    assert all(torch.equal(a, b) for a, b in zip(w_ref, w_got))
    assert all(torch.equal(a, b) for a, b in zip(m_ref, m_got))
    assert not torch.equal(w_ref[0], GaussianMLPPolicy(6, 3, PolicyNetConfig(hidden=(40, 40)), seed=5)._linears()[0].weight)


def test_fused_adam_needs_allocated_gradients():
    from gps_idg.policies.neural import FusedAdam

    w = torch.zeros(3, requires_grad=True)
    with pytest.raises(ValueError, match="grad"):
        FusedAdam([w], lr=1e-3)


@pytest.mark.parametrize("hidden", [(9, 7, 5), (42, 42)])
def test_compiled_sstep_steps_as_torch_adam_on_autograd(hidden):
    """The compiled S-step kernel against an independent oracle: torch.optim.Adam (not fused)
    on autograd's gradients of the same precision-weighted loss, minibatch for minibatch with
    the same order and weight decay. After 150 steps every weight agrees to float32 rounding,
    and the recorded loss windows are the oracle's mean minibatch losses."""
    rng = np.random.default_rng(3)
    n, dX, dU, steps, window = 200, 6, 3, 150, 10
    X, U = rng.normal(size=(n, dX)), rng.normal(size=(n, dU))
    A = rng.normal(size=(n, dU, dU))
    P = A @ np.swapaxes(A, 1, 2) + np.eye(dU)
    wt = rng.uniform(0.5, 1.5, size=n)
    cfg = SStepConfig(iterations=steps, batch_size=25, weight_decay=5e-3, loss_every=window)
    pol = GaussianMLPPolicy(dX, dU, PolicyNetConfig(hidden=hidden), seed=2)
    oracle = GaussianMLPPolicy(dX, dU, PolicyNetConfig(hidden=hidden), seed=2)
    res = pol.fit(X, U, P, wt, seed=4, config=cfg)

    oracle.obs_mean.copy_(pol.obs_mean)  # the normaliser the first fit set from X
    oracle.obs_std.copy_(pol.obs_std)
    Xt, Ut, Pt = oracle._training_tensors(X, U, P, normalise_weights(wt))
    gen = torch.Generator().manual_seed(4)
    order = torch.cat([torch.randperm(n, generator=gen) for _ in range(-(-steps * 25 // n))])[: steps * 25]
    opt = torch.optim.Adam(oracle.net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    losses = []
    for idx in order.view(steps, 25):
        r = Ut[idx] - oracle.net(Xt[idx])
        loss = (r.unsqueeze(1) @ Pt[idx] @ r.unsqueeze(2)).sum() / 50.0
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    for got, want in zip(pol.net.parameters(), oracle.net.parameters()):
        torch.testing.assert_close(got, want, rtol=1e-4, atol=2e-5)
    np.testing.assert_allclose(res.losses, np.mean(np.reshape(losses, (-1, window)), axis=1), rtol=1e-4)
    assert not torch.equal(pol._linears()[0].weight,
                           GaussianMLPPolicy(dX, dU, PolicyNetConfig(hidden=hidden), seed=2)._linears()[0].weight)


def test_compiled_and_torch_backends_agree():
    """The two S-step backends from one start: the same network to float32 rounding after 500
    steps, the same final loss and variance."""
    X, U, P, _, _ = linear_data(6, M=2, N=3, T=20)
    fits = []
    for backend in ("compiled", "torch"):
        pol = GaussianMLPPolicy(6, 3, seed=1)
        res = pol.fit(X, U, P, seed=9, config=SStepConfig(iterations=500, backend=backend))
        fits.append((pol, res))
    (a, ra), (b, rb) = fits
    for p, q in zip(a.net.parameters(), b.net.parameters()):
        torch.testing.assert_close(p, q, rtol=1e-3, atol=1e-4)
    assert ra.final_loss == pytest.approx(rb.final_loss, rel=1e-4)
    np.testing.assert_array_equal(ra.var, rb.var)
    np.testing.assert_allclose(ra.losses, rb.losses, rtol=1e-4)


def test_unknown_sstep_backend_is_a_config_error():
    from gps_idg.errors import ConfigError

    with pytest.raises(ConfigError, match="backend"):
        SStepConfig(backend="jax")
