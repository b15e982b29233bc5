"""Learned time-varying linear-Gaussian dynamics: the per-step MAP fit and ``DynamicsModel``.

GPS never differentiates the simulator: at every iteration it fits, per condition and per time
step, a joint Gaussian over ``z_t = [x_t; u_t; x_{t+1}]`` from the N rollouts of that iteration
and conditions it on ``[x_t; u_t]``. With N (about 5) far below dim(z) (59 for the peg), the fit
is regularised by a normal-inverse-Wishart (NIW) prior read off a Gaussian mixture that is fitted
over all transitions of the last ``max_samples`` trajectories of that condition (``priors``).

Notation (arrays may lead with batch axes ``...``, e.g. [M conditions]; z_t, T' as in ``priors``):

=================  ==========================  ===============================================
symbol             shape                       meaning
=================  ==========================  ===============================================
X                  [..., N, T(+1), dX]         states of N rollouts
U                  [..., N, T, dU]             inputs (u, or the adversary's v: any "input")
Fm, fv             [..., T, dX, dXU], [..., T, dX]
                                               x_{t+1} = Fm_t [x_t; u_t] + fv_t + w_t
dyn_covar          [..., T, dX, dX]            covariance of w_t
x0mu, x0sigma      [..., dX], [..., dX, dX]    initial-state distribution
=================  ==========================  ===============================================

Per fitted step (docs/dynamics.md): (mean, sigma) = ``priors.niw_map`` of the N transitions
under the prior at that step, then (Fm_t, fv_t, dyn_covar_t) =
``priors.condition_gaussian(mean, sigma, dX + dU, regularization)``; the initial state by
``fit_initial_state``.

No Python loop runs over time steps or samples: every step is one slice of a batched solve.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np

from gps_idg.errors import require
from gps_idg.maths.lqr import sym
from gps_idg.maths.priors import (
    GMMPrior,
    GMMPriorConfig,
    MeanMode,
    MixtureDiagnostics,
    NIWPrior,
    blas_single_thread,
    condition_gaussian,
    niw_map,
    transition_steps,
    transitions,
)

__all__ = [
    "DynamicsConfig",
    "DynamicsDiagnostics",
    "LinearGaussianDynamics",
    "DynamicsModel",
    "fit_dynamics",
    "fit_initial_state",
    "prediction_error",
]


@dataclasses.dataclass(frozen=True)
class DynamicsConfig:
    """Settings of the per-step linear-Gaussian dynamics fit (GPS's DynamicsLRPrior)."""

    regularization: float = 1e-6
    """Added to the diagonal of the [x, u] block of the joint covariance before conditioning."""
    initial_state_var: float = 1e-6
    """Floor on the diagonal of x0sigma (units of the state squared)."""
    mean: MeanMode = "empirical"
    """Mean of the joint Gaussian: "empirical" (the sample mean, as GPS) or "posterior" (the NIW
    posterior mean (m mean0 + N xbar) / (m + N), which with sigma is the joint posterior mode)."""
    prior: GMMPriorConfig | None = GMMPriorConfig()
    """Mixture prior used by ``DynamicsModel``; None fits without a prior (ridge least squares)."""
    single_thread_blas: bool = True
    """Limit BLAS to one thread in the batched per-step maths (small matrices)."""

    def __post_init__(self) -> None:
        require(self.regularization >= 0, "regularization", f"must be >= 0, got {self.regularization}")
        require(self.initial_state_var >= 0, "initial_state_var", f"must be >= 0, got {self.initial_state_var}")
        require(self.mean in ("empirical", "posterior"), "mean",
                f"must be 'empirical' or 'posterior', got {self.mean!r}")


@dataclasses.dataclass(frozen=True)
class DynamicsDiagnostics:
    """Diagnostics of one ``DynamicsModel.update``; ``as_dict`` gives loggable scalars."""

    mixture: MixtureDiagnostics | None
    """The mixture fit, or None when the model has no prior."""
    buffer_trajectories: int
    """Trajectories in the prior's buffer."""
    train_error: float
    """One-step prediction MSE on the samples the dynamics were fitted on."""
    prediction_error: float
    """One-step prediction MSE on held-out rollouts (nan when none were given)."""

    def as_dict(self) -> dict[str, float]:
        """Flat {name: float} for a scalar logger."""
        out = {
            "buffer_trajectories": float(self.buffer_trajectories),
            "train_error": self.train_error,
            "prediction_error": self.prediction_error,
        }
        if self.mixture is not None:
            out.update(
                clusters=float(self.mixture.clusters),
                points=float(self.mixture.points),
                em_iterations=float(self.mixture.em_iterations),
                converged=float(self.mixture.converged),
                log_likelihood=self.mixture.log_likelihood,
                cold_start=float(self.mixture.cold_start),
            )
        return out


@dataclasses.dataclass(frozen=True)
class LinearGaussianDynamics:
    """Time-varying linear-Gaussian dynamics x_{t+1} = Fm_t [x_t; u_t] + fv_t + w_t.

    When fitted from X with as many steps as U (GPS's convention), the last step cannot be
    fitted and is zero; downstream code (LQR, forward pass) never uses the last step.
    """

    Fm: np.ndarray
    """Linear term [..., T, dX, dX + dU]."""
    fv: np.ndarray
    """Constant term [..., T, dX]."""
    dyn_covar: np.ndarray
    """Covariance of w_t [..., T, dX, dX]."""
    x0mu: np.ndarray
    """Initial-state mean [..., dX]."""
    x0sigma: np.ndarray
    """Initial-state covariance [..., dX, dX]."""

    def __post_init__(self) -> None:
        lead_t = self.Fm.shape[:-2]
        dX, dXU = self.Fm.shape[-2:]
        if dXU < dX:
            raise ValueError(f"Fm has shape {self.Fm.shape}: expected [..., T, dX, dX + dU]")
        checks = {
            "fv": (self.fv.shape, lead_t + (dX,)),
            "dyn_covar": (self.dyn_covar.shape, lead_t + (dX, dX)),
            "x0mu": (self.x0mu.shape, lead_t[:-1] + (dX,)),
            "x0sigma": (self.x0sigma.shape, lead_t[:-1] + (dX, dX)),
        }
        for name, (got, want) in checks.items():
            if got != want:
                raise ValueError(f"{name} has shape {got}, expected {want}")

    @property
    def T(self) -> int:
        return self.Fm.shape[-3]

    @property
    def dX(self) -> int:
        return self.Fm.shape[-2]

    @property
    def dU(self) -> int:
        return self.Fm.shape[-1] - self.Fm.shape[-2]

    def predict(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        """Mean next states [..., N, T', dX] of the transitions in X [..., N, T(+1), dX],
        U [..., N, T, dU] (T' as in ``transitions``)."""
        X, U = np.asarray(X, dtype=float), np.asarray(U, dtype=float)
        Tp = transition_steps(X, U)
        xu = np.concatenate([X[..., :Tp, :], U[..., :Tp, :]], axis=-1)
        Fm = self.Fm[..., None, :Tp, :, :]  # broadcast over the sample axis
        fv = self.fv[..., None, :Tp, :]
        return np.einsum("...ij,...j->...i", Fm, xu) + fv


def _stack_priors(priors: Sequence[NIWPrior]) -> NIWPrior:
    return NIWPrior(
        mean0=np.stack([p.mean0 for p in priors]),
        Phi=np.stack([p.Phi for p in priors]),
        m=np.stack([np.asarray(p.m) for p in priors]),
        n0=np.stack([np.asarray(p.n0) for p in priors]),
    )


def fit_initial_state(
    X0: np.ndarray, prior: NIWPrior | None = None, initial_state_var: float = 1e-6,
) -> tuple[np.ndarray, np.ndarray]:
    """Initial-state distribution from N initial states X0 [..., N, dX].

    x0mu = mean; without a prior x0sigma = diag(max(var, initial_state_var)). With a prior,
    the MAP formula of ``niw_map`` applied to the diagonal sample covariance,
    (Phi + N diag(var) + N m/(N + m) (x0mu - mean0)(x0mu - mean0)') / (N + n0), floored on the
    diagonal at ``initial_state_var``.
    """
    X0 = np.asarray(X0, dtype=float)
    N, dX = X0.shape[-2:]
    x0mu = X0.mean(axis=-2)
    var = X0.var(axis=-2)
    eye = np.eye(dX)
    if prior is None:
        return x0mu, np.maximum(var, initial_state_var)[..., None, :] * eye
    m = np.asarray(prior.m, dtype=float)[..., None, None]
    n0 = np.asarray(prior.n0, dtype=float)[..., None, None]
    d0 = x0mu - prior.mean0
    sigma = (prior.Phi + N * var[..., None, :] * eye + (N * m / (N + m)) * (d0[..., :, None] * d0[..., None, :])) / (N + n0)
    diag = np.einsum("...ii->...i", sigma)
    sigma = sigma + np.maximum(initial_state_var - diag, 0.0)[..., None, :] * eye
    return x0mu, sym(sigma)


def fit_dynamics(
    X: np.ndarray,
    U: np.ndarray,
    prior: GMMPrior | Sequence[GMMPrior] | None = None,
    config: DynamicsConfig = DynamicsConfig(),
) -> LinearGaussianDynamics:
    """Per-step MAP linear-Gaussian dynamics from N rollouts, batched over steps (and conditions).

    Args:
      X: states [..., N, T(+1), dX]; U: inputs [..., N, T, dU].
      prior: a fitted ``GMMPrior`` (shared by all leading indices), one per leading index
        (a sequence, for X [M, N, T, dX]), or None for ridge least squares.
      config: regularisation, initial-state floor, mean convention.

    Returns:
      ``LinearGaussianDynamics`` with T = U's number of steps; when X has T steps (GPS) the
      last step is zero.
    """
    with blas_single_thread(config.single_thread_blas):
        return _fit_dynamics(X, U, prior, config)


def _fit_dynamics(X, U, prior, config: DynamicsConfig) -> LinearGaussianDynamics:
    X, U = np.asarray(X, dtype=float), np.asarray(U, dtype=float)
    dX, dU = X.shape[-1], U.shape[-1]
    T = U.shape[-2]
    z = np.swapaxes(transitions(X, U), -2, -3)  # [..., T', N, D]
    Tp = z.shape[-3]
    if prior is None:
        niw, x0prior = None, None
    elif isinstance(prior, GMMPrior):
        niw = prior.evaluate(X, U)
        x0prior = prior.initial_state()
    else:
        if len(prior) != X.shape[0] or X.ndim != 4:
            raise ValueError(f"{len(prior)} priors for X of shape {X.shape}: need X [M, N, T, dX]")
        niw = _stack_priors([p.evaluate(X[i], U[i]) for i, p in enumerate(prior)])
        x0prior = _stack_priors([p.initial_state() for p in prior])
    mean, sigma = niw_map(z, niw, config.mean)
    F, f, cov = condition_gaussian(mean, sigma, dX + dU, config.regularization)
    if Tp < T:  # GPS convention: the last step has no successor state
        pad = [(0, 0)] * (F.ndim - 3) + [(0, T - Tp), (0, 0), (0, 0)]
        F, cov = np.pad(F, pad), np.pad(cov, pad)
        f = np.pad(f, pad[:-1])
    x0mu, x0sigma = fit_initial_state(X[..., 0, :], x0prior, config.initial_state_var)
    return LinearGaussianDynamics(Fm=F, fv=f, dyn_covar=cov, x0mu=x0mu, x0sigma=x0sigma)


def prediction_error(dyn: LinearGaussianDynamics, X: np.ndarray, U: np.ndarray) -> float:
    """One-step prediction mean squared error of ``dyn`` on rollouts X [..., N, T(+1), dX],
    U [..., N, T, dU]: mean over samples, fitted steps and state entries of
    (x_{t+1} - Fm_t [x_t; u_t] - fv_t)^2."""
    X, U = np.asarray(X, dtype=float), np.asarray(U, dtype=float)
    Tp = transition_steps(X, U)
    err = X[..., 1 : Tp + 1, :] - dyn.predict(X, U)
    return float(np.mean(err**2))


class DynamicsModel:
    """Learned dynamics of one condition, as the GPS loop holds them across iterations.

    ``update(X, U)`` adds the rollouts to the prior's buffer, refits the mixture, fits the
    per-step dynamics and returns them; ``diagnostics`` reports the last update.
    """

    def __init__(self, config: DynamicsConfig, rng: np.random.Generator):
        """``rng`` seeds the mixture's cold starts (unused when ``config.prior`` is None)."""
        self.config = config
        self.prior = GMMPrior(config.prior, rng) if config.prior is not None else None
        self.dynamics: LinearGaussianDynamics | None = None
        self._mixture_diag: MixtureDiagnostics | None = None
        self._train_error = math.nan

    def update(self, X: np.ndarray, U: np.ndarray) -> LinearGaussianDynamics:
        """Fit on this iteration's rollouts X [N, T(+1), dX], U [N, T, dU]."""
        if self.prior is not None:
            self._mixture_diag = self.prior.update(X, U)
        self.dynamics = fit_dynamics(X, U, self.prior, self.config)
        self._train_error = prediction_error(self.dynamics, X, U)
        return self.dynamics

    def diagnostics(self, X_held: np.ndarray | None = None, U_held: np.ndarray | None = None) -> DynamicsDiagnostics:
        """Diagnostics of the last update; pass held-out rollouts for the prediction error."""
        if self.dynamics is None:
            raise RuntimeError("update has not been called yet")
        held = math.nan if X_held is None else prediction_error(self.dynamics, X_held, U_held)
        return DynamicsDiagnostics(
            mixture=self._mixture_diag,
            buffer_trajectories=0 if self.prior is None else self.prior.buffer_size,
            train_error=self._train_error,
            prediction_error=held,
        )
