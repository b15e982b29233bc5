"""Rollouts of N controllers per condition, with smoothed exploration noise and a disturbance input.

Shapes lead with [M conditions, N samples, T steps, ...]:

| array | shape | meaning |
|---|---|---|
| X | [M, N, T, dX] | states x_0 .. x_{T-1} (x_t is the state the action u_t is taken in) |
| U | [M, N, T, dU] | applied actions: the commands clamped to the actuators' range (`env.action_bounds`) |
| clipped | [M, N, T] | whether any entry of the command u_t lay outside that range |
| diverged | [M, N] | whether the sample's simulation diverged (then NaN from that step on) |
| V | [M, N, T, dV] | disturbances (zeros without an adversary) |
| X_final | [M, N, dX] | x_T, the state after the last action |
| noise | [M, N, T, dU] | the standard-normal (smoothed) noise fed to the controller |
| v_noise | [M, N, T, dV] | the same for the adversary (zeros without one) |

The physics is stepped sample by sample with ``env.step_state`` (one environment per condition);
the controllers are evaluated for all M x N samples at once at each step. A sample whose step
raises dm-control's ``PhysicsError`` (``step_state`` does where MuJoCo raised a warning, such as
its instability warning mjWARN_BADQACC) or returns a non-finite state has diverged: its states,
actions and disturbances are NaN from that step on, it is not stepped again, and
``Samples.diverged`` marks it. The other samples are unaffected; the GPS loop rejects the
condition (docs/gps.md, "Faults").

Every draw comes from the numpy Generator passed in: the control noise is drawn first, then (only
when there is an adversary) the disturbance noise, so adding an adversary leaves the control noise
unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Protocol, Sequence, Union

import numpy as np
from dm_control.rl.control import PhysicsError

from gps_idg.errors import require
from gps_idg.maths.linear_gaussian import LinearGaussianPolicy

__all__ = [
    "NoiseConfig",
    "Samples",
    "smoothed_noise",
    "sample",
    "sample_noiseless",
    "Controller",
]

Controller = Callable[[int, np.ndarray, np.ndarray], np.ndarray]
"""A batched controller ``act(t, x [M, N, dX], noise [M, N, dU]) -> u [M, N, dU]``."""


class _SteppableEnv(Protocol):
    dX: int
    dU: int
    dV: int
    T: int
    x0: np.ndarray

    def step_state(self, x: np.ndarray, u: np.ndarray, v: np.ndarray | None = None) -> np.ndarray: ...


@dataclass(frozen=True)
class NoiseConfig:
    """Exploration noise (GPS's agent noise settings)."""

    smooth: bool = True
    """Filter the white noise along time with a Gaussian kernel."""
    smooth_noise_var: float = 2.0
    """Width of that kernel in control steps. GPS names it a variance but passes it to
    ``gaussian_filter`` as the standard deviation; so do we (sigma = 2 steps = 0.1 s on the peg)."""
    smooth_noise_renormalize: bool = True
    """After smoothing, rescale each (sample, dimension) series to unit variance over time."""
    scale: float = 1.0
    """Multiplier of the noise (1: the controller's own covariance; 0: noiseless rollouts)."""

    def __post_init__(self) -> None:
        require(self.smooth_noise_var >= 0, "smooth_noise_var", f"must be >= 0, got {self.smooth_noise_var}")
        # (scale >= 0 is checked by the sections that hold a NoiseConfig: their field names it)


@dataclass(frozen=True, eq=False)
class Samples:
    """Rollouts of N samples in each of M conditions (see the module docstring for the shapes)."""

    X: np.ndarray
    """States x_0 .. x_{T-1} [M, N, T, dX]."""
    U: np.ndarray
    """Applied actions [M, N, T, dU]: the controller's commands clamped to the actuator range,
    as the physics applies them (costs and dynamics fits see what the robot received)."""
    V: np.ndarray
    """Disturbances [M, N, T, dV] (zeros without an adversary)."""
    X_final: np.ndarray
    """Final states x_T [M, N, dX]."""
    noise: np.ndarray
    """Control noise used [M, N, T, dU]."""
    v_noise: np.ndarray
    """Disturbance noise used [M, N, T, dV] (zeros without an adversary)."""
    clipped: np.ndarray | None = None
    """[M, N, T] bool: the command u_t had an entry outside the actuator range (None: unknown)."""
    diverged: np.ndarray | None = None
    """[M, N] bool: the sample's simulation diverged; its arrays are NaN from the step that
    diverged on (None: unknown)."""

    @property
    def X_all(self) -> np.ndarray:
        """States x_0 .. x_T [M, N, T + 1, dX] (the input of ``env.metrics``)."""
        return np.concatenate([self.X, self.X_final[:, :, None, :]], axis=2)

    @property
    def clipped_share(self) -> np.ndarray:
        """[M] share of each condition's (sample, step) pairs whose command was clamped."""
        if self.clipped is None:
            return np.zeros(self.M)
        return self.clipped.reshape(self.M, -1).mean(axis=1)

    @property
    def M(self) -> int:
        """Number of conditions."""
        return self.X.shape[0]

    @property
    def N(self) -> int:
        """Samples per condition."""
        return self.X.shape[1]

    @property
    def T(self) -> int:
        """Number of time steps."""
        return self.X.shape[2]


def smoothed_noise(shape: tuple[int, ...], rng: np.random.Generator, config: NoiseConfig) -> np.ndarray:
    """Standard-normal noise of ``shape`` [..., T, d], smoothed along the time axis (-2).

    With ``config.smooth``, each series is filtered with a Gaussian kernel of standard deviation
    ``smooth_noise_var`` steps (scipy ``gaussian_filter1d``, reflected edges, truncated at 4
    sigma); with ``smooth_noise_renormalize`` it is then divided by its standard deviation over
    time, so every (sample, dimension) series has unit variance. Finally times ``config.scale``.
    """
    noise = rng.standard_normal(shape)
    if config.smooth and shape[-2] > 1:
        from scipy.ndimage import gaussian_filter1d  # scipy: imported where it runs

        noise = gaussian_filter1d(noise, config.smooth_noise_var, axis=-2, mode="reflect")
        if config.smooth_noise_renormalize:
            noise = noise / np.sqrt(np.var(noise, axis=-2, keepdims=True))
    return config.scale * noise


def _as_controller(
    policy: Union[LinearGaussianPolicy, Controller], M: int, dim: int, name: str
) -> Controller:
    if isinstance(policy, LinearGaussianPolicy):
        if policy.batch_shape != (M,) or policy.dU != dim:
            raise ValueError(
                f"{name} must be batched [M={M}, T, {dim}, dX], got K of shape {policy.K.shape}"
            )
        return policy.act
    if callable(policy):
        return policy
    raise TypeError(f"{name} must be a LinearGaussianPolicy or a callable act(t, x, noise)")


def sample(
    envs: Sequence[_SteppableEnv],
    policy: Union[LinearGaussianPolicy, Controller],
    N: int,
    rng: np.random.Generator,
    noise: NoiseConfig = NoiseConfig(),
    adversary: Union[LinearGaussianPolicy, Controller, None] = None,
    adversary_noise: NoiseConfig = NoiseConfig(),
    T: int | None = None,
    x0: np.ndarray | None = None,
) -> Samples:
    """Roll out N samples of a controller in each of M conditions.

    u_t = clamp(policy(t, x_t, noise_t)) to the actuator range; v_t = adversary(t, x_t,
    v_noise_t) (zero without one); x_{t+1} = env_m.step_state(x_t, u_t, v_t). ``Samples.U`` holds
    the clamped (applied) actions and ``Samples.clipped`` marks the steps whose command was clamped.

    Args:
        envs: one environment per condition (M), each with ``step_state``, ``x0``, ``dX``,
            ``dU``, ``dV``, ``T``.
        policy: a LinearGaussianPolicy batched [M, T, dU, dX], or a batched callable
            ``act(t, x [M, N, dX], noise [M, N, dU]) -> u [M, N, dU]`` (the neural policy).
        N: samples per condition.
        rng: the seeded Generator every draw comes from.
        noise: exploration noise of the policy.
        adversary: optional disturbance controller (LinearGaussianPolicy [M, T, dV, dX] or a
            callable as above with dV); its feedback acts on the same state.
        adversary_noise: exploration noise of the adversary.
        T: number of steps (default ``envs[0].T``; smaller for quick runs).
        x0: initial states [M, dX] (default each ``env.x0``).

    Returns:
        Samples with X [M, N, T, dX], U, V, X_final, noise, v_noise, clipped and diverged (a
        diverged sample is NaN from the step that diverged on; the others are unaffected).
    """
    M, T = len(envs), _horizon(envs, T)
    dU, dV = envs[0].dU, envs[0].dV
    eps_u = smoothed_noise((M, N, T, dU), rng, noise)
    eps_v = None if adversary is None else smoothed_noise((M, N, T, dV), rng, adversary_noise)
    return _rollout(envs, policy, adversary, N, T, x0, eps_u, eps_v)


def sample_noiseless(
    envs: Sequence[_SteppableEnv],
    policy: Union[LinearGaussianPolicy, Controller],
    adversary: Union[LinearGaussianPolicy, Controller, None] = None,
    T: int | None = None,
    x0: np.ndarray | None = None,
) -> Samples:
    """One rollout per condition of the controllers' mean actions (for evaluation).

    Same arguments as ``sample``; draws no random numbers. Returns Samples with N = 1 and zero
    noise (a LinearGaussianPolicy is called with ``noise=None``; a callable gets zeros).
    """
    return _rollout(envs, policy, adversary, 1, _horizon(envs, T), x0, None, None)


def _horizon(envs: Sequence[_SteppableEnv], T: int | None) -> int:
    return int(envs[0].T if T is None else T)


def _rollout(envs, policy, adversary, N, T, x0, eps_u, eps_v) -> Samples:
    """Step all M x N samples; eps_u / eps_v of None mean noiseless (returned as zeros)."""
    M = len(envs)
    dX, dU, dV = envs[0].dX, envs[0].dU, envs[0].dV
    act = _as_controller(policy, M, dU, "policy")
    adv = None if adversary is None else _as_controller(adversary, M, dV, "adversary")
    if x0 is None:
        x0 = np.stack([np.asarray(env.x0, dtype=np.float64) for env in envs])
    x0 = np.asarray(x0, dtype=np.float64).reshape(M, dX)
    # A LinearGaussianPolicy skips the noise product when given None; callables get zeros.
    lg_u = isinstance(policy, LinearGaussianPolicy)
    lg_v = isinstance(adversary, LinearGaussianPolicy)
    zeros_u, zeros_v = np.zeros((M, N, dU)), np.zeros((M, N, dV))

    low, high = _bounds(envs[0], dU)
    X = np.empty((M, N, T, dX))
    U = np.empty((M, N, T, dU))
    clipped = np.zeros((M, N, T), dtype=bool)
    V = np.zeros((M, N, T, dV))
    diverged = np.zeros((M, N), dtype=bool)
    x = np.broadcast_to(x0[:, None, :], (M, N, dX)).copy()
    for t in range(T):
        X[:, :, t] = x
        nu = eps_u[:, :, t] if eps_u is not None else (None if lg_u else zeros_u)
        with np.errstate(invalid="ignore"):  # (the NaN states of diverged samples)
            command = np.asarray(act(t, x, nu), dtype=np.float64)
        u = np.clip(command, low, high)
        clipped[:, :, t] = np.any(u != command, axis=-1)
        U[:, :, t] = u
        v = None
        if adv is not None:
            nv = eps_v[:, :, t] if eps_v is not None else (None if lg_v else zeros_v)
            with np.errstate(invalid="ignore"):
                v = np.asarray(adv(t, x, nv), dtype=np.float64)
            V[:, :, t] = v
        if diverged.any():
            U[diverged, t] = np.nan
            V[diverged, t] = np.nan
            clipped[diverged, t] = False
        for m, env in enumerate(envs):
            for n in range(N):
                if diverged[m, n]:
                    continue
                try:
                    if v is None:
                        x_next = env.step_state(x[m, n], u[m, n])
                    else:
                        x_next = env.step_state(x[m, n], u[m, n], v[m, n])
                except PhysicsError:
                    x_next = None
                if x_next is None or not np.all(np.isfinite(x_next)):
                    diverged[m, n] = True
                    x[m, n] = np.nan
                else:
                    x[m, n] = x_next
    return Samples(
        X=X,
        U=U,
        V=V,
        X_final=x,
        noise=np.zeros((M, N, T, dU)) if eps_u is None else eps_u,
        v_noise=np.zeros((M, N, T, dV)) if eps_v is None else eps_v,
        clipped=clipped,
        diverged=diverged,
    )


def _bounds(env, dU: int) -> tuple[np.ndarray, np.ndarray]:
    """The actuator range of an environment (unbounded for one that declares none)."""
    bounds = getattr(env, "action_bounds", None)
    if bounds is None:
        return np.full(dU, -np.inf), np.full(dU, np.inf)
    return np.asarray(bounds[0], dtype=np.float64), np.asarray(bounds[1], dtype=np.float64)
