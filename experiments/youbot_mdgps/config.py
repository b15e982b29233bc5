"""youBot navigation with mirror-descent GPS: a network policy that drives the base to its goal.

Learned dynamics only (the GMM-prior fit of the rollouts; the model-based iLQG / iDG runs of
docs/youbot_results.md differentiate the simulator instead). Four training goals, the far-left
and far-right corners of the paper plus the two near corners (conditions 0-3, 2.1 m from the
start), and two held-out goals, far-centre and left-centre (conditions 4 and 5, 1.8 m). The
network sees the state and the goal relative to the base (TaskConfig.goal_in_observation). The
cost is the paper's, scaled for our model (NavigationCostConfig, docs/idg.md "youBot costs"),
charged on the applied (clamped) wheel torques; no final cost; T = 150 steps of 0.1 s.

What differs from the peg experiment, and why (docs/youbot_gps.md):
- initial controllers: zero-mean Gaussian torques of variance 0.1 (N m)^2, no feedback (the
  LQR initialiser needs dX >= 2 dU); with 0.5 the 48 kg base ends tens of metres away;
- kl_step 0.1 (epsilon = 15 nats over the 150 steps at step_mult 1): with the peg's 1.0 the
  C-step spends the KL on a few steps and asks for torques far beyond the +-2 N m bound, where
  the fitted dynamics (clamped actuators) are wrong, and the rollouts diverge.
"""

from gps_idg.loop.configs import GPSConfig
from gps_idg.experiment import ExperimentConfig
from gps_idg.maths.linear_gaussian import InitLQRConfig
from gps_idg.tasks import NavigationCostConfig, TaskConfig

TASK = TaskConfig(env="youbot", train_conditions=(0, 1, 2, 3), heldout_conditions=(4, 5),
                  cost=NavigationCostConfig(applied_control=True), goal_in_observation=True)

GPS = GPSConfig(algorithm="mdgps", iterations=15, num_samples=5, kl_step=0.1, init_mode="gaussian",
                init=InitLQRConfig(init_var=0.1))

CONFIG = ExperimentConfig(name="youbot_mdgps", task=TASK, gps=GPS, seed=0, workers=2)
