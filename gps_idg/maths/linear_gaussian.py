"""Time-varying linear-Gaussian controllers and their LQR initialisation.

Notation (see docs/architecture.md):

| symbol | shape | meaning |
|---|---|---|
| K | [..., T, dU, dX] | feedback gains |
| k | [..., T, dU] | feed-forward terms |
| pol_covar | [..., T, dU, dU] | action covariance, u ~ N(K x + k, pol_covar) |
| chol_pol_covar | [..., T, dU, dU] | lower Cholesky factor L, pol_covar = L L' |
| inv_pol_covar | [..., T, dU, dU] | precision inv(pol_covar) |

The leading axes ``...`` are batch axes (conditions M, and anything else); a policy batched as
[M, T, ...] acts on states [M, N, dX] by broadcasting the sample axis N.

The controller of a disturbance (the adversary of the robust variants) is the same object with dV
in place of dU.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gps_idg.maths import lqr
from gps_idg.errors import require

__all__ = ["LinearGaussianPolicy", "InitLQRConfig", "guess_dynamics", "init_lqr"]


def _frozen(a: np.ndarray) -> np.ndarray:
    """A read-only float64 copy of ``a``."""
    out = np.array(a, dtype=np.float64, copy=True)
    out.setflags(write=False)
    return out


@dataclass(frozen=True, eq=False)
class LinearGaussianPolicy:
    """A time-varying linear-Gaussian controller u_t ~ N(K_t x_t + k_t, pol_covar_t).

    The Cholesky factor and the precision are computed once, on construction. All arrays are
    stored as read-only float64 copies, so the cached factors cannot go stale.

    Raises ``ValueError`` on inconsistent shapes, and ``numpy.linalg.LinAlgError`` when a
    covariance is not positive definite.
    """

    K: np.ndarray
    """Feedback gains [..., T, dU, dX]."""
    k: np.ndarray
    """Feed-forward terms [..., T, dU]."""
    pol_covar: np.ndarray
    """Action covariances [..., T, dU, dU] (symmetric positive definite)."""
    chol_pol_covar: np.ndarray = field(init=False, repr=False)
    """Lower Cholesky factors of ``pol_covar`` [..., T, dU, dU] (computed)."""
    inv_pol_covar: np.ndarray = field(init=False, repr=False)
    """Precisions inv(pol_covar) [..., T, dU, dU] (computed)."""

    def __post_init__(self) -> None:
        K, k, S = _frozen(self.K), _frozen(self.k), _frozen(self.pol_covar)
        if K.ndim < 3:
            raise ValueError(f"K must be [..., T, dU, dX], got shape {K.shape}")
        lead, (dU, dX) = K.shape[:-2], K.shape[-2:]
        if k.shape != lead + (dU,):
            raise ValueError(f"k must have shape {lead + (dU,)} to match K {K.shape}, got {k.shape}")
        if S.shape != lead + (dU, dU):
            raise ValueError(
                f"pol_covar must have shape {lead + (dU, dU)} to match K {K.shape}, got {S.shape}"
            )
        S = _frozen(0.5 * (S + np.swapaxes(S, -1, -2)))
        chol = np.linalg.cholesky(S)
        eye = np.broadcast_to(np.eye(dU), S.shape)
        inv_chol = np.linalg.solve(chol, eye)  # L^{-1}
        prec = np.swapaxes(inv_chol, -1, -2) @ inv_chol  # L^{-T} L^{-1} = S^{-1}
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "k", k)
        object.__setattr__(self, "pol_covar", S)
        object.__setattr__(self, "chol_pol_covar", _frozen(chol))
        object.__setattr__(self, "inv_pol_covar", _frozen(0.5 * (prec + np.swapaxes(prec, -1, -2))))

    # ------------------------------------------------------------------ sizes
    @property
    def T(self) -> int:
        """Number of time steps."""
        return self.K.shape[-3]

    @property
    def dU(self) -> int:
        """Action size."""
        return self.K.shape[-2]

    @property
    def dX(self) -> int:
        """State size."""
        return self.K.shape[-1]

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """Leading batch axes (before T)."""
        return self.K.shape[:-3]

    # ------------------------------------------------------------------ use
    def act(self, t: int, x: np.ndarray, noise: np.ndarray | None = None) -> np.ndarray:
        """Actions at step t: K_t x + k_t + L_t noise.

        Args:
            t: time index in [0, T).
            x: states [*batch_shape, *S, dX], where S are extra sample axes (for example N).
            noise: standard-normal draws [*batch_shape, *S, dU], or None for the mean action.

        Returns:
            u [*batch_shape, *S, dU].
        """
        x = np.asarray(x, dtype=np.float64)
        b = len(self.batch_shape)
        if x.shape[:b] != self.batch_shape or x.shape[-1] != self.dX:
            raise ValueError(
                f"x must have shape {self.batch_shape} + (..., {self.dX}), got {x.shape}"
            )
        extra = x.ndim - 1 - b
        pad = (slice(None),) * b + (None,) * extra
        Kt = self.K[..., t, :, :][pad]
        kt = self.k[..., t, :][pad]
        u = np.einsum("...ij,...j->...i", Kt, x) + kt
        if noise is not None:
            Lt = self.chol_pol_covar[..., t, :, :][pad]
            u = u + np.einsum("...ij,...j->...i", Lt, noise)
        return u

    def mean_actions(self, X: np.ndarray) -> np.ndarray:
        """Mean actions K_t x_t + k_t along whole trajectories (the S-step's targets).

        Args:
            X: states [*batch_shape, *S, T, dX] (for example [M, N, T, dX]).

        Returns:
            [*batch_shape, *S, T, dU].
        """
        X = np.asarray(X, dtype=np.float64)
        b = len(self.batch_shape)
        if X.shape[:b] != self.batch_shape or X.shape[-2:] != (self.T, self.dX):
            raise ValueError(
                f"X must have shape {self.batch_shape} + (..., {self.T}, {self.dX}), got {X.shape}"
            )
        pad = (slice(None),) * b + (None,) * (X.ndim - 2 - b)
        return np.einsum("...ij,...j->...i", self.K[pad], X) + self.k[pad]

    def __getitem__(self, index) -> "LinearGaussianPolicy":
        """The controller(s) at a batch index, for example ``policy[m]`` for condition m."""
        if not self.batch_shape:
            raise IndexError("this policy has no batch axes")
        K = self.K[index]
        if K.ndim < 3:
            raise IndexError("indexing must keep the T, dU, dX axes")
        return LinearGaussianPolicy(K, self.k[index], self.pol_covar[index])

    @classmethod
    def stack(cls, policies: list["LinearGaussianPolicy"]) -> "LinearGaussianPolicy":
        """Stack policies of equal shapes along a new leading axis (for example one per condition)."""
        return cls(
            np.stack([p.K for p in policies]),
            np.stack([p.k for p in policies]),
            np.stack([p.pol_covar for p in policies]),
        )


# ---------------------------------------------------------------------- LQR initialisation
@dataclass(frozen=True)
class InitLQRConfig:
    """Settings of the LQR initial controller (GPS's ``init_lqr``; peg-insertion values)."""

    init_var: float = 1.0
    """Scale of the quadratic cost (its inverse): the controller's action variance is about this
    much where the value function is flat (at the last steps)."""
    stiffness: float = 1.0
    """Weight on the joint-position error relative to x0."""
    stiffness_vel: float = 0.5
    """Weight on the joint velocities, as a multiple of ``stiffness``."""
    final_weight: float = 50.0
    """Multiplier of the whole cost at the last step."""
    init_acc: tuple[float, ...] | None = None
    """Guessed constant joint accelerations [dU] (rad/s^2) of the double integrator; None: zeros."""

    def __post_init__(self) -> None:
        require(self.init_var > 0, "init_var", f"must be > 0, got {self.init_var}")
        require(self.stiffness >= 0, "stiffness", f"must be >= 0, got {self.stiffness}")
        require(self.stiffness_vel >= 0, "stiffness_vel", f"must be >= 0, got {self.stiffness_vel}")
        require(self.final_weight > 0, "final_weight", f"must be > 0, got {self.final_weight}")


def guess_dynamics(
    gains: np.ndarray, acc: np.ndarray, dX: int, dU: int, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """Double-integrator guess of the dynamics on the first 2*dU state entries [q, qdot].

    q' = q + dt qdot + dt^2 (gains * u + acc),  qdot' = qdot + dt (gains * u + acc);
    every other state entry maps to zero.

    Args:
        gains: [dU] acceleration per unit action (for a torque-driven arm, 1 / inertia).
        acc: [dU] constant acceleration.
        dX, dU: state and action sizes (dX >= 2 dU).
        dt: control step (seconds).

    Returns:
        Fd [dX, dX + dU], fc [dX].
    """
    if dX < 2 * dU:
        raise ValueError(f"guess_dynamics needs dX >= 2*dU, got dX={dX}, dU={dU}")
    gains = np.asarray(gains, dtype=np.float64).reshape(dU)
    acc = np.asarray(acc, dtype=np.float64).reshape(dU)
    Fd = np.zeros((dX, dX + dU))
    eye = np.eye(dU)
    q, qd, u = slice(0, dU), slice(dU, 2 * dU), slice(dX, dX + dU)
    Fd[q, q] = eye
    Fd[q, qd] = dt * eye
    Fd[q, u] = dt**2 * np.diag(gains)
    Fd[qd, qd] = eye
    Fd[qd, u] = dt * np.diag(gains)
    fc = np.zeros(dX)
    fc[q] = dt**2 * acc
    fc[qd] = dt * acc
    return Fd, fc


def init_lqr(
    x0: np.ndarray,
    dU: int,
    T: int,
    dt: float,
    gains: np.ndarray,
    config: InitLQRConfig = InitLQRConfig(),
) -> LinearGaussianPolicy:
    """Initial controller: LQR on guessed double-integrator dynamics that holds x0.

    The cost at each step is 0.5 (y - y0)' C (y - y0) with y = [x; u], y0 = [x0; 0] and
    C = diag(stiffness [dU], stiffness * stiffness_vel [dU], 0 [dX - 2 dU], 1 [dU]) / init_var,
    times ``final_weight`` at the last step. The controller's covariance is inv(Q_uu) (the
    maximum-entropy LQR solution), so the exploration is wide where holding x0 matters little.

    Args:
        x0: initial state [..., dX] (batch axes, for example one per condition, are kept).
        dU: action size.
        T: number of time steps.
        dt: control step (seconds).
        gains: [dU] guessed acceleration per unit action (peg insertion: 1 / PR2_GAINS).
        config: cost weights.

    Returns:
        LinearGaussianPolicy with arrays [..., T, dU, dX] etc.
    """
    x0 = np.asarray(x0, dtype=np.float64)
    dX = x0.shape[-1]
    lead = x0.shape[:-1]
    acc = np.zeros(dU) if config.init_acc is None else np.asarray(config.init_acc, float)
    Fd, fc = guess_dynamics(gains, acc, dX, dU, dt)
    diag = np.concatenate(
        [
            config.stiffness * np.ones(dU),
            config.stiffness * config.stiffness_vel * np.ones(dU),
            np.zeros(dX - 2 * dU),
            np.ones(dU),
        ]
    ) / config.init_var
    Ltt = np.diag(diag)
    y0 = np.concatenate([x0, np.zeros(lead + (dU,))], axis=-1)  # [..., dXU]
    lt = -np.einsum("ij,...j->...i", Ltt, y0)
    scale = np.ones(T)
    scale[-1] = config.final_weight
    Cm = np.broadcast_to(scale[:, None, None] * Ltt, lead + (T, dX + dU, dX + dU))
    cv = scale[:, None] * lt[..., None, :]  # [..., T, dXU]
    Fm = np.broadcast_to(Fd, lead + (T, dX, dX + dU))
    fv = np.broadcast_to(fc, lead + (T, dX))
    res = lqr.lqr_backward(Fm, fv, Cm, cv)
    if not np.all(res.pd_ok):
        raise np.linalg.LinAlgError("init_lqr: Q_uu is not positive definite (check init_var > 0)")
    return LinearGaussianPolicy(res.K, res.k, res.pol_covar)
