"""The loop's state as arrays and numbers, for checkpoints (`GPS.state_dict`,
`LocalControllers.state_dict`): samples, controllers, dynamics, mixtures and random generators,
kept such that a resumed run continues bit for bit."""

from __future__ import annotations

from typing import Any

import numpy as np

from gps_idg import sampling
from gps_idg.maths.dynamics import DynamicsModel, LinearGaussianDynamics
from gps_idg.maths.linear_gaussian import LinearGaussianPolicy

__all__ = []


_SAMPLE_FIELDS = ("X", "U", "V", "X_final", "noise", "v_noise", "clipped", "diverged")


def _accepted_state(acc: dict) -> dict:
    return {"samples": {k: getattr(acc["samples"], k) for k in _SAMPLE_FIELDS},
            "controllers": _policy_state(acc["controllers"]),
            "adversary": None if acc["adversary"] is None else _policy_state(acc["adversary"]),
            "cost": acc["cost"], "prediction_error": acc["prediction_error"]}


def _accepted_from(state: dict) -> dict:
    return {"samples": sampling.Samples(**state["samples"]),
            "controllers": _policy_from(state["controllers"]),
            "adversary": None if state["adversary"] is None else _policy_from(state["adversary"]),
            "cost": state["cost"], "prediction_error": state["prediction_error"]}


def _policy_state(p: LinearGaussianPolicy) -> dict:
    return {"K": p.K, "k": p.k, "pol_covar": p.pol_covar}


def _policy_from(s: dict) -> LinearGaussianPolicy:
    return LinearGaussianPolicy(s["K"], s["k"], s["pol_covar"])


def _dynamics_state(d: LinearGaussianDynamics) -> dict:
    return {"Fm": d.Fm, "fv": d.fv, "dyn_covar": d.dyn_covar, "x0mu": d.x0mu, "x0sigma": d.x0sigma}


_GMM_FITTED = ("weights_", "means_", "covariances_", "precisions_cholesky_", "precisions_",
               "converged_", "n_iter_", "lower_bound_")


def _mixture_state(mixture: Any) -> dict:
    """Everything a `GaussianMixturePrior` needs to continue exactly (arrays and numbers only)."""
    state = {"rng": _rng_state(mixture._rng), "points": int(mixture.points), "gmm": None}
    gmm = mixture.gmm
    if gmm is not None:
        state["gmm"] = {"params": {k: v for k, v in gmm.get_params().items()},
                        "fitted": {k: getattr(gmm, k) for k in _GMM_FITTED if hasattr(gmm, k)}}
    return state


def _load_mixture_state(mixture: Any, state: dict) -> None:
    from sklearn.mixture import GaussianMixture

    _set_rng_state(mixture._rng, state["rng"])
    mixture.points = int(state["points"])
    if state["gmm"] is None:
        mixture.gmm = None
        return
    gmm = GaussianMixture(**state["gmm"]["params"])
    for k, v in state["gmm"]["fitted"].items():
        setattr(gmm, k, v)
    mixture.gmm = gmm


def _model_state(model: DynamicsModel) -> dict:
    prior = model.prior
    return {"prior": None if prior is None else {"X": prior.X, "U": prior.U, "mixture": _mixture_state(prior.mixture)}}


def _load_model_state(model: DynamicsModel, state: dict) -> None:
    if state["prior"] is not None:
        model.prior.X, model.prior.U = state["prior"]["X"], state["prior"]["U"]
        _load_mixture_state(model.prior.mixture, state["prior"]["mixture"])


def _rng_state(rng: np.random.Generator) -> dict:
    return rng.bit_generator.state


def _set_rng_state(rng: np.random.Generator, state: dict) -> None:
    rng.bit_generator.state = state
