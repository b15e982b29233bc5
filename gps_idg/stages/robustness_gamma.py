"""One gamma of the robustness sweep: the adversary trained against the frozen policy, and the
evaluations of that policy with and without attack.

A payload (a dict, picklable: the sweep sends it to a worker process) carries the task, the
adversary's settings, the seed, the policy network's config and weights and the evaluation
settings. `run_gamma` trains one gamma's adversaries (`gps_idg.loop.adversary.Adversary`) and
evaluates the policy under the best of them; `evaluate_nominal` evaluates it without any
disturbance; both evaluate over one noiseless and several noisy rollouts per condition
(`evaluate_rollouts`, common random numbers). `FAULT_ENV` injects faults for the tests.
"""

from __future__ import annotations

import contextlib
import math
import os
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
from threadpoolctl import threadpool_limits

from gps_idg import checkpoint
from gps_idg.sampling import NoiseConfig

__all__ = ["sweep_payload", "run_gamma", "evaluate_nominal", "evaluate_rollouts", "FAULT_ENV", "EVAL_STREAM"]

def sweep_payload(config: Any, gps: Any) -> dict:
    """The payload of an experiment's sweep (`run_gamma` adds `gamma` and `attempt`): its name,
    task, adversary settings, seed, evaluation settings and the policy network to attack, from
    `robustness.policy_checkpoint` or else the GPS stage that just trained it (`gps`)."""
    from gps_idg.policies.neural_config import PolicyNetConfig

    rob = config.robustness
    if rob.policy_checkpoint:
        policy_state = _load_policy_state(rob.policy_checkpoint)
    elif gps is not None and gps.policy is not None:
        policy_state = {k: v.clone() for k, v in gps.policy.state_dict().items()}
    else:
        raise ValueError("robustness needs a network policy: an mdgps stage or robustness.policy_checkpoint")
    policy_config = config.gps.policy if config.gps is not None else PolicyNetConfig()
    return {"name": config.name, "task": config.task, "adversary": rob.adversary, "seed": config.seed,
            "policy_config": policy_config, "policy_state": policy_state,
            "evaluation": (rob.eval_rollouts, rob.eval_noise)}


EVAL_STREAM = 4
"""Stream index of the evaluation noise: np.random.default_rng([seed, EVAL_STREAM]) (the
adversary's own draws use stream 2, the GPS stage's noisy evaluation [seed, 3, iteration])."""


def evaluate_rollouts(envs: Sequence[Any], cost_fns: Sequence[Any], policy_act: Callable,
                      adversary_act: Callable | None, rollouts: int, noise: NoiseConfig,
                      action_scale: np.ndarray, seed: int) -> dict[str, list]:
    """The policy (under an attack, or none) over one noiseless and ``rollouts`` noisy
    rollouts per condition.

    ``policy_act(t, x, noise)`` is the frozen policy's mean (it ignores its noise argument);
    the noisy rollouts add ``action_scale * eps`` to its actions, eps the smoothed noise of
    ``noise`` drawn from np.random.default_rng([seed, EVAL_STREAM]). The control noise is drawn
    first, so every call with the same seed, attacked or not, sees the same eps (common random
    numbers). ``adversary_act`` should be a deterministic attack (`Adversary.best_adversary`).

    Returns per condition: ``success_rate`` over the 1 + rollouts rollouts, the mean
    ``eval_cost`` and ``eval_final_distance``, and the noiseless rollout's ``eval_success``.
    """
    from gps_idg import sampling
    from gps_idg.loop.metrics import state_metrics

    parts = [sampling.sample_noiseless(envs, policy_act, adversary=adversary_act)]
    if rollouts > 0:
        scale = np.asarray(action_scale, dtype=float)

        def noisy(t: int, x: np.ndarray, eps: np.ndarray) -> np.ndarray:
            return policy_act(t, x, None) + scale * eps

        rng = np.random.default_rng([int(seed), EVAL_STREAM])
        parts.append(sampling.sample(envs, noisy, rollouts, rng, noise, adversary=adversary_act,
                                     adversary_noise=NoiseConfig(scale=0.0)))
    X_all = np.concatenate([p.X_all for p in parts], axis=1)  # [M, 1 + rollouts, T + 1, dX]
    U = np.concatenate([p.U for p in parts], axis=1)
    cost = np.stack([fn.total(X_all[m], U[m]) for m, fn in enumerate(cost_fns)])  # [M, N]
    metrics = state_metrics(envs, X_all)
    success, distance = metrics["success"], metrics["distance"]  # [M, N]
    return {"success_rate": success.mean(1).tolist(), "eval_cost": cost.mean(1).tolist(),
            "eval_final_distance": distance.mean(1).tolist(), "eval_success": success[:, 0].tolist()}


def _policy_tools(policy: Any, observation: Any):
    """(act, jacobian) of a frozen network policy on states (through the observation map)."""
    J_obs = observation.jacobian()  # [dO, dX]

    def act(t: int, x: np.ndarray, noise: np.ndarray | None) -> np.ndarray:
        return policy.act(t, observation(x), None)

    def jacobian(X: np.ndarray) -> np.ndarray:
        return policy.jacobian(observation(X)) @ J_obs

    return act, jacobian


@contextlib.contextmanager
def _frozen_policy(payload: dict):
    """The training environments, their costs and the frozen network (act, jacobian) of a payload,
    with torch on one thread (the same arithmetic in worker processes and in-process)."""
    import torch

    from gps_idg.policies.neural import GaussianMLPPolicy
    from gps_idg.tasks import Observation, build_cost, make_envs

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        task = payload["task"]
        envs = make_envs(task, task.train_conditions, payload["seed"])
        cost_fns = [build_cost(task, env) for env in envs]
        observation = Observation.for_envs(task, envs)
        policy = GaussianMLPPolicy(observation.dO, envs[0].dU, payload["policy_config"])
        policy.load_state_dict(payload["policy_state"])
        policy.eval()
        act, jac = _policy_tools(policy, observation)
        yield envs, cost_fns, act, jac
    finally:
        torch.set_num_threads(threads)


def _evaluate(payload: dict, envs: Sequence[Any], cost_fns: Sequence[Any], act: Callable,
              adversary_act: Callable | None) -> dict[str, list]:
    """`evaluate_rollouts` with the payload's settings (the same seed for every gamma)."""
    from gps_idg.loop.disturbance import disturbance_scale

    rollouts, noise = payload["evaluation"]
    scale = disturbance_scale(payload["task"], (), int(envs[0].dU))  # the task's torque scale
    with threadpool_limits(limits=1, user_api="blas"):
        return evaluate_rollouts(envs, cost_fns, act, adversary_act, rollouts, noise, scale, payload["seed"])


FAULT_ENV = "GPS_IDG_SWEEP_FAULT"
"""Test hook: faults injected into `run_gamma`, read from this environment variable in the
process that runs the gamma (a worker inherits it). Comma-separated entries
``KIND@GAMMA`` or ``KIND@GAMMA#ATTEMPT`` (only at that attempt, 1 or 2), either followed by
``/NAME`` to hit only the runs of the experiment called NAME (a study of several). KIND: ``raise`` (an
exception), ``exit`` (the process ends at once: os._exit(3)), ``sleep`` (hang for an hour, to
be killed), ``nan`` (the result's objective, policy cost and evaluation cost on the first
condition become NaN)."""

_FAULT_KINDS = ("raise", "exit", "sleep", "nan")


def _injected_faults(gamma: float, attempt: int, name: str | None = None) -> set[str]:
    """The kinds of fault `FAULT_ENV` asks for at this gamma and attempt (in experiment `name`)."""
    kinds = set()
    for entry in os.environ.get(FAULT_ENV, "").split(","):
        if not entry.strip():
            continue
        entry, _, only_name = entry.strip().partition("/")
        kind, _, rest = entry.partition("@")
        where, _, only = rest.partition("#")
        if kind not in _FAULT_KINDS:
            raise ValueError(f"{FAULT_ENV}: unknown fault {kind!r} in {entry!r} (one of {_FAULT_KINDS})")
        if float(where) == gamma and (not only or int(only) == attempt) and (not only_name or only_name == name):
            kinds.add(kind)
    return kinds


def run_gamma(payload: dict) -> dict:
    """Train and evaluate the adversary of one gamma (picklable for worker processes): the
    noiseless evaluation of the best adversary per condition (`Adversary.run`) and its
    evaluation over several rollouts (`success_rate`, `eval_cost`, `eval_final_distance`).
    `attempts` is the payload's `attempt` (1, or 2 for the retry)."""
    from gps_idg.loop.adversary import Adversary

    gamma = payload["gamma"]
    attempt = int(payload.get("attempt", 1))
    faults = _injected_faults(float(gamma), attempt, payload.get("name"))
    if "raise" in faults:
        raise RuntimeError(f"fault injected by {FAULT_ENV} at gamma {gamma:g}, attempt {attempt}")
    if "exit" in faults:
        os._exit(3)
    if "sleep" in faults:
        import time

        time.sleep(3600)
    with _frozen_policy(payload) as (envs, cost_fns, act, jac):
        adversary = Adversary(act, jac, envs, cost_fns, gamma, payload["adversary"], payload["task"],
                              payload["seed"])
        result = adversary.run()
        evaluation = _evaluate(payload, envs, cost_fns, act, adversary.best_adversary())
    evaluation.pop("eval_success")  # the noiseless rollout again: `success` holds it
    best = adversary.best_controllers
    out = {"gamma": gamma, **{k: np.asarray(v).tolist() for k, v in result.items()}, **evaluation,
           "history": adversary.history, "attempts": attempt,
           # The best adversary per training condition (`Adversary.best_adversary`: v = clip(Kv x
           # + kv, -bound, bound)), kept in robustness_partial.pt for `gps_idg.evaluate`.
           "adversary": {"K": np.array(best.K), "k": np.array(best.k),
                         "bound": None if adversary.bound is None else np.array(adversary.bound)}}
    if "nan" in faults:
        for key in ("objective", "policy_cost", "eval_cost"):
            out[key][0] = math.nan
    return out


def evaluate_nominal(payload: dict) -> dict:
    """The policy without any disturbance, per condition: the noiseless rollout's cost, success
    and distance, the rate and means over the evaluation rollouts, and the cost's floor."""
    from gps_idg import sampling
    from gps_idg.loop.expansion import total_costs
    from gps_idg.loop.metrics import _metrics

    with _frozen_policy(payload) as (envs, cost_fns, act, _):
        s = sampling.sample_noiseless(envs, act)
        cost = total_costs(cost_fns, s)[:, 0]
        metrics = _metrics(envs, s)
        evaluation = _evaluate(payload, envs, cost_fns, act, None)
        floor = [fn.minimum(int(env.T)) for fn, env in zip(cost_fns, envs)]
    evaluation.pop("eval_success")
    return {"policy_cost": cost.tolist(), "success": metrics["success"].tolist(),
            "final_distance": metrics["distance"].tolist(), **evaluation, "cost_floor": floor}


def _load_policy_state(path: str) -> dict:
    """The trained network's weights in a run directory's checkpoint.pt (or that file)."""
    p = Path(path)
    if p.is_dir():
        p = p / "checkpoint.pt"
    state = checkpoint.load(p)
    try:
        return state["gps"]["policy"]
    except (KeyError, TypeError):
        raise ValueError(f"{p} holds no trained network policy (an mdgps checkpoint)") from None
