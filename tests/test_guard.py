"""Learning reliability: the MDGPS step rule, the guarded step, applied torques, success as a rate."""

from __future__ import annotations

import numpy as np
import pytest

from gps_idg import sampling
from gps_idg.algorithms.cstep import CStepConfig, StepSizeConfig
from gps_idg.algorithms.dynamics import DynamicsConfig, LinearGaussianDynamics
from gps_idg.algorithms.gps import GPS, GPSConfig, GuardConfig, LocalControllers, diverged
from gps_idg.policies.linear_gaussian import LinearGaussianPolicy
from gps_idg.policies.neural import SStepConfig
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
