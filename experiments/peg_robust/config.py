"""The headline experiment: train the peg-insertion policy with MDGPS, then measure its brittleness.

For each gamma of the seed paper's sweep (extended upward to 10 and 100, where the policy is
unaffected) an adversary, trained with GPS for 11 iterations, adds a disturbance torque v to the
frozen policy's torques and maximises the policy's cost minus gamma g(v), with
g(v) = 0.5 sum_i v_i^2 / PR2_GAINS_i: the torque cost's per-joint weighting without its 1e-3
scale. With the torque cost's own weights (1e-3 / PR2_GAINS) the same transition sits 1000x
higher, between gamma = 1e3 and 1e4 (docs/robustness.md).
"""

from gps_idg.loop.configs import AdversaryConfig, GPSConfig
from gps_idg.stages.robustness import PAPER_GAMMAS, RobustnessConfig
from gps_idg.experiment import ExperimentConfig
from gps_idg.maths.dynamics import DynamicsConfig
from gps_idg.maths.priors import GMMPriorConfig
from gps_idg.tasks import PR2_GAINS, TaskConfig

PENALTY_WEIGHTS = tuple(float(w) for w in 1.0 / PR2_GAINS)

CONFIG = ExperimentConfig(
    name="peg_robust",
    task=TaskConfig(env="peg_insertion", train_conditions=(0, 1, 2, 3), heldout_conditions=(4, 5, 6, 7)),
    gps=GPSConfig(algorithm="mdgps", iterations=12, num_samples=5),
    robustness=RobustnessConfig(
        gammas=PAPER_GAMMAS + (10.0, 100.0),
        # The adversary's mixture fits stop after 2 EM iterations, as the GPS loop's (the seed
        # study of docs/performance.md: gamma* and the adversaries' strength unchanged in
        # distribution, the sweep about a fifth faster); both peg sweeps alike.
        adversary=AdversaryConfig(iterations=11, penalty_weights=PENALTY_WEIGHTS,
                                  dynamics=DynamicsConfig(prior=GMMPriorConfig(max_clusters=20, max_iter=2))),
    ),
    workers=2,
)
