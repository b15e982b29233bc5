"""Settings of the network policy and its S-step (`gps_idg.policies.neural`), without torch.

An experiment's config (`GPSConfig.policy`, `GPSConfig.sstep`) holds these; keeping them apart
from the network keeps loading a config free of torch (tests/test_layout.py).
"""

from __future__ import annotations

from dataclasses import dataclass

from gps_idg.errors import require

__all__ = ["PolicyNetConfig", "SStepConfig"]


@dataclass(frozen=True)
class PolicyNetConfig:
    """Architecture and initial variance of the Gaussian MLP policy."""

    hidden: tuple[int, ...] = (42, 42)
    """Sizes of the hidden ReLU layers."""
    init_var: float = 0.1
    """Action variance before the first S-step (GPS's ``init_var``)."""
    num_threads: int = 1
    """torch intra-op threads in ``act`` and ``prob`` (restored afterwards; 0 leaves the setting
    alone). One thread: 0.75 ms for 2000 states here; two threads on the shared 2-core machine:
    65 ms."""

    def __post_init__(self) -> None:
        require(all(isinstance(h, int) and h >= 1 for h in self.hidden), "hidden",
                f"must be layer sizes >= 1, got {self.hidden}")
        require(self.init_var > 0, "init_var", f"must be > 0, got {self.init_var}")
        require(self.num_threads >= 0, "num_threads", f"must be >= 0, got {self.num_threads}")


@dataclass(frozen=True)
class SStepConfig:
    """Training of the policy in one S-step (GPS's policy_opt values for the peg)."""

    iterations: int = 4000
    """Adam steps per S-step."""
    batch_size: int = 25
    """Samples per minibatch."""
    lr: float = 1e-3
    """Adam learning rate (fixed)."""
    weight_decay: float = 0.005
    """L2 coefficient on all parameters (Adam's weight_decay: adds weight_decay * theta to the
    gradient)."""
    ent_reg: float = 0.0
    """Entropy regulariser of the closed-form variance."""
    num_threads: int = 1
    """torch intra-op threads while training (1 is fastest for this tiny network); restored
    afterwards. 0 leaves the setting alone."""
    loss_every: int = 100
    """Record the mean minibatch loss over every this many steps in ``SStepResult.losses``."""
    backend: str = "compiled"
    """How the training loop runs: ``"compiled"`` (the whole loop in one numba kernel,
    ``gps_idg.maths.kernels.mlp``; about 7x faster at the peg's size) or ``"torch"`` (PyTorch
    operators step by step: the hand-written gradients and the fused Adam). The two agree to
    float32 rounding."""

    def __post_init__(self) -> None:
        require(self.iterations >= 1, "iterations", f"must be >= 1, got {self.iterations}")
        require(self.batch_size >= 1, "batch_size", f"must be >= 1, got {self.batch_size}")
        require(self.lr > 0, "lr", f"must be > 0, got {self.lr}")
        require(self.weight_decay >= 0, "weight_decay", f"must be >= 0, got {self.weight_decay}")
        require(self.ent_reg >= 0, "ent_reg", f"must be >= 0, got {self.ent_reg}")
        require(self.num_threads >= 0, "num_threads", f"must be >= 0, got {self.num_threads}")
        require(self.loss_every >= 1, "loss_every", f"must be >= 1, got {self.loss_every}")
        require(self.backend in ("compiled", "torch"), "backend",
                f"must be 'compiled' or 'torch', got {self.backend!r}")
