"""Task settings of an experiment: which environment and conditions, its cost, the policy's input.

The environments (`gps_idg.envs`) know the physics; this module holds what an experiment chooses
on top of them: the training and held-out conditions, the horizon, the cost of the task in the
seed paper's form, and the observation the network policy reads.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from gps_idg.maths import costs
from gps_idg.maths.action_costs import CoshControlCost, TorqueCost
from gps_idg.maths.state_costs import SmoothAbsStateCost, StateEndEffectorCost, StateQuadraticCost
from gps_idg.config import require

__all__ = [
    "PR2_GAINS",
    "TaskConfig",
    "PegCostConfig",
    "NavigationCostConfig",
    "AppliedControlCost",
    "make_envs",
    "build_cost",
    "Observation",
]

PR2_GAINS = np.array([3.09, 1.08, 0.393, 0.674, 0.111, 0.152, 0.098])
"""Torque scales of the PR2 arm's joints (N m per unit of the original controller's output)."""


@dataclass(frozen=True)
class PegCostConfig:
    """The peg-insertion cost of the original GPS experiment (docs/tasks.md)."""

    torque_scale: float = 1e-3
    """Torque cost 0.5 sum(wu u^2) with wu = torque_scale / PR2_GAINS."""
    ee_weights: tuple[float, ...] = (2.0, 2.0, 1.0, 2.0, 2.0, 1.0)
    """wp: weights of the six end-effector coordinates (peg bottom xyz, peg top xyz)."""
    l1: float = 0.1
    """Weight of the log term 0.5 l1 log(alpha + sum(wp d^2)) of the every-step term."""
    l2: float = 10.0
    """Weight of the quadratic term 0.5 l2 sum(wp d^2) of the every-step term."""
    alpha: float = 1e-5
    """Curvature constant of the log term (m^2)."""
    final_l1: float = 1.0
    """l1 of the final-step-only end-effector term."""
    final_l2: float = 0.0
    """l2 of the final-step-only end-effector term."""
    final_weight_multiplier: float = 10.0
    """The final-only term uses wp times this."""

    def __post_init__(self) -> None:
        require(len(self.ee_weights) == 6, "ee_weights", f"needs 6 entries, got {len(self.ee_weights)}")
        require(self.alpha > 0, "alpha", f"must be > 0, got {self.alpha}")
        require(self.torque_scale >= 0, "torque_scale", f"must be >= 0, got {self.torque_scale}")
        require(all(w >= 0 for w in self.ee_weights), "ee_weights", f"must be >= 0, got {self.ee_weights}")
        for name in ("l1", "l2", "final_l1", "final_l2", "final_weight_multiplier"):
            value = getattr(self, name)
            require(value >= 0, name, f"must be >= 0, got {value}")


@dataclass(frozen=True)
class NavigationCostConfig:
    """The youBot cost of the seed paper, scaled for our model (docs/idg.md, "youBot costs"):
    sqrt(alpha + dq' diag(wx) dq) on the pose plus alpha_u^2 sum_i (cosh(wu_i u_i) - 1)."""

    state_weights: tuple[float, float, float] = (1.0, 1.0, 0.8)
    """wx on the pose error [x, y, theta]."""
    state_alpha: float = 1e-4
    """alpha of sqrt(alpha + dq' diag(wx) dq) (m^2)."""
    velocity_weight: float = 0.0
    """Optional quadratic weight on the base velocities (0 in the paper)."""
    control_alpha: float = 0.1**0.5
    """alpha_u of the control cost (the paper's 1e-4 makes it negligible in our model)."""
    control_weights: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0)
    """wu of the cosh control cost."""
    control_elementwise: bool = True
    """Per-wheel cosh terms (the paper's cosh(wu'u) has a rank-one Hessian: Q_uu is singular
    along the wheel torques that produce no force)."""
    final_multiplier: float = 0.0
    """Weight of the pose cost at the final state x_T (0: running cost only, as the paper)."""
    applied_control: bool = False
    """Charge the control cost on the applied torque clip(u, action bounds) (MuJoCo clamps the
    wheel torques to +-2 N m) instead of on the commanded u. A network policy's output is not
    bounded, and far from its training states it commands torques whose cosh overflows; with
    this the cost stays that of what the wheels deliver (its u-derivatives are zero where u is
    clamped). The iLQG / iDG solutions stay inside the bounds, where both costs agree."""

    def __post_init__(self) -> None:
        require(self.state_alpha > 0, "state_alpha", f"must be > 0, got {self.state_alpha}")
        require(self.control_alpha > 0, "control_alpha", f"must be > 0, got {self.control_alpha}")
        require(self.final_multiplier >= 0, "final_multiplier", f"must be >= 0, got {self.final_multiplier}")
        require(all(w >= 0 for w in self.state_weights), "state_weights", f"must be >= 0, got {self.state_weights}")
        require(self.velocity_weight >= 0, "velocity_weight", f"must be >= 0, got {self.velocity_weight}")
        require(all(w > 0 for w in self.control_weights), "control_weights",
                f"must be > 0, got {self.control_weights}")


@dataclass(frozen=True)
class TaskConfig:
    """Which environment, which conditions, which horizon and cost."""

    env: str = "peg_insertion"
    """Registered environment name (`gps_idg.envs.names()`)."""
    train_conditions: tuple[int, ...] = (0, 1, 2, 3)
    """Condition indices trained on."""
    heldout_conditions: tuple[int, ...] = ()
    """Condition indices only evaluated (generalisation)."""
    T: int = 0
    """Horizon in control steps; 0 uses the task's own (peg 100, youBot 150)."""
    cost: PegCostConfig | NavigationCostConfig = PegCostConfig()
    """The task cost c(x, u)."""
    goal_in_observation: bool = False
    """Append the goal's position relative to the base to the policy's input (youBot)."""

    def __post_init__(self) -> None:
        require(isinstance(self.env, str) and bool(self.env), "env", f"must name an environment, got {self.env!r}")
        require(len(self.train_conditions) > 0, "train_conditions", "needs at least one condition")
        for name in ("train_conditions", "heldout_conditions"):
            given = getattr(self, name)
            require(all(c >= 0 for c in given), name, f"must be condition indices >= 0, got {given}")
            twice = sorted({c for c in given if given.count(c) > 1})
            require(not twice, name, f"lists condition {twice[0] if len(twice) == 1 else twice} twice" if twice else "")
        require(self.T >= 0, "T", f"must be >= 0, got {self.T}")
        overlap = set(self.train_conditions) & set(self.heldout_conditions)
        require(not overlap, "heldout_conditions", f"overlaps the training conditions: {sorted(overlap)}")


def make_envs(task: TaskConfig, conditions: Sequence[int], seed: int) -> list[Any]:
    """One environment per condition (each seeded from `seed` and its index)."""
    from gps_idg import envs

    if task.env not in envs.names():
        from gps_idg.config import ConfigError

        raise ConfigError("task.env", f"unknown environment {task.env!r} (known: {envs.names()})")
    options = {"T": task.T} if task.T else {}
    return [envs.make(task.env, condition=int(c), seed=seed + i, **options) for i, c in enumerate(conditions)]


def _peg_cost(cfg: PegCostConfig, env: Any) -> costs.TrajectoryCost:
    wu = cfg.torque_scale / PR2_GAINS
    target = np.asarray(env.ee_target, dtype=float)
    wp = np.asarray(cfg.ee_weights, dtype=float)
    index = tuple(range(env.dX))[env.ee_slice]
    ee = StateEndEffectorCost(target=target, wp=wp, l1=cfg.l1, l2=cfg.l2, alpha=cfg.alpha, index=index)
    ee_final = StateEndEffectorCost(target=target, wp=wp * cfg.final_weight_multiplier,
                                    l1=cfg.final_l1, l2=cfg.final_l2, alpha=cfg.alpha, index=index)
    running = costs.CostSum(("torque", TorqueCost(wu=wu), 1.0), ("ee", ee, 1.0))
    final = costs.CostSum(("ee", ee, 1.0), ("ee_final", ee_final, 1.0))
    return costs.TrajectoryCost(running=running, final=final)


@dataclass(frozen=True, eq=False)
class AppliedControlCost(costs.CostTerm):
    """A control term charged on the applied action clip(u, low, high).

    l(x, clip(u)) with its derivatives: the u-derivatives (gradient, Hessian rows and columns,
    mixed block) of every entry outside [low, high] are zero, which is the exact derivative of
    the clipped cost away from the bounds. Terms on v are left as they are.
    """

    term: costs.CostTerm
    """The control term (acting on u)."""
    low: np.ndarray
    """Lower action bounds [dU]."""
    high: np.ndarray
    """Upper action bounds [dU]."""

    def __call__(self, x, u, v=None):
        u = np.asarray(u, dtype=float)
        out = self.term(x, np.clip(u, self.low, self.high), v)
        inside = ((u >= self.low) & (u <= self.high)).astype(float)  # [..., T, dU]
        ones = np.ones(inside.shape[:-1] + (out.lu.shape[-1] - inside.shape[-1],))  # the v entries
        w = np.concatenate([inside, ones], axis=-1)  # [..., T, dW]
        return costs.CostDerivatives(out.l, out.lx, out.lu * w, out.lxx,
                                     out.luu * w[..., :, None] * w[..., None, :], out.lux * w[..., :, None],
                                     out.dV)

    def minimum(self) -> float:
        """The wrapped term's minimum (a control term's minimum, at u = 0, lies inside the bounds)."""
        return self.term.minimum()


def _navigation_cost(cfg: NavigationCostConfig, env: Any) -> costs.TrajectoryCost:
    goal = np.asarray(env.goal, dtype=float)
    pose = SmoothAbsStateCost(target=goal, wx=np.asarray(cfg.state_weights), alpha=cfg.state_alpha,
                              index=(0, 1, 2))
    control = CoshControlCost(alpha=cfg.control_alpha, wu=np.asarray(cfg.control_weights),
                              elementwise=cfg.control_elementwise)
    if cfg.applied_control:
        spec = env.action_spec()
        control = AppliedControlCost(control, np.asarray(spec.minimum, dtype=float),
                                     np.asarray(spec.maximum, dtype=float))
    running = [("pose", pose, 1.0), ("control", control, 1.0)]
    final = [("pose", pose, cfg.final_multiplier)] if cfg.final_multiplier > 0 else []
    if cfg.velocity_weight > 0:
        vel = StateQuadraticCost(target=np.zeros(3), wx=cfg.velocity_weight, index=(3, 4, 5))
        running.append(("velocity", vel, 1.0))
        if cfg.final_multiplier > 0:
            final.append(("velocity", vel, cfg.final_multiplier))
    return costs.TrajectoryCost(running=costs.CostSum(*running), final=costs.CostSum(*final))


def build_cost(task: TaskConfig, env: Any) -> costs.TrajectoryCost:
    """The task cost c(x, u) of one condition's environment."""
    if isinstance(task.cost, PegCostConfig):
        return _peg_cost(task.cost, env)
    return _navigation_cost(task.cost, env)


@dataclass(frozen=True)
class Observation:
    """The network policy's input: the state, optionally with the goal relative to the base.

    `goals` [M, 2] holds one goal per condition (youBot); `__call__(X [M, ..., dX])` returns
    [M, ..., dO].
    """

    dX: int
    goals: np.ndarray | None = None

    @property
    def dO(self) -> int:
        return self.dX + (0 if self.goals is None else self.goals.shape[-1])

    def __call__(self, X: np.ndarray) -> np.ndarray:
        if self.goals is None:
            return X
        M = X.shape[0]
        goals = self.goals.reshape((M,) + (1,) * (X.ndim - 2) + (-1,))
        rel = goals - X[..., : goals.shape[-1]]
        return np.concatenate([X, rel], axis=-1)

    def jacobian(self) -> np.ndarray:
        """d obs / d x [dO, dX] (the map is linear)."""
        J = np.eye(self.dX)
        if self.goals is None:
            return J
        k = self.goals.shape[-1]
        rel = np.zeros((k, self.dX))
        rel[:, :k] = -np.eye(k)
        return np.vstack([J, rel])

    @staticmethod
    def for_envs(task: TaskConfig, envs_: Sequence[Any]) -> "Observation":
        dX = envs_[0].dX
        if not task.goal_in_observation:
            return Observation(dX)
        return Observation(dX, np.stack([np.asarray(e.goal, dtype=float)[:2] for e in envs_]))
