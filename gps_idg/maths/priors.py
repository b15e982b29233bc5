"""Priors of the per-step Gaussian fits: the normal-inverse-Wishart (NIW) MAP estimate and the
Gaussian-mixture prior it is read from.

With N (about 5) rollouts far below the dimension D of the points of one time step (59 for the
peg's transitions), a per-step Gaussian fit is regularised by an NIW prior read off a Gaussian
mixture that is fitted over all points of the last ``max_samples`` trajectories of a condition.
The dynamics fit (``dynamics``) uses it on the transitions z_t = [x_t; u_t; x_{t+1}], the policy
linearisation (``gps_idg.policies.prior``) on [x_t; pi(x_t)].

Notation (arrays may lead with batch axes ``...``, e.g. [M conditions]):

=================  ==========================  ===============================================
symbol             shape                       meaning
=================  ==========================  ===============================================
X                  [..., N, T(+1), dX]         states of N rollouts
U                  [..., N, T, dU]             inputs (u, or the adversary's v: any "input")
z_t                [..., N, T', D]             transitions [x_t; u_t; x_{t+1}], D = 2 dX + dU;
                                               T' = T if X has T+1 steps, else T - 1 (GPS)
mean0, Phi, m, n0  [..., D], [..., D, D], [...] NIW hyperparameters (``NIWPrior``)
=================  ==========================  ===============================================

Maths as implemented (docs/dynamics.md has the derivation):

* Prior from the mixture (weights pi_k, means mean_k, covariances Sigma_k over points of
  dimension D, fitted on P points): for the N points z_n of one time step, w_k = (1/N)
  sum_n p(k | z_n); mean0 = sum_k w_k mean_k;
  Sigma_mix = sum_k w_k (Sigma_k + (mean_k - mean0)(mean_k - mean0)');
  m = strength; n0 = strength * max(0, P - D - 2) / P; Phi = strength * Sigma_mix (GPS).
* MAP fit (``niw_map``): xbar = (1/N) sum_n z_n, S = (1/N) sum_n (z_n - xbar)(z_n - xbar)',
  Psi_N = Phi + N S + (N m / (N + m)) (xbar - mean0)(xbar - mean0)',
  sigma = Psi_N / (N + n0), mean = xbar ("empirical", GPS) or (m mean0 + N xbar) / (m + N)
  ("posterior"). For NIW(mean0, kappa0=m, Psi0=Phi, nu0) this (with mean="posterior") is the
  exact joint posterior mode when n0 = nu0 + D + 2.
* Conditioning (``condition_gaussian``): with ``reg`` added to the input block,
  F = sigma_yx sigma_xx^-1, f = mean_y - F mean_x, cov = sigma_yy - F sigma_xy.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import warnings
from typing import TYPE_CHECKING, Literal

import numpy as np
from threadpoolctl import ThreadpoolController

from gps_idg.errors import require
from gps_idg.maths.lqr import sym

if TYPE_CHECKING:  # scikit-learn is imported where a mixture is fitted
    from sklearn.mixture import GaussianMixture

__all__ = [
    "NIWPrior",
    "GMMPriorConfig",
    "MixtureDiagnostics",
    "GaussianMixturePrior",
    "GMMPrior",
    "cluster_count",
    "transitions",
    "transition_steps",
    "niw_map",
    "condition_gaussian",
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


def _outer(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Batched outer product a b' over the last axis: [..., p], [..., q] -> [..., p, q]."""
    return a[..., :, None] * b[..., None, :]


# --------------------------------------------------------------------------------------------
# NIW prior: MAP estimate and conditioning (also used by gps_idg.policies.prior)
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class NIWPrior:
    """Normal-inverse-Wishart hyperparameters in GPS's parameterisation, batched over ``...``.

    ``m`` weighs ``mean0`` against the empirical mean in the covariance (kappa0 of the NIW) and
    ``n0`` counts pseudo-observations in the covariance denominator (nu0 + D + 2 of the NIW, so
    that ``niw_map`` returns the joint posterior mode). A zero prior (Phi = 0, m = n0 = 0) gives
    the maximum-likelihood Gaussian.
    """

    mean0: np.ndarray
    """Prior mean [..., D]."""
    Phi: np.ndarray
    """Prior scatter matrix [..., D, D] (already multiplied by the strength)."""
    m: np.ndarray
    """Prior mean weight [...] (pseudo-observations for the mean), >= 0."""
    n0: np.ndarray
    """Prior covariance weight [...] (pseudo-observations for the covariance), >= 0."""

    def __post_init__(self) -> None:
        D = self.mean0.shape[-1]
        lead = self.mean0.shape[:-1]
        if self.Phi.shape != lead + (D, D):
            raise ValueError(f"Phi has shape {self.Phi.shape}, expected {lead + (D, D)}")
        if np.shape(self.m) != lead or np.shape(self.n0) != lead:
            raise ValueError(f"m {np.shape(self.m)} and n0 {np.shape(self.n0)} must have shape {lead}")


def niw_map(
    pts: np.ndarray, prior: NIWPrior | None = None, mean: MeanMode = "empirical"
) -> tuple[np.ndarray, np.ndarray]:
    """MAP joint Gaussian of N points under a normal-inverse-Wishart prior, batched.

    Args:
      pts: points [..., N, D] (one Gaussian per leading index).
      prior: NIW hyperparameters over the leading axes (mean0 [..., D], Phi [..., D, D],
        m [...], n0 [...]), or None for the maximum-likelihood estimate.
      mean: "empirical" (the sample mean xbar, GPS) or "posterior" ((m mean0 + N xbar)/(m + N)).

    Returns:
      (mean [..., D], sigma [..., D, D]) with
      sigma = (Phi + N S + (N m / (N + m)) (xbar - mean0)(xbar - mean0)') / (N + n0),
      S the biased (1/N) sample covariance.
    """
    pts = np.asarray(pts, dtype=float)
    N = pts.shape[-2]
    xbar = pts.mean(axis=-2)
    diff = pts - xbar[..., None, :]
    scatter = np.swapaxes(diff, -1, -2) @ diff  # N S, [..., D, D]
    if prior is None:
        return xbar, sym(scatter / N)
    m = np.asarray(prior.m, dtype=float)
    n0 = np.asarray(prior.n0, dtype=float)
    d0 = xbar - prior.mean0
    shrink = (N * m / (N + m))[..., None, None]
    psi = prior.Phi + scatter + shrink * _outer(d0, d0)
    sigma = sym(psi / (N + n0)[..., None, None])
    if mean == "empirical":
        return xbar, sigma
    if mean == "posterior":
        return (m[..., None] * prior.mean0 + N * xbar) / (m + N)[..., None], sigma
    raise ValueError(f"mean must be 'empirical' or 'posterior', got {mean!r}")


def condition_gaussian(
    mean: np.ndarray, sigma: np.ndarray, d_in: int, reg: float = 0.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Condition a joint Gaussian over [a; b] on a (the first ``d_in`` entries), batched.

    Args:
      mean: means [..., D]; sigma: covariances [..., D, D].
      d_in: size of the conditioning block a.
      reg: added to the diagonal of the a-block before the solve.

    Returns:
      (F [..., dB, d_in], f [..., dB], cov [..., dB, dB]) with b | a ~ N(F a + f, cov),
      F = sigma_ba (sigma_aa + reg I)^-1, f = mean_b - F mean_a, cov = sigma_bb - F sigma_ab.
    """
    s_aa = sigma[..., :d_in, :d_in]
    if reg:
        s_aa = s_aa + reg * np.eye(d_in)
    s_ab = sigma[..., :d_in, d_in:]
    F = np.swapaxes(np.linalg.solve(s_aa, s_ab), -1, -2)
    f = mean[..., d_in:] - np.einsum("...ij,...j->...i", F, mean[..., :d_in])
    cov = sym(sigma[..., d_in:, d_in:] - F @ s_ab)
    return F, f, cov


# --------------------------------------------------------------------------------------------
# Transitions
# --------------------------------------------------------------------------------------------


def transition_steps(X: np.ndarray, U: np.ndarray) -> int:
    """Number of transitions T' in X [..., N, T or T+1, dX], U [..., N, T, dU] (ValueError where
    the shapes do not pair up)."""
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
    Tp = transition_steps(X, U)
    return np.concatenate([X[..., :Tp, :], U[..., :Tp, :], X[..., 1 : Tp + 1, :]], axis=-1)


# --------------------------------------------------------------------------------------------
# Gaussian mixture prior
# --------------------------------------------------------------------------------------------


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


def cluster_count(points: int, config: GMMPriorConfig) -> int:
    """K = max(2, min(max_clusters, floor(points / min_samples_per_cluster)))."""
    return int(max(2, min(config.max_clusters, points // config.min_samples_per_cluster)))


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
        mean = sum_k w_k mean_k, Sigma = sum_k w_k (Sigma_k + (mean_k - mean)(mean_k - mean)')."""
        means, covs = self.gmm.means_, self.gmm.covariances_
        K, D = means.shape
        mean = w @ means
        diff = means - mean[..., None, :]  # [..., K, D]
        between = np.swapaxes(w[..., :, None] * diff, -1, -2) @ diff
        within = (w @ covs.reshape(K, D * D)).reshape(w.shape[:-1] + (D, D))
        return mean, sym(within + between)

    def evaluate(self, pts: np.ndarray) -> NIWPrior:
        """NIW hyperparameters [...] for groups of points pts [..., N, D] (GPS semantics).

        mean0, Sigma_mix = ``moments(weights_at(pts))``; m = strength,
        n0 = strength * max(0, P - D - 2) / P, Phi = strength * Sigma_mix.
        """
        with self._blas():
            mean0, sigma = self.moments(self.weights_at(pts))
        s = self.config.strength
        D = mean0.shape[-1]
        lead = mean0.shape[:-1]
        n0 = s * max(0.0, self.points - D - 2.0) / self.points
        return NIWPrior(mean0=mean0, Phi=s * sigma, m=np.full(lead, float(s)), n0=np.full(lead, n0))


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
        transition_steps(X, U)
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
        """NIW prior on x0 from the buffer (GPS): mean0 = buffer mean of x0,
        Phi = m diag(buffer variance of x0), m = strength * Nb, n0 = strength * dX."""
        if self.X is None:
            raise RuntimeError("the prior has no data yet")
        x0 = self.X[:, 0, :]
        s = self.config.strength
        m = s * x0.shape[0]
        return NIWPrior(
            mean0=x0.mean(axis=0),
            Phi=m * np.diag(x0.var(axis=0)),
            m=np.asarray(float(m)),
            n0=np.asarray(float(s * x0.shape[1])),
        )
