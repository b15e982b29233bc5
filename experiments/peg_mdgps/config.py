"""Peg insertion with mirror-descent GPS: the protagonist of the brittleness test.

Settings of the original GPS peg experiment (docs/sources.md): 4 training
conditions (base offsets +-0.08 m), 12 iterations, 5 samples per condition, a 40-component
dynamics prior, a 42x42 ReLU network trained for 4000 steps per iteration.
"""

from gps_idg.loop.configs import GPSConfig
from gps_idg.experiment import ExperimentConfig
from gps_idg.tasks import TaskConfig

CONFIG = ExperimentConfig(
    name="peg_mdgps",
    task=TaskConfig(env="peg_insertion", train_conditions=(0, 1, 2, 3), heldout_conditions=(4, 5, 6, 7)),
    gps=GPSConfig(algorithm="mdgps", iterations=12, num_samples=5),
)
