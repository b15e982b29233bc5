"""Local controllers: dynamics, step size and C-step over all conditions (`LocalControllers`).

The controllers `u ~ N(K x + k, S)` of all M conditions are one batched `LinearGaussianPolicy`
[M, T, ...]; the same class holds the adversary's controllers on v (`gps_idg.loop.adversary`).
"""

from __future__ import annotations

import copy
import warnings
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np

from gps_idg.loop.faults import _describe, _fatal, _FAULTS
from gps_idg.loop.state import _dynamics_state, _load_model_state, _model_state, _policy_from, _policy_state
from gps_idg.maths import cstep as cstep_lib
from gps_idg.maths.dynamics import DynamicsConfig, DynamicsModel, LinearGaussianDynamics
from gps_idg.maths.game_cstep import GameCStepConfig, GameCStepResult, kl_constrained_game_step
from gps_idg.maths.linear_gaussian import LinearGaussianPolicy

__all__ = ["LocalControllers", "step_improvements"]


def _missing_dynamics(X_all: np.ndarray, W: np.ndarray) -> LinearGaussianDynamics:
    """NaN dynamics of the shapes a fit on X_all [N, T + 1, dX], W [N, T, dW] gives: the stand-in
    of a condition that has none yet (it fails every step until it has)."""
    T, dX, dW = W.shape[1], X_all.shape[-1], W.shape[-1]
    nan = np.nan
    return LinearGaussianDynamics(Fm=np.full((T, dX, dX + dW), nan), fv=np.full((T, dX), nan),
                                  dyn_covar=np.full((T, dX, dX), nan), x0mu=np.full(dX, nan),
                                  x0sigma=np.full((dX, dX), nan))


def _stack_dynamics(dyns: Sequence[LinearGaussianDynamics]) -> LinearGaussianDynamics:
    return LinearGaussianDynamics(
        Fm=np.stack([d.Fm for d in dyns]), fv=np.stack([d.fv for d in dyns]),
        dyn_covar=np.stack([d.dyn_covar for d in dyns]), x0mu=np.stack([d.x0mu for d in dyns]),
        x0sigma=np.stack([d.x0sigma for d in dyns]),
    )


@dataclass
class _Previous:
    """What the step-size rule needs of the previous iteration."""

    reference: LinearGaussianPolicy
    dynamics: LinearGaussianDynamics
    Cm: np.ndarray
    cv: np.ndarray
    cc: np.ndarray
    stepped: LinearGaussianPolicy | None = None
    """The controllers that iteration's C-step produced (None until it ran)."""


class LocalControllers:
    """Linear-Gaussian controllers of M conditions on one input (u, or the adversary's v).

    Holds the controllers, their learned dynamics models, eta and step_mult, and performs the
    dynamics fit, the step-size rule and the KL-constrained C-step for all conditions at once.

    Faults are per condition (docs/gps.md, "Faults"): where a condition's samples are not
    finite, its dynamics fit or its C-step raises (`_FAULTS`) or gives non-finite results, that
    condition keeps its previous controller (the one before this iteration's C-step), its model
    and eta stay as they were, the step rule skips it next iteration, and `failed` / `failure`
    record it (with a RuntimeWarning); the other conditions go on as if nothing happened.
    """

    def __init__(self, controllers: LinearGaussianPolicy, dynamics: DynamicsConfig,
                 rng: np.random.Generator, kl_step: float, init_eta: float, init_step_mult: float,
                 step: cstep_lib.StepSizeConfig, cstep: cstep_lib.CStepConfig):
        M = controllers.batch_shape[0]
        self.controllers = controllers
        self.models = [DynamicsModel(dynamics, rng=np.random.default_rng(rng.integers(2**63)))
                       for _ in range(M)]
        self.kl_step, self.step, self.cstep_config = kl_step, step, cstep
        self.eta = np.full(M, float(init_eta))
        self.step_mult = np.full(M, float(init_step_mult))
        self.dynamics: LinearGaussianDynamics | None = None
        self.previous: _Previous | None = None
        self.failed = np.zeros(M, dtype=bool)
        """Conditions that kept their previous controller this iteration (a failure)."""
        self.failure = [""] * M
        """Why, per condition ("" if it did not fail)."""
        self.fitted = np.zeros(M, dtype=bool)
        """Conditions with fitted dynamics to step on (a successful fit at some iteration)."""
        self.hold = np.zeros(M, dtype=bool)
        """Conditions whose step rule skips the next iteration (a rejected step: the previous
        iteration's prediction is not about the controllers that were sampled)."""

    def fail(self, m: int, reason: str) -> None:
        """Condition m keeps its previous controller this iteration, for `reason` (warned)."""
        if not self.failed[m]:
            warnings.warn(f"condition {m}: {reason}; it keeps its previous controller this iteration",
                          RuntimeWarning, stacklevel=3)
            self.failure[m] = reason
        self.failed[m] = True

    @property
    def M(self) -> int:
        return len(self.models)

    def prediction_errors(self, X_all: np.ndarray, W: np.ndarray) -> np.ndarray:
        """[M] one-step prediction error of the current fitted dynamics on new samples (NaN
        before the first fit, or where the samples are not finite)."""
        from gps_idg.maths.dynamics import prediction_error

        if self.dynamics is None:
            return np.full(self.M, np.nan)
        out = np.full(self.M, np.nan)
        for m in range(self.M):
            if np.all(np.isfinite(X_all[m])) and np.all(np.isfinite(W[m])):
                with np.errstate(all="ignore"):
                    out[m] = prediction_error(self.dynamics_of(m), X_all[m], W[m])
        return out

    def fit_dynamics(self, X_all: np.ndarray, W: np.ndarray,
                     keep: np.ndarray | None = None) -> dict[str, float]:
        """Fit each condition's dynamics on its samples; returns the diagnostics to log.

        ``keep`` [M] bool marks conditions whose samples are not used (a rejected step): their
        model, buffer and fitted dynamics stay as they were. Starts a new iteration's record of
        failures: a condition whose samples are not finite, whose fit raises (`_FAULTS`) or gives
        non-finite dynamics, or that is kept without ever having been fitted, fails (`fail`);
        its model is left (or restored) as it was and its previous dynamics stand (NaN if none).
        """
        keep = np.zeros(self.M, dtype=bool) if keep is None else np.asarray(keep, dtype=bool)
        self.failed = np.zeros(self.M, dtype=bool)  # a new iteration
        self.failure = [""] * self.M
        errors = self.prediction_errors(X_all, W)  # last iteration's model on these new samples
        pre_error = float(np.mean(errors[~keep])) if np.any(~keep) else np.nan
        dyns = []
        for m in range(self.M):
            dyn = None if keep[m] else self._fit_one(m, X_all[m], W[m])
            if dyn is None:
                if keep[m] and not self.fitted[m]:
                    self.fail(m, "no accepted samples to fit its dynamics on yet")
                dyn = self.dynamics_of(m) if self.dynamics is not None else _missing_dynamics(X_all[m], W[m])
            dyns.append(dyn)
        self.dynamics = _stack_dynamics(dyns)
        diags = [model.diagnostics() for model in self.models if model.dynamics is not None]
        mix = [d.mixture for d in diags if d.mixture is not None]
        out = {"dynamics/prediction_error": pre_error}
        if mix:
            out["dynamics/clusters"] = float(np.mean([d.clusters for d in mix]))
            out["dynamics/em_iterations"] = float(np.mean([d.em_iterations for d in mix]))
            out["dynamics/log_likelihood"] = float(np.mean([d.log_likelihood for d in mix]))
        return out

    def _fit_one(self, m: int, X_all: np.ndarray, W: np.ndarray) -> LinearGaussianDynamics | None:
        """Condition m's model updated on its samples; None (model untouched, failure recorded)
        where the samples are not finite, the fit raises or its result is not finite."""
        if not (np.all(np.isfinite(X_all)) and np.all(np.isfinite(W))):
            self.fail(m, "its samples are not finite (no dynamics fit)")
            return None
        model = self.models[m]
        backup = copy.deepcopy(model)  # the update changes the buffer and mixture in place
        try:
            dyn = model.update(X_all, W)
            bad = [n for n in ("Fm", "fv", "dyn_covar", "x0mu", "x0sigma") if not np.all(np.isfinite(getattr(dyn, n)))]
            if bad:
                raise FloatingPointError(f"the fitted {', '.join(bad)} {'is' if len(bad) == 1 else 'are'} not finite")
        except _FAULTS as err:
            if _fatal(err):
                raise
            self.models[m] = backup
            self.fail(m, f"its dynamics fit failed ({_describe(err)})")
            return None
        self.fitted[m] = True
        return dyn

    def dynamics_of(self, m: int) -> LinearGaussianDynamics:
        d = self.dynamics
        return LinearGaussianDynamics(Fm=d.Fm[m], fv=d.fv[m], dyn_covar=d.dyn_covar[m],
                                      x0mu=d.x0mu[m], x0sigma=d.x0sigma[m])

    def adjust_step(self, reference: LinearGaussianPolicy, Cm: np.ndarray, cv: np.ndarray,
                    cc: np.ndarray, dynamics: LinearGaussianDynamics | None = None) -> dict[str, np.ndarray]:
        """The step-size rule, then remember this iteration for the next one.

        `reference` is the controller whose improvement is measured: for traj_opt the
        controllers that produced this iteration's samples, for MDGPS the linearised policy.
        `dynamics` (default: the fitted ones) and the cost must be over [x, u]; the game passes
        them with its adversary substituted (`substitute_adversary`).
        """
        dynamics = self.dynamics if dynamics is None else dynamics
        out: dict[str, np.ndarray] = {}
        if self.previous is not None and self.previous.stepped is not None:
            p = self.previous
            with np.errstate(all="ignore"):  # (NaN where a condition failed)
                predicted, actual = step_improvements(p, reference, dynamics, Cm, cv, cc)
                out = {"predicted": predicted, "actual": actual}
                # left out: conditions held (a rejected or failed step last iteration) or that
                # failed this iteration (their dynamics are stale or missing)
                use = ~self.hold & ~self.failed & np.isfinite(predicted) & np.isfinite(actual)
                if self.step.rule == "mean" and np.any(use):
                    predicted = np.full(self.M, np.mean(predicted[use]))
                    actual = np.full(self.M, np.mean(actual[use]))
                new = cstep_lib.new_step_mult(self.step_mult, predicted, actual, self.step)
            self.step_mult = np.where(use, new, self.step_mult)
        self.hold = np.zeros(self.M, dtype=bool)
        self.previous = _Previous(reference, dynamics, Cm, cv, cc)
        return out

    def reject(self, rejected: np.ndarray, restore: LinearGaussianPolicy) -> None:
        """Undo the last C-step of the ``rejected`` conditions: their controllers become those
        of ``restore``, step_mult the minimum, and the step rule skips them next iteration."""
        rejected = np.asarray(rejected, dtype=bool)
        self.controllers = _select(rejected, restore, self.controllers)
        self.step_mult = np.where(rejected, self.step.min_step_mult, self.step_mult)
        self.hold = self.hold | rejected
        if self.previous is not None and self.previous.stepped is not None:
            self.previous.stepped = _select(rejected, restore, self.previous.stepped)

    def c_step(self, reference: LinearGaussianPolicy, Cm: np.ndarray, cv: np.ndarray) -> cstep_lib.CStepResult:
        """KL-constrained LQR on the fitted dynamics for every condition; updates the controllers.

        All conditions are solved at once. Where that raises (`_FAULTS`: Q_uu not positive
        definite up to max_eta, non-finite dynamics or cost, a LinAlgError) or gives a
        non-finite controller, or a condition already failed this iteration (its samples or
        its dynamics fit), the conditions are solved one by one and each failing one keeps its
        previous controller and eta (kl NaN), with a warning; `failed` / `failure` mark them
        and the step rule skips them next iteration.
        """
        T = reference.T
        eps = cstep_lib.kl_epsilon(self.kl_step, self.step_mult, T)
        res = None
        if not self.failed.any():
            try:
                res = cstep_lib.kl_constrained_step(self.dynamics, Cm, cv, reference, eps, self.eta,
                                                    self.cstep_config)
            except _FAULTS as err:
                if _fatal(err):
                    raise
            if res is not None and not np.all(_finite_controllers(res.policy)):
                res = None
        if res is None:
            res = self._c_step_per_condition(reference, Cm, cv, eps)
        self._stepped(res.policy)
        self.eta = np.asarray(res.eta, dtype=float)
        self.hold = self.hold | self.failed
        return res

    def _solve_each(self, solve: Callable[[int], Any]) -> list:
        """solve(m) for every condition that has not failed; None where it fails (recorded)."""
        results: list = []
        for m in range(self.M):
            out = None
            if not self.failed[m]:
                try:
                    out = solve(m)
                    if not _finite_controllers(out.policy):
                        raise FloatingPointError("the new controller is not finite")
                except cstep_lib.NonPositiveDefiniteError as err:
                    self.fail(m, f"Q_uu is not positive definite even at eta = {err.eta:.3g} (max_eta)")
                    out = None
                except _FAULTS as err:
                    if _fatal(err):
                        raise
                    self.fail(m, f"its C-step failed ({_describe(err)})")
                    out = None
            results.append(out)
        return results

    def _stepped(self, policy: LinearGaussianPolicy) -> None:
        """The C-step's new controllers, remembered for the next step-size rule."""
        self.controllers = policy
        if self.previous is not None:
            self.previous.stepped = policy

    def _c_step_per_condition(self, reference, Cm, cv, eps) -> cstep_lib.CStepResult:
        results = self._solve_each(lambda m: cstep_lib.kl_constrained_step(
            self.dynamics_of(m), Cm[m], cv[m], reference[m], eps[m], self.eta[m], self.cstep_config))
        T, dXU = Cm.shape[1], Cm.shape[-1]

        def pick(name, m, fallback):
            return getattr(results[m], name) if results[m] is not None else fallback

        previous = self.controllers
        policies = [results[m].policy if results[m] is not None else previous[m] for m in range(self.M)]
        return cstep_lib.CStepResult(
            policy=LinearGaussianPolicy.stack(policies),
            eta=np.array([pick("eta", m, self.eta[m]) for m in range(self.M)], dtype=float),
            kl=np.array([pick("kl", m, np.nan) for m in range(self.M)], dtype=float),
            epsilon=np.asarray(eps, dtype=float),
            iterations=np.array([pick("iterations", m, 0) for m in range(self.M)]),
            converged=np.array([pick("converged", m, False) for m in range(self.M)]),
            inactive=np.array([pick("inactive", m, False) for m in range(self.M)]),
            xu_mean=np.stack([pick("xu_mean", m, np.full((T, dXU), np.nan)) for m in range(self.M)]),
            xu_cov=np.stack([pick("xu_cov", m, np.full((T, dXU, dXU), np.nan)) for m in range(self.M)]),
        )

    def game_step(self, reference: LinearGaussianPolicy, Cm: np.ndarray, cv: np.ndarray,
                  config: GameCStepConfig, adversary: LinearGaussianPolicy | None = None) -> GameCStepResult:
        """The KL-constrained game on the dynamics over [x, u, v]; updates the u controllers.

        Faults as in `c_step`: a failing condition keeps its previous u controller and eta and
        gets back `adversary` [M] (the one its samples were drawn with; None: a zero adversary
        of covariance adversary_covar I), with `bounded` False and kl NaN.
        """
        eps = cstep_lib.kl_epsilon(self.kl_step, self.step_mult, reference.T)
        res = None
        if not self.failed.any():
            try:
                res = kl_constrained_game_step(self.dynamics, Cm, cv, reference, eps, self.eta, config)
            except _FAULTS as err:
                if _fatal(err):
                    raise
            if res is not None and not (np.all(_finite_controllers(res.policy))
                                        and np.all(_finite_controllers(res.adversary))):
                res = None
        if res is None:
            res = self._game_step_per_condition(reference, Cm, cv, config, eps, adversary)
        self._stepped(res.policy)
        self.eta = np.asarray(res.eta, dtype=float)
        self.hold = self.hold | self.failed
        return res

    def _game_step_per_condition(self, reference, Cm, cv, config, eps, adversary) -> GameCStepResult:
        def solve(m):
            out = kl_constrained_game_step(self.dynamics_of(m), Cm[m], cv[m], reference[m], eps[m],
                                           self.eta[m], config)
            if not _finite_controllers(out.adversary):
                raise FloatingPointError("the new adversary is not finite")
            return out

        results = self._solve_each(solve)
        T, dZ = Cm.shape[1], Cm.shape[-1]
        dX, dU = reference.K.shape[-1], reference.K.shape[-2]
        dV = dZ - dX - dU
        if adversary is None:
            cov = np.broadcast_to(config.adversary_covar * np.eye(dV), (self.M, T, dV, dV))
            adversary = LinearGaussianPolicy(np.zeros((self.M, T, dV, dX)), np.zeros((self.M, T, dV)), cov)

        def pick(name, m, fallback):
            return getattr(results[m], name) if results[m] is not None else fallback

        previous = self.controllers
        M = range(self.M)
        return GameCStepResult(
            policy=LinearGaussianPolicy.stack([pick("policy", m, previous[m]) for m in M]),
            adversary=LinearGaussianPolicy.stack([pick("adversary", m, adversary[m]) for m in M]),
            eta=np.array([pick("eta", m, self.eta[m]) for m in M], dtype=float),
            kl=np.array([pick("kl", m, np.nan) for m in M], dtype=float),
            epsilon=np.asarray(eps, dtype=float),
            iterations=np.array([pick("iterations", m, 0) for m in M]),
            converged=np.array([pick("converged", m, False) for m in M]),
            inactive=np.array([pick("inactive", m, False) for m in M]),
            bounded=np.array([pick("bounded", m, False) for m in M]),
            unbounded_eta=np.array([pick("unbounded_eta", m, np.nan) for m in M], dtype=float),
            z_mean=np.stack([pick("z_mean", m, np.full((T, dZ), np.nan)) for m in M]),
            z_cov=np.stack([pick("z_cov", m, np.full((T, dZ, dZ), np.nan)) for m in M]),
        )

    # ---------------------------------------------------------------- checkpointing
    def state_dict(self) -> dict:
        prev = None
        if self.previous is not None:
            p = self.previous
            prev = {"reference": _policy_state(p.reference), "dynamics": _dynamics_state(p.dynamics),
                    "Cm": p.Cm, "cv": p.cv, "cc": p.cc,
                    "stepped": None if p.stepped is None else _policy_state(p.stepped)}
        return {
            "controllers": _policy_state(self.controllers),
            "models": [_model_state(m) for m in self.models],
            "eta": self.eta, "step_mult": self.step_mult, "hold": self.hold, "fitted": self.fitted,
            "dynamics": None if self.dynamics is None else _dynamics_state(self.dynamics),
            "previous": prev,
        }

    def load_state_dict(self, state: dict) -> None:
        self.controllers = _policy_from(state["controllers"])
        for model, s in zip(self.models, state["models"]):
            _load_model_state(model, s)
        self.eta, self.step_mult = state["eta"], state["step_mult"]
        self.hold = state.get("hold", np.zeros(self.M, dtype=bool))
        self.dynamics = None if state["dynamics"] is None else LinearGaussianDynamics(**state["dynamics"])
        # (checkpoints from before the per-condition faults: every condition with dynamics)
        self.fitted = np.asarray(state.get("fitted", np.full(self.M, self.dynamics is not None)), dtype=bool)
        p = state["previous"]
        self.previous = None if p is None else _Previous(
            _policy_from(p["reference"]), LinearGaussianDynamics(**p["dynamics"]), p["Cm"], p["cv"], p["cc"],
            None if p.get("stepped") is None else _policy_from(p["stepped"]))


def step_improvements(previous: _Previous, reference: LinearGaussianPolicy,
                      dynamics: LinearGaussianDynamics, Cm: np.ndarray, cv: np.ndarray,
                      cc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(predicted, actual) improvement [M] of the last C-step (docs/gps.md, step-size rule).

    predicted: the previous reference's expected cost minus that of the controllers the
    previous C-step produced, both under the previous dynamics and cost; actual: the previous
    reference's expected cost minus the current reference's under the current dynamics and
    cost. For traj_opt the reference is the sampled controller (so the previous C-step's output
    is the current reference); for MDGPS it is the linearised network.
    """
    p = previous
    prev_laplace = cstep_lib.laplace_cost(p.reference, p.dynamics, p.Cm, p.cv, p.cc)
    prev_predicted = cstep_lib.laplace_cost(p.stepped, p.dynamics, p.Cm, p.cv, p.cc)
    cur_laplace = cstep_lib.laplace_cost(reference, dynamics, Cm, cv, cc)
    return cstep_lib.step_improvements(prev_laplace, prev_predicted, cur_laplace)


def _finite_controllers(p: LinearGaussianPolicy) -> np.ndarray:
    """[...] whether each controller's K, k and covariance are finite (over its T steps)."""
    lead = p.k.ndim - 2  # K [..., T, dU, dX], k [..., T, dU]
    K = np.isfinite(p.K).reshape(p.K.shape[:lead] + (-1,)).all(-1)
    k = np.isfinite(p.k).reshape(p.k.shape[:lead] + (-1,)).all(-1)
    S = np.isfinite(p.pol_covar).reshape(p.pol_covar.shape[:lead] + (-1,)).all(-1)
    return K & k & S


def _select(mask: np.ndarray, a: LinearGaussianPolicy, b: LinearGaussianPolicy) -> LinearGaussianPolicy:
    """Per condition m: a[m] where mask[m], else b[m]."""
    return LinearGaussianPolicy.stack([a[m] if mask[m] else b[m] for m in range(len(mask))])
