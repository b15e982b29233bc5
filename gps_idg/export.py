"""The trained network policy of a GPS run as two small files a user can take elsewhere.

At the end of every GPS stage with a network policy (`mdgps`, `mdgps_idg`) the run directory
gets:

- `policy.pt`: plain data, loadable with ``torch.load(path, weights_only=True)``: the network's
  ``state_dict`` (weights, the observation normaliser ``obs_mean`` / ``obs_std`` and the closed-
  form variance ``var``), its sizes and architecture (`PolicyNetConfig` as a dict), the
  observation map (whether the goal is appended), and the experiment, seed, iteration and task
  config (`TaskConfig` as a dict). `load_policy` rebuilds the `GaussianMLPPolicy` from it.
- `policy.ts`: TorchScript (``torch.jit.load``, no gps_idg import needed) of the mean action
  in float64: ``module(x)`` for a GPS state x [..., dX] returns the mean action [..., dU], the
  observation map included; a policy that reads the goal (youBot, ``goal_in_observation``) is
  called as ``module(x, goal)`` with goal [2] or [..., 2] (metres). ``module.var`` holds the
  diagonal action variance [dU]; actions outside the actuator range are clamped by the simulator.

The TorchScript module computes in float64 with the float32 weights converted exactly, so it
agrees with the network evaluated in float64 to rounding (the training-time ``act`` runs in
float32, ~1e-6 apart). docs/evaluate.md shows both in use.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

import torch
from torch import nn

__all__ = ["FORMAT", "policy_payload", "write_policy", "load_payload", "load_policy", "MeanAction",
           "script_policy"]

FORMAT = "gps_idg.policy/1"
"""The `format` entry of policy.pt (bumped when its layout changes)."""


class MeanAction(nn.Module):
    """The policy's mean action on GPS states, observation map included (float64).

    Args:
        linears: the MLP's Linear layers (ReLU between consecutive ones, none after the last).
        obs_mean, obs_std: the normaliser of the network's input [dO].
        var: diagonal action variance [dU].
        dX: GPS state size; goal_dim: size of the appended goal (0: none).
    """

    def __init__(self, linears: list[nn.Linear], obs_mean: torch.Tensor, obs_std: torch.Tensor,
                 var: torch.Tensor, dX: int, goal_dim: int):
        super().__init__()
        layers: list[nn.Module] = []
        for i, lin in enumerate(linears):
            copy = nn.Linear(lin.in_features, lin.out_features, dtype=torch.float64)
            with torch.no_grad():
                copy.weight.copy_(lin.weight.detach().double())
                copy.bias.copy_(lin.bias.detach().double())
            layers.append(copy)
            if i < len(linears) - 1:
                layers.append(nn.ReLU())
        self.net = nn.Sequential(*layers)
        self.net.requires_grad_(False)  # an inference module: outputs convert to numpy directly
        self.register_buffer("obs_mean", obs_mean.detach().double().clone())
        self.register_buffer("obs_std", obs_std.detach().double().clone())
        self.register_buffer("var", var.detach().double().clone())
        self.dX = int(dX)
        self.goal_dim = int(goal_dim)

    def forward(self, x: torch.Tensor, goal: Optional[torch.Tensor] = None) -> torch.Tensor:
        x = x.to(torch.float64)
        if x.shape[-1] != self.dX:
            raise ValueError(f"states must be [..., {self.dX}]")
        if self.goal_dim > 0:
            if goal is None:
                raise ValueError("this policy reads the goal: call it as module(x, goal)")
            lead: list[int] = list(x.shape[:-1])
            g = torch.broadcast_to(goal.to(torch.float64), lead + [self.goal_dim])
            x = torch.cat([x, g - x[..., : self.goal_dim]], dim=-1)
        return self.net((x - self.obs_mean) / self.obs_std)


def policy_payload(policy: Any, task: Any, *, experiment: str, seed: int, iteration: int,
                   algorithm: str) -> dict:
    """The plain-data content of policy.pt (tensors, numbers, strings, lists and dicts only)."""
    from gps_idg.config import to_dict

    return {
        "format": FORMAT,
        "experiment": str(experiment),
        "seed": int(seed),
        "iteration": int(iteration),
        "algorithm": str(algorithm),
        "env": str(task.env),
        "task": to_dict(task),
        "dX": int(policy.dX) - (2 if task.goal_in_observation else 0),
        "dO": int(policy.dX),
        "dU": int(policy.dU),
        "goal_dim": 2 if task.goal_in_observation else 0,
        "architecture": to_dict(policy.config),
        "state_dict": {k: v.detach().clone() for k, v in policy.state_dict().items()},
    }


def script_policy(policy: Any, dX: int, goal_dim: int) -> torch.jit.ScriptModule:
    """`MeanAction` of a `GaussianMLPPolicy`, scripted."""
    linears = [m for m in policy.net if isinstance(m, nn.Linear)]
    import warnings

    module = MeanAction(linears, policy.obs_mean, policy.obs_std, policy.var, dX, goal_dim)
    with warnings.catch_warnings():  # TorchScript is deprecated in favour of torch.export, which
        warnings.simplefilter("ignore", DeprecationWarning)  # cannot take the optional goal
        return torch.jit.script(module.eval())


def write_policy(run_dir: str | Path, policy: Any, task: Any, *, experiment: str, seed: int,
                 iteration: int, algorithm: str) -> tuple[Path, Path]:
    """Write policy.pt and policy.ts into `run_dir` (atomically); returns their paths."""
    from gps_idg.checkpoint import _atomic_replace

    run_dir = Path(run_dir)
    payload = policy_payload(policy, task, experiment=experiment, seed=seed, iteration=iteration,
                             algorithm=algorithm)
    pt, ts = run_dir / "policy.pt", run_dir / "policy.ts"
    _atomic_replace(pt, lambda handle: torch.save(payload, handle))
    scripted = script_policy(policy, payload["dX"], payload["goal_dim"])
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        _atomic_replace(ts, lambda handle: torch.jit.save(scripted, handle))
    return pt, ts


def load_payload(path: str | Path) -> dict:
    """policy.pt as written by `write_policy` (weights-only load; raises ValueError if it is not one)."""
    payload = torch.load(Path(path), map_location="cpu", weights_only=True)
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ValueError(f"{path} is not a gps_idg policy file (format {FORMAT})")
    return payload


def load_policy(path_or_payload: str | Path | dict) -> Any:
    """The `GaussianMLPPolicy` of a policy.pt (path or loaded payload), in eval mode."""
    from gps_idg.config import from_dict
    from gps_idg.policies.neural import GaussianMLPPolicy
    from gps_idg.policies.neural_config import PolicyNetConfig

    payload = path_or_payload if isinstance(path_or_payload, dict) else load_payload(path_or_payload)
    config = from_dict(PolicyNetConfig, payload["architecture"], "architecture")
    policy = GaussianMLPPolicy(payload["dO"], payload["dU"], config)
    policy.load_state_dict(payload["state_dict"])
    return policy.eval()
