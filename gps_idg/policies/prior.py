"""Policy-linearisation prior: a GMM over [x_t, pi(x_t)] used by MDGPS to linearise the policy.

MDGPS needs a time-varying linear-Gaussian stand-in for the neural policy around the samples of
each condition: u_t ~ N(pol_K_t x_t + pol_k_t, pol_S_t). With N (about 5) samples and dX = 26
the per-step regression of the policy's mean actions on the states is ill-posed, so, exactly as
for the dynamics (``gps_idg.maths.priors``), it is regularised by a normal-inverse-Wishart
prior read off a Gaussian mixture over [x, pi(x)], fitted on the last ``max_samples``
trajectories of states with the policy's current mean actions at them (GPS's PolicyPriorGMM).

Shapes: X [N, T, dX] states, pol_mean [N, T, dU] policy mean actions at X, pol_sig
[N, T, dU, dU] policy covariances; results pol_K [T, dU, dX], pol_k [T, dU], pol_S [T, dU, dU].

Per step t, with z_n = [x_nt; pol_mean_nt] and the prior at those N points:
(mean, sigma) = ``niw_map`` (the dynamics' MAP formula); (pol_K, pol_k, cond) =
``condition_gaussian(mean, sigma, dX, regularization)``; pol_S = cond + (1/N) sum_n pol_sig_nt
(the policy noise is state-independent, so its covariance adds to the conditional spread
of the mean actions).

This module takes arrays and a callable for the policy's mean; it does not import torch.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from gps_idg.maths.priors import (
    GaussianMixturePrior,
    GMMPriorConfig,
    MeanMode,
    MixtureDiagnostics,
    blas_single_thread,
    condition_gaussian,
    niw_map,
)
from gps_idg.errors import require

__all__ = ["PolicyPriorConfig", "PolicyLinearization", "PolicyPriorGMM"]


@dataclasses.dataclass(frozen=True)
class PolicyPriorConfig:
    """Settings of the policy-linearisation prior."""

    gmm: GMMPriorConfig = GMMPriorConfig()
    """Mixture settings (strength, cluster rule, buffer). The peg task uses the dynamics
    prior's settings (GPS's library defaults for this prior were 50 clusters, 20 points each)."""
    regularization: float = 1e-8
    """Added to the diagonal of the state block of the joint covariance before conditioning
    (GPS added 1e-8 at the first step only, where all samples share x0)."""
    mean: MeanMode = "empirical"
    """Mean convention of ``niw_map``: "empirical" (GPS) or "posterior"."""

    def __post_init__(self) -> None:
        require(self.regularization >= 0, "regularization", f"must be >= 0, got {self.regularization}")
        require(self.mean in ("empirical", "posterior"), "mean",
                f"must be 'empirical' or 'posterior', got {self.mean!r}")


@dataclasses.dataclass(frozen=True)
class PolicyLinearization:
    """u_t ~ N(pol_K_t x_t + pol_k_t, pol_S_t); iterates as (pol_K, pol_k, pol_S)."""

    pol_K: np.ndarray
    """Feedback [T, dU, dX]."""
    pol_k: np.ndarray
    """Feedforward [T, dU]."""
    pol_S: np.ndarray
    """Covariance [T, dU, dU]."""

    def __iter__(self):
        return iter((self.pol_K, self.pol_k, self.pol_S))


class PolicyPriorGMM:
    """Per-condition policy prior: a buffer of visited states and a mixture over [x, pi(x)].

    ``update`` adds states to the buffer and refits the mixture with the policy's *current*
    mean actions at every buffered state (the policy changes every iteration); ``fit``
    linearises the policy at this iteration's samples.
    """

    def __init__(self, config: PolicyPriorConfig, rng: np.random.Generator):
        """``rng`` seeds the mixture's cold starts."""
        self.config = config
        self.mixture = GaussianMixturePrior(config.gmm, rng)
        self.X: np.ndarray | None = None
        """Buffered states [Nb, T, dX]."""
        self.obs: np.ndarray | None = None
        """Buffered policy inputs [Nb, T, dO] (None when the policy reads the state)."""

    @property
    def buffer_size(self) -> int:
        return 0 if self.X is None else self.X.shape[0]

    def update(
        self,
        X: np.ndarray,
        policy_mean: Callable[[np.ndarray], np.ndarray],
        obs: np.ndarray | None = None,
    ) -> MixtureDiagnostics:
        """Add X [N, T, dX] (and the policy's inputs obs [N, T, dO], if they differ from the
        state) to the buffer, keep the last ``max_samples`` trajectories and refit the mixture
        on [x, policy_mean(inputs)] over the whole buffer.

        ``policy_mean`` maps inputs [Nb, T, dO or dX] to mean actions [Nb, T, dU].
        """
        X = np.asarray(X, dtype=float)
        if X.ndim != 3:
            raise ValueError(f"X must be [N, T, dX], got {X.shape}")
        if (obs is None) != (self.obs is None) and self.X is not None:
            raise ValueError("give obs on every update or on none")
        keep = self.config.gmm.max_samples
        if self.X is None:
            self.X = X.copy()
            self.obs = None if obs is None else np.asarray(obs, dtype=float).copy()
        else:
            if X.shape[1:] != self.X.shape[1:]:
                raise ValueError(f"new states {X.shape} do not match the buffer {self.X.shape}")
            self.X = np.concatenate([self.X, X])
            if obs is not None:
                self.obs = np.concatenate([self.obs, np.asarray(obs, dtype=float)])
        self.X = self.X[-keep:]
        if self.obs is not None:
            self.obs = self.obs[-keep:]
        U = np.asarray(policy_mean(self.X if self.obs is None else self.obs), dtype=float)
        if U.shape[:2] != self.X.shape[:2]:
            raise ValueError(f"policy_mean returned {U.shape}, expected {self.X.shape[:2]} + (dU,)")
        xu = np.concatenate([self.X, U], axis=-1)
        return self.mixture.fit(xu.reshape(-1, xu.shape[-1]))

    def fit(self, X: np.ndarray, pol_mean: np.ndarray, pol_sig: np.ndarray) -> PolicyLinearization:
        """Linearise the policy at samples X [N, T, dX] with mean actions pol_mean [N, T, dU] and
        covariances pol_sig [N, T, dU, dU] (or anything broadcasting to [T, dU, dU] after the
        sample mean). Uses the prior when the mixture has been fitted, else ridge least squares.
        """
        X, pol_mean = np.asarray(X, dtype=float), np.asarray(pol_mean, dtype=float)
        pol_sig = np.asarray(pol_sig, dtype=float)
        if X.ndim != 3 or pol_mean.shape[:2] != X.shape[:2]:
            raise ValueError(f"X {X.shape} and pol_mean {pol_mean.shape} must be [N, T, d]")
        N, T, dX = X.shape
        dU = pol_mean.shape[-1]
        z = np.swapaxes(np.concatenate([X, pol_mean], axis=-1), 0, 1)  # [T, N, dX + dU]
        with blas_single_thread(self.config.gmm.single_thread_blas):
            niw = self.mixture.evaluate(z) if self.mixture.fitted else None
            mean, sigma = niw_map(z, niw, self.config.mean)
            pol_K, pol_k, cond = condition_gaussian(mean, sigma, dX, self.config.regularization)
        sig = pol_sig.mean(axis=0) if pol_sig.ndim == 4 else pol_sig
        pol_S = cond + np.broadcast_to(sig, (T, dU, dU))
        return PolicyLinearization(pol_K=pol_K, pol_k=pol_k, pol_S=pol_S)
