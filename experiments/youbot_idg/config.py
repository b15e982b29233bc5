"""youBot minimax iDG (the seed paper's second experiment): for both goals, iLQG and iDG over the
paper's gamma sweep {10, 5, 3, 1.5, 0.65, 0.1, 2e-3, 1e-5, 2e-5}, T = 150, then every controller
in closed loop against no disturbance, each gamma's trained adversary, and random disturbances
of the same energy. Tables and the differences from the paper: docs/youbot_results.md.
"""

from gps_idg.experiment import ExperimentConfig
from gps_idg.stages.trajopt import PAPER_GAMMAS, TrajOptStageConfig

CONFIG = ExperimentConfig(
    name="youbot_idg",
    trajopt=TrajOptStageConfig(solver="idg", goals=(0, 1), gammas=PAPER_GAMMAS),
    workers=2,
)
