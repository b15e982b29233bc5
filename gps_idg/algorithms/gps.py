"""The GPS outer loop: `traj_opt`, `mdgps`, `mdgps_idg`, and the adversary of the brittleness test.

This is the one module that wires the pieces together (envs -> sampling -> dynamics fit -> C-step
-> S-step -> logging). Each algorithm's `iteration()` reads as the outline of the method:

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
from dataclasses import dataclass
from typing import Any, Callable, Literal, Sequence

import numpy as np
from threadpoolctl import threadpool_limits

from gps_idg import sampling
from gps_idg.maths import costs as costs_lib
from gps_idg.maths import cstep as cstep_lib
from gps_idg.maths.game_cstep import GameCStepConfig, GameCStepResult, kl_constrained_game_step
from gps_idg.maths.dynamics import DynamicsConfig, DynamicsModel, GMMPriorConfig, LinearGaussianDynamics
from gps_idg.config import require
from gps_idg.maths.linear_gaussian import InitLQRConfig, LinearGaussianPolicy, init_lqr
from gps_idg.policies.neural import GaussianMLPPolicy, PolicyNetConfig, SStepConfig
from gps_idg.policies.prior import PolicyPriorConfig, PolicyPriorGMM
from gps_idg.sampling import NoiseConfig
from gps_idg.tasks import PR2_GAINS, Observation, TaskConfig, build_cost, make_envs

__all__ = [
    "GPSConfig",
    "Quadratic",
    "expand_cost",
    "fold_final_cost",
    "LocalControllers",
    "GPS",
    "NoConditionLeftError",
]

_FAULTS = (ValueError, ArithmeticError)
"""What a per-condition failure of the numerics raises: ValueError (the C-step's non-finite input
and `NonPositiveDefiniteError`, numpy's LinAlgError, scikit-learn's failed mixture fit) and
ArithmeticError (FloatingPointError, OverflowError). Anything else is a bug and propagates."""


class NoConditionLeftError(RuntimeError):
    """No condition can go on: none has accepted samples and fitted dynamics to continue from
    (docs/gps.md, "Faults"). The message is one line, naming each condition's failure."""

    def __init__(self, iteration: int, failures: Sequence[str]):
        self.iteration = int(iteration)
        self.failures = [_one_line(f) for f in failures]
        detail = "; ".join(f"condition {m}: {f or 'failed'}" for m, f in enumerate(self.failures))
        super().__init__(f"GPS iteration {self.iteration}: no condition can go on ({detail})")

    def __reduce__(self):  # picklable across worker processes
        return (type(self), (self.iteration, self.failures))


def _one_line(text: object) -> str:
    return " ".join(part.strip() for part in str(text).splitlines() if part.strip())


def _describe(err: BaseException) -> str:
    """An exception as one line: its type and message."""
    return _one_line(f"{type(err).__name__}: {err}")


def _fatal(err: BaseException) -> bool:
    """An invalid setting (ConfigError) is not a per-condition failure."""
    from gps_idg.config import ConfigError

    return isinstance(err, ConfigError)


@dataclass(frozen=True)
class DisturbanceConfig:
    """The disturbance v and its penalty g, shared by the brittleness adversary and the game."""

    init_std: float = 1.0
    """Standard deviation of the first (zero-mean) adversary, in units of the disturbance scale."""
    max_disturbance: float = 10.0
    """Bound on |v_i| in units of the disturbance scale (0: unbounded). A physical limit on the
    worst case: unbounded torques at small gamma make the 0.01 s RK4 arm simulation diverge."""
    penalty: Literal["quadratic", "cosh"] = "quadratic"
    """g(v): 0.5 sum(wv v^2), or alpha^2 sum(cosh(wv v) - 1)."""
    penalty_weights: tuple[float, ...] = ()
    """wv of g; () uses the task's torque-cost weights (peg: torque_scale / PR2_GAINS)."""

    def __post_init__(self) -> None:
        require(self.init_std > 0, "init_std", f"must be > 0, got {self.init_std}")
        require(self.max_disturbance >= 0, "max_disturbance", f"must be >= 0, got {self.max_disturbance}")
        require(self.penalty in ("quadratic", "cosh"), "penalty",
                f"must be 'quadratic' or 'cosh', got {self.penalty!r}")
        require(all(w >= 0 for w in self.penalty_weights), "penalty_weights",
                f"must be >= 0, got {self.penalty_weights}")


@dataclass(frozen=True)
class GameConfig(DisturbanceConfig):
    """The adversary that robust MDGPS (mdgps_idg) plays against in its C-step."""

    gamma: float = 1.0
    """Penalty weight of the adversary's effort g(v) in the game's cost c - gamma g."""
    exploration_std: float = 0.3
    """Standard deviation of the adversary's exploration after each game C-step (same units)."""
    cstep: GameCStepConfig = GameCStepConfig()
    """Dual search of the game C-step (its adversary_covar is set from exploration_std)."""
    gamma_schedule: tuple[float, ...] = ()
    """gamma per iteration: iteration i plays gamma_schedule[min(i, len - 1)]; () plays `gamma`
    throughout. The game on the fitted dynamics has a saddle at a moderate gamma only once the
    local controllers stabilise the task, so a run can start against a negligible adversary
    (a large gamma) and lower it (docs/youbot_gps.md)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        require(self.gamma > 0, "gamma", f"must be > 0, got {self.gamma}")
        require(all(g > 0 for g in self.gamma_schedule), "gamma_schedule",
                f"must all be > 0, got {self.gamma_schedule}")
        require(self.exploration_std > 0, "exploration_std", f"must be > 0, got {self.exploration_std}")


@dataclass(frozen=True)
class GuardConfig:
    """The guarded step: a condition whose new samples diverge is rejected (docs/gps.md).

    A C-step can make a controller unstable on the real robot though the fitted model
    predicted an improvement. Its samples are then rejected: the condition's previous
    controller (the one that produced its last accepted samples) is restored, its step_mult
    set to the minimum, and the diverged samples kept out of the dynamics buffer, the cost
    expansion, the policy prior and the S-step (the last accepted samples stand in for them).
    """

    enabled: bool = True
    """Check every iteration after the first; False accepts every step."""
    max_clipped_share: float = 0.5
    """Reject when more than this share of the (sample, step) pairs had a command outside the
    actuator range (a controller fighting its torque limits)."""
    max_cost_ratio: float = 10.0
    """Reject when the mean sample cost, measured above the task cost's floor (its lower bound),
    exceeds this multiple of the last accepted one's (an increase by an order of magnitude);
    for a cost with no known floor, the increase over max(|last accepted|, 1)."""
    max_prediction_error_ratio: float = 100.0
    """Reject when the one-step prediction error of the last fitted dynamics on the new samples
    exceeds this multiple of its value on the last accepted samples (left out when unknown)."""

    def __post_init__(self) -> None:
        require(0 < self.max_clipped_share <= 1, "max_clipped_share",
                f"must lie in (0, 1], got {self.max_clipped_share}")
        require(self.max_cost_ratio > 1, "max_cost_ratio", f"must be > 1, got {self.max_cost_ratio}")
        require(self.max_prediction_error_ratio > 1, "max_prediction_error_ratio",
                f"must be > 1, got {self.max_prediction_error_ratio}")


def sample_faults(samples: sampling.Samples, cost: np.ndarray) -> list[str]:
    """[M] why each condition's samples cannot be learnt from ("" if they can): a simulation
    that diverged (the sampler's `Samples.diverged`: MuJoCo's warning), or non-finite states,
    actions or cost. Checked on every iteration's samples, whatever `GuardConfig` says."""
    M, N = samples.M, samples.N
    finite = np.isfinite(samples.X_all).all(axis=(1, 2, 3)) & np.isfinite(samples.U).all(axis=(1, 2, 3))
    if samples.V is not None and samples.V.size:
        finite &= np.isfinite(samples.V).all(axis=(1, 2, 3))
    gone = np.zeros((M, N), dtype=bool) if samples.diverged is None else np.asarray(samples.diverged, dtype=bool)
    reasons = [""] * M
    for m in range(M):
        if gone[m].any():
            reasons[m] = f"the simulation diverged in {int(gone[m].sum())} of {N} samples"
        elif not finite[m] or not np.isfinite(cost[m]):
            reasons[m] = "non-finite states or actions"
    return reasons


def diverged(samples: sampling.Samples, cost: np.ndarray, prediction_error: np.ndarray,
             accepted_cost: np.ndarray, accepted_prediction_error: np.ndarray,
             config: GuardConfig, floor: np.ndarray | None = None) -> tuple[np.ndarray, list[str]]:
    """Which conditions' new samples diverged, and why ([M] bool, [M] reasons, "" if accepted).

    Args:
      samples: the new rollouts [M, N, ...] (with `clipped`, the commands outside the range).
      cost: their mean total cost [M]; prediction_error: the one-step error [M] of the last
        fitted dynamics on them (NaN: unknown).
      accepted_cost, accepted_prediction_error: the same of the last accepted samples.
      floor: [M] the lower bound of each condition's total cost (NaN or None: unknown).
    """
    M = samples.M
    reasons = sample_faults(samples, cost)
    clipped = samples.clipped_share
    floor = np.full(M, np.nan) if floor is None else np.asarray(floor, dtype=float)
    with np.errstate(all="ignore"):
        cost_limit = np.where(
            np.isfinite(floor), floor + config.max_cost_ratio * (accepted_cost - floor),
            accepted_cost + (config.max_cost_ratio - 1.0) * np.maximum(np.abs(accepted_cost), 1.0))
        error_limit = config.max_prediction_error_ratio * accepted_prediction_error
    for m in range(M):
        if reasons[m]:
            pass
        elif clipped[m] > config.max_clipped_share:
            reasons[m] = f"commands outside the actuator range on {clipped[m]:.0%} of the steps"
        elif np.isfinite(cost_limit[m]) and cost[m] > cost_limit[m]:
            reasons[m] = f"sample cost {cost[m]:.4g} against {accepted_cost[m]:.4g} last accepted"
        elif np.isfinite(error_limit[m]) and np.isfinite(prediction_error[m]) and prediction_error[m] > error_limit[m]:
            reasons[m] = (f"dynamics prediction error {prediction_error[m]:.3g} against "
                          f"{accepted_prediction_error[m]:.3g} last accepted")
    return np.array([bool(r) for r in reasons]), reasons


@dataclass(frozen=True)
class GPSConfig:
    """Settings of the GPS loop (defaults: the peg-insertion MDGPS experiment)."""

    algorithm: Literal["traj_opt", "mdgps", "mdgps_idg"] = "mdgps"
    """`traj_opt` trains local controllers only; `mdgps` also distils a network policy;
    `mdgps_idg` is robust MDGPS, whose C-step is the two-player game against an adversary."""
    iterations: int = 12
    """GPS iterations."""
    num_samples: int = 5
    """Rollouts per condition per iteration (N)."""
    kl_step: float = 1.0
    """KL step per time step: epsilon = kl_step * step_mult * T."""
    init_step_mult: float = 1.0
    """Initial step multiplier of every condition."""
    init_eta: float = 1.0
    """Initial Lagrange multiplier of the dual search."""
    step: cstep_lib.StepSizeConfig = cstep_lib.StepSizeConfig()
    """The step-size rule on predicted versus actual improvement."""
    cstep: cstep_lib.CStepConfig = cstep_lib.CStepConfig()
    """The dual search on eta."""
    noise: NoiseConfig = NoiseConfig()
    """Exploration noise of the local controllers."""
    init_mode: Literal["lqr", "gaussian"] = "lqr"
    """Initial local controllers: `lqr` holds x0 by LQR on guessed double-integrator dynamics
    (needs dX >= 2 dU: the arm); `gaussian` is zero-mean noise of variance init.init_var."""
    init: InitLQRConfig = InitLQRConfig()
    """The initial LQR controller on guessed double-integrator dynamics (and init_var)."""
    init_gains: tuple[float, ...] = tuple(float(g) for g in 1.0 / PR2_GAINS)
    """Guessed acceleration per unit action of the double integrator (peg: 1 / PR2_GAINS)."""
    dynamics: DynamicsConfig = DynamicsConfig()
    """Learned dynamics and their GMM prior."""
    policy: PolicyNetConfig = PolicyNetConfig()
    """Network architecture of the global policy (mdgps)."""
    sstep: SStepConfig = SStepConfig()
    """S-step settings (mdgps)."""
    policy_prior: PolicyPriorConfig = PolicyPriorConfig(gmm=GMMPriorConfig(max_clusters=20))
    """Policy-linearisation prior (mdgps); at most 20 components, as in the original GPS peg
    experiment (the seed paper's 40 components are the dynamics prior's)."""
    evaluate_every: int = 1
    """Evaluate the noiseless controller (policy) every this many iterations (and at the end)."""
    eval_noisy_rollouts: int = 4
    """Noisy rollouts per condition at each evaluation, besides the noiseless one: the policy
    (or controller) with its own exploration noise, from a generator of its own (evaluation
    changes no training draw). Their success rate is reported next to the noiseless success."""
    guard: GuardConfig = GuardConfig()
    """The guarded step: rejecting a condition whose new samples diverge."""
    sstep_policy_states: bool = False
    """mdgps: the S-step also trains at the states of the network's own evaluation rollouts of
    the previous iteration (noiseless and noisy), with the local controllers' actions there as
    targets (DAgger-style: the network learns what to do where it actually goes)."""
    sstep_buffer: int = 1
    """mdgps: the S-step trains on the samples of the last this many iterations (the current
    local controllers' actions at their states); 1: this iteration's samples only."""
    sample_on_policy: bool = False
    """mdgps: from the second iteration on, take the rollouts from the network policy with its
    own (closed-form) noise instead of the local controllers (GPS's `sample_on_policy`);
    False: off-policy, the local controllers' rollouts (the peg default)."""
    game: GameConfig = GameConfig()
    """The adversary of the game C-step (mdgps_idg only)."""
    video_every: int = 4
    """Render the noiseless rollout of the policy (traj_opt: the local controller) on the first
    training condition every this many iterations and after the last, to TensorBoard
    (`gps/video`) and the run directory (`videos/iteration_<i>.mp4`); 0: no videos."""

    def __post_init__(self) -> None:
        require(self.iterations >= 1, "iterations", f"must be >= 1, got {self.iterations}")
        require(self.num_samples >= 2, "num_samples", f"must be >= 2, got {self.num_samples}")
        require(self.kl_step > 0, "kl_step", f"must be > 0, got {self.kl_step}")
        require(self.init_eta > 0, "init_eta", f"must be > 0, got {self.init_eta}")
        require(self.evaluate_every >= 1, "evaluate_every", f"must be >= 1, got {self.evaluate_every}")
        require(self.sstep_buffer >= 1, "sstep_buffer", f"must be >= 1, got {self.sstep_buffer}")
        require(self.video_every >= 0, "video_every", f"must be >= 0, got {self.video_every}")
        require(self.eval_noisy_rollouts >= 0, "eval_noisy_rollouts",
                f"must be >= 0, got {self.eval_noisy_rollouts}")
        require(not self.sample_on_policy or self.algorithm != "traj_opt", "sample_on_policy",
                "needs a network policy (algorithm mdgps or mdgps_idg)")
        require(all(g > 0 for g in self.init_gains), "init_gains", f"must be > 0, got {self.init_gains}")
        require(self.noise.scale >= 0, "noise.scale", f"must be >= 0, got {self.noise.scale}")
        lo, hi = self.step.min_step_mult, self.step.max_step_mult
        require(lo <= self.init_step_mult <= hi, "init_step_mult",
                f"must lie in [step.min_step_mult, step.max_step_mult] = [{lo}, {hi}]")


def disturbance_scale(task: TaskConfig, given: tuple[float, ...], dV: int) -> np.ndarray:
    """Per-dimension scale of v (N m): `given`, else the peg's joint torque scales PR2_GAINS, else ones."""
    from gps_idg.tasks import PegCostConfig

    if given:
        scale = np.asarray(given, dtype=float)
    elif isinstance(task.cost, PegCostConfig) and dV == PR2_GAINS.size:
        scale = PR2_GAINS.copy()
    else:
        scale = np.ones(dV)
    if scale.shape != (dV,):
        raise ValueError(f"disturbance scale must have {dV} entries, got {scale.shape}")
    return scale


# --------------------------------------------------------------------------------------------
# Cost expansion
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Quadratic:
    """A quadratic cost per condition, 0.5 z' Cm z + z' cv + cc with z = [x; w], w the input.

    Cm [M, T, dXW, dXW], cv [M, T, dXW], cc [M, T] for the running steps, and the final cost
    at x_T as (A [M, dX, dX], b [M, dX], c [M]).
    """

    Cm: np.ndarray
    cv: np.ndarray
    cc: np.ndarray
    A: np.ndarray
    b: np.ndarray
    c: np.ndarray


def _constant(l: np.ndarray, g: np.ndarray, H: np.ndarray, z: np.ndarray) -> np.ndarray:
    """cc = l - g'z + 0.5 z'Hz: the constant of the expansion about z in absolute coordinates."""
    Hz = (H @ z[..., None])[..., 0]
    return l + np.sum(z * (0.5 * Hz - g), axis=-1)


def expand_cost(run: costs_lib.CostDerivatives, fin: costs_lib.CostDerivatives,
                X_all: np.ndarray, W: np.ndarray) -> Quadratic:
    """Average over samples the second-order expansions of the cost around each sample.

    Args:
      run: running derivatives [M, N, T] w.r.t. (x, w) (the input w is u or v).
      fin: final derivatives [M, N] w.r.t. x_T.
      X_all: states [M, N, T + 1, dX]; W: inputs [M, N, T, dW].
    """
    X = X_all[..., :-1, :]
    Cm, cv = costs_lib.quadratic_form(run, X, W)
    z = np.concatenate([X, W], axis=-1)
    g = np.concatenate([run.lx, run.lu], axis=-1)
    cc = _constant(run.l, g, Cm, z)
    xT = X_all[..., -1, :]
    A, lx, l = fin.lxx, fin.lx, fin.l
    b = lx - np.einsum("...ij,...j->...i", A, xT)
    c = _constant(l, lx, A, xT)
    return Quadratic(Cm=Cm.mean(1), cv=cv.mean(1), cc=cc.mean(1), A=A.mean(1), b=b.mean(1), c=c.mean(1))


def fold_final_cost(q: Quadratic, dyn: LinearGaussianDynamics) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(Cm, cv, cc) with the final cost E[0.5 x_T'A x_T + b'x_T + c] folded into the last step.

    With x_T = F z_{T-1} + f + w, w ~ N(0, Sigma): the last step gains F'AF, F'(Af + b) and
    c + b'f + 0.5 f'Af + 0.5 tr(A Sigma). Exact for the linear-Gaussian model the C-step uses.
    """
    F, f, S = dyn.Fm[..., -1, :, :], dyn.fv[..., -1, :], dyn.dyn_covar[..., -1, :, :]
    Ft = np.swapaxes(F, -1, -2)
    Cm, cv, cc = q.Cm.copy(), q.cv.copy(), q.cc.copy()
    Cm[..., -1, :, :] += Ft @ q.A @ F
    cv[..., -1, :] += np.einsum("...ij,...j->...i", Ft, np.einsum("...ij,...j->...i", q.A, f) + q.b)
    cc[..., -1] += (q.c + np.einsum("...i,...i->...", q.b, f)
                    + 0.5 * np.einsum("...i,...ij,...j->...", f, q.A, f)
                    + 0.5 * np.einsum("...ij,...ji->...", q.A, S))
    return Cm, cv, cc


def substitute_adversary(dyn: LinearGaussianDynamics, Cm: np.ndarray, cv: np.ndarray, cc: np.ndarray,
                         adversary: LinearGaussianPolicy, dU: int):
    """Dynamics and cost over [x, u] with v = Kv x + kv substituted into those over [x, u, v].

    With z = [x; u; v] = Tm [x; u] + c0, Tm = [[I, 0], [0, I], [Kv, 0]], c0 = [0; 0; kv]:
    Fm' = Fm Tm, fv' = fv + Fm c0, Cm' = Tm' Cm Tm, cv' = Tm' (cv + Cm c0),
    cc' = cc + cv'c0 + 0.5 c0' Cm c0. (The adversary's exploration noise is left out.)
    """
    Kv, kv = adversary.K, adversary.k
    dV, dX = Kv.shape[-2:]
    dXU = dX + dU
    Tm = np.zeros(Kv.shape[:-2] + (dXU + dV, dXU))
    Tm[..., :dXU, :dXU] = np.eye(dXU)
    Tm[..., dXU:, :dX] = Kv
    c0 = np.concatenate([np.zeros(kv.shape[:-1] + (dXU,)), kv], axis=-1)
    Fm_xu, fv_xu, Cm_xu, cv_xu, Cc0 = cstep_lib.affine_substitution(Tm, c0, dyn.Fm, dyn.fv, Cm, cv)
    dyn_xu = LinearGaussianDynamics(Fm=Fm_xu, fv=fv_xu, dyn_covar=dyn.dyn_covar, x0mu=dyn.x0mu,
                                    x0sigma=dyn.x0sigma)
    cc_xu = cc + np.sum(cv * c0, axis=-1) + 0.5 * np.sum(c0 * Cc0, axis=-1)
    return dyn_xu, Cm_xu, cv_xu, cc_xu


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


# --------------------------------------------------------------------------------------------
# Local controllers: dynamics, step size and C-step over all conditions
# --------------------------------------------------------------------------------------------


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
            mu=np.stack([pick("mu", m, np.full((T, dXU), np.nan)) for m in range(self.M)]),
            sigma=np.stack([pick("sigma", m, np.full((T, dXU, dXU), np.nan)) for m in range(self.M)]),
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
            mu=np.stack([pick("mu", m, np.full((T, dZ), np.nan)) for m in M]),
            sigma=np.stack([pick("sigma", m, np.full((T, dZ, dZ), np.nan)) for m in M]),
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


_SAMPLE_FIELDS = ("X", "U", "V", "X_final", "noise", "v_noise", "clipped", "diverged")


def _accepted_state(acc: dict) -> dict:
    return {"samples": {k: getattr(acc["samples"], k) for k in _SAMPLE_FIELDS},
            "controllers": _policy_state(acc["controllers"]),
            "adversary": None if acc["adversary"] is None else _policy_state(acc["adversary"]),
            "cost": acc["cost"], "prediction_error": acc["prediction_error"]}


def _accepted_from(state: dict) -> dict:
    return {"samples": sampling.Samples(**state["samples"]),
            "controllers": _policy_from(state["controllers"]),
            "adversary": None if state["adversary"] is None else _policy_from(state["adversary"]),
            "cost": state["cost"], "prediction_error": state["prediction_error"]}


def _policy_state(p: LinearGaussianPolicy) -> dict:
    return {"K": p.K, "k": p.k, "pol_covar": p.pol_covar}


def _policy_from(s: dict) -> LinearGaussianPolicy:
    return LinearGaussianPolicy(s["K"], s["k"], s["pol_covar"])


def _dynamics_state(d: LinearGaussianDynamics) -> dict:
    return {"Fm": d.Fm, "fv": d.fv, "dyn_covar": d.dyn_covar, "x0mu": d.x0mu, "x0sigma": d.x0sigma}


_GMM_FITTED = ("weights_", "means_", "covariances_", "precisions_cholesky_", "precisions_",
               "converged_", "n_iter_", "lower_bound_")


def _mixture_state(mixture: Any) -> dict:
    """Everything a `GaussianMixturePrior` needs to continue exactly (arrays and numbers only)."""
    state = {"rng": _rng_state(mixture._rng), "points": int(mixture.points), "gmm": None}
    gmm = mixture.gmm
    if gmm is not None:
        state["gmm"] = {"params": {k: v for k, v in gmm.get_params().items()},
                        "fitted": {k: getattr(gmm, k) for k in _GMM_FITTED if hasattr(gmm, k)}}
    return state


def _load_mixture_state(mixture: Any, state: dict) -> None:
    from sklearn.mixture import GaussianMixture

    _set_rng_state(mixture._rng, state["rng"])
    mixture.points = int(state["points"])
    if state["gmm"] is None:
        mixture.gmm = None
        return
    gmm = GaussianMixture(**state["gmm"]["params"])
    for k, v in state["gmm"]["fitted"].items():
        setattr(gmm, k, v)
    mixture.gmm = gmm


def _model_state(model: DynamicsModel) -> dict:
    prior = model.prior
    return {"prior": None if prior is None else {"X": prior.X, "U": prior.U, "mixture": _mixture_state(prior.mixture)}}


def _load_model_state(model: DynamicsModel, state: dict) -> None:
    if state["prior"] is not None:
        model.prior.X, model.prior.U = state["prior"]["X"], state["prior"]["U"]
        _load_mixture_state(model.prior.mixture, state["prior"]["mixture"])


def _rng_state(rng: np.random.Generator) -> dict:
    return rng.bit_generator.state


def _set_rng_state(rng: np.random.Generator, state: dict) -> None:
    rng.bit_generator.state = state


# --------------------------------------------------------------------------------------------
# The GPS loop
# --------------------------------------------------------------------------------------------


def _mean_finite(values: np.ndarray) -> float:
    """The mean of the finite entries (NaN if none)."""
    values = np.asarray(values, dtype=float)
    finite = values[np.isfinite(values)]
    return float(finite.mean()) if finite.size else float("nan")


def _mean_metric(values: np.ndarray) -> float:
    return float(np.mean(values)) if np.size(values) else float("nan")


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
            self.penalty = costs_lib.DisturbancePenalty(gamma=config.game.gamma, form=config.game.penalty, wv=wv)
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
        mu = np.einsum("mtij,mntj->mnti", c.K, X) + c.k[:, None]
        prc = np.broadcast_to(c.inv_pol_covar[:, None], X.shape[:3] + (self.dU, self.dU))
        return mu, prc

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
            mu, prc = self._targets(X)
            seed = int(self.rng.integers(2**31))
            obs = self.observation(X)
        good = np.isfinite(X).all(axis=(-2, -1))  # [M, N'] rollouts to learn from
        if not good.all():  # a condition without accepted samples yet: its rollouts are NaN
            if not good.any():
                return {"losses/policy": float("nan"), "losses/policy_initial": float("nan")}
            obs, mu, prc = obs[good], mu[good], prc[good]
        res = self.policy.fit(obs, mu, prc, seed=seed, config=cfg)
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
                    pol_mu, pol_sig = self.policy.prob(obs[m])
                    lin = prior.fit(X[m], pol_mu, pol_sig)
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
        itr, cfg, times = self.iteration_index, self.config, {}
        start = tic = time.perf_counter()
        sampled_from = self.local.controllers
        on_policy = cfg.sample_on_policy and itr > 0  # the first policy is not trained yet
        rollout_policy = self.network_controller(self.observation) if on_policy else sampled_from
        samples = sampling.sample(self.envs, rollout_policy, cfg.num_samples, self.rng, cfg.noise,
                                  adversary=None if self.adversary is None else bounded(self.adversary, self.bound))
        W = np.concatenate([samples.U, samples.V], axis=-1) if self.game else samples.U
        with np.errstate(all="ignore"):
            raw_cost = self.total_cost(self.costs, samples).mean(axis=1)
        clipped_share = samples.clipped_share
        samples, rejected, reasons = self._guard(samples, W, raw_cost, sampled_from)
        if rejected.any():
            W = np.concatenate([samples.U, samples.V], axis=-1) if self.game else samples.U
            sampled_from = self.accepted["controllers"]
        times["sampling"], tic = time.perf_counter() - tic, time.perf_counter()

        logs = self.local.fit_dynamics(samples.X_all, W, keep=rejected)
        if not self.local.fitted.any():  # no condition has anything to go on from
            raise NoConditionLeftError(itr, [reasons[m] or self.local.failure[m] for m in range(self.M)])
        times["dynamics"], tic = time.perf_counter() - tic, time.perf_counter()

        if self.game:
            self.penalty = dataclasses.replace(self.penalty, gamma=self.game_gamma(itr))
        with np.errstate(invalid="ignore", over="ignore"):  # (NaN where a condition has no samples)
            run, fin = self._cost(self.costs, samples.X_all, samples.U, samples.V if self.game else None)
            quad = expand_cost(run, fin, samples.X_all, W)
            Cm, cv, cc = fold_final_cost(quad, self.local.dynamics)
        sample_cost = raw_cost  # of this iteration's own rollouts, rejected or not

        sstep_logs: dict[str, float] = {}
        times["sstep"] = 0.0
        if self.policy is not None:
            tic = time.perf_counter()
            if itr == 0:  # the first policy imitates the initial controllers
                sstep_logs = self._s_step(samples.X)
            reference = self._linearise_policy(samples.X)
            times["sstep"] += time.perf_counter() - tic
        else:
            reference = sampled_from

        tic = time.perf_counter()
        if self.game:  # the step-size rule on the closed loop with this iteration's adversary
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
        if rejected.any():  # the rejected conditions keep the controllers of their last accepted samples
            self.local.reject(rejected, self.accepted["controllers"])
            if self.game:
                self.adversary = _select(rejected, self.accepted["adversary"], self.adversary)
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
        self._log(record, times, logs, sstep_logs)
        self.history.append(_jsonable(record))
        self.iteration_index += 1
        return record

    def _log(self, record: dict, times: dict, logs: dict, sstep_logs: dict) -> None:
        if self.monitor is None:
            return
        itr = record["iteration"]
        scalars = {f"time/{k}": v for k, v in times.items()}
        scalars.update(logs)
        scalars.update(sstep_logs)
        scalars["cost/mean"] = record["cost_mean"]
        scalars["cstep/dual_iterations"] = float(np.mean(record["dual_iterations"]))
        for m in range(self.M):
            scalars[f"cost/condition_{m}"] = record["cost_per_condition"][m]
            scalars[f"cstep/kl_condition_{m}"] = record["kl"][m]
            scalars[f"cstep/epsilon_condition_{m}"] = record["epsilon"][m]
            scalars[f"cstep/eta_condition_{m}"] = record["eta"][m]
            scalars[f"cstep/step_mult_condition_{m}"] = record["step_mult"][m]
            if "predicted_improvement" in record:
                scalars[f"cost/predicted_improvement_{m}"] = record["predicted_improvement"][m]
                scalars[f"cost/actual_improvement_{m}"] = record["actual_improvement"][m]
        scalars["guard/rejected"] = float(np.sum(record["rejected"]))
        scalars["guard/clipped_share"] = float(np.mean(record["clipped_share"]))
        for m in range(self.M):
            scalars[f"guard/rejected_condition_{m}"] = float(record["rejected"][m])
        if "local_success" in record:
            scalars["eval/local_success_rate"] = float(np.mean(record["local_success"]))
        if "train_success_noisy" in record:
            scalars["eval/train_success_rate_noisy"] = float(np.mean(record["train_success_noisy"]))
        if "heldout_success_noisy" in record:
            scalars["eval/heldout_success_rate_noisy"] = _mean_metric(record["heldout_success_noisy"])
        if "train_success" in record:
            scalars["eval/train_success_rate"] = float(np.mean(record["train_success"]))
            scalars["eval/train_final_distance"] = float(np.mean(record["train_final_distance"]))
            for m in range(self.M):
                scalars[f"eval/final_distance_condition_{m}"] = record["train_final_distance"][m]
            if self.policy is not None:
                for m in range(self.M):
                    scalars[f"policy/cost_condition_{m}"] = record["train_cost"][m]
                scalars["policy/cost_mean"] = float(np.mean(record["train_cost"]))
        if "heldout_success" in record:
            scalars["eval/heldout_success_rate"] = _mean_metric(record["heldout_success"])
            scalars["eval/heldout_final_distance"] = _mean_metric(record["heldout_final_distance"])
        self.monitor.scalars({k: v for k, v in scalars.items() if v is not None}, itr)
        self.monitor.flush()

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


def condition_costs(cost_fns: Sequence[costs_lib.TrajectoryCost], X_all: np.ndarray, U: np.ndarray,
                    V: np.ndarray | None = None) -> tuple[costs_lib.CostDerivatives, costs_lib.CostDerivatives]:
    """Each condition's cost derivatives on its rollouts X_all [M, N, T+1, dX], U [M, N, T, dU]
    (and V), stacked to [M, N, T] (running) and [M, N] (final)."""
    parts = [fn(X_all[m], U[m], None if V is None else V[m]) for m, fn in enumerate(cost_fns)]
    return _stack_derivatives([p[0] for p in parts]), _stack_derivatives([p[1] for p in parts])


def total_costs(cost_fns: Sequence[costs_lib.TrajectoryCost], samples: sampling.Samples) -> np.ndarray:
    """Total task cost [M, N] of each rollout, with each condition's own cost."""
    X_all = samples.X_all
    return np.stack([fn.total(X_all[m], samples.U[m]) for m, fn in enumerate(cost_fns)])


def _stack_derivatives(parts: Sequence[costs_lib.CostDerivatives]) -> costs_lib.CostDerivatives:
    names = ("l", "lx", "lu", "lxx", "luu", "lux")
    return costs_lib.CostDerivatives(**{n: np.stack([getattr(p, n) for p in parts]) for n in names},
                                     dV=parts[0].dV)


def _cost_floor(cost_fn: Any, T: int) -> float:
    """The lower bound of a task cost over a whole episode, NaN where it is not known."""
    try:
        return float(cost_fn.minimum(T))
    except (ValueError, AttributeError):
        return float("nan")


def state_metrics(envs: Sequence[Any], X_all: np.ndarray) -> dict[str, np.ndarray]:
    """Task metrics of trajectories X_all [M, N, T + 1, dX]: distance [M, N], success [M, N]."""
    out = [env.metrics(X_all[m]) for m, env in enumerate(envs)]
    return {
        "distance": np.stack([np.asarray(o["distance"], dtype=float).reshape(-1) for o in out]),
        "success": np.stack([np.asarray(o["success"], dtype=bool).reshape(-1) for o in out]),
    }


def rollout_metrics(envs: Sequence[Any], samples: sampling.Samples) -> dict[str, np.ndarray]:
    """Task metrics of every rollout: distance [M, N] and success [M, N]."""
    return state_metrics(envs, samples.X_all)


def _merge_samples(mask: np.ndarray, a: sampling.Samples, b: sampling.Samples) -> sampling.Samples:
    """Per condition m: the rollouts of a where mask[m], else those of b."""
    def pick(x, y):
        if x is None or y is None:
            return None
        return np.where(np.reshape(mask, (-1,) + (1,) * (x.ndim - 1)), x, y)

    return sampling.Samples(X=pick(a.X, b.X), U=pick(a.U, b.U), V=pick(a.V, b.V),
                            X_final=pick(a.X_final, b.X_final), noise=pick(a.noise, b.noise),
                            v_noise=pick(a.v_noise, b.v_noise), clipped=pick(a.clipped, b.clipped),
                            diverged=pick(a.diverged, b.diverged))


def _metrics(envs: Sequence[Any], samples: sampling.Samples) -> dict[str, np.ndarray]:
    """Task metrics of the first rollout of each condition: distance [M] and success [M]."""
    return {k: v[:, 0] for k, v in state_metrics(envs, samples.X_all[:, :1]).items()}


def _jsonable(value: Any) -> Any:
    """numpy values as plain Python, NaN as None (valid JSON)."""
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


# --------------------------------------------------------------------------------------------
# The adversary of the brittleness test: GPS on the disturbance v against a frozen policy
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class AdversaryConfig(DisturbanceConfig):
    """Settings of the adversary stage (the seed paper's Algorithm 1, done as GPS on v)."""

    iterations: int = 11
    """GPS iterations of the adversary per gamma."""
    num_samples: int = 5
    """Rollouts per condition per iteration."""
    kl_step: float = 1.0
    """KL step per time step of the adversary's C-step."""
    disturbance_scale: tuple[float, ...] = ()
    """Per-dimension scale of v (N m); () uses the peg's joint torque scales PR2_GAINS (else ones)."""
    step: cstep_lib.StepSizeConfig = cstep_lib.StepSizeConfig()
    """Step-size rule of the adversary's KL bound."""
    cstep: cstep_lib.CStepConfig = cstep_lib.CStepConfig()
    """Dual search of the adversary's C-step."""
    noise: NoiseConfig = NoiseConfig()
    """Exploration noise of the adversary."""
    dynamics: DynamicsConfig = DynamicsConfig(prior=GMMPriorConfig(max_clusters=20))
    """Learned closed-loop dynamics x' ~ f(x, v) and their prior (20 components: the sweep trains
    11 gammas x 11 iterations; the protagonist's prior keeps the seed paper's 40)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        require(self.iterations >= 1, "iterations", f"must be >= 1, got {self.iterations}")
        require(self.num_samples >= 2, "num_samples", f"must be >= 2, got {self.num_samples}")
        require(self.kl_step > 0, "kl_step", f"must be > 0, got {self.kl_step}")
        require(all(s > 0 for s in self.disturbance_scale), "disturbance_scale",
                f"must be > 0, got {self.disturbance_scale}")
        require(self.noise.scale >= 0, "noise.scale", f"must be >= 0, got {self.noise.scale}")


def bounded(controller: LinearGaussianPolicy, bound: np.ndarray | None) -> Any:
    """The controller with its actions clipped to [-bound, bound] (as a sampler callable)."""
    if bound is None:
        return controller

    def act(t: int, x: np.ndarray, noise: np.ndarray | None) -> np.ndarray:
        return np.clip(controller.act(t, x, noise), -bound, bound)

    return act


def penalty_weights(task: TaskConfig, config: Any, dV: int) -> np.ndarray:
    """wv of the disturbance penalty g (`config.penalty_weights`, else weighted like the torque cost)."""
    from gps_idg.tasks import PR2_GAINS, PegCostConfig

    if config.penalty_weights:
        w = np.asarray(config.penalty_weights, dtype=float)
    elif isinstance(task.cost, PegCostConfig):
        w = task.cost.torque_scale / PR2_GAINS
    else:
        w = np.asarray(task.cost.control_weights, dtype=float)
    if w.shape != (dV,):
        raise ValueError(f"penalty weights must have {dV} entries, got {w.shape}")
    return w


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
        self.penalty = costs_lib.DisturbancePenalty(gamma=self.gamma, form=config.penalty, wv=wv)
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
