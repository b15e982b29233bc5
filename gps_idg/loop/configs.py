"""Settings of the GPS loop and of the brittleness adversary, and nothing else.

`GPSConfig` (with `GuardConfig` and the game's `GameConfig`) configures `gps_idg.loop.gps.GPS`;
`AdversaryConfig` configures `gps_idg.loop.adversary.Adversary`; both share the disturbance's
`DisturbanceConfig`. An experiment's config.py imports these classes, so this module and what it
imports stay light: no torch, scikit-learn or numba (tests/test_layout.py checks it), and loading
a config takes a fraction of a second.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from gps_idg.config import require
from gps_idg.maths import cstep as cstep_lib
from gps_idg.maths.dynamics import DynamicsConfig
from gps_idg.maths.priors import GMMPriorConfig
from gps_idg.maths.game_cstep import GameCStepConfig
from gps_idg.maths.linear_gaussian import InitLQRConfig
from gps_idg.policies.neural_config import PolicyNetConfig, SStepConfig
from gps_idg.policies.prior import PolicyPriorConfig
from gps_idg.sampling import NoiseConfig
from gps_idg.tasks import PR2_GAINS

__all__ = ["DisturbanceConfig", "GameConfig", "GuardConfig", "GPSConfig", "AdversaryConfig"]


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
    dynamics: DynamicsConfig = DynamicsConfig(prior=GMMPriorConfig(max_iter=2))
    """Learned dynamics and their GMM prior. At most 2 EM iterations per fit (the mixture's own
    default is 5): the warm start carries EM on from the last GPS iteration. On the peg the
    four fits of an iteration take half the time, and over seeds 0-9 of experiments/peg_mdgps
    the learning curves stayed the same in distribution (docs/performance.md)."""
    policy: PolicyNetConfig = PolicyNetConfig()
    """Network architecture of the global policy (mdgps)."""
    sstep: SStepConfig = SStepConfig()
    """S-step settings (mdgps)."""
    policy_prior: PolicyPriorConfig = PolicyPriorConfig(gmm=GMMPriorConfig(max_clusters=20, max_iter=2))
    """Policy-linearisation prior (mdgps); at most 20 components, as in the original GPS peg
    experiment (the seed paper's 40 components are the dynamics prior's), and at most 2 EM
    iterations per warm-started fit, as the dynamics prior."""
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
