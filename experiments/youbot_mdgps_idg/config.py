"""Robust MDGPS on the youBot: the C-step is the two-player game against a wheel-torque adversary,
then the brittleness sweep of experiments/youbot_robust against the distilled policy.

Task, initial controllers, KL step and network as experiments/youbot_mdgps; the adversary of the
game adds v to the wheel torques, |v_i| <= 2 N m, penalised by gamma g(v), g = 0.5 sum(v^2).

gamma schedule (docs/youbot_gps.md): on the fitted dynamics the game has a saddle at a moderate
gamma only once the local controllers stabilise the base (against the open-loop initial
controllers even gamma = 10 leaves no bounded game within the KL bound). So the first 10
iterations play a negligible adversary (gamma = 1e4, numerically the single-player C-step), then
gamma falls to 2, the smallest value at which the game C-step still meets its KL bound on every
condition (from 1.7 down the dual search misses the bound, and at 1 the rollouts diverge).
Needs `GameConfig.gamma_schedule` in gps_idg/loop/configs.py.
"""

from gps_idg.loop.configs import AdversaryConfig, GameConfig, GPSConfig
from gps_idg.stages.robustness import RobustnessConfig
from gps_idg.experiment import ExperimentConfig
from gps_idg.maths.linear_gaussian import InitLQRConfig
from gps_idg.tasks import NavigationCostConfig, TaskConfig

TASK = TaskConfig(env="youbot", train_conditions=(0, 1, 2, 3), heldout_conditions=(4, 5),
                  cost=NavigationCostConfig(applied_control=True), goal_in_observation=True)

GAMMA_SCHEDULE = (1e4,) * 10 + (10.0, 5.0, 3.0, 2.5, 2.0)
"""gamma of the game per iteration; the last entry holds for the remaining iterations."""

GAME = GameConfig(gamma=2.0, gamma_schedule=GAMMA_SCHEDULE, penalty="quadratic", init_std=0.3,
                  exploration_std=0.1, max_disturbance=2.0)

GPS = GPSConfig(algorithm="mdgps_idg", iterations=18, num_samples=5, kl_step=0.1, init_mode="gaussian",
                init=InitLQRConfig(init_var=0.1), game=GAME)

GAMMAS = (0.1, 0.3, 0.5, 0.7, 1.0, 1.5, 2.0, 3.0, 10.0, 30.0)
"""The sweep of experiments/youbot_robust."""

ADVERSARY = AdversaryConfig(iterations=11, num_samples=5, kl_step=0.1, init_std=1.0, max_disturbance=2.0,
                            penalty="quadratic")

CONFIG = ExperimentConfig(
    name="youbot_mdgps_idg",
    task=TASK,
    gps=GPS,
    robustness=RobustnessConfig(gammas=GAMMAS, adversary=ADVERSARY, acceptance="absolute",
                                min_success=4),
    seed=0,
    workers=2,
)
