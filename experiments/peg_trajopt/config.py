"""Peg insertion with trajectory optimisation only (local linear-Gaussian controllers, no network)."""

from gps_idg.loop.configs import GPSConfig
from gps_idg.experiment import ExperimentConfig
from gps_idg.tasks import TaskConfig

CONFIG = ExperimentConfig(
    name="peg_trajopt",
    task=TaskConfig(env="peg_insertion", train_conditions=(0, 1, 2, 3)),
    gps=GPSConfig(algorithm="traj_opt", iterations=12, num_samples=5),
)
