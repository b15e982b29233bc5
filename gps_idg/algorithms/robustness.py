"""The brittleness test: an adversary per gamma against a frozen policy, the robustness curve, gamma*.

For each gamma of a sweep, `gps.Adversary` trains linear-Gaussian adversaries (GPS on the
disturbance v, added to the policy's torques in the same episode) that maximise
E[sum_t c(x_t, u_t) - gamma g(v_t)]. Per gamma we record the adversary's objective, the policy's
cost, success and final distance under attack, and the adversary's effort sum_t g(v_t).

gamma* is the smallest gamma of the sweep from which on (for it and every larger gamma) the
policy meets the acceptance rule (success on at least `min_success` conditions); the robustness
margin is 1 / gamma*. An optional geometric bisection refines gamma* between the largest
failing and the smallest accepted sweep points. docs/robustness.md explains how to read it.

Gammas are independent: each runs from the same seed (common random numbers, which also makes
the curve smoother), in worker processes when `workers > 1`, with results identical to a
serial run.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import csv
import io
import multiprocessing
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from gps_idg import checkpoint
from gps_idg.algorithms.gps import AdversaryConfig
from gps_idg.algorithms.idg import closed_loop_hinf_sq, critical_gamma
from gps_idg.config import require

__all__ = [
    "PAPER_GAMMAS",
    "RobustnessConfig",
    "run_sweep",
    "gamma_star",
    "bisect_gamma_star",
    "accepted",
    "critical_gamma",
    "closed_loop_hinf_sq",
    "plot_robustness",
]

PAPER_GAMMAS = (1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 0.5, 1.5, 2.0, 3.0, 5.0, 7.0)
"""The gamma sweep of the seed paper's peg-insertion figure."""


@dataclass(frozen=True)
class RobustnessConfig:
    """The gamma sweep of the brittleness test."""

    gammas: tuple[float, ...] = PAPER_GAMMAS
    """Penalty weights of the adversary's effort, swept (any order; reported sorted)."""
    adversary: AdversaryConfig = AdversaryConfig()
    """Adversary training per gamma."""
    min_success: int = 3
    """Acceptance rule: the policy succeeds on at least this many conditions under attack."""
    bisection_steps: int = 0
    """Extra gammas tried by geometric bisection around gamma* (0: the sweep only)."""
    policy_checkpoint: str = ""
    """A run directory (or its checkpoint.pt) whose trained policy to test; "" trains it here."""
    pool_adversaries: bool = True
    """Report, per gamma and condition, the best adversary found at any gamma of the sweep
    (`pooled`): every adversary is admissible at every gamma. False: each gamma's own only."""

    def __post_init__(self) -> None:
        require(len(self.gammas) > 0, "gammas", "needs at least one gamma")
        require(all(g > 0 for g in self.gammas), "gammas", f"must all be > 0, got {self.gammas}")
        require(self.min_success >= 0, "min_success", f"must be >= 0, got {self.min_success}")
        require(self.bisection_steps >= 0, "bisection_steps", f"must be >= 0, got {self.bisection_steps}")


def accepted(success: Sequence[bool], min_success: int) -> bool:
    """The acceptance rule: at least `min_success` successful conditions."""
    return int(np.sum(np.asarray(success, dtype=bool))) >= min_success


def gamma_star(gammas: Sequence[float], ok: Sequence[bool]) -> float | None:
    """Smallest gamma such that it and every larger gamma are accepted (None if the largest fails)."""
    order = np.argsort(gammas)
    g = np.asarray(gammas, dtype=float)[order]
    a = np.asarray(ok, dtype=bool)[order]
    star = None
    for gi, ai in zip(g[::-1], a[::-1]):
        if not ai:
            break
        star = float(gi)
    return star


def judged(done: dict[float, dict], pool: bool) -> dict[float, dict]:
    """The results each gamma is judged by: the pooled view (``pooled``) or its own."""
    return pooled(done) if pool else done


def bisect_gamma_star(
    done: dict[float, dict],
    gammas: Sequence[float],
    run_gamma: Callable[[float], dict],
    steps: int,
    min_success: int,
    pool: bool,
) -> tuple[float | None, float | None]:
    """(gamma*, refined gamma*) of a sweep, refined by ``steps`` geometric bisection steps.

    ``done`` maps each gamma to its result (as ``_run_gamma`` returns it); the bisection runs
    ``run_gamma`` at sqrt(lo * hi) between the largest failing sweep gamma and gamma*, and adds
    those results to ``done``. With ``pool`` every decision uses the pooled view (``pooled``),
    which grows with each new adversary: a point accepted early can fail once a stronger
    adversary is found. So both values are judged again at the end, under the final pool:
    gamma* over the sweep gammas, the refined value over every gamma evaluated. Without
    bisection (``steps`` 0, no failing sweep gamma, or no gamma* at all) both are gamma*.
    """
    def star_of(gs: Sequence[float]) -> float | None:
        view = judged(done, pool)
        return gamma_star(gs, [accepted(view[g]["success"], min_success) for g in gs])

    star = star_of(gammas)
    failing = [g for g in gammas if star is not None and g < star]
    if not steps or not failing:
        return star, star
    lo, hi = max(failing), star
    for _ in range(steps):
        mid = float(np.sqrt(lo * hi))
        if mid not in done:
            done[mid] = run_gamma(mid)
        if accepted(judged(done, pool)[mid]["success"], min_success):
            hi = mid
        else:
            lo = mid
    return star_of(gammas), star_of(list(done))


# --------------------------------------------------------------------------------------------
# One gamma (runs in a worker process or in-process)
# --------------------------------------------------------------------------------------------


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


def _run_gamma(payload: dict) -> dict:
    """Train and evaluate the adversary of one gamma (picklable for worker processes)."""
    from gps_idg.algorithms.gps import Adversary

    gamma = payload["gamma"]
    with _frozen_policy(payload) as (envs, cost_fns, act, jac):
        adversary = Adversary(act, jac, envs, cost_fns, gamma, payload["adversary"], payload["task"],
                              payload["seed"])
        result = adversary.run()
    return {"gamma": gamma, **{k: np.asarray(v).tolist() for k, v in result.items()},
            "history": adversary.history}


def _nominal(payload: dict) -> dict:
    """The policy without any disturbance: cost, success, distance per condition."""
    from gps_idg import sampling
    from gps_idg.algorithms.gps import _metrics, total_costs

    with _frozen_policy(payload) as (envs, cost_fns, act, _):
        s = sampling.sample_noiseless(envs, act)
        cost = total_costs(cost_fns, s)[:, 0]
        metrics = _metrics(envs, s)
    return {"policy_cost": cost.tolist(), "success": metrics["success"].tolist(),
            "final_distance": metrics["distance"].tolist()}


def _map(fn, payloads: list[dict], workers: int, progress: bool, desc: str) -> list[dict]:
    from tqdm.auto import tqdm

    bar = tqdm(total=len(payloads), desc=desc, disable=not progress, dynamic_ncols=True)
    results: list[dict | None] = [None] * len(payloads)
    try:
        if workers <= 1 or len(payloads) == 1:
            for i, p in enumerate(payloads):
                results[i] = fn(p)
                bar.update(1)
        else:
            ctx = multiprocessing.get_context("spawn")
            with concurrent.futures.ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
                futures = {pool.submit(fn, p): i for i, p in enumerate(payloads)}
                for fut in concurrent.futures.as_completed(futures):
                    results[futures[fut]] = fut.result()
                    bar.update(1)
    finally:
        bar.close()
    return results  # type: ignore[return-value]


# --------------------------------------------------------------------------------------------
# The sweep
# --------------------------------------------------------------------------------------------


_PER_CONDITION = ("objective", "policy_cost", "effort", "success", "final_distance", "best_iteration")


def pooled(done: dict[float, dict]) -> dict[float, dict]:
    """Per gamma and condition, the best of all adversaries found in the sweep.

    Every adversary is a valid disturbance at every gamma, and its noiseless rollout, hence its
    task cost c_j and effort g_j, does not depend on gamma. So for gamma_i and each condition the
    adversary maximising c_j - gamma_i g_j over every gamma's result j is a better estimate of the
    optimum than gamma_i's own local search alone. The maximiser of this upper envelope of lines
    moves to smaller effort and cost as gamma grows, so the pooled curve is monotone.
    `source_gamma` records, per condition, whose adversary was used.
    """
    gammas = sorted(done)
    out = {}
    for gi in gammas:
        res = {k: np.array(done[gi][k], dtype=float if k not in ("success", "best_iteration") else None)
               for k in _PER_CONDITION}
        res["source_gamma"] = np.full(res["policy_cost"].shape, gi)
        for gj in gammas:
            cand = done[gj]
            obj = np.asarray(cand["policy_cost"], float) - gi * np.asarray(cand["effort"], float)
            better = obj > res["objective"] + 1e-12 * np.abs(res["objective"])
            if not better.any():
                continue
            for k in ("policy_cost", "effort", "success", "final_distance", "best_iteration"):
                res[k] = np.where(better, np.asarray(cand[k]), res[k])
            res["objective"] = np.where(better, obj, res["objective"])
            res["source_gamma"] = np.where(better, gj, res["source_gamma"])
        out[gi] = {**done[gi], **{k: v.tolist() for k, v in res.items()}}
    return out


def _load_policy_state(path: str) -> dict:
    p = Path(path)
    if p.is_dir():
        p = p / "checkpoint.pt"
    state = checkpoint.load(p)
    try:
        return state["gps"]["policy"]
    except (KeyError, TypeError):
        raise ValueError(f"{p} holds no trained network policy (an mdgps checkpoint)") from None


def _row(result: dict, min_success: int) -> dict:
    success = np.asarray(result["success"], dtype=bool)
    return {
        "gamma": float(result["gamma"]),
        "adversary_objective": float(np.mean(result["objective"])),
        "adversary_cost": float(-np.mean(result["objective"])),
        "policy_cost": float(np.mean(result["policy_cost"])),
        "success_rate": float(success.mean()),
        "successes": int(success.sum()),
        "final_distance": float(np.mean(result["final_distance"])),
        "effort": float(np.mean(result["effort"])),
        "sample_objective_last": float(np.mean(result["history"][-1]["sample_objective"])),
        "accepted": accepted(success, min_success),
        "per_condition": {k: result[k] for k in _PER_CONDITION + ("source_gamma",) if k in result},
    }


CSV_COLUMNS = ("gamma", "adversary_objective", "adversary_cost", "policy_cost", "success_rate", "successes",
               "final_distance", "effort", "sample_objective_last", "accepted")


def _write_csv(path: Path, rows: list[dict]) -> None:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=CSV_COLUMNS, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for r in rows:
        writer.writerow({k: r[k] for k in CSV_COLUMNS})
    checkpoint.atomic_write_text(path, buf.getvalue())


def plot_robustness(rows: list[dict], nominal_cost: float, star: float | None, title: str = ""):
    """The robustness chart: the adversary's cost per gamma (bars, log gamma axis), and the
    policy's cost and success under attack (the performance-robustness tradeoff)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    g = np.array([r["gamma"] for r in rows])
    adv = np.array([r["adversary_cost"] for r in rows])
    cost = np.array([r["policy_cost"] for r in rows])
    succ = np.array([r["success_rate"] for r in rows])
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(11, 4.2))
    width = 0.35 * g  # bars of equal width on the log axis
    ax0.bar(g, adv, width=width, color=["tab:green" if r["accepted"] else "tab:red" for r in rows],
            edgecolor="black")
    ax0.set_xscale("log")
    ax0.set_yscale("symlog", linthresh=max(1.0, float(np.min(np.abs(adv[adv != 0]))) if np.any(adv) else 1.0))
    ax0.set_xlabel("gamma (penalty on the adversary's effort)")
    ax0.set_ylabel("adversary's optimal cost  sum -c + gamma g")
    ax0.set_title("Optimal adversarial cost vs gamma")
    ax0.axhline(0.0, color="black", linewidth=0.5)
    ax1.plot(g, cost, "o-", color="tab:blue", label="policy cost under attack")
    ax1.axhline(nominal_cost, color="tab:blue", linestyle=":", label="nominal cost")
    ax1.set_xscale("log")
    ax1.set_yscale("log" if np.all(cost > 0) else "symlog")
    ax1.set_xlabel("gamma")
    ax1.set_ylabel("policy cost", color="tab:blue")
    twin = ax1.twinx()
    twin.plot(g, succ, "s--", color="tab:orange", label="success rate")
    twin.set_ylim(-0.05, 1.05)
    twin.set_ylabel("success rate under attack", color="tab:orange")
    if star is not None:
        for ax in (ax0, ax1):
            ax.axvline(star, color="gray", linestyle="--")
        ax1.annotate(f"gamma* = {star:.3g}", xy=(star, 0.9), xycoords=("data", "axes fraction"))
    ax1.set_title("Performance-robustness tradeoff")
    lines = ax1.get_legend_handles_labels()[0] + twin.get_legend_handles_labels()[0]
    labels = ax1.get_legend_handles_labels()[1] + twin.get_legend_handles_labels()[1]
    ax1.legend(lines, labels, loc="best", fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def run_sweep(config: Any, gps: Any, run_dir: Path, monitor: Any, resume: bool, progress: bool,
              timings: dict) -> dict:
    """The robustness stage of an experiment; returns the `robustness` section of results.json."""
    import time

    rob: RobustnessConfig = config.robustness
    task = config.task
    if rob.policy_checkpoint:
        policy_state = _load_policy_state(rob.policy_checkpoint)
    elif gps is not None and gps.policy is not None:
        policy_state = {k: v.clone() for k, v in gps.policy.state_dict().items()}
    else:
        raise ValueError("robustness needs a network policy: an mdgps stage or robustness.policy_checkpoint")
    from gps_idg.policies.neural import PolicyNetConfig

    policy_config = config.gps.policy if config.gps is not None else PolicyNetConfig()
    base = {"task": task, "adversary": rob.adversary, "seed": config.seed,
            "policy_config": policy_config, "policy_state": policy_state}
    tic = time.perf_counter()
    nominal = _nominal(base)
    nominal_cost = float(np.mean(nominal["policy_cost"]))

    done: dict[float, dict] = {}
    partial = run_dir / "robustness_partial.pt"
    if resume and partial.is_file():
        done = {float(r["gamma"]): r for r in checkpoint.load(partial)["results"]}
    gammas = sorted(set(float(g) for g in rob.gammas))
    todo = [g for g in gammas if g not in done]
    results = _map(_run_gamma, [{**base, "gamma": g} for g in todo], config.workers, progress,
                   f"{config.name} gamma sweep")
    for r in results:
        done[float(r["gamma"])] = r
    checkpoint.save(partial, {"results": list(done.values())})

    def view() -> dict[float, dict]:
        return judged(done, rob.pool_adversaries)

    n_done = len(done)
    star, refined = bisect_gamma_star(
        done, gammas, lambda g: _map(_run_gamma, [{**base, "gamma": g}], 1, False, "")[0],
        rob.bisection_steps, rob.min_success, rob.pool_adversaries)
    if len(done) > n_done:
        checkpoint.save(partial, {"results": list(done.values())})
    rows = [_row(view()[g], rob.min_success) for g in gammas]
    timings["robustness"] = time.perf_counter() - tic

    _write_csv(run_dir / "robustness.csv", rows)
    fig = plot_robustness(rows, nominal_cost, star, title=config.name)
    fig.savefig(run_dir / "robustness.png", dpi=120)
    if monitor is not None:
        for i, r in enumerate(rows):
            monitor.scalars({
                "robustness/adversary_objective": r["adversary_objective"],
                "robustness/policy_cost": r["policy_cost"],
                "robustness/success_rate": r["success_rate"],
                "robustness/final_distance": r["final_distance"],
                "robustness/effort": r["effort"],
                "robustness/log10_gamma": float(np.log10(r["gamma"])),
            }, i)
            label = f"{r['gamma']:g}"
            for j, h in enumerate(done[r["gamma"]]["history"]):
                monitor.scalars({f"adversary_{label}/objective": float(np.mean(h["sample_objective"])),
                                 f"adversary_{label}/policy_cost": float(np.mean(h["sample_policy_cost"]))}, j)
        monitor.figure("robustness/chart", fig)
        monitor.flush()
    import matplotlib.pyplot as plt

    plt.close(fig)
    largest = rows[-1]
    return {
        "gammas": gammas,
        "per_gamma": rows,
        "nominal": nominal,
        "nominal_cost": nominal_cost,
        "gamma_star": star,
        "gamma_star_refined": refined,
        "robustness_margin": None if not star else 1.0 / star,
        "largest_gamma_cost_ratio": largest["policy_cost"] / nominal_cost if nominal_cost else None,
        "min_success": rob.min_success,
        "bisection": sorted((float(g), accepted(r["success"], rob.min_success))
                            for g, r in view().items()
                            if g not in gammas),
    }
