"""gps_idg: guided policy search and minimax iterative dynamic games on MuJoCo robots."""

__version__ = "0.1.0"
