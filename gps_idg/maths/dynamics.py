"""Learned time-varying linear-Gaussian dynamics with a GMM normal-inverse-Wishart prior.

GPS never differentiates the simulator: at every iteration it fits, per condition and per time
step, a joint Gaussian over ``z_t = [x_t; u_t; x_{t+1}]`` from the N rollouts of that iteration
and conditions it on ``[x_t; u_t]``. With N (about 5) far below dim(z) (59 for the peg), the fit
is regularised by a normal-inverse-Wishart (NIW) prior read off a Gaussian mixture that is fitted
over all transitions of the last ``max_samples`` trajectories of that condition.

Notation (arrays may lead with batch axes ``...``, e.g. [M conditions]):

=================  ==========================  ===============================================
symbol             shape                       meaning
=================  ==========================  ===============================================
X                  [..., N, T(+1), dX]         states of N rollouts
U                  [..., N, T, dU]             inputs (u, or the adversary's v: any "input")
z_t                [..., N, T', D]             transitions [x_t; u_t; x_{t+1}], D = 2 dX + dU;
                                               T' = T if X has T+1 steps, else T - 1 (GPS)
mu0, Phi, m, n0    [..., D], [..., D, D], [...] NIW hyperparameters (``NIWPrior``)
Fm, fv             [..., T, dX, dXU], [..., T, dX]
                                               x_{t+1} = Fm_t [x_t; u_t] + fv_t + w_t
dyn_covar          [..., T, dX, dX]            covariance of w_t
x0mu, x0sigma      [..., dX], [..., dX, dX]    initial-state distribution
=================  ==========================  ===============================================

Maths as implemented (docs/dynamics.md has the derivation):

* Prior from the mixture (weights pi_k, means mu_k, covariances Sigma_k over points of
  dimension D, fitted on P points): for the N points z_n of one time step, w_k = mean_n
  p(k | z_n); mu0 = sum_k w_k mu_k; Sigma_mix = sum_k w_k (Sigma_k + (mu_k - mu0)(mu_k - mu0)');
  m = strength; n0 = strength * max(0, P - D - 2) / P; Phi = strength * Sigma_mix (GPS).
* MAP fit (``niw_map``): xbar = mean_n z_n, S = (1/N) sum_n (z_n - xbar)(z_n - xbar)',
  Psi_N = Phi + N S + (N m / (N + m)) (xbar - mu0)(xbar - mu0)',
  sigma = Psi_N / (N + n0), mu = xbar ("empirical", GPS) or (m mu0 + N xbar) / (m + N)
  ("posterior"). For NIW(mu0, kappa0=m, Psi0=Phi, nu0) this (with mean="posterior") is the
  exact joint posterior mode when n0 = nu0 + D + 2.
* Conditioning (``condition_gaussian``): with ``reg`` added to the input block,
  F = sigma_yx sigma_xx^-1, f = mu_y - F mu_x, cov = sigma_yy - F sigma_xy.

No Python loop runs over time steps or samples: every step is one slice of a batched solve.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math
import warnings
from collections.abc import Sequence
from typing import TYPE_CHECKING, Literal

import numpy as np
from threadpoolctl import ThreadpoolController

from gps_idg.errors import require

if TYPE_CHECKING:  # scikit-learn is imported where a mixture is fitted
    from sklearn.mixture import GaussianMixture

__all__ = [
    "NIWPrior",
    "GMMPriorConfig",
    "DynamicsConfig",
    "MixtureDiagnostics",
    "DynamicsDiagnostics",
    "LinearGaussianDynamics",
    "GaussianMixturePrior",
    "GMMPrior",
    "DynamicsModel",
    "cluster_count",
    "transitions",
    "niw_map",
    "condition_gaussian",
    "fit_dynamics",
    "fit_initial_state",
    "prediction_error",
    "blas_single_thread",
]

MeanMode = Literal["empirical", "posterior"]


@functools.cache
def _threadpools() -> ThreadpoolController:
    """The BLAS/OpenMP pools loaded in this process (looked up once: ``limit`` then costs ~15 us
    instead of the ~1 ms of ``threadpool_limits``)."""
    return ThreadpoolController()


def blas_single_thread(enabled: bool = True):
    """Context that limits BLAS and OpenMP to one thread (a no-op context when not ``enabled``).

    For these small matrices one thread is faster, and much faster when other processes load
    the cores (multi-threaded BLAS then waits for busy cores)."""
    return _threadpools().limit(limits=1) if enabled else contextlib.nullcontext()


def _sym(a: np.ndarray) -> np.ndarray:
    """Symmetric part 0.5 (a + a') over the last two axes."""
    return 0.5 * (a + np.swapaxes(a, -1, -2))


def _outer(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Batched outer product a b' over the last axis: [..., p], [..., q] -> [..., p, q]."""
    return a[..., :, None] * b[..., None, :]


# --------------------------------------------------------------------------------------------
# Configuration and results
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class NIWPrior:
    """Normal-inverse-Wishart hyperparameters in GPS's parameterisation, batched over ``...``.

    ``m`` weighs ``mu0`` against the empirical mean in the covariance (kappa0 of the NIW) and
    ``n0`` counts pseudo-observations in the covariance denominator (nu0 + D + 2 of the NIW, so
    that ``niw_map`` returns the joint posterior mode). A zero prior (Phi = 0, m = n0 = 0) gives
    the maximum-likelihood Gaussian.
    """

    mu0: np.ndarray
    """Prior mean [..., D]."""
    Phi: np.ndarray
    """Prior scatter matrix [..., D, D] (already multiplied by the strength)."""
    m: np.ndarray
    """Prior mean weight [...] (pseudo-observations for the mean), >= 0."""
    n0: np.ndarray
    """Prior covariance weight [...] (pseudo-observations for the covariance), >= 0."""

    def __post_init__(self) -> None:
        D = self.mu0.shape[-1]
        lead = self.mu0.shape[:-1]
        if self.Phi.shape != lead + (D, D):
            raise ValueError(f"Phi has shape {self.Phi.shape}, expected {lead + (D, D)}")
        if np.shape(self.m) != lead or np.shape(self.n0) != lead:
            raise ValueError(f"m {np.shape(self.m)} and n0 {np.shape(self.n0)} must have shape {lead}")


@dataclasses.dataclass(frozen=True)
class GMMPriorConfig:
    """Settings of the Gaussian-mixture prior (GPS's DynamicsPriorGMM / PolicyPriorGMM)."""

    max_clusters: int = 40
    """Most mixture components. 40 is the seed paper's peg setting (GPS's library default: 20)."""
    min_samples_per_cluster: int = 40
    """Points per component in the cluster-count rule K = max(2, min(max_clusters,
    floor(points / min_samples_per_cluster)))."""
    max_samples: int = 20
    """Trajectories kept in the buffer the mixture is fitted on (the most recent ones)."""
    strength: float = 1.0
    """Prior strength: m = strength, n0 ~= strength, Phi = strength * mixture covariance, so the
    prior counts as about ``strength`` pseudo-samples per time step. 0 switches the prior off."""
    max_iter: int = 5
    """Most EM iterations per fit (scikit-learn ``max_iter``; GPS allowed 100). Warm starts carry
    EM on across GPS iterations, so a small cap amortises convergence over iterations and bounds
    the time of a fit (one iteration on 1980 peg points, K = 40, D = 59 takes 60-100 ms); on the
    peg, caps from 1 to 100 gave the same one-step prediction error within 7% (docs/dynamics.md)."""
    tol: float = 0.05
    """EM stops earlier when the mean per-point log-likelihood (about 150 nats on the peg)
    changes by less than this (nats; scikit-learn's own default is 1e-3)."""
    reg_covar: float = 1e-6
    """Added to the diagonal of every component covariance (scikit-learn ``reg_covar``)."""
    init_params: Literal["kmeans", "k-means++", "random", "random_from_data"] = "kmeans"
    """Initialisation of a cold fit (scikit-learn ``init_params``)."""
    single_thread_blas: bool = True
    """Limit BLAS/OpenMP to one thread while fitting and evaluating the mixture."""

    def __post_init__(self) -> None:
        require(self.max_clusters >= 2, "max_clusters", f"must be >= 2, got {self.max_clusters}")
        require(self.min_samples_per_cluster >= 1, "min_samples_per_cluster",
                f"must be >= 1, got {self.min_samples_per_cluster}")
        require(self.max_samples >= 1, "max_samples", f"must be >= 1, got {self.max_samples}")
        require(self.strength >= 0, "strength", f"must be >= 0, got {self.strength}")
        require(self.max_iter >= 1, "max_iter", f"must be >= 1, got {self.max_iter}")
        require(self.tol > 0, "tol", f"must be > 0, got {self.tol}")
        require(self.reg_covar >= 0, "reg_covar", f"must be >= 0, got {self.reg_covar}")
        require(self.init_params in ("kmeans", "k-means++", "random", "random_from_data"), "init_params",
                f"must be 'kmeans', 'k-means++', 'random' or 'random_from_data', got {self.init_params!r}")


@dataclasses.dataclass(frozen=True)
class DynamicsConfig:
    """Settings of the per-step linear-Gaussian dynamics fit (GPS's DynamicsLRPrior)."""

    regularization: float = 1e-6
    """Added to the diagonal of the [x, u] block of the joint covariance before conditioning."""
    initial_state_var: float = 1e-6
    """Floor on the diagonal of x0sigma (units of the state squared)."""
    mean: MeanMode = "empirical"
    """Mean of the joint Gaussian: "empirical" (the sample mean, as GPS) or "posterior" (the NIW
    posterior mean (m mu0 + N xbar) / (m + N), which with sigma is the joint posterior mode)."""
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
class MixtureDiagnostics:
    """What one mixture fit did (logged by the GPS loop)."""

    clusters: int
    """Number of mixture components K used."""
    points: int
    """Number of points the mixture was fitted on."""
    em_iterations: int
    """EM iterations run (scikit-learn ``n_iter_``)."""
    converged: bool
    """Whether EM met ``tol`` within ``max_iter``."""
    log_likelihood: float
    """Mean per-point log-likelihood at the last E step (scikit-learn ``lower_bound_``; nats)."""
    cold_start: bool
    """True when the fit started from a fresh initialisation (first fit or K changed)."""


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
        Tp = _fitted_steps(X, U)
        xu = np.concatenate([X[..., :Tp, :], U[..., :Tp, :]], axis=-1)
        Fm = self.Fm[..., None, :Tp, :, :]  # broadcast over the sample axis
        fv = self.fv[..., None, :Tp, :]
        return np.einsum("...ij,...j->...i", Fm, xu) + fv


# --------------------------------------------------------------------------------------------
# Shared NIW / conditioning helpers (also used by gps_idg.policies.prior)
# --------------------------------------------------------------------------------------------


def niw_map(
    pts: np.ndarray, prior: NIWPrior | None = None, mean: MeanMode = "empirical"
) -> tuple[np.ndarray, np.ndarray]:
    """MAP joint Gaussian of N points under a normal-inverse-Wishart prior, batched.

    Args:
      pts: points [..., N, D] (one Gaussian per leading index).
      prior: NIW hyperparameters over the leading axes (mu0 [..., D], Phi [..., D, D],
        m [...], n0 [...]), or None for the maximum-likelihood estimate.
      mean: "empirical" (mu = sample mean, GPS) or "posterior" (mu = (m mu0 + N xbar)/(m + N)).

    Returns:
      (mu [..., D], sigma [..., D, D]) with
      sigma = (Phi + N S + (N m / (N + m)) (xbar - mu0)(xbar - mu0)') / (N + n0),
      S the biased (1/N) sample covariance.
    """
    pts = np.asarray(pts, dtype=float)
    N = pts.shape[-2]
    xbar = pts.mean(axis=-2)
    diff = pts - xbar[..., None, :]
    scatter = np.swapaxes(diff, -1, -2) @ diff  # N S, [..., D, D]
    if prior is None:
        return xbar, _sym(scatter / N)
    m = np.asarray(prior.m, dtype=float)
    n0 = np.asarray(prior.n0, dtype=float)
    d0 = xbar - prior.mu0
    shrink = (N * m / (N + m))[..., None, None]
    psi = prior.Phi + scatter + shrink * _outer(d0, d0)
    sigma = _sym(psi / (N + n0)[..., None, None])
    if mean == "empirical":
        mu = xbar
    elif mean == "posterior":
        mu = (m[..., None] * prior.mu0 + N * xbar) / (m + N)[..., None]
    else:
        raise ValueError(f"mean must be 'empirical' or 'posterior', got {mean!r}")
    return mu, sigma


def condition_gaussian(
    mu: np.ndarray, sigma: np.ndarray, d_in: int, reg: float = 0.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Condition a joint Gaussian over [a; b] on a (the first ``d_in`` entries), batched.

    Args:
      mu: means [..., D]; sigma: covariances [..., D, D].
      d_in: size of the conditioning block a.
      reg: added to the diagonal of the a-block before the solve.

    Returns:
      (F [..., dB, d_in], f [..., dB], cov [..., dB, dB]) with b | a ~ N(F a + f, cov),
      F = sigma_ba (sigma_aa + reg I)^-1, f = mu_b - F mu_a, cov = sigma_bb - F sigma_ab.
    """
    s_aa = sigma[..., :d_in, :d_in]
    if reg:
        s_aa = s_aa + reg * np.eye(d_in)
    s_ab = sigma[..., :d_in, d_in:]
    F = np.swapaxes(np.linalg.solve(s_aa, s_ab), -1, -2)
    f = mu[..., d_in:] - np.einsum("...ij,...j->...i", F, mu[..., :d_in])
    cov = _sym(sigma[..., d_in:, d_in:] - F @ s_ab)
    return F, f, cov


def _fitted_steps(X: np.ndarray, U: np.ndarray) -> int:
    """Number of transitions T' in X [..., N, T or T+1, dX], U [..., N, T, dU]."""
    TX, TU = X.shape[-2], U.shape[-2]
    if X.shape[:-2] != U.shape[:-2]:
        raise ValueError(f"X {X.shape} and U {U.shape} disagree on the leading axes")
    if TX == TU + 1:
        return TU
    if TX == TU:
        return TU - 1
    raise ValueError(f"X has {TX} steps and U {TU}: expected T + 1 and T, or T and T")


def transitions(X: np.ndarray, U: np.ndarray) -> np.ndarray:
    """Transitions z [..., N, T', 2 dX + dU] = [x_t; u_t; x_{t+1}] of X [..., N, T(+1), dX],
    U [..., N, T, dU]; T' = T when X has T + 1 steps, T - 1 when it has T (last u unused)."""
    X, U = np.asarray(X, dtype=float), np.asarray(U, dtype=float)
    Tp = _fitted_steps(X, U)
    return np.concatenate([X[..., :Tp, :], U[..., :Tp, :], X[..., 1 : Tp + 1, :]], axis=-1)


def cluster_count(points: int, config: GMMPriorConfig) -> int:
    """K = max(2, min(max_clusters, floor(points / min_samples_per_cluster)))."""
    return int(max(2, min(config.max_clusters, points // config.min_samples_per_cluster)))


# --------------------------------------------------------------------------------------------
# Gaussian mixture prior
# --------------------------------------------------------------------------------------------


class GaussianMixturePrior:
    """A full-covariance Gaussian mixture (scikit-learn) read as an NIW prior.

    ``fit`` chooses K by ``cluster_count``, warm-starts EM from the previous parameters when K
    is unchanged and starts afresh (seeded from ``rng``) when it changes. ``evaluate`` turns
    the mixture, at a group of points, into NIW hyperparameters.
    """

    def __init__(self, config: GMMPriorConfig, rng: np.random.Generator):
        """``rng`` seeds every cold start (``random_state`` of the k-means initialisation)."""
        self.config = config
        self._rng = rng
        self.gmm: GaussianMixture | None = None
        self.points = 0
        self.diagnostics: MixtureDiagnostics | None = None

    def _blas(self):
        return blas_single_thread(self.config.single_thread_blas)

    @property
    def fitted(self) -> bool:
        return self.gmm is not None

    def fit(self, points: np.ndarray) -> MixtureDiagnostics:
        """Fit the mixture on points [P, D]; returns (and stores) the diagnostics."""
        points = np.asarray(points, dtype=float)
        if points.ndim != 2 or points.shape[0] < 2:
            raise ValueError(f"points must be [P >= 2, D], got {points.shape}")
        P = points.shape[0]
        K = cluster_count(P, self.config)
        cold = self.gmm is None or self.gmm.n_components != K or self.gmm.means_.shape[1] != points.shape[1]
        if cold:
            from sklearn.mixture import GaussianMixture  # scikit-learn: imported where it runs

            self.gmm = GaussianMixture(
                n_components=K,
                covariance_type="full",
                tol=self.config.tol,
                reg_covar=self.config.reg_covar,
                max_iter=self.config.max_iter,
                init_params=self.config.init_params,
                warm_start=True,
                random_state=int(self._rng.integers(0, 2**31 - 1)),
            )
        with self._blas(), _no_convergence_warning():
            self.gmm.fit(points)
        self.points = P
        self.diagnostics = MixtureDiagnostics(
            clusters=K,
            points=P,
            em_iterations=int(self.gmm.n_iter_),
            converged=bool(self.gmm.converged_),
            log_likelihood=float(self.gmm.lower_bound_),
            cold_start=cold,
        )
        return self.diagnostics

    def weights_at(self, pts: np.ndarray) -> np.ndarray:
        """Mean responsibilities w [..., K] of the groups of points pts [..., N, D]."""
        if self.gmm is None:
            raise RuntimeError("the mixture has not been fitted yet")
        pts = np.asarray(pts, dtype=float)
        with self._blas():
            resp = self.gmm.predict_proba(pts.reshape(-1, pts.shape[-1]))
            return resp.reshape(pts.shape[:-1] + (-1,)).mean(axis=-2)

    def moments(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean [..., D] and covariance [..., D, D] of the mixture reweighted by w [..., K]:
        mu = sum_k w_k mu_k, Sigma = sum_k w_k (Sigma_k + (mu_k - mu)(mu_k - mu)')."""
        means, covs = self.gmm.means_, self.gmm.covariances_
        K, D = means.shape
        mu = w @ means
        diff = means - mu[..., None, :]  # [..., K, D]
        between = np.swapaxes(w[..., :, None] * diff, -1, -2) @ diff
        within = (w @ covs.reshape(K, D * D)).reshape(w.shape[:-1] + (D, D))
        return mu, _sym(within + between)

    def evaluate(self, pts: np.ndarray) -> NIWPrior:
        """NIW hyperparameters [...] for groups of points pts [..., N, D] (GPS semantics).

        mu0, Sigma_mix = ``moments(weights_at(pts))``; m = strength,
        n0 = strength * max(0, P - D - 2) / P, Phi = strength * Sigma_mix.
        """
        with self._blas():
            mu0, sigma = self.moments(self.weights_at(pts))
        s = self.config.strength
        D = mu0.shape[-1]
        lead = mu0.shape[:-1]
        n0 = s * max(0.0, self.points - D - 2.0) / self.points
        return NIWPrior(mu0=mu0, Phi=s * sigma, m=np.full(lead, float(s)), n0=np.full(lead, n0))


@contextlib.contextmanager
def _no_convergence_warning():
    """Silence scikit-learn's ConvergenceWarning; convergence is reported in the diagnostics."""
    from sklearn.exceptions import ConvergenceWarning

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        yield


class GMMPrior:
    """Dynamics prior of one condition: a buffer of trajectories and a mixture over transitions.

    The "input" block may be the controls u or, for the adversary stage, the disturbances v
    of the closed loop: the prior only sees arrays X [N, T(+1), dX] and U [N, T, dU].
    """

    def __init__(self, config: GMMPriorConfig, rng: np.random.Generator):
        self.config = config
        self.mixture = GaussianMixturePrior(config, rng)
        self.X: np.ndarray | None = None
        """Buffered states [Nb, T(+1), dX] (the last ``max_samples`` trajectories)."""
        self.U: np.ndarray | None = None
        """Buffered inputs [Nb, T, dU]."""

    @property
    def buffer_size(self) -> int:
        return 0 if self.X is None else self.X.shape[0]

    @property
    def fitted(self) -> bool:
        return self.mixture.fitted

    def update(self, X: np.ndarray, U: np.ndarray) -> MixtureDiagnostics:
        """Add trajectories X [N, T(+1), dX], U [N, T, dU] to the buffer, keep the last
        ``max_samples`` and refit the mixture on all their transitions."""
        X, U = np.asarray(X, dtype=float), np.asarray(U, dtype=float)
        if X.ndim != 3 or U.ndim != 3:
            raise ValueError(f"X {X.shape} and U {U.shape} must be [N, T, d]")
        _fitted_steps(X, U)
        if self.X is None:
            self.X, self.U = X.copy(), U.copy()
        else:
            if X.shape[1:] != self.X.shape[1:] or U.shape[1:] != self.U.shape[1:]:
                raise ValueError(f"new samples {X.shape}, {U.shape} do not match the buffer "
                                 f"{self.X.shape}, {self.U.shape}")
            self.X = np.concatenate([self.X, X])
            self.U = np.concatenate([self.U, U])
        self.X = self.X[-self.config.max_samples :]
        self.U = self.U[-self.config.max_samples :]
        z = transitions(self.X, self.U)
        return self.mixture.fit(z.reshape(-1, z.shape[-1]))

    def evaluate(self, X: np.ndarray, U: np.ndarray) -> NIWPrior:
        """NIW prior per fitted step [..., T', D] at the transitions of X [..., N, T(+1), dX],
        U [..., N, T, dU] (one ``predict_proba`` over all points)."""
        z = np.swapaxes(transitions(X, U), -2, -3)  # [..., T', N, D]
        return self.mixture.evaluate(z)

    def initial_state(self) -> NIWPrior:
        """NIW prior on x0 from the buffer (GPS): mu0 = buffer mean of x0,
        Phi = m diag(buffer variance of x0), m = strength * Nb, n0 = strength * dX."""
        if self.X is None:
            raise RuntimeError("the prior has no data yet")
        x0 = self.X[:, 0, :]
        s = self.config.strength
        m = s * x0.shape[0]
        return NIWPrior(
            mu0=x0.mean(axis=0),
            Phi=m * np.diag(x0.var(axis=0)),
            m=np.asarray(float(m)),
            n0=np.asarray(float(s * x0.shape[1])),
        )


# --------------------------------------------------------------------------------------------
# Dynamics fit
# --------------------------------------------------------------------------------------------


def _stack_priors(priors: Sequence[NIWPrior]) -> NIWPrior:
    return NIWPrior(
        mu0=np.stack([p.mu0 for p in priors]),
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
    (Phi + N diag(var) + N m/(N + m) (x0mu - mu0)(x0mu - mu0)') / (N + n0), floored on the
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
    d0 = x0mu - prior.mu0
    sigma = (prior.Phi + N * var[..., None, :] * eye + (N * m / (N + m)) * _outer(d0, d0)) / (N + n0)
    diag = np.einsum("...ii->...i", sigma)
    sigma = sigma + np.maximum(initial_state_var - diag, 0.0)[..., None, :] * eye
    return x0mu, _sym(sigma)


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
    mu, sigma = niw_map(z, niw, config.mean)
    F, f, cov = condition_gaussian(mu, sigma, dX + dU, config.regularization)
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
    Tp = _fitted_steps(X, U)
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
