"""The GPS loop's own maths (cost expansion, final-cost folding) and learning on the real peg task."""

from __future__ import annotations

import numpy as np
import pytest

from gps_idg.maths import lqr
from gps_idg.maths.dynamics import LinearGaussianDynamics
from gps_idg.loop.configs import GPSConfig
from gps_idg.loop.expansion import Quadratic, expand_cost, fold_final_cost
from gps_idg.loop.gps import GPS
from gps_idg.policies.neural_config import SStepConfig
from gps_idg.tasks import TaskConfig, build_cost, make_envs


def _random_problem(rng, M=2, T=4, dX=3, dU=2):
    Fm = 0.3 * rng.standard_normal((M, T, dX, dX + dU))
    fv = rng.standard_normal((M, T, dX))
    L = rng.standard_normal((M, T, dX + dU, dX + dU))
    Cm = L @ np.swapaxes(L, -1, -2) + np.eye(dX + dU)
    cv = rng.standard_normal((M, T, dX + dU))
    B = rng.standard_normal((M, dX, dX))
    A = B @ np.swapaxes(B, -1, -2)
    b = rng.standard_normal((M, dX))
    return Fm, fv, Cm, cv, A, b


def test_folding_the_final_cost_equals_a_terminal_value():
    rng = np.random.default_rng(0)
    Fm, fv, Cm, cv, A, b = _random_problem(rng)
    M, T, dX = fv.shape
    dyn = LinearGaussianDynamics(Fm=Fm, fv=fv, dyn_covar=np.broadcast_to(0.1 * np.eye(dX), (M, T, dX, dX)).copy(),
                                 x0mu=np.zeros((M, dX)), x0sigma=np.broadcast_to(np.eye(dX), (M, dX, dX)).copy())
    q = Quadratic(Cm=Cm, cv=cv, cc=np.zeros((M, T)), A=A, b=b, c=np.zeros(M))
    fCm, fcv, fcc = fold_final_cost(q, dyn)
    folded = lqr.lqr_backward(Fm, fv, fCm, fcv)
    terminal = lqr.lqr_backward(Fm, fv, Cm, cv, Vxx_final=A, Vx_final=b)
    np.testing.assert_allclose(folded.K, terminal.K, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(folded.k, terminal.k, rtol=1e-10, atol=1e-12)
    # the constant: E[0.5 x'Ax + b'x] under x = F z + f + w at a fixed z
    z = rng.standard_normal((M, Fm.shape[-1]))
    F, f, S = Fm[:, -1], fv[:, -1], dyn.dyn_covar[:, -1]
    x = np.einsum("mij,mj->mi", F, z) + f
    expected = 0.5 * np.einsum("mi,mij,mj->m", x, A, x) + np.einsum("mi,mi->m", b, x) + 0.5 * np.einsum("mij,mji->m", A, S)
    got = (0.5 * np.einsum("mi,mij,mj->m", z, fCm[:, -1] - Cm[:, -1], z)
           + np.einsum("mi,mi->m", z, fcv[:, -1] - cv[:, -1]) + fcc[:, -1])
    np.testing.assert_allclose(got, expected, rtol=1e-10)


def test_cost_expansion_is_exact_at_the_sample_and_second_order_nearby():
    env = make_envs(TaskConfig(T=10), [0], seed=0)[0]
    cost = build_cost(TaskConfig(T=10), env)
    rng = np.random.default_rng(1)
    X_all = env.x0 + 0.05 * rng.standard_normal((1, 1, 11, env.dX))
    U = rng.standard_normal((1, 1, 10, env.dU))
    run, fin = cost(X_all[0], U[0])
    run = type(run)(**{k: getattr(run, k)[None] for k in ("l", "lx", "lu", "lxx", "luu", "lux")})
    fin = type(fin)(**{k: getattr(fin, k)[None] for k in ("l", "lx", "lu", "lxx", "luu", "lux")})
    q = expand_cost(run, fin, X_all, U)
    z = np.concatenate([X_all[0, 0, :-1], U[0, 0]], axis=-1)
    quad = 0.5 * np.einsum("ti,tij,tj->t", z, q.Cm[0], z) + np.einsum("ti,ti->t", z, q.cv[0]) + q.cc[0]
    np.testing.assert_allclose(quad, run.l[0, 0], rtol=1e-9, atol=1e-9)
    xT = X_all[0, 0, -1]
    np.testing.assert_allclose(0.5 * xT @ q.A[0] @ xT + q.b[0] @ xT + q.c[0], fin.l[0, 0], rtol=1e-9)
    # a small step: the model error is third order
    errs = []
    for h in (1e-3, 5e-4):
        dz = h * rng.standard_normal(z.shape)
        zz = z + dz
        d2, _ = cost(np.concatenate([zz[None, :, : env.dX], X_all[0, :, -1:]], axis=1), zz[None, :, env.dX:])
        model = 0.5 * np.einsum("ti,tij,tj->t", zz, q.Cm[0], zz) + np.einsum("ti,ti->t", zz, q.cv[0]) + q.cc[0]
        errs.append(np.abs(model - d2.l[0]).max())
    assert errs[1] < errs[0] / 4


def test_gps_config_validation():
    from gps_idg.config import ConfigError

    with pytest.raises(ConfigError, match="num_samples"):
        GPSConfig(num_samples=1)
    with pytest.raises(ConfigError, match="init_step_mult"):
        GPSConfig(init_step_mult=10.0)


@pytest.mark.parametrize("algorithm", ["traj_opt", "mdgps"])
def test_gps_improves_the_peg_cost(algorithm):
    """A CI-sized run on the real task: the local controllers' cost falls, the KL meets its bound."""
    sstep = SStepConfig(iterations=300)
    cfg = GPSConfig(algorithm=algorithm, iterations=3, num_samples=4, sstep=sstep)
    task = TaskConfig(T=30, heldout_conditions=(4,) if algorithm == "mdgps" else ())
    gps = GPS(cfg, task, seed=0)
    records = [gps.iteration() for _ in range(3)]
    first, last = records[0]["cost_mean"], records[-1]["cost_mean"]
    assert last < 0.6 * first, (first, last)
    for r in records:
        ok = np.abs(r["kl"] - r["epsilon"]) < 0.1 * r["epsilon"]
        assert np.all(ok | (r["kl"] < r["epsilon"])), (r["kl"], r["epsilon"])
    assert "train_success" in records[-1]
    if algorithm == "mdgps":
        assert len(records[-1]["heldout_success"]) == 1
        assert np.all(np.isfinite(records[-1]["train_cost"]))


def test_failed_c_step_keeps_the_previous_controller():
    """A condition whose Q_uu cannot be made PD keeps its previous controller and eta (kl NaN,
    the step rule skips it next iteration); the others take their step."""
    from gps_idg.maths import cstep as cstep_lib
    from gps_idg.loop.controllers import LocalControllers
    from gps_idg.maths.linear_gaussian import LinearGaussianPolicy

    rng = np.random.default_rng(0)
    M, T, dX, dU = 2, 5, 2, 1
    Fm, fv, Cm, cv, _, _ = _random_problem(rng, M=M, T=T, dX=dX, dU=dU)
    Cm[1, :, dX:, dX:] = -1e30  # hopelessly concave in u: no eta can fix it
    ref = LinearGaussianPolicy(np.zeros((M, T, dU, dX)), np.zeros((M, T, dU)), np.ones((M, T, dU, dU)))
    previous = LinearGaussianPolicy(np.zeros((M, T, dU, dX)), np.full((M, T, dU), 0.3), np.ones((M, T, dU, dU)))
    from gps_idg.maths.dynamics import DynamicsConfig

    local = LocalControllers(previous, DynamicsConfig(prior=None), rng, 0.5, 1.0, 1.0,
                             cstep_lib.StepSizeConfig(), cstep_lib.CStepConfig(max_eta=1e8))
    local.dynamics = LinearGaussianDynamics(
        Fm=Fm, fv=fv, dyn_covar=np.broadcast_to(0.01 * np.eye(dX), (M, T, dX, dX)).copy(),
        x0mu=np.zeros((M, dX)), x0sigma=np.broadcast_to(np.eye(dX), (M, dX, dX)).copy())
    with pytest.warns(RuntimeWarning, match="condition 1: Q_uu is not positive definite.*keeps its previous"):
        res = local.c_step(ref, Cm, cv)
    assert local.failed.tolist() == [False, True] and "not positive definite" in local.failure[1]
    np.testing.assert_array_equal(local.controllers.k[1], previous.k[1])  # not the reference's 0
    np.testing.assert_array_equal(local.controllers.K[1], previous.K[1])
    assert res.converged[0] and not res.converged[1]
    assert res.eta[1] == 1.0 and np.isnan(res.kl[1]) and local.hold.tolist() == [False, True]
    assert not np.allclose(local.controllers.k[0], 0.3)


def test_substituting_the_adversary_is_exact_on_the_closed_loop():
    from gps_idg.loop.expansion import substitute_adversary
    from gps_idg.maths.linear_gaussian import LinearGaussianPolicy

    rng = np.random.default_rng(3)
    M, T, dX, dU, dV = 2, 3, 3, 2, 2
    dZ = dX + dU + dV
    Fm = rng.standard_normal((M, T, dX, dZ))
    fv = rng.standard_normal((M, T, dX))
    L = rng.standard_normal((M, T, dZ, dZ))
    Cm = L + np.swapaxes(L, -1, -2)
    cv, cc = rng.standard_normal((M, T, dZ)), rng.standard_normal((M, T))
    adv = LinearGaussianPolicy(rng.standard_normal((M, T, dV, dX)), rng.standard_normal((M, T, dV)),
                               np.broadcast_to(np.eye(dV), (M, T, dV, dV)))
    dyn = LinearGaussianDynamics(Fm=Fm, fv=fv, dyn_covar=np.broadcast_to(np.eye(dX), (M, T, dX, dX)).copy(),
                                 x0mu=np.zeros((M, dX)), x0sigma=np.broadcast_to(np.eye(dX), (M, dX, dX)).copy())
    d2, Cm2, cv2, cc2 = substitute_adversary(dyn, Cm, cv, cc, adv, dU)
    xu = rng.standard_normal((M, T, dX + dU))
    v = np.einsum("mtij,mtj->mti", adv.K, xu[..., :dX]) + adv.k
    z = np.concatenate([xu, v], axis=-1)
    np.testing.assert_allclose(np.einsum("mtij,mtj->mti", d2.Fm, xu) + d2.fv,
                               np.einsum("mtij,mtj->mti", Fm, z) + fv, rtol=1e-12)
    q = lambda A, b, c, y: 0.5 * np.einsum("mti,mtij,mtj->mt", y, A, y) + np.einsum("mti,mti->mt", y, b) + c
    np.testing.assert_allclose(q(Cm2, cv2, cc2, xu), q(Cm, cv, cc, z), rtol=1e-12)


def test_robust_gps_runs_the_game_on_the_real_config(tmp_path):
    """A CI-sized run of experiments/peg_robust_idg's GPS stage: the game C-step is bounded and
    meets its KL bound, the adversary acts in the samples, and the cost falls."""
    from pathlib import Path

    from gps_idg import run

    root = Path(__file__).resolve().parents[1]
    out = tmp_path / "idg"
    assert run.main(["--quiet", str(root / "experiments/peg_robust_idg"), "--logdir", str(out),
                     "--set", "robustness=None", "--set", "task.T=40", "--set", "task.heldout_conditions=()",
                     "--set", "gps.iterations=3", "--set", "gps.num_samples=5",
                     "--set", "gps.sstep.iterations=150", "--set", "gps.dynamics.prior.max_clusters=4",
                     "--set", "gps.policy_prior.gmm.max_clusters=4"]) == 0
    import json

    its = json.loads((out / "results.json").read_text())["gps"]["iterations"]
    assert all(all(i["game_bounded"]) for i in its)
    assert all(i["adversary_mean_abs_v"] > 0 for i in its)
    assert its[-1]["cost_mean"] < its[0]["cost_mean"]
    for i in its:
        kl, eps = np.array(i["kl"]), np.array(i["epsilon"])
        assert np.all((np.abs(kl - eps) < 0.1 * eps) | (kl < eps))


@pytest.mark.parametrize("on_policy", [False, True])
def test_on_and_off_policy_sampling(on_policy, monkeypatch):
    """Off-policy MDGPS samples the local controllers; on-policy samples the noisy network from
    the second iteration on (the first network is untrained), and still learns."""
    from gps_idg import sampling
    from gps_idg.maths.linear_gaussian import LinearGaussianPolicy

    seen = []
    real = sampling.sample

    def spy(envs, policy, *args, **kwargs):
        seen.append(isinstance(policy, LinearGaussianPolicy))
        return real(envs, policy, *args, **kwargs)

    monkeypatch.setattr(sampling, "sample", spy)
    cfg = GPSConfig(algorithm="mdgps", iterations=3, num_samples=4, sstep=SStepConfig(iterations=300),
                    sample_on_policy=on_policy, eval_noisy_rollouts=0)  # only training rollouts
    gps = GPS(cfg, TaskConfig(T=30), seed=0)
    records = [gps.iteration() for _ in range(3)]
    assert seen == ([True, False, False] if on_policy else [True, True, True])
    assert records[-1]["cost_mean"] < records[0]["cost_mean"]
    assert np.all(np.isfinite(records[-1]["train_cost"]))


def test_on_policy_sampling_needs_a_network():
    from gps_idg.config import ConfigError

    with pytest.raises(ConfigError, match="sample_on_policy"):
        GPSConfig(algorithm="traj_opt", sample_on_policy=True)
