"""The brittleness test of the youBot MDGPS policy: an adversary on the wheel torques per gamma.

The policy is trained in the same run with the settings of experiments/youbot_mdgps (same task,
same GPS settings, same seed, hence the same policy). Then, for each gamma, an adversary trained
with GPS for 11 iterations adds disturbance torques v to the policy's wheel torques and maximises
the policy's cost minus gamma g(v), g(v) = 0.5 sum(v^2) (weights: the control weights, ones).

Adversary settings, and why (docs/youbot_gps.md):
- |v_i| <= 2 N m (max_disturbance, in units of the disturbance scale, 1 N m for the youBot):
  the motors' own range. Unbounded, the adversary at small gamma pushes the base hundreds of
  metres, and its objective is then dominated by its own runaway;
- kl_step 0.1 (the peg's 1.0 makes the adversary overshoot), and an initial standard deviation
  of 1 N m: a brittleness test should search hard (with 0.3 N m the adversary finds the
  policy's weak spots only at smaller gammas, and gamma* comes out 0.8 instead of 1.5);
- acceptance: the policy reaches its goal (final distance < 0.1 m) on all 4 training goals
  (the absolute rule, as the results in docs/youbot_gps.md were measured; with the evaluation
  rollouts every rollout of every goal must reach it).
The gammas bracket the transition: at 30 the policy is unaffected, at 0.1 it fails.
"""

from gps_idg.loop.configs import AdversaryConfig, GPSConfig
from gps_idg.stages.robustness import RobustnessConfig
from gps_idg.experiment import ExperimentConfig
from gps_idg.maths.linear_gaussian import InitLQRConfig
from gps_idg.tasks import NavigationCostConfig, TaskConfig

TASK = TaskConfig(env="youbot", train_conditions=(0, 1, 2, 3), heldout_conditions=(4, 5),
                  cost=NavigationCostConfig(applied_control=True), goal_in_observation=True)

GPS = GPSConfig(algorithm="mdgps", iterations=15, num_samples=5, kl_step=0.1, init_mode="gaussian",
                init=InitLQRConfig(init_var=0.1))

GAMMAS = (0.1, 0.3, 0.5, 0.7, 1.0, 1.5, 2.0, 3.0, 10.0, 30.0)

ADVERSARY = AdversaryConfig(iterations=11, num_samples=5, kl_step=0.1, init_std=1.0, max_disturbance=2.0,
                            penalty="quadratic")

CONFIG = ExperimentConfig(
    name="youbot_robust",
    task=TASK,
    gps=GPS,
    robustness=RobustnessConfig(gammas=GAMMAS, adversary=ADVERSARY, acceptance="absolute",
                                min_success=4),
    seed=0,
    workers=2,
)
