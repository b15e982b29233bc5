"""The GPS outer loop: `traj_opt`, `mdgps` and `mdgps_idg` (`GPS`).

This is the module that wires the pieces together (envs -> sampling -> dynamics fit -> C-step
-> S-step -> logging); the adversary of the brittleness test (`gps_idg.loop.adversary`) runs the
same pieces on v. Each algorithm's `iteration()` reads as the outline of the method:

    traj_opt:   sample -> fit dynamics -> cost -> step size -> C-step (KL to previous controller)
    mdgps:      sample -> fit dynamics -> cost -> [first: S-step] -> linearise policy
                -> step size -> C-step (KL to the linearised policy) -> S-step -> evaluate
    mdgps_idg:  as mdgps, with the game's adversary v in the samples, dynamics over [x, u, v], the
                penalty -gamma g(v) in the cost and the KL-constrained game as the C-step
    adversary:  sample with the frozen policy plus the adversary's v -> fit closed-loop dynamics
                over [x, v] -> adversary cost -c + gamma g -> step size -> C-step on v

Shapes follow the framework: [M conditions, N samples, T steps, ...]. The local controllers
`u ~ N(K x + k, S)` of all conditions are one batched `LinearGaussianPolicy` [M, T, ...]; the
C-step solves all conditions at once.

Conventions: samples hold x_0..x_T (`Samples.X_all`) and u_0..u_{T-1}; the fitted dynamics have
T transitions; the cost has a running part on (x_t, u_t), t < T, and a final part on x_T, which
the C-step sees folded into the last step through the fitted dynamics (`fold_final_cost`).
"""

from __future__ import annotations

import copy
import dataclasses
import time
import warnings
from typing import Any, Callable, Sequence

import numpy as np
from threadpoolctl import threadpool_limits

from gps_idg import sampling
from gps_idg.loop.configs import GPSConfig
from gps_idg.loop.controllers import LocalControllers, _select
from gps_idg.loop.disturbance import bounded, disturbance_scale, penalty_weights
from gps_idg.loop.expansion import (
    condition_costs, _cost_floor, expand_cost, fold_final_cost, substitute_adversary, total_costs,
)
from gps_idg.loop.faults import (
    _describe, diverged, _fatal, _FAULTS, _merge_samples, NoConditionLeftError, sample_faults,
)
from gps_idg.loop.metrics import _jsonable, _mean_finite, _metrics, log_iteration, rollout_metrics
from gps_idg.loop.state import (
    _accepted_from, _accepted_state, _load_mixture_state, _mixture_state, _policy_from, _policy_state,
    _rng_state, _set_rng_state,
)
from gps_idg.maths import costs as costs_lib
from gps_idg.maths.action_costs import DisturbancePenalty
from gps_idg.maths.linear_gaussian import LinearGaussianPolicy, init_lqr
from gps_idg.policies.neural import GaussianMLPPolicy
from gps_idg.policies.prior import PolicyPriorGMM
from gps_idg.tasks import Observation, TaskConfig, build_cost, make_envs

__all__ = ["GPS"]


class GPS:
    """Guided policy search on one task: `traj_opt`, `mdgps` or `mdgps_idg` (module docstring).

    Args:
      config: the loop's settings.
      task: environment, conditions, horizon, cost.
      seed: seeds every random draw (sampling, mixtures, network, minibatches).
      monitor: an optional `gps_idg.monitor.Monitor` for TensorBoard.
    """

    def __init__(self, config: GPSConfig, task: TaskConfig, seed: int, monitor: Any = None):
        self.config, self.task, self.seed = config, task, int(seed)
        self.monitor = monitor
        self.envs = make_envs(task, task.train_conditions, self.seed)
        self.heldout_envs = make_envs(task, task.heldout_conditions, self.seed + 7919)
        self.costs = [build_cost(task, env) for env in self.envs]
        self.heldout_costs = [build_cost(task, env) for env in self.heldout_envs]
        env0 = self.envs[0]
        self.T, self.dX, self.dU = int(env0.T), int(env0.dX), int(env0.dU)
        self.rng = np.random.default_rng([self.seed, 1])
        x0 = np.stack([env.x0 for env in self.envs])
        if config.init_mode == "lqr":
            gains = np.asarray(config.init_gains, dtype=float)
            initial = init_lqr(x0, self.dU, self.T, float(env0.dt), gains, config.init)
        else:
            initial = LinearGaussianPolicy(np.zeros((self.M, self.T, self.dU, self.dX)), np.zeros((self.M, self.T, self.dU)),
                                           np.broadcast_to(config.init.init_var * np.eye(self.dU),
                                                           (self.M, self.T, self.dU, self.dU)))
        self.local = LocalControllers(initial, config.dynamics, self.rng, config.kl_step, config.init_eta,
                                      config.init_step_mult, config.step, config.cstep)
        self.observation = Observation.for_envs(task, self.envs)
        self.heldout_observation = (Observation.for_envs(task, self.heldout_envs)
                                    if self.heldout_envs else None)
        self.policy = None
        self.game = config.algorithm == "mdgps_idg"
        self.adversary: LinearGaussianPolicy | None = None
        if self.game:
            self.dV = int(env0.dV)
            scale = disturbance_scale(task, (), self.dV)
            self.bound = config.game.max_disturbance * scale if config.game.max_disturbance > 0 else None
            cov = np.broadcast_to(np.diag((config.game.init_std * scale) ** 2), (self.M, self.T, self.dV, self.dV))
            self.adversary = LinearGaussianPolicy(np.zeros((self.M, self.T, self.dV, self.dX)),
                                                  np.zeros((self.M, self.T, self.dV)), cov)
            self.game_cstep = dataclasses.replace(
                config.game.cstep, adversary_covar=float(np.mean((config.game.exploration_std * scale) ** 2)))
            wv = penalty_weights(task, config.game, self.dV)
            self.penalty = DisturbancePenalty(gamma=config.game.gamma, form=config.game.penalty, wv=wv)
        if config.algorithm in ("mdgps", "mdgps_idg"):
            self.policy = GaussianMLPPolicy(self.observation.dO, self.dU, config.policy, seed=self.seed)
            self.policy_priors = [PolicyPriorGMM(config.policy_prior, rng=np.random.default_rng(self.rng.integers(2**63)))
                                  for _ in self.envs]
        self.iteration_index = 0
        self.history: list[dict] = []
        self.cost_floor = np.array([_cost_floor(fn, self.T) for fn in self.costs])
        """[M] lower bound of each condition's total cost (NaN where the cost has none)."""
        self.policy_states: np.ndarray | None = None
        """States [M, R, T, dX] of the network's last evaluation rollouts on the training
        conditions (`sstep_policy_states`)."""
        self.sstep_states: list[np.ndarray] = []
        """States [M, N, T, dX] of the previous iterations' samples the S-step also trains on."""
        self.accepted: dict[str, Any] | None = None
        """Per condition, the last accepted samples, the controllers (and adversary) that
        produced them, their mean cost and prediction error (the guarded step's reference)."""

    @property
    def M(self) -> int:
        return len(self.envs)

    def game_gamma(self, itr: int) -> float:
        """gamma of the game C-step at iteration `itr` (`GameConfig.gamma_schedule`, else gamma)."""
        game = self.config.game
        if game.gamma_schedule:
            return float(game.gamma_schedule[min(itr, len(game.gamma_schedule) - 1)])
        return float(game.gamma)

    # ---------------------------------------------------------------- pieces of an iteration
    def network_controller(self, observation: Observation) -> Callable:
        """The network policy as a batched sampler controller act(t, x [M, N, dX], noise)."""
        policy = self.policy

        def act(t: int, x: np.ndarray, noise: np.ndarray | None) -> np.ndarray:
            return policy.act(t, observation(x), noise)

        return act

    def _cost(self, cost_fns: Sequence[costs_lib.TrajectoryCost], X_all: np.ndarray, U: np.ndarray,
              V: np.ndarray | None = None):
        """`condition_costs`; with V, w.r.t. w = [u; v] and the game's -gamma g(v) added."""
        run, fin = condition_costs(cost_fns, X_all, U, V)
        if V is not None:
            run = run + self.penalty(X_all[..., :-1, :], U, V)
        return run, fin

    def total_cost(self, cost_fns, samples: sampling.Samples) -> np.ndarray:
        """Total cost [M, N] of each rollout."""
        return total_costs(cost_fns, samples)

    def _targets(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Local controllers' mean actions [M, N, T, dU] at X [M, N, T, dX] and precisions."""
        c = self.local.controllers
        tgt_mean = c.mean_actions(X)
        prc = np.broadcast_to(c.inv_pol_covar[:, None], X.shape[:3] + (self.dU, self.dU))
        return tgt_mean, prc

    def _s_step(self, X: np.ndarray, remember: bool = False) -> dict[str, float]:
        """Train the network on the local controllers' actions at X and, with
        `sstep_buffer` > 1, at the states of the previous iterations' samples (the current
        controllers' actions there). `remember` adds X to that buffer."""
        cfg = self.config.sstep
        keep = self.config.sstep_buffer - 1
        past = self.sstep_states[-keep:] if keep else []
        if remember:
            self.sstep_states = (past + [X])[-max(keep, 1):] if keep else []
        if past:
            X = np.concatenate(past + [X], axis=1)
        if self.config.sstep_policy_states and self.policy_states is not None:
            X = np.concatenate([X, self.policy_states], axis=1)
        with np.errstate(invalid="ignore"):
            tgt_mean, prc = self._targets(X)
            seed = int(self.rng.integers(2**31))
            obs = self.observation(X)
        good = np.isfinite(X).all(axis=(-2, -1))  # [M, N'] rollouts to learn from
        if not good.all():  # a condition without accepted samples yet: its rollouts are NaN
            if not good.any():
                return {"losses/policy": float("nan"), "losses/policy_initial": float("nan")}
            obs, tgt_mean, prc = obs[good], tgt_mean[good], prc[good]
        res = self.policy.fit(obs, tgt_mean, prc, seed=seed, config=cfg)
        first = float(res.losses[0]) if res.losses.size else float("nan")
        return {"losses/policy": res.final_loss, "losses/policy_initial": first}

    def _linearise_policy(self, X: np.ndarray) -> LinearGaussianPolicy:
        """Fit the policy prior on the buffer and linearise the policy at the samples.

        A condition that already failed this iteration is left out (its C-step does not run);
        one whose linearisation raises or is not finite fails (its prior is restored). Either
        stands in with its current local controller."""
        with np.errstate(invalid="ignore"):
            obs = self.observation(X)
        lins = []
        for m, prior in enumerate(self.policy_priors):
            lin = None
            if not self.local.failed[m]:
                backup = copy.deepcopy(prior)  # the update changes its buffer and mixture in place
                try:
                    prior.update(X[m], lambda o: self.policy.prob(o)[0], obs=obs[m])
                    pol_mean, pol_sig = self.policy.prob(obs[m])
                    lin = prior.fit(X[m], pol_mean, pol_sig)
                    if not all(np.all(np.isfinite(a)) for a in (lin.pol_K, lin.pol_k, lin.pol_S)):
                        raise FloatingPointError("the linearised policy is not finite")
                except _FAULTS as err:
                    if _fatal(err):
                        raise
                    self.policy_priors[m] = backup
                    self.local.fail(m, f"its policy linearisation failed ({_describe(err)})")
                    lin = None
            lins.append(lin)
        if any(l is None for l in lins):
            c = self.local.controllers
            parts = [(l.pol_K, l.pol_k, l.pol_S) if l is not None else (c.K[m], c.k[m], c.pol_covar[m])
                     for m, l in enumerate(lins)]
            return LinearGaussianPolicy(*(np.stack([p[i] for p in parts]) for i in range(3)))
        return LinearGaussianPolicy(np.stack([l.pol_K for l in lins]), np.stack([l.pol_k for l in lins]),
                                    np.stack([l.pol_S for l in lins]))

    def evaluate(self) -> dict[str, Any]:
        """The network policy (mdgps) or the local controllers (traj_opt) on the training (and
        held-out) conditions: one noiseless rollout per condition (success, final distance,
        cost) and `eval_noisy_rollouts` noisy ones (success rate per condition)."""
        out: dict[str, Any] = {}
        rng = np.random.default_rng([self.seed, 3, self.iteration_index])
        if self.policy is None:
            controller = self.local.controllers
        else:
            controller = self.network_controller(self.observation)
        out.update(self._evaluate_on("train", self.envs, self.costs, controller, rng,
                                     keep_states=self.policy is not None))
        if self.policy is not None:  # the teachers, to compare with the network
            local = sampling.sample_noiseless(self.envs, self.local.controllers)
            lm = _metrics(self.envs, local)
            out["local_success"], out["local_final_distance"] = lm["success"], lm["distance"]
        if self.policy is not None and self.heldout_envs:
            out.update(self._evaluate_on("heldout", self.heldout_envs, self.heldout_costs,
                                         self.network_controller(self.heldout_observation), rng))
        return out

    def _evaluate_on(self, prefix: str, envs, cost_fns, controller, rng,
                     keep_states: bool = False) -> dict[str, Any]:
        clean = sampling.sample_noiseless(envs, controller)
        states = [clean.X]
        metrics = _metrics(envs, clean)
        out = {f"{prefix}_success": metrics["success"],
               f"{prefix}_final_distance": metrics["distance"],
               f"{prefix}_cost": self.total_cost(cost_fns, clean)[:, 0]}
        n = self.config.eval_noisy_rollouts
        if n:
            noisy = sampling.sample(envs, controller, n, rng, self.config.noise)
            out[f"{prefix}_success_noisy"] = rollout_metrics(envs, noisy)["success"].mean(axis=1)
            states.append(noisy.X)
        if keep_states:
            X = np.concatenate(states, axis=1)
            self.policy_states = X if np.all(np.isfinite(X)) else None
        return out

    # ---------------------------------------------------------------- the guarded step
    def _guard(self, samples: sampling.Samples, W: np.ndarray, cost: np.ndarray,
               sampled_from: LinearGaussianPolicy) -> tuple[sampling.Samples, np.ndarray, list[str]]:
        """Check the new samples against the last accepted ones; returns the samples to learn
        from (the last accepted ones in place of the rejected conditions'), the rejected mask
        and the reasons. Remembers the accepted samples and controllers for the next check.

        Samples that cannot be learnt from (a diverged simulation, non-finite values:
        `sample_faults`) are rejected on every iteration, the first included and with the guard
        off. A condition rejected before it ever had accepted samples keeps NaN samples: it
        learns nothing this iteration (its dynamics fit fails) and samples again next time."""
        with np.errstate(all="ignore"):
            errors = self.local.prediction_errors(samples.X_all, W)
        acc = self.accepted
        if acc is not None and self.config.guard.enabled:
            rejected, reasons = diverged(samples, cost, errors, acc["cost"], acc["prediction_error"],
                                         self.config.guard, self.cost_floor)
        else:
            reasons = sample_faults(samples, cost)
            rejected = np.array([bool(r) for r in reasons])
        if rejected.any():
            for m in np.flatnonzero(rejected):
                fallback = acc is not None and bool(np.all(np.isfinite(acc["samples"].X[m])))
                then = ("its previous controller is restored" if fallback else
                        "it has no accepted samples to fall back on yet and learns nothing this iteration")
                warnings.warn(f"iteration {self.iteration_index}, condition {m}: step rejected "
                              f"({reasons[m]}); {then}", RuntimeWarning, stacklevel=3)
            if acc is not None:
                samples = _merge_samples(rejected, acc["samples"], samples)
                cost = np.where(rejected, acc["cost"], cost)
                errors = np.where(rejected, acc["prediction_error"], errors)
                sampled_from = _select(rejected, acc["controllers"], sampled_from)
            else:
                cost = np.where(rejected, np.nan, cost)
                errors = np.where(rejected, np.nan, errors)
        adversary = self.adversary
        if adversary is not None and acc is not None and rejected.any():
            adversary = _select(rejected, acc["adversary"], adversary)
            self.adversary = adversary
        self.accepted = {"samples": samples, "controllers": sampled_from, "adversary": adversary,
                         "cost": cost, "prediction_error": errors}
        return samples, rejected, reasons

    # ---------------------------------------------------------------- the iteration
    def iteration(self) -> dict[str, Any]:
        """One GPS iteration; returns its metrics (also logged to TensorBoard)."""
        with threadpool_limits(limits=1, user_api="blas"):
            return self._iteration()

    def _iteration(self) -> dict[str, Any]:
        """One iteration, the outline of the module docstring; returns its record."""
        itr, cfg, times = self.iteration_index, self.config, {}
        start = tic = time.perf_counter()
        samples, sample_cost, clipped_share, rejected, reasons, sampled_from = self._sample(itr)
        W = self._actions(samples)
        times["sampling"], tic = time.perf_counter() - tic, time.perf_counter()

        logs = self.local.fit_dynamics(samples.X_all, W, keep=rejected)
        if not self.local.fitted.any():  # no condition has anything to go on from
            raise NoConditionLeftError(itr, [reasons[m] or self.local.failure[m] for m in range(self.M)])
        times["dynamics"], tic = time.perf_counter() - tic, time.perf_counter()

        Cm, cv, cc = self._quadratic_cost(itr, samples, W)
        sstep_logs: dict[str, float] = {}
        times["sstep"] = 0.0
        reference = sampled_from
        if self.policy is not None:
            tic = time.perf_counter()
            if itr == 0:  # the first policy imitates the initial controllers
                sstep_logs = self._s_step(samples.X)
            reference = self._linearise_policy(samples.X)
            times["sstep"] += time.perf_counter() - tic

        tic = time.perf_counter()
        res, step_mult, improvement = self._c_step(reference, Cm, cv, cc, rejected)
        times["cstep"] = time.perf_counter() - tic

        if self.policy is not None:
            tic = time.perf_counter()
            sstep_logs = self._s_step(samples.X, remember=True)
            times["sstep"] += time.perf_counter() - tic

        tic = time.perf_counter()
        last = itr == cfg.iterations - 1
        evaluation = self.evaluate() if (itr % cfg.evaluate_every == 0 or last) else {}
        times["evaluation"] = time.perf_counter() - tic
        times["iteration"] = time.perf_counter() - start

        record = {
            "iteration": itr,
            "cost_per_condition": sample_cost,
            "cost_mean": float(sample_cost.mean()) if np.all(np.isfinite(sample_cost)) else _mean_finite(sample_cost),
            "kl": np.asarray(res.kl), "epsilon": np.asarray(res.epsilon), "eta": np.asarray(res.eta),
            "step_mult": step_mult,
            "dual_iterations": np.asarray(res.iterations),
            "cstep_converged": np.asarray(res.converged),
            "cstep_failed": self.local.failed.copy(),
            "failure_reason": list(self.local.failure),
            "rejected": rejected,
            "rejected_reason": reasons,
            "clipped_share": clipped_share,
            **{k.split("/")[1]: v for k, v in logs.items()},
            **{k.split("/")[1]: v for k, v in sstep_logs.items()},
            **evaluation,
        }
        if self.game:
            record["game_gamma"] = self.game_gamma(itr)
            record["game_bounded"] = np.asarray(res.bounded)
            record["adversary_mean_abs_v"] = float(np.abs(samples.V).mean())
        if improvement:
            record["predicted_improvement"] = improvement["predicted"]
            record["actual_improvement"] = improvement["actual"]
        if self.monitor is not None:
            log_iteration(self.monitor, record, times, logs, sstep_logs, with_policy=self.policy is not None)
        self.history.append(_jsonable(record))
        self.iteration_index += 1
        return record

    def _actions(self, samples: sampling.Samples) -> np.ndarray:
        """What the dynamics are fitted over besides x: u, or w = [u; v] in the game."""
        return np.concatenate([samples.U, samples.V], axis=-1) if self.game else samples.U

    def _sample(self, itr: int) -> tuple[sampling.Samples, np.ndarray, np.ndarray, np.ndarray, list[str],
                                         LinearGaussianPolicy]:
        """Roll out the local controllers (or, on-policy, the network) with the adversary, and pass
        the samples through the guard (`_guard`). Returns the samples to learn from, the mean
        cost [M] and clipped share of this iteration's own rollouts, the rejected mask, the
        reasons and the controllers the samples to learn from came from."""
        cfg = self.config
        sampled_from = self.local.controllers
        on_policy = cfg.sample_on_policy and itr > 0  # the first policy is not trained yet
        rollout_policy = self.network_controller(self.observation) if on_policy else sampled_from
        samples = sampling.sample(self.envs, rollout_policy, cfg.num_samples, self.rng, cfg.noise,
                                  adversary=None if self.adversary is None else bounded(self.adversary, self.bound))
        with np.errstate(all="ignore"):
            raw_cost = self.total_cost(self.costs, samples).mean(axis=1)
        clipped_share = samples.clipped_share
        samples, rejected, reasons = self._guard(samples, self._actions(samples), raw_cost, sampled_from)
        if rejected.any():
            sampled_from = self.accepted["controllers"]
        return samples, raw_cost, clipped_share, rejected, reasons, sampled_from

    def _quadratic_cost(self, itr: int, samples: sampling.Samples, W: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The task cost's quadratic model around the samples (in the game with this iteration's
        gamma), its final step folded in through the fitted dynamics: (Cm, cv, cc)."""
        if self.game:
            self.penalty = dataclasses.replace(self.penalty, gamma=self.game_gamma(itr))
        with np.errstate(invalid="ignore", over="ignore"):  # (NaN where a condition has no samples)
            run, fin = self._cost(self.costs, samples.X_all, samples.U, samples.V if self.game else None)
            quad = expand_cost(run, fin, samples.X_all, W)
            return fold_final_cost(quad, self.local.dynamics)

    def _c_step(self, reference: LinearGaussianPolicy, Cm: np.ndarray, cv: np.ndarray, cc: np.ndarray,
                rejected: np.ndarray) -> tuple[Any, np.ndarray, dict]:
        """The step-size rule, then the KL-constrained step (the game's, on the closed loop with
        this iteration's adversary, in mdgps_idg); the rejected conditions keep the controllers
        of their last accepted samples. Returns the step's result, the step multipliers it used
        and the predicted and actual improvements (empty on the first iteration)."""
        if self.game:
            with np.errstate(invalid="ignore", over="ignore"):
                dyn_xu, Cm_xu, cv_xu, cc_xu = substitute_adversary(self.local.dynamics, Cm, cv, cc,
                                                                   self.adversary, self.dU)
            improvement = self.local.adjust_step(reference, Cm_xu, cv_xu, cc_xu, dynamics=dyn_xu)
            step_mult = self.local.step_mult.copy()
            res = self.local.game_step(reference, Cm, cv, self.game_cstep, adversary=self.adversary)
            self.adversary = res.adversary
        else:
            improvement = self.local.adjust_step(reference, Cm, cv, cc)
            step_mult = self.local.step_mult.copy()
            res = self.local.c_step(reference, Cm, cv)
        if rejected.any():
            self.local.reject(rejected, self.accepted["controllers"])
            if self.game:
                self.adversary = _select(rejected, self.accepted["adversary"], self.adversary)
        return res, step_mult, improvement

    # ---------------------------------------------------------------- checkpointing
    def state_dict(self) -> dict:
        state = {
            "iteration_index": self.iteration_index,
            "rng": _rng_state(self.rng),
            "local": self.local.state_dict(),
            "history": self.history,
            "accepted": None if self.accepted is None else _accepted_state(self.accepted),
            "sstep_states": list(self.sstep_states),
            "policy_states": self.policy_states,
        }
        if self.adversary is not None:
            state["adversary"] = _policy_state(self.adversary)
        if self.policy is not None:
            state["policy"] = {k: v.clone() for k, v in self.policy.state_dict().items()}
            state["policy_priors"] = [
                {"X": p.X, "obs": p.obs, "mixture": _mixture_state(p.mixture)} for p in self.policy_priors
            ]
        return state

    def load_state_dict(self, state: dict) -> None:
        self.iteration_index = int(state["iteration_index"])
        _set_rng_state(self.rng, state["rng"])
        self.local.load_state_dict(state["local"])
        self.history = list(state["history"])
        # (.get: checkpoints written before the guarded step and the S-step options)
        self.accepted = None if state.get("accepted") is None else _accepted_from(state["accepted"])
        self.sstep_states = list(state.get("sstep_states", []))
        self.policy_states = state.get("policy_states")
        if "adversary" in state:
            self.adversary = _policy_from(state["adversary"])
        if self.policy is not None:
            self.policy.load_state_dict(state["policy"])
            for prior, s in zip(self.policy_priors, state["policy_priors"]):
                prior.X, prior.obs = s["X"], s["obs"]
                _load_mixture_state(prior.mixture, s["mixture"])
