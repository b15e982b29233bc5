"""The solver runs of the trajopt stage: iLQG per goal and, with solver='idg', the iterative
dynamic game per goal and gamma, each with the feedback gains of its final trajectory.

`stage_cost` is the running cost of the stage (`gps_idg.stages.trajopt`'s docstring) and
`solver_config` the solvers' settings; `final_gains` recomputes the feedback at the final
trajectory with the least regularisation that works; `solve_runs` runs every solver run of a
stage, in worker processes when there are several workers (`gps_idg.workers`: the same results).
"""

from __future__ import annotations

import math
import sys
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from gps_idg import workers
from gps_idg.maths import costs
from gps_idg.maths.action_costs import CoshControlCost, DisturbancePenalty
from gps_idg.maths.state_costs import SmoothAbsStateCost
from gps_idg.maths.idg import game_backward
from gps_idg.maths.ilqg import Model, TrajOptConfig, idg, ilqg, initial_disturbance, lq_expansion
from gps_idg.maths.lqr import lqr_backward

if TYPE_CHECKING:
    from gps_idg.stages.trajopt import TrajOptStageConfig

__all__ = ["stage_cost", "solver_config", "final_gains", "solve_runs", "run_label", "goal_env"]

def stage_cost(cfg: TrajOptStageConfig, goal_pose: np.ndarray, gamma: float | None = None
               ) -> costs.TrajectoryCost:
    """The running cost of the module docstring for the target pose q* = goal_pose [3].

    gamma None gives the one-player (iLQG) cost, which is also the task cost of the evaluation.
    No final cost (as in the paper).
    """
    terms = [
        ("pose", SmoothAbsStateCost(np.asarray(goal_pose, dtype=float), np.asarray(cfg.pose_weights),
                                          cfg.pose_alpha, (0, 1, 2)), 1.0),
        ("control", CoshControlCost(math.sqrt(cfg.control_scale), np.asarray(cfg.control_weights),
                                          elementwise=cfg.cosh_elementwise), 1.0),
    ]
    if gamma is not None:
        terms.append(("disturbance", DisturbancePenalty(
            float(gamma), "cosh", np.asarray(cfg.disturbance_weights), math.sqrt(cfg.disturbance_scale),
            cfg.cosh_elementwise), 1.0))
    return costs.TrajectoryCost(costs.CostSum(*terms))


def solver_config(cfg: TrajOptStageConfig, keep_history: bool = True) -> TrajOptConfig:
    """The solver settings of the stage (both iLQG and iDG)."""
    return TrajOptConfig(max_iter=cfg.max_iter, tol_rel=cfg.tol_rel, tol_grad=cfg.tol_grad,
                         schedule=cfg.schedule, mu_init=cfg.mu_init, c_accept=cfg.c_accept,
                         keep_history=keep_history)



_GAIN_MU = (0.0,) + tuple(10.0 ** np.arange(-6, 11))  # regulariser ladder of final_gains


def final_gains(model: Model, cost: costs.TrajectoryCost, xs: np.ndarray, us: np.ndarray,
                vs: np.ndarray | None, game: bool
                ) -> tuple[np.ndarray, np.ndarray | None, float] | None:
    """Feedback gains at the final trajectory with the least regularisation that works.

    One backward pass (LQR, or the game's with v the maximiser) of the LQ expansion around
    (xs [T+1, dX], us [T, dU], vs [T, dV]) for mu = 0, 1e-6, 1e-5, ..., 1e10 until it is positive
    definite (LQR) or a saddle at every step (game). Returns (K [T, dU, dX], Kv [T, dV, dX] or
    None, mu), or None when no mu of the ladder works.
    """
    Fm, Cm, cv, fin = lq_expansion(model, cost, xs, us, vs, game)
    zero = np.zeros(Fm.shape[:-1])
    for mu in _GAIN_MU:
        if game:
            bw = game_backward(Fm, zero, Cm, cv, us.shape[-1], mu_u=mu, mu_v=mu, Vxx_final=fin.lxx,
                               Vx_final=fin.lx)
            if bool(bw.bounded_all):
                return bw.Ku, bw.Kv, float(mu)
        else:
            bw = lqr_backward(Fm, zero, Cm, cv, reg=mu, Vxx_final=fin.lxx, Vx_final=fin.lx)
            if bool(bw.pd_ok):
                return bw.K, None, float(mu)
    return None


def run_label(goal: int, gamma: float | None) -> str:
    """Run name: goal0_ilqg, goal0_idg_gamma1.5 (also the TensorBoard {g} of trajopt_{g}/...)."""
    return f"goal{goal}_ilqg" if gamma is None else f"goal{goal}_idg_gamma{gamma:g}"


def goal_env(cfg: TrajOptStageConfig, goal: int) -> Any:
    """The youBot environment of one goal (condition), at the stage's horizon."""
    from gps_idg import envs

    options = {"T": cfg.T} if cfg.T else {}
    return envs.make("youbot", condition=int(goal), **options)


def _solve(payload: dict) -> dict:
    """One solver run: iLQG (gamma None) or iDG at gamma, on one goal; arrays and diagnostics."""
    from threadpoolctl import threadpool_limits

    cfg: TrajOptStageConfig = payload["cfg"]
    goal, gamma = payload["goal"], payload["gamma"]
    env = goal_env(cfg, goal)
    model = Model.from_env(env)
    T, dU, dV = env.T, env.dU, env.dV
    us0 = payload["us0"] if payload["us0"] is not None else np.zeros((T, dU))
    tic = time.perf_counter()
    with threadpool_limits(1):
        if gamma is None:
            res = ilqg(model, stage_cost(cfg, env.goal), env.x0, us0, config=solver_config(cfg))
        else:
            if cfg.init_disturbance_variance > 0:
                # One initial adversary per goal, the same for every gamma (common random numbers).
                rng = np.random.default_rng([payload["seed"], goal])
                vs0 = initial_disturbance(rng, T, dV, cfg.init_disturbance_variance, cfg.init_disturbance_smooth)
            else:
                vs0 = np.zeros((T, dV))
            res = idg(model, stage_cost(cfg, env.goal, gamma), env.x0, us0, vs0, config=solver_config(cfg))
    K, Kv, gain_mu = res.K, res.Kv, None
    if cfg.feedback_gains == "final":
        with threadpool_limits(1):
            cost = stage_cost(cfg, env.goal, gamma)
            gains = final_gains(model, cost, res.xs, res.us, res.vs if gamma is not None else None,
                                gamma is not None)
        if gains is not None:
            K, Kv, gain_mu = gains
    wall = time.perf_counter() - tic
    distances = [float(env.metrics(h[0])["distance"]) for h in res.history]
    reached = [i for i, d in enumerate(distances) if d < 0.1]  # GOAL_RADIUS of the youBot task
    m = env.metrics(res.xs)
    task = stage_cost(cfg, env.goal)
    vs = res.vs
    record = {
        "goal": int(goal),
        "goal_position": [float(g) for g in env.goal[:2]],
        "solver": "ilqg" if gamma is None else "idg",
        "gamma": None if gamma is None else float(gamma),
        "label": run_label(goal, gamma),
        "final_distance": float(m["distance"]),
        "success": bool(m["success"]),
        "iterations": int(res.iterations),
        "iterations_to_goal": reached[0] if reached else None,
        "accepted": int(res.accepted),
        "backward_failures": int(res.backward_failures),
        "converged": bool(res.converged),
        "reason": res.reason,
        "saddle_point": None if res.saddle is None else bool(np.all(res.saddle)),
        "objective": float(res.cost[-1]),
        "objective_history": [float(c) for c in res.cost],
        "task_cost": float(task.total(res.xs, res.us)),
        "disturbance_energy": 0.0 if vs is None else float(np.sum(vs * vs)),
        "max_abs_u": float(np.max(np.abs(res.us))),
        "max_abs_v": 0.0 if vs is None else float(np.max(np.abs(vs))),
        "final_regularisation": float(res.mu[-1]) if res.mu.size else float(cfg.mu_init),
        "gain_regularisation": gain_mu,
        "max_gain_norm": float(np.max(np.linalg.norm(K, axis=(-2, -1)))),
    }
    arrays = {"xs": res.xs, "us": res.us, "vs": vs, "K": K, "Kv": Kv, "mu": res.mu}
    return {"record": record, "arrays": arrays, "wall_time": wall}


def solve_runs(cfg: TrajOptStageConfig, seed: int, n_workers: int, bar: Any) -> dict[str, dict]:
    """Every solver run of the stage, by `run_label` (`_solve`'s outputs; iLQG of every goal,
    then the games): iLQG per goal and (idg) the game per goal x gamma. A game warm-started from
    iLQG waits for its goal's iLQG solution; a cold one runs in the same batch. The runs go to
    `n_workers` spawned processes when it is > 1 (the same results); a run that fails stops the
    stage with its error."""
    gammas = tuple(float(g) for g in cfg.gammas) if cfg.solver == "idg" else ()
    warm = cfg.idg_warm_start == "ilqg"
    solved: dict[str, dict] = {}

    def games() -> list[dict]:
        out = []
        for goal in cfg.goals:
            us0 = solved[run_label(goal, None)]["arrays"]["us"] if warm else None
            out += [{"cfg": cfg, "goal": goal, "gamma": g, "gamma_index": i, "us0": us0, "seed": seed}
                    for i, g in enumerate(gammas)]
        return out

    base = [{"cfg": cfg, "goal": g, "gamma": None, "gamma_index": None, "us0": None, "seed": seed}
            for g in cfg.goals]
    with workers.executor(_solve, min(n_workers, len(cfg.goals) * (1 + len(gammas)))) as pool:
        for batch in ([base, games] if warm else [base + games()]):
            payloads = batch() if callable(batch) else batch
            outs: list[dict | None] = [None] * len(payloads)
            for i, outcome in pool.map(payloads):
                p = payloads[i]
                if not outcome.ok:
                    print(outcome.traceback or "", file=sys.stderr, flush=True)
                    raise RuntimeError(f"trajopt run {run_label(p['goal'], p['gamma'])} failed: {outcome.error}")
                outs[i] = outcome.value
                bar.set_postfix_str(outcome.value["record"]["label"])
                bar.update(1)
            solved.update((out["record"]["label"], out) for out in outs)
    return solved
