"""The headline experiment: train the peg-insertion policy with MDGPS, then measure its brittleness.

For each gamma of the seed paper's sweep an adversary, trained with GPS for 11 iterations, adds a
disturbance torque v to the frozen policy's torques and maximises the policy's cost minus
gamma g(v), g(v) = 0.5 sum(wu v^2) weighted like the torque cost (docs/robustness.md).
"""

from gps_idg.algorithms.gps import AdversaryConfig, GPSConfig
from gps_idg.algorithms.robustness import PAPER_GAMMAS, RobustnessConfig
from gps_idg.experiment import ExperimentConfig
from gps_idg.tasks import TaskConfig

CONFIG = ExperimentConfig(
    name="peg_robust",
    task=TaskConfig(env="peg_insertion", train_conditions=(0, 1, 2, 3), heldout_conditions=(4, 5, 6, 7)),
    gps=GPSConfig(algorithm="mdgps", iterations=12, num_samples=5),
    robustness=RobustnessConfig(gammas=PAPER_GAMMAS, adversary=AdversaryConfig(iterations=11)),
    workers=2,
)
