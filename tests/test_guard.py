"""Learning reliability: the MDGPS step rule, the guarded step, applied torques, success as a rate."""

from __future__ import annotations

import numpy as np
import pytest

from gps_idg import sampling
from gps_idg.maths.cstep import CStepConfig, StepSizeConfig
from gps_idg.maths.dynamics import DynamicsConfig, LinearGaussianDynamics
from gps_idg.maths.priors import GMMPriorConfig
from gps_idg.loop.configs import GPSConfig, GuardConfig
from gps_idg.loop.controllers import LocalControllers
from gps_idg.loop.faults import diverged
from gps_idg.loop.gps import GPS
from gps_idg.maths.linear_gaussian import LinearGaussianPolicy
from gps_idg.policies.neural_config import SStepConfig
from gps_idg.sampling import NoiseConfig
from gps_idg.tasks import TaskConfig, make_envs

# ---------------------------------------------------------------------------------------------
# The step rule on known Laplace costs
# ---------------------------------------------------------------------------------------------
# One step, dX = dU = 1, x0 = 0 exactly and Fm = 0: a controller u ~ N(k, var) has the expected
# cost 0.5 Cuu (k^2 + var) + cu k + cc. With Cuu = 2, cu = -2, cc = 0 that is (k - 1)^2 - 1 + var.
VAR = 0.1


def _controllers(ks) -> LinearGaussianPolicy:
    M = len(ks)
    return LinearGaussianPolicy(np.zeros((M, 1, 1, 1)), np.asarray(ks, float).reshape(M, 1, 1),
                                np.full((M, 1, 1, 1), VAR))


def _problem(M):
    dyn = LinearGaussianDynamics(Fm=np.zeros((M, 1, 1, 2)), fv=np.zeros((M, 1, 1)),
                                 dyn_covar=np.full((M, 1, 1, 1), 1e-6), x0mu=np.zeros((M, 1)),
                                 x0sigma=np.full((M, 1, 1), 1e-12))
    Cm = np.zeros((M, 1, 2, 2))
    Cm[..., 1, 1] = 2.0
    cv = np.zeros((M, 1, 2))
    cv[..., 1] = -2.0
    return dyn, Cm, cv, np.zeros((M, 1))


def _rule(rule: str, current_k) -> np.ndarray:
    """step_mult after one rule update: previous reference k = 0, previous C-step output k = 1
    (predicted improvement 1), current reference k = current_k (actual 1 - (k - 1)^2)."""
    M = len(current_k)
    local = LocalControllers(_controllers([0.0] * M), DynamicsConfig(prior=None), np.random.default_rng(0),
                             kl_step=1.0, init_eta=1.0, init_step_mult=1.0,
                             step=StepSizeConfig(rule=rule), cstep=CStepConfig())
    dyn, Cm, cv, cc = _problem(M)
    local.adjust_step(_controllers([0.0] * M), Cm, cv, cc, dynamics=dyn)
    local._stepped(_controllers([1.0] * M))  # what the C-step produced
    out = local.adjust_step(_controllers(current_k), Cm, cv, cc, dynamics=dyn)
    np.testing.assert_allclose(out["predicted"], 1.0, atol=1e-9)
    np.testing.assert_allclose(out["actual"], 1.0 - (np.asarray(current_k) - 1.0) ** 2, atol=1e-9)
    return local.step_mult


def test_step_rule_predicts_with_the_previous_c_step_controllers():
    # actual 0.75 of predicted 1: mult = 1 / (2 * 0.25) = 2. Predicting with the current
    # reference instead (the old defect) would give predicted = actual and the maximum.
    np.testing.assert_allclose(_rule("per_condition", [0.5, 0.0]), [2.0, 0.5], atol=1e-9)


def test_step_rule_mean_over_conditions():
    # predicted 1, actual mean(0.75, 0) = 0.375: mult = 1 / (2 * 0.625) = 0.8 for both.
    np.testing.assert_allclose(_rule("mean", [0.5, 0.0]), [0.8, 0.8], atol=1e-9)


def test_held_conditions_keep_their_multiplier():
    M = 2
    local = LocalControllers(_controllers([0.0] * M), DynamicsConfig(prior=None), np.random.default_rng(0),
                             1.0, 1.0, 1.0, StepSizeConfig(rule="mean"), CStepConfig())
    dyn, Cm, cv, cc = _problem(M)
    local.adjust_step(_controllers([0.0] * M), Cm, cv, cc, dynamics=dyn)
    local._stepped(_controllers([1.0] * M))
    local.reject(np.array([False, True]), _controllers([0.0] * M))  # condition 1 rejected
    assert local.step_mult[1] == StepSizeConfig().min_step_mult
    np.testing.assert_allclose(local.controllers.k[1], 0.0)
    local.adjust_step(_controllers([0.5, 0.0]), Cm, cv, cc, dynamics=dyn)
    # condition 1 is left out of the mean (and keeps the minimum): condition 0 alone gives 2
    np.testing.assert_allclose(local.step_mult, [2.0, 0.5], atol=1e-9)


# ---------------------------------------------------------------------------------------------
# Applied torques and the divergence test
# ---------------------------------------------------------------------------------------------


def test_samples_hold_the_applied_clamped_torques():
    task = TaskConfig(T=5)
    envs = make_envs(task, (0,), 0)
    low, high = envs[0].action_bounds
    np.testing.assert_array_equal(high, 100.0)
    np.testing.assert_array_equal(low, -100.0)

    def push(t, x, noise):
        u = np.zeros(x.shape[:-1] + (7,))
        u[..., 0] = 5000.0 if t < 3 else 10.0
        return u

    s = sampling.sample_noiseless(envs, push)
    assert s.U.max() == 100.0
    np.testing.assert_array_equal(s.clipped[0, 0], [True, True, True, False, False])
    # the physics saw the same torque as the record: replaying the record reproduces the states
    replay = sampling.sample_noiseless(envs, lambda t, x, n: s.U[:, :, t])
    np.testing.assert_allclose(replay.X, s.X)
    assert not replay.clipped.any()


def _fake_samples(M=2, N=2, T=4, dX=3, dU=2):
    X = np.zeros((M, N, T, dX))
    return sampling.Samples(X=X, U=np.zeros((M, N, T, dU)), V=np.zeros((M, N, T, 0)),
                            X_final=np.zeros((M, N, dX)), noise=np.zeros((M, N, T, dU)),
                            v_noise=np.zeros((M, N, T, 0)), clipped=np.zeros((M, N, T), dtype=bool))


@pytest.mark.parametrize("fault", ["nan", "clipped", "cost", "prediction"])
def test_diverged_names_each_fault(fault):
    s = _fake_samples()
    cost, err = np.array([10.0, 10.0]), np.array([1e-3, 1e-3])
    if fault == "nan":
        s.X[1, 0, 2, 1] = np.nan
    elif fault == "clipped":
        s.clipped[1, :, :3] = True  # 75% of the steps
    elif fault == "cost":
        cost[1] = 500.0
    else:
        err[1] = 1.0
    rejected, reasons = diverged(s, cost, err, np.array([10.0, 10.0]), np.array([1e-3, 1e-3]), GuardConfig())
    assert rejected.tolist() == [False, True]
    assert reasons[0] == "" and reasons[1]
    # within the limits: accepted
    ok, _ = diverged(_fake_samples(), np.array([50.0, 90.0]), np.array([0.05, 0.09]),
                     np.array([10.0, 10.0]), np.array([1e-3, 1e-3]), GuardConfig())
    assert not ok.any()
    # above the cost's floor: from -50 to 10 is a factor 6 of the excess over -60, accepted;
    # to 100 a factor 15, rejected
    floor = np.array([-60.0, -60.0])
    ok, _ = diverged(_fake_samples(), np.array([10.0, 100.0]), np.array([1e-3, 1e-3]),
                     np.array([-50.0, -50.0]), np.array([1e-3, 1e-3]), GuardConfig(), floor)
    assert ok.tolist() == [False, True]
    # an unknown reference (first iteration's prediction error) is left out
    ok, _ = diverged(_fake_samples(), np.array([10.0, 10.0]), np.array([1.0, 1.0]),
                     np.array([10.0, 10.0]), np.array([np.nan, np.nan]), GuardConfig())
    assert not ok.any()


# ---------------------------------------------------------------------------------------------
# The guarded step in the loop, with an injected divergent controller
# ---------------------------------------------------------------------------------------------

SMALL = dict(iterations=3, num_samples=3, sstep=SStepConfig(iterations=150),
             dynamics=DynamicsConfig(prior=None), eval_noisy_rollouts=2)


def test_injected_divergent_controller_is_rejected_and_restored(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from gps_idg.monitor import Monitor

    task = TaskConfig(T=20, train_conditions=(0, 1), heldout_conditions=())
    monitor = Monitor(tmp_path / "tb")
    gps = GPS(GPSConfig(algorithm="mdgps", **SMALL), task, seed=0, monitor=monitor)
    first_sampled = gps.local.controllers
    first = gps.iteration()
    assert not np.any(first["rejected"])
    accepted_X = gps.accepted["samples"].X.copy()
    dyn_before = gps.local.dynamics_of(1)
    # Condition 1's new controller pushes every joint far past the torque limit.
    c = gps.local.controllers
    k = c.k.copy()
    k[1] = 1e4
    gps.local.controllers = LinearGaussianPolicy(c.K, k, c.pol_covar)
    rec = gps.iteration()
    assert rec["rejected"].tolist() == [False, True]
    assert "actuator range" in rec["rejected_reason"][1]
    assert rec["clipped_share"][1] > 0.9
    # restored: the controller that produced condition 1's last accepted samples
    np.testing.assert_array_equal(gps.local.controllers.k[1], first_sampled.k[1])
    np.testing.assert_array_equal(gps.local.controllers.K[1], first_sampled.K[1])
    assert gps.local.step_mult[1] == gps.config.step.min_step_mult
    # the diverged samples reached neither the dynamics fit nor the buffer the S-step used
    np.testing.assert_array_equal(gps.local.dynamics_of(1).Fm, dyn_before.Fm)
    np.testing.assert_array_equal(gps.accepted["samples"].X[1], accepted_X[1])
    assert not np.array_equal(gps.accepted["samples"].X[0], accepted_X[0])
    # condition 0 learned on: its controller is a new C-step output
    assert not np.array_equal(gps.local.controllers.k[0], first_sampled.k[0])
    nxt = gps.iteration()  # the restored controller samples fine again
    monitor.close()
    assert not np.any(nxt["rejected"])
    acc = EventAccumulator(str(tmp_path / "tb"))
    acc.Reload()
    rejected = [e.value for e in acc.Scalars("guard/rejected_condition_1")]
    assert rejected == [0.0, 1.0, 0.0]


def test_guard_off_accepts_the_divergent_controller():
    task = TaskConfig(T=20, train_conditions=(0, 1), heldout_conditions=())
    gps = GPS(GPSConfig(algorithm="mdgps", guard=GuardConfig(enabled=False), **SMALL), task, seed=0)
    gps.iteration()
    c = gps.local.controllers
    k = c.k.copy()
    k[1] = 1e4
    gps.local.controllers = LinearGaussianPolicy(c.K, k, c.pol_covar)
    rec = gps.iteration()
    assert not np.any(rec["rejected"])


def test_guarded_run_resumes_exactly():
    """The guard's reference (the last accepted samples) is part of the checkpointed state."""
    from gps_idg import checkpoint

    task = TaskConfig(T=20, train_conditions=(0, 1), heldout_conditions=())
    cfg = GPSConfig(algorithm="mdgps", **SMALL)
    a = GPS(cfg, task, seed=1)
    a.iteration()
    import io

    import torch

    buf = io.BytesIO()
    torch.save(checkpoint._encode(a.state_dict()), buf)
    b = GPS(cfg, task, seed=1)
    b.load_state_dict(checkpoint._decode(torch.load(io.BytesIO(buf.getvalue()), weights_only=True)))
    ra, rb = a.iteration(), b.iteration()
    np.testing.assert_array_equal(ra["cost_per_condition"], rb["cost_per_condition"])
    np.testing.assert_array_equal(a.local.controllers.k, b.local.controllers.k)


# ---------------------------------------------------------------------------------------------
# Success as a rate
# ---------------------------------------------------------------------------------------------


def test_noisy_evaluation_is_a_rate_and_changes_no_training_draw():
    task = TaskConfig(T=20, train_conditions=(0, 1), heldout_conditions=(4,))
    with_eval = GPS(GPSConfig(algorithm="mdgps", **SMALL), task, seed=2)
    without = GPS(GPSConfig(algorithm="mdgps", **{**SMALL, "eval_noisy_rollouts": 0}), task, seed=2)
    for _ in range(2):
        ra, rb = with_eval.iteration(), without.iteration()
        np.testing.assert_array_equal(ra["cost_per_condition"], rb["cost_per_condition"])
        np.testing.assert_array_equal(ra["train_success"], rb["train_success"])
    assert "train_success_noisy" in ra and "train_success_noisy" not in rb
    rate = np.asarray(ra["train_success_noisy"])
    assert rate.shape == (2,) and np.all(np.isin(rate * 2, [0, 1, 2]))  # 2 rollouts per condition
    assert np.asarray(ra["heldout_success_noisy"]).shape == (1,)


def test_noisy_rate_equals_noiseless_success_without_noise():
    """With the noise scaled to zero the noisy rollouts are the noiseless one: with success
    thresholds just above (even conditions) and below (odd) each noiseless final distance, the
    noiseless success is [T, F, T, F] and every noisy rollout agrees."""
    task = TaskConfig(T=30, train_conditions=(0, 1, 2, 3), heldout_conditions=())
    gps = GPS(GPSConfig(algorithm="traj_opt", noise=NoiseConfig(scale=0.0), eval_noisy_rollouts=3,
                        dynamics=DynamicsConfig(prior=None)), task, seed=0)
    distance = gps.evaluate()["train_final_distance"]
    for m, env in enumerate(gps.envs):
        env._task.success_threshold = float(distance[m]) * (1 + 1e-9 if m % 2 == 0 else 1 - 1e-9)
    out = gps.evaluate()
    assert list(out["train_success"]) == [True, False, True, False]
    np.testing.assert_array_equal(out["train_success_noisy"], [1.0, 0.0, 1.0, 0.0])
    # with the run's own noise the rollouts differ from the noiseless one
    gps.config = GPSConfig(algorithm="traj_opt", eval_noisy_rollouts=3, dynamics=DynamicsConfig(prior=None))
    noisy = gps.evaluate()
    assert noisy["train_final_distance"].tolist() == out["train_final_distance"].tolist()


def test_sstep_data_options_add_states(monkeypatch):
    """`sstep_buffer` keeps the last iterations' sample states, `sstep_policy_states` the
    network's evaluation-rollout states; the S-step regresses on all of them."""
    from gps_idg.policies.neural import GaussianMLPPolicy

    seen = []
    real = GaussianMLPPolicy.fit

    def spy(self, obs, mu, prc, *args, **kwargs):
        seen.append(obs.shape[:3])
        return real(self, obs, mu, prc, *args, **kwargs)

    monkeypatch.setattr(GaussianMLPPolicy, "fit", spy)
    task = TaskConfig(T=20, train_conditions=(0, 1), heldout_conditions=())
    gps = GPS(GPSConfig(algorithm="mdgps", sstep_buffer=2, sstep_policy_states=True, **SMALL), task, seed=0)
    for _ in range(3):
        gps.iteration()
    N, R = SMALL["num_samples"], 1 + SMALL["eval_noisy_rollouts"]
    # iteration 0: initial S-step on N, final S-step on N; iteration 1: N + N (buffer) + R
    # (policy states); iteration 2 the same
    assert seen == [(2, N, 20), (2, N, 20), (2, 2 * N + R, 20), (2, 2 * N + R, 20)]
    assert gps.policy_states.shape == (2, R, 20, gps.dX)
    assert len(gps.sstep_states) == 1


# ---------------------------------------------------------------------------------------------
# Faults inside GPS: every per-condition failure keeps that condition's previous controller
# ---------------------------------------------------------------------------------------------
# Each fault is injected through the real code: a real fitted dynamics object, a real sample
# array, a real C-step input or a real mixture buffer is corrupted, or the real physics diverges;
# the real sampler, dynamics fit, C-step and loop then meet it.

FAULT_TASK = TaskConfig(T=15, train_conditions=(0, 1), heldout_conditions=())
WITH_PRIOR = {**SMALL, "dynamics": DynamicsConfig(prior=GMMPriorConfig(max_clusters=4))}


def _corrupt_one_sample(monkeypatch, condition, sample=1, when=lambda call: True):
    """The real sampler, with one entry of one sample of `condition` set to NaN in its output
    on the training rollouts (N = SMALL's num_samples) of the iterations `when` picks."""
    real = sampling.sample
    calls = []

    def sample_then_corrupt(*args, **kwargs):
        s = real(*args, **kwargs)
        if s.N == SMALL["num_samples"]:
            calls.append(len(calls))
            if when(calls[-1]):
                s.X[condition, sample, 7, 3] = np.nan
        return s

    monkeypatch.setattr(sampling, "sample", sample_then_corrupt)


def test_nan_in_one_sample_at_the_first_iteration_is_a_condition_failure(monkeypatch):
    """A NaN in one sample of condition 1 on the first iteration (no accepted samples to fall
    back on): condition 1 learns nothing this iteration, keeps its controller and its model is
    untouched; condition 0 and the network learn on; next iteration condition 1 starts."""
    _corrupt_one_sample(monkeypatch, 1, when=lambda call: call == 0)
    gps = GPS(GPSConfig(algorithm="mdgps", **WITH_PRIOR), FAULT_TASK, seed=0)
    initial = gps.local.controllers
    with pytest.warns(RuntimeWarning, match="condition 1: step rejected \\(non-finite states"):
        rec = gps.iteration()
    assert rec["rejected"].tolist() == [False, True]
    assert rec["cstep_failed"].tolist() == [False, True]
    assert "no accepted samples" in rec["failure_reason"][1] and rec["failure_reason"][0] == ""
    np.testing.assert_array_equal(gps.local.controllers.k[1], initial.k[1])
    np.testing.assert_array_equal(gps.local.controllers.K[1], initial.K[1])
    assert not np.array_equal(gps.local.controllers.k[0], initial.k[0])
    assert gps.local.fitted.tolist() == [True, False] and gps.local.models[1].dynamics is None
    assert gps.local.models[1].prior.X is None  # nothing reached condition 1's dynamics buffer
    assert np.isnan(rec["kl"][1]) and np.isfinite(rec["kl"][0])
    assert np.isfinite(rec["cost_mean"]) and np.isnan(rec["cost_per_condition"][1])
    # the network trained on condition 0 alone and is finite
    for p in gps.policy.parameters():
        assert np.all(np.isfinite(p.detach().numpy()))
    rec = gps.iteration()  # clean samples: condition 1 is accepted and takes its first step
    assert not rec["rejected"].any() and not rec["cstep_failed"].any()
    assert gps.local.fitted.all()
    assert not np.array_equal(gps.local.controllers.k[1], initial.k[1])


def test_nan_in_one_sample_later_restores_the_previous_controller(monkeypatch):
    _corrupt_one_sample(monkeypatch, 1, when=lambda call: call == 1)
    gps = GPS(GPSConfig(algorithm="traj_opt", guard=GuardConfig(enabled=False), **WITH_PRIOR), FAULT_TASK, seed=0)
    accepted = gps.local.controllers  # they produce the accepted samples of iteration 0
    gps.iteration()
    buffer = gps.local.models[1].prior.X.copy()
    dynamics = gps.local.dynamics_of(1)
    with pytest.warns(RuntimeWarning, match="condition 1: step rejected .*previous controller is restored"):
        rec = gps.iteration()  # with the guard off, too
    assert rec["rejected"].tolist() == [False, True]
    assert "non-finite" in rec["rejected_reason"][1]
    # as for any rejected step: the controller of its last accepted samples
    np.testing.assert_array_equal(gps.local.controllers.k[1], accepted.k[1])
    assert gps.local.step_mult[1] == gps.config.step.min_step_mult
    assert np.all(np.isfinite(gps.accepted["samples"].X))
    np.testing.assert_array_equal(gps.local.models[1].prior.X, buffer)  # no refit on the NaN
    np.testing.assert_array_equal(gps.local.dynamics_of(1).Fm, dynamics.Fm)


def test_exploding_disturbance_is_caught_by_the_rollout_and_rejected():
    """Robust GPS with an unbounded disturbance: condition 1's adversary pushes 1e12 N m, MuJoCo
    raises its instability warning, the rollout marks those samples diverged (NaN) instead of
    carrying MuJoCo's reset state into the dynamics fit, and the condition keeps its previous
    controller and adversary; condition 0 learns on."""
    from gps_idg.loop.configs import GameConfig

    cfg = GPSConfig(algorithm="mdgps_idg", game=GameConfig(max_disturbance=0.0, gamma=1e3), **WITH_PRIOR)
    gps = GPS(cfg, FAULT_TASK, seed=0)
    accepted, accepted_adversary = gps.local.controllers, gps.adversary  # iteration 0's pair
    gps.iteration()
    sampled, adversary = gps.local.controllers, gps.adversary
    buffer = gps.local.models[1].prior.X.copy()
    k = adversary.k.copy()
    k[1] = 1e12
    gps.adversary = LinearGaussianPolicy(adversary.K, k, adversary.pol_covar)
    with pytest.warns(RuntimeWarning, match="condition 1: step rejected \\(the simulation diverged in 3 of 3"):
        rec = gps.iteration()
    assert rec["rejected"].tolist() == [False, True]
    # the pair that produced condition 1's last accepted samples
    np.testing.assert_array_equal(gps.local.controllers.k[1], accepted.k[1])
    np.testing.assert_array_equal(gps.adversary.k[1], accepted_adversary.k[1])
    np.testing.assert_array_equal(gps.local.models[1].prior.X, buffer)
    assert np.all(np.isfinite(gps.adversary.k)) and np.all(np.isfinite(gps.local.controllers.k))
    assert rec["game_bounded"][0]
    assert not np.array_equal(gps.local.controllers.k[0], sampled.k[0])
    assert not gps.iteration()["rejected"].any()  # the restored pair samples fine again


def test_failed_mixture_fit_keeps_the_previous_controller_and_model():
    """Condition 1's dynamics-prior buffer holds a NaN (as diverged samples once put there): the
    real scikit-learn mixture fit of the next iteration raises; condition 1 keeps its previous
    controller, its model is restored as it was, condition 0 learns on."""
    gps = GPS(GPSConfig(algorithm="mdgps", **WITH_PRIOR), FAULT_TASK, seed=0)
    gps.iteration()
    before = gps.local.controllers
    model = gps.local.models[1]
    model.prior.X[0, 3, 2] = np.nan  # the corrupted buffer entry
    buffered = model.prior.X.copy()
    dynamics = gps.local.dynamics_of(1)
    with pytest.warns(RuntimeWarning, match="condition 1: its dynamics fit failed \\(ValueError"):
        rec = gps.iteration()
    assert rec["cstep_failed"].tolist() == [False, True] and not rec["rejected"].any()
    assert "dynamics fit failed" in rec["failure_reason"][1]
    np.testing.assert_array_equal(gps.local.controllers.k[1], before.k[1])
    np.testing.assert_array_equal(gps.local.models[1].prior.X, buffered)  # the model as it was
    np.testing.assert_array_equal(gps.local.dynamics_of(1).Fm, dynamics.Fm)
    assert gps.local.hold[1]  # the step rule skips condition 1 next iteration
    assert not np.array_equal(gps.local.controllers.k[0], before.k[0])


def _c_step_inputs(gps):
    """Real C-step inputs of the next iteration: samples of the current controllers, the fitted
    dynamics and the cost expansion (what GPS._iteration computes)."""
    from gps_idg.loop.expansion import expand_cost, fold_final_cost

    s = sampling.sample(gps.envs, gps.local.controllers, 3, gps.rng, gps.config.noise,
                        adversary=None if gps.adversary is None else gps.adversary)
    W = np.concatenate([s.U, s.V], axis=-1) if gps.game else s.U
    gps.local.fit_dynamics(s.X_all, W)
    run, fin = gps._cost(gps.costs, s.X_all, s.U, s.V if gps.game else None)
    Cm, cv, _ = fold_final_cost(expand_cost(run, fin, s.X_all, W), gps.local.dynamics)
    return Cm, cv


def _clone(local):
    import copy

    return copy.deepcopy(local)


@pytest.mark.parametrize("game", [False, True])
def test_nan_in_the_fitted_dynamics_fails_that_condition_only(game):
    """A NaN in condition 1's real fitted dynamics: the real (game) C-step rejects it with a
    ValueError; condition 1 keeps its previous controller (and adversary) and eta, condition 0
    gets what the uncorrupted step gives it."""
    from gps_idg.maths.dynamics import LinearGaussianDynamics
    from gps_idg.loop.configs import GameConfig

    algo = GPSConfig(algorithm="mdgps_idg", game=GameConfig(gamma=1e3), **SMALL) if game else \
        GPSConfig(algorithm="traj_opt", **SMALL)
    gps = GPS(algo, FAULT_TASK, seed=0)
    gps.iteration()
    Cm, cv = _c_step_inputs(gps)
    clean = _clone(gps.local)
    d = gps.local.dynamics
    Fm = d.Fm.copy()
    Fm[1, 4, 2, 3] = np.nan
    gps.local.dynamics = LinearGaussianDynamics(Fm=Fm, fv=d.fv, dyn_covar=d.dyn_covar, x0mu=d.x0mu,
                                                x0sigma=d.x0sigma)
    before, eta = gps.local.controllers, gps.local.eta.copy()
    ref = gps.local.controllers
    if game:
        from gps_idg.maths.game_cstep import kl_constrained_game_step
        from gps_idg.maths import cstep

        eps = cstep.kl_epsilon(gps.local.kl_step, gps.local.step_mult, ref.T)
        with pytest.raises(ValueError, match="Fm is not finite"):
            kl_constrained_game_step(gps.local.dynamics, Cm, cv, ref, eps, gps.local.eta, gps.game_cstep)
        with pytest.warns(RuntimeWarning, match="condition 1: its C-step failed \\(ValueError"):
            res = gps.local.game_step(ref, Cm, cv, gps.game_cstep, adversary=gps.adversary)
        want = clean.game_step(ref, Cm, cv, gps.game_cstep, adversary=gps.adversary)
        np.testing.assert_array_equal(res.adversary.k[1], gps.adversary.k[1])
        np.testing.assert_allclose(res.adversary.k[0], want.adversary.k[0], rtol=1e-6, atol=1e-9)
        assert res.bounded.tolist() == [True, False]
    else:
        with pytest.warns(RuntimeWarning, match="condition 1: its C-step failed \\(ValueError"):
            res = gps.local.c_step(ref, Cm, cv)
        want = clean.c_step(ref, Cm, cv)
    assert gps.local.failed.tolist() == [False, True] and "Fm is not finite" in gps.local.failure[1]
    np.testing.assert_array_equal(gps.local.controllers.k[1], before.k[1])
    np.testing.assert_array_equal(gps.local.controllers.K[1], before.K[1])
    np.testing.assert_allclose(gps.local.controllers.k[0], want.policy.k[0], rtol=1e-6, atol=1e-9)
    assert gps.local.eta[1] == eta[1] and np.isnan(res.kl[1]) and np.isfinite(res.kl[0])
    assert gps.local.hold.tolist() == [False, True]


def _ill_conditioned_covariance(dU, rng):
    """A covariance that LinearGaussianPolicy accepts (its Cholesky factor exists) but whose
    precision is numerically indefinite (eigenvalues from 1e-18 to 1): a nearly deterministic
    controller, the kind a policy linearisation can produce."""
    from gps_idg.maths import lqr

    for _ in range(5000):
        Q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
        S3 = Q @ np.diag(10.0 ** rng.uniform(-18, 0, 3)) @ Q.T
        S = np.eye(dU)
        S[:3, :3] = 0.5 * (S3 + S3.T)
        try:
            p = LinearGaussianPolicy(np.zeros((1, dU, 1)), np.zeros((1, dU)), S[None])
        except np.linalg.LinAlgError:
            continue
        try:
            np.linalg.cholesky(lqr.sym(p.inv_pol_covar[0]))
        except np.linalg.LinAlgError:
            return S
    raise AssertionError("no such covariance found")


def test_linalg_error_in_the_c_step_fails_that_condition_only():
    """Condition 1's reference controller is nearly deterministic: the real C-step's KL raises
    numpy's LinAlgError (not a NonPositiveDefiniteError); condition 1 keeps its previous
    controller, condition 0 takes its step."""
    from gps_idg.maths import cstep

    gps = GPS(GPSConfig(algorithm="traj_opt", **SMALL), FAULT_TASK, seed=0)
    gps.iteration()
    Cm, cv = _c_step_inputs(gps)
    c = gps.local.controllers
    cov = np.array(c.pol_covar)
    cov[1] = _ill_conditioned_covariance(gps.dU, np.random.default_rng(0))
    ref = LinearGaussianPolicy(c.K, c.k, cov)  # a valid controller: its covariance is PD
    eps = cstep.kl_epsilon(gps.local.kl_step, gps.local.step_mult, ref.T)
    with pytest.raises(np.linalg.LinAlgError):
        cstep.kl_constrained_step(gps.local.dynamics, Cm, cv, ref, eps, gps.local.eta, gps.local.cstep_config)
    clean = _clone(gps.local)
    with pytest.warns(RuntimeWarning, match="condition 1: its C-step failed \\(LinAlgError"):
        res = gps.local.c_step(ref, Cm, cv)
    assert gps.local.failed.tolist() == [False, True]
    np.testing.assert_array_equal(gps.local.controllers.k[1], c.k[1])
    want = clean.c_step(LinearGaussianPolicy(c.K, c.k, c.pol_covar), Cm, cv)
    np.testing.assert_allclose(gps.local.controllers.k[0], want.policy.k[0], rtol=1e-6, atol=1e-9)
    assert res.converged[0] and not res.converged[1]


def test_no_condition_left_stops_the_run_with_one_line(monkeypatch):
    from gps_idg.loop.faults import NoConditionLeftError

    real = sampling.sample

    def all_nan(*args, **kwargs):
        s = real(*args, **kwargs)
        s.X[:, 0, 5, 0] = np.nan
        return s

    monkeypatch.setattr(sampling, "sample", all_nan)
    gps = GPS(GPSConfig(algorithm="mdgps", **SMALL), FAULT_TASK, seed=0)
    with pytest.warns(RuntimeWarning), pytest.raises(NoConditionLeftError) as err:
        gps.iteration()
    message = str(err.value)
    assert "\n" not in message and message.startswith("GPS iteration 0: no condition can go on")
    assert "condition 0: non-finite states or actions" in message and "condition 1:" in message
    import pickle

    assert str(pickle.loads(pickle.dumps(err.value))) == message


def test_a_diverging_sample_is_marked_and_the_others_are_untouched():
    """The rollout checks every step: where step_state raises PhysicsError (MuJoCo's warning)
    the sample is NaN from there on and `diverged`; every other sample is what it would be."""
    envs = make_envs(FAULT_TASK, (0, 1), 0)

    def push(kick):
        def act(t, x, noise):
            v = np.zeros(x.shape[:-1] + (7,))
            if kick and t == 4:
                v[1, 2, 6] = 1e12  # condition 1, sample 2, wrist roll
            return v
        return act

    policy = lambda t, x, noise: np.full(x.shape[:-1] + (7,), 5.0)
    a = sampling.sample(envs, policy, 3, np.random.default_rng(0), adversary=push(True))
    b = sampling.sample(envs, policy, 3, np.random.default_rng(0), adversary=push(False))
    assert a.diverged.tolist() == [[False, False, False], [False, False, True]]
    assert np.all(np.isnan(a.X[1, 2, 5:])) and np.all(np.isfinite(a.X[1, 2, :5]))
    assert np.all(np.isnan(a.U[1, 2, 5:])) and np.all(np.isnan(a.X_final[1, 2]))
    keep = np.ones((2, 3), dtype=bool)
    keep[1, 2] = False
    np.testing.assert_array_equal(a.X[keep], b.X[keep])
    from gps_idg.loop.faults import sample_faults

    assert sample_faults(a, np.zeros(2)) == ["", "the simulation diverged in 1 of 3 samples"]
