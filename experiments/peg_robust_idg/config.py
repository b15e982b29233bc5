"""Robust GPS on the peg: MDGPS whose C-step is the two-player game (iDG on the fitted dynamics,
with the adversary's torque v as a second input), then the brittleness sweep of peg_robust.

The game's adversary pays gamma g(v) with the same g as the sweep's (0.5 sum v_i^2 / PR2_GAINS_i),
at a gamma where the MDGPS policy is already degraded, so the local controllers (and the network
distilled from them) learn to resist it.
"""

from gps_idg.loop.configs import AdversaryConfig, GameConfig, GPSConfig
from gps_idg.stages.robustness import PAPER_GAMMAS, RobustnessConfig
from gps_idg.experiment import ExperimentConfig
from gps_idg.maths.dynamics import DynamicsConfig
from gps_idg.maths.priors import GMMPriorConfig
from gps_idg.tasks import PR2_GAINS, TaskConfig

PENALTY_WEIGHTS = tuple(float(w) for w in 1.0 / PR2_GAINS)

CONFIG = ExperimentConfig(
    name="peg_robust_idg",
    task=TaskConfig(env="peg_insertion", train_conditions=(0, 1, 2, 3), heldout_conditions=(4, 5, 6, 7)),
    gps=GPSConfig(algorithm="mdgps_idg", iterations=12, num_samples=5,
                  game=GameConfig(gamma=10.0, penalty_weights=PENALTY_WEIGHTS)),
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
