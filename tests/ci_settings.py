"""CI-sized settings of the real experiment configs, shared by the tests that run them.

`sets(CI_GPS, CI_SWEEP, {"task.T": 16})` merges the dicts (later ones win) into `--set key=value`
arguments for `gps_idg.run` and `gps_idg.study`.
"""

from __future__ import annotations

from typing import Any, Mapping

CI_GPS: dict[str, Any] = {
    "task.T": 20,
    "task.heldout_conditions": (4,),
    "gps.iterations": 2,
    "gps.num_samples": 3,
    "gps.sstep.iterations": 150,
    "gps.dynamics.prior.max_clusters": 4,
    "gps.policy_prior.gmm.max_clusters": 4,
    "gps.video_every": 0,
}
"""A peg MDGPS run of a few seconds: short horizon, two iterations, small mixtures, no video."""

CI_SWEEP: dict[str, Any] = {
    "robustness.gammas": (1e-2, 1e2),
    "robustness.adversary.iterations": 1,
    "robustness.adversary.num_samples": 2,
    "robustness.adversary.dynamics.prior.max_clusters": 4,
}
"""A robustness sweep of two gammas with one adversary iteration each."""


def sets(*settings: Mapping[str, Any]) -> list[str]:
    """The merged settings as `--set key=value` arguments (values as Python literals)."""
    merged: dict[str, Any] = {}
    for s in settings:
        merged.update(s)
    out: list[str] = []
    for key, value in merged.items():
        out += ["--set", f"{key}={value!r}"]
    return out
