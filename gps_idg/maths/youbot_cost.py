"""The seed paper's youBot cost for iLQG / iDG, scaled for our model (docs/idg.md, "youBot costs")."""

from __future__ import annotations

import numpy as np

from gps_idg.maths.action_costs import CoshControlCost, DisturbancePenalty
from gps_idg.maths.costs import CostSum, TrajectoryCost
from gps_idg.maths.state_costs import SmoothAbsStateCost

__all__ = ["youbot_cost"]

YOUBOT_POSE_WEIGHTS = np.array([1.0, 1.0, 0.8])  # wx on (x, y, theta), the seed paper's
YOUBOT_POSE_ALPHA = 1e-4  # (m^2) smooth-abs constant, the seed paper's
YOUBOT_CONTROL_SCALE = 0.1  # (cost per step) alpha_u^2 of the cosh control cost; paper: 1e-8
YOUBOT_DISTURBANCE_SCALE = 1.0  # (cost per step) alpha_v^2 of the cosh disturbance penalty


def youbot_cost(
    goal_pose: np.ndarray,
    gamma: float | None = None,
    *,
    control_scale: float = YOUBOT_CONTROL_SCALE,
    disturbance_scale: float = YOUBOT_DISTURBANCE_SCALE,
) -> TrajectoryCost:
    """The seed paper's youBot cost, scaled for our model (docs/idg.md, "youBot costs").

    Running cost: sqrt(1e-4 + (q - q*)' diag([1, 1, 0.8]) (q - q*)) on the pose q = x[0:3],
    plus control_scale * sum_i (cosh(u_i) - 1), and for the game
    - gamma * disturbance_scale * sum_i (cosh(v_i) - 1). No final cost.

    Differences from the paper, and why: the cosh terms are per wheel (elementwise), because
    cosh(wu'u) with wu = [1, 1, 1, 1] has a rank-one Hessian and leaves the wheel-torque null
    space of B(theta)^T (u = [1, -1, 1, -1]) with zero curvature, so Q_uu is singular there; the
    scale alpha^2 = 1e-8 of the paper makes the control cost negligible against the distance
    summed over 150 steps, so it is 0.1 here (torques then stay near the +-2 N m bound); and the
    disturbance penalty has its own scale (1.0) so that gamma = 1.5 lies above the critical
    gamma of the linearised game around the iLQG solution (about 0.2-0.3; with the control's
    0.1 scale it would be about 2-3).

    Args:
      goal_pose: (x*, y*, theta*) [3] (m, m, rad).
      gamma: disturbance weight, or None for the one-player (iLQG) cost.
      control_scale, disturbance_scale: alpha_u^2 and alpha_v^2.
    """
    terms = [
        ("pose", SmoothAbsStateCost(np.asarray(goal_pose, dtype=float), YOUBOT_POSE_WEIGHTS,
                                    YOUBOT_POSE_ALPHA, (0, 1, 2)), 1.0),
        ("control", CoshControlCost(np.sqrt(control_scale), 1.0, elementwise=True), 1.0),
    ]
    if gamma is not None:
        terms.append(("disturbance", DisturbancePenalty(gamma, "cosh", 1.0,
                                                        np.sqrt(disturbance_scale), True), 1.0))
    return TrajectoryCost(CostSum(*terms))
