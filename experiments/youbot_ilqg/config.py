"""youBot iLQG (the seed paper's baseline): drive the mecanum base to the far-left and far-right
goals with the paper's costs (scaled for our model, docs/youbot_results.md), T = 150, and
evaluate the feedback controller in closed loop without disturbance.

The comparison of iLQG with iDG under the trained adversaries is in experiments/youbot_idg
(which runs this same iLQG baseline per goal).
"""

from gps_idg.experiment import ExperimentConfig
from gps_idg.stages.trajopt import TrajOptStageConfig

CONFIG = ExperimentConfig(
    name="youbot_ilqg",
    trajopt=TrajOptStageConfig(solver="ilqg", goals=(0, 1)),
)
