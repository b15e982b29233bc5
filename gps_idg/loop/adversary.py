"""The adversary of the brittleness test: GPS on the disturbance v against a frozen policy.

`Adversary` samples with the frozen policy plus its v, fits closed-loop dynamics over [x, v],
models the cost -c + gamma g and takes the KL-constrained C-step on v (`LocalControllers`).
Its settings are `gps_idg.loop.configs.AdversaryConfig`; the gamma sweep that trains one per
gamma is the stage `gps_idg.stages.robustness`.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Sequence

import numpy as np
from threadpoolctl import threadpool_limits

from gps_idg import sampling
from gps_idg.loop.configs import AdversaryConfig
from gps_idg.loop.controllers import LocalControllers
from gps_idg.loop.disturbance import bounded, disturbance_scale, penalty_weights
from gps_idg.loop.expansion import condition_costs, expand_cost, fold_final_cost, Quadratic, total_costs
from gps_idg.loop.faults import NoConditionLeftError
from gps_idg.loop.metrics import _jsonable, _metrics
from gps_idg.maths import costs as costs_lib
from gps_idg.maths.action_costs import DisturbancePenalty
from gps_idg.maths.linear_gaussian import LinearGaussianPolicy
from gps_idg.sampling import NoiseConfig
from gps_idg.tasks import TaskConfig

__all__ = ["Adversary"]


class Adversary:
    """Trains linear-Gaussian adversaries v ~ N(Kv x + kv, Sv) against a frozen policy.

    The adversary minimises E[sum_t -c(x_t, pi(x_t)) + gamma g(v_t)] (it maximises the policy's
    cost minus gamma times its effort). Its quadratic model of c sees the policy's actions through
    the policy's Jacobian, u = pi(x): c_x + J' c_u and c_xx + J' c_uu J + J' c_ux + c_ux' J.

    Args:
      policy_act: the frozen policy as a sampler controller act(t, x [M, N, dX], noise).
      policy_jacobian: d pi / d x at states [..., dX] -> [..., dU, dX].
      envs, cost_fns: one environment and task cost per condition.
      gamma: the penalty weight of the adversary's effort.
      config, task: settings; seed: every random draw of this adversary.
    """

    def __init__(self, policy_act: Callable, policy_jacobian: Callable, envs: Sequence[Any],
                 cost_fns: Sequence[costs_lib.TrajectoryCost], gamma: float, config: AdversaryConfig,
                 task: TaskConfig, seed: int):
        self.policy_act, self.policy_jacobian = policy_act, policy_jacobian
        self.envs, self.cost_fns, self.gamma, self.config = list(envs), list(cost_fns), float(gamma), config
        env0 = self.envs[0]
        self.T, self.dX, self.dU, self.dV = int(env0.T), int(env0.dX), int(env0.dU), int(env0.dV)
        self.rng = np.random.default_rng([int(seed), 2])
        scale = disturbance_scale(task, config.disturbance_scale, self.dV)
        self.bound = config.max_disturbance * scale if config.max_disturbance > 0 else None
        M = len(self.envs)
        cov = np.broadcast_to(np.diag((config.init_std * scale) ** 2), (M, self.T, self.dV, self.dV))
        initial = LinearGaussianPolicy(np.zeros((M, self.T, self.dV, self.dX)), np.zeros((M, self.T, self.dV)), cov)
        self.local = LocalControllers(initial, config.dynamics, self.rng, config.kl_step, 1.0, 1.0,
                                      config.step, config.cstep)
        wv = penalty_weights(task, config, self.dV)
        self.penalty = DisturbancePenalty(gamma=self.gamma, form=config.penalty, wv=wv)
        self._unit_penalty = dataclasses.replace(self.penalty, gamma=1.0)
        self.history: list[dict] = []
        self.best_controllers: LinearGaussianPolicy = self.local.controllers
        """Per condition, the controller of the best adversary found by `run` (the initial one before)."""

    def _effort(self, V: np.ndarray) -> np.ndarray:
        """g(v_t) summed over time [M, N] (the penalty at gamma = 1, so it does not depend on gamma)."""
        zeros_u = np.zeros(V.shape[:-1] + (self.dU,))
        return -self._unit_penalty(np.zeros(V.shape[:-1] + (self.dX,)), zeros_u, V).l.sum(-1)

    def _quadratic(self, samples: sampling.Samples) -> Quadratic:
        """Expansion of -c(x, pi(x)) + gamma g(v) in (x, v), averaged over samples."""
        X_all, U, V = samples.X_all, samples.U, samples.V
        run, fin = condition_costs(self.cost_fns, X_all, U)
        J = self.policy_jacobian(samples.X)  # [M, N, T, dU, dX]
        Jt = np.swapaxes(J, -1, -2)
        lx = run.lx + np.einsum("...ji,...j->...i", J, run.lu)
        lxx = (run.lxx + Jt @ run.luu @ J + Jt @ run.lux + np.swapaxes(run.lux, -1, -2) @ J)
        pen = self.penalty(samples.X, U, V)  # -gamma g(v), derivatives in the v block
        closed = costs_lib.CostDerivatives(
            l=-(run.l + pen.l), lx=-lx, lu=-pen.lu[..., self.dU:], lxx=-lxx,
            luu=-pen.luu[..., self.dU:, self.dU:], lux=np.zeros(V.shape + (self.dX,)))
        final = costs_lib.CostDerivatives(l=-fin.l, lx=-fin.lx, lu=fin.lu, lxx=-fin.lxx, luu=fin.luu,
                                          lux=fin.lux)
        return expand_cost(closed, final, X_all, V)

    def _rollouts(self, noiseless: bool) -> sampling.Samples:
        adversary = bounded(self.local.controllers, self.bound)
        if noiseless:
            return sampling.sample_noiseless(self.envs, self.policy_act, adversary=adversary)
        quiet = NoiseConfig(scale=0.0)
        return sampling.sample(self.envs, self.policy_act, self.config.num_samples, self.rng, quiet,
                               adversary=adversary, adversary_noise=self.config.noise)

    def evaluate(self) -> dict[str, Any]:
        """The policy against the noiseless (mean) adversary: objective, cost, success, effort."""
        s = self._rollouts(noiseless=True)
        cost = total_costs(self.cost_fns, s)[:, 0]
        effort = self._effort(s.V)[:, 0]
        metrics = _metrics(self.envs, s)
        return {
            "objective": cost - self.gamma * effort, "policy_cost": cost, "effort": effort,
            "success": metrics["success"], "final_distance": metrics["distance"],
        }

    def iteration(self) -> dict[str, Any]:
        with threadpool_limits(limits=1, user_api="blas"):
            sampled_from = self.local.controllers
            samples = self._rollouts(noiseless=False)
            self.local.fit_dynamics(samples.X_all, samples.V)  # (faults per condition)
            if not self.local.fitted.any():
                raise NoConditionLeftError(len(self.history), self.local.failure)
            with np.errstate(invalid="ignore", over="ignore"):  # (NaN where a sample diverged)
                q = self._quadratic(samples)
                Cm, cv, cc = fold_final_cost(q, self.local.dynamics)
            self.local.adjust_step(sampled_from, Cm, cv, cc)
            res = self.local.c_step(sampled_from, Cm, cv)
            cost = total_costs(self.cost_fns, samples)
            effort = self._effort(samples.V)
            record = {
                "sample_objective": (cost - self.gamma * effort).mean(1),
                "sample_policy_cost": cost.mean(1), "sample_effort": effort.mean(1),
                "kl": np.asarray(res.kl), "eta": np.asarray(res.eta),
                "cstep_failed": self.local.failed.copy(),
                "failure_reason": list(self.local.failure),
            }
        self.history.append(_jsonable(record))
        return record

    def run(self, monitor: Any = None, label: str = "") -> dict[str, Any]:
        """All iterations; returns, per condition, the evaluation of the best adversary found.

        The noiseless adversary is evaluated before the first iteration (the zero-mean initial
        adversary: the undisturbed policy) and after every C-step; each condition keeps the one
        with the largest objective sum_t c - gamma g. So the reported optimum is never below
        doing nothing, and a late C-step that overshoots on the real system does not hide an
        earlier, better adversary. `best_iteration` says where it came from (0: the initial one).
        The controllers of these best adversaries, per condition, are kept as `best_controllers`
        (further evaluation: `best_adversary`).
        """
        with threadpool_limits(limits=1, user_api="blas"):
            best = self.evaluate()
        best["best_iteration"] = np.zeros(len(self.envs), dtype=int)
        self.best_controllers = self.local.controllers
        for i in range(self.config.iterations):
            rec = self.iteration()
            if monitor is not None and label:
                monitor.scalars({f"adversary_{label}/objective": float(rec["sample_objective"].mean()),
                                 f"adversary_{label}/policy_cost": float(rec["sample_policy_cost"].mean())}, i)
            with threadpool_limits(limits=1, user_api="blas"):
                cur = self.evaluate()
            better = cur["objective"] > best["objective"]
            for key, value in cur.items():
                best[key] = np.where(better, value, best[key])
            best["best_iteration"] = np.where(better, i + 1, best["best_iteration"])
            if better.any():
                current = self.local.controllers
                self.best_controllers = LinearGaussianPolicy.stack(
                    [current[m] if better[m] else self.best_controllers[m] for m in range(len(better))])
        return best

    def best_adversary(self) -> Callable:
        """The best adversaries of `run`, as a sampler controller of their clipped mean actions:
        the noiseless attack that `run` evaluated, whatever noise the sampler feeds it."""
        controllers, bound = self.best_controllers, self.bound

        def act(t: int, x: np.ndarray, noise: np.ndarray | None) -> np.ndarray:
            v = controllers.act(t, x, None)
            return v if bound is None else np.clip(v, -bound, bound)

        return act
