"""The closed-loop evaluation of the trajopt stage: every controller of a goal on the real
environment, without disturbance, under each gamma's trained adversary and under random
torques of the same energy (`matched_random_disturbance`).

`closed_loop` rolls one feedback controller out (a `Rollout`, stopped where it diverges);
`evaluate_goal` gives one goal's rows of trajopt.csv and `comparison` sets iLQG against the iDG
controller of each gamma, both under that gamma's adversary.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from gps_idg.maths.ilqg import initial_disturbance
from gps_idg.stages.trajopt_solve import goal_env, run_label, stage_cost

if TYPE_CHECKING:
    from gps_idg.stages.trajopt import TrajOptStageConfig

__all__ = ["Rollout", "closed_loop", "matched_random_disturbance", "evaluate_goal", "find_row", "comparison"]

_DIVERGED_ACTION = 1e8  # (N m) a commanded disturbance beyond this ends a rollout as diverged
_DIVERGED_STATE = 1e6  # (m, rad, m/s, rad/s) a state entry beyond this ends a rollout as diverged


@dataclass(frozen=True)
class Rollout:
    """A closed-loop rollout (``closed_loop``)."""

    xs: np.ndarray
    """States [T+1, dX]; after a divergence the last finite state is held."""
    us: np.ndarray
    """Applied (clipped) torques [T, dU]; zero after a divergence."""
    vs: np.ndarray | None
    """Disturbances [T, dV] (zero after a divergence), or None without one."""
    diverged_at: int | None
    """First step whose disturbance or next state was non-finite or beyond the divergence bounds
    (|v| > 1e8 N m, |x| > 1e6), or None. MuJoCo would otherwise reset such a state silently."""


def closed_loop(
    step: Any,
    x0: np.ndarray,
    x_bar: np.ndarray,
    u_bar: np.ndarray,
    K: np.ndarray,
    *,
    u_limit: float | None = None,
    adversary: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    v_open: np.ndarray | None = None,
) -> Rollout:
    """Roll a feedback controller out on the model ``step(x, u, v)``.

    u_t = clip(u_bar_t + K_t (x_t - x_bar_t), -u_limit, u_limit); the disturbance is either
    the feedback adversary (xv_bar [T+1, dX], v_bar [T, dV], Kv [T, dV, dX]):
    v_t = v_bar_t + Kv_t (x_t - xv_bar_t), or the open-loop schedule v_open [T, dV], or none.

    Args:
      x0 [dX]; x_bar [T+1, dX], u_bar [T, dU], K [T, dU, dX]: the controller.
    """
    if adversary is not None and v_open is not None:
        raise ValueError("give either an adversary or an open-loop disturbance, not both")
    T, dU = u_bar.shape
    xs = np.empty((T + 1, np.asarray(x0).shape[-1]))
    xs[0] = x0
    us = np.zeros((T, dU))
    vs = None
    if adversary is not None:
        xv_bar, v_bar, Kv = adversary
        vs = np.zeros((T, v_bar.shape[-1]))
    elif v_open is not None:
        vs = np.array(v_open, dtype=float)
    diverged = None
    for t in range(T):
        u = u_bar[t] + K[t] @ (xs[t] - x_bar[t])
        if u_limit is not None:
            u = np.clip(u, -u_limit, u_limit)
        v = None
        if adversary is not None:
            v = v_bar[t] + Kv[t] @ (xs[t] - xv_bar[t])
        elif vs is not None:
            v = vs[t]
        ok = bool(np.all(np.isfinite(u)) and np.all(np.abs(u) < _DIVERGED_ACTION))
        if ok and v is not None:
            ok = bool(np.all(np.isfinite(v)) and np.all(np.abs(v) < _DIVERGED_ACTION))
        x_next = step(xs[t], u, v) if ok else None
        if x_next is None or not (np.all(np.isfinite(x_next)) and np.all(np.abs(x_next) < _DIVERGED_STATE)):
            diverged = t
            xs[t + 1:] = xs[t]
            if vs is not None:
                vs[t:] = 0.0
            break
        us[t] = u
        if vs is not None:
            vs[t] = v
        xs[t + 1] = x_next
    return Rollout(xs=xs, us=us, vs=vs, diverged_at=diverged)


def matched_random_disturbance(rng: np.random.Generator, T: int, dV: int, energy: float,
                               smooth: float) -> np.ndarray:
    """Smoothed Gaussian torques [T, dV] with sum_t |v_t|^2 equal to ``energy`` exactly.

    White noise filtered along time with a Gaussian kernel of ``smooth`` steps, then scaled.
    """
    w = initial_disturbance(rng, T, dV, variance=1.0, smooth=smooth)
    total = float(np.sum(w * w))
    if energy <= 0.0 or total == 0.0:
        return np.zeros((T, dV))
    return w * math.sqrt(energy / total)


def evaluate_goal(cfg: TrajOptStageConfig, seed: int, goal: int, solved: dict) -> tuple[list[dict], dict]:
    """Every controller of one goal against every disturbance; (rows, closed-loop paths).

    solved: run_label -> the solver run (`trajopt_solve.solve_runs`). Returns the aggregated rows and, for the figure, the x-y
    paths {(label, attack_gamma): xs} under each adversary.
    """
    env = goal_env(cfg, goal)
    task = stage_cost(cfg, env.goal)
    limit = float(env.action_spec().maximum[0])
    T, dV = env.T, env.dV
    controllers = [(None, solved[run_label(goal, None)])]
    attacks: list[tuple[str, float | None, int]] = [("none", None, 0)]
    if cfg.solver == "idg":
        controllers += [(g, solved[run_label(goal, g)]) for g in cfg.gammas]
        for i, g in enumerate(cfg.gammas):
            attacks.append(("adversary", g, i))
        if cfg.random_seeds:
            for i, g in enumerate(cfg.gammas):
                attacks.append(("random", g, i))
    random_schedules: dict[float, list[np.ndarray]] = {}
    for kind, g, i in attacks:
        if kind == "random":
            energy = solved[run_label(goal, g)]["record"]["disturbance_energy"]
            random_schedules[g] = [
                matched_random_disturbance(np.random.default_rng([seed, goal, i, k + 1]), T, dV, energy,
                                           cfg.random_smooth)
                for k in range(cfg.random_seeds)]
    rows, paths = [], {}
    for cg, ctrl in controllers:
        a = ctrl["arrays"]
        rec = ctrl["record"]
        for kind, g, _ in attacks:
            outcomes = []
            if kind == "none":
                outcomes.append(closed_loop(env.step_state, env.x0, a["xs"], a["us"], a["K"], u_limit=limit))
            elif kind == "adversary":
                adv = solved[run_label(goal, g)]["arrays"]
                outcomes.append(closed_loop(env.step_state, env.x0, a["xs"], a["us"], a["K"], u_limit=limit,
                                            adversary=(adv["xs"], adv["vs"], adv["Kv"])))
            else:
                for v in random_schedules[g]:
                    outcomes.append(closed_loop(env.step_state, env.x0, a["xs"], a["us"], a["K"], u_limit=limit,
                                                v_open=v))
            dist = np.array([float(env.metrics(o.xs)["distance"]) for o in outcomes])
            cost = np.array([float(task.total(o.xs, o.us)) for o in outcomes])
            energy = np.array([0.0 if o.vs is None else float(np.sum(o.vs * o.vs)) for o in outcomes])
            if kind in ("none", "adversary"):
                paths[(rec["label"], g)] = outcomes[0].xs[:, :2]
            rows.append({
                "goal": int(goal),
                "controller": rec["solver"],
                "controller_gamma": rec["gamma"],
                "disturbance": kind,
                "attack_gamma": None if g is None else float(g),
                "samples": len(outcomes),
                "final_distance": float(dist.mean()),
                "final_distance_max": float(dist.max()),
                "success_rate": float(np.mean(dist < 0.1)),
                "cost": float(cost.mean()),
                "cost_max": float(cost.max()),
                "disturbance_energy": float(energy.mean()),
                "diverged": sum(o.diverged_at is not None for o in outcomes),
                "controller_iterations": rec["iterations"],
                "controller_converged": rec["converged"],
                "controller_saddle_point": rec["saddle_point"],
            })
    return rows, paths


def find_row(rows: list[dict], goal: int, controller: str, cgamma: float | None, kind: str,
             agamma: float | None) -> dict | None:
    """The row of `evaluate_goal` for goal, controller (its gamma), disturbance kind (its gamma)."""
    for r in rows:
        if (r["goal"] == goal and r["controller"] == controller and r["controller_gamma"] == cgamma
                and r["disturbance"] == kind and r["attack_gamma"] == agamma):
            return r
    return None


def comparison(cfg: TrajOptStageConfig, rows: list[dict], runs: list[dict]) -> list[dict]:
    """iLQG vs the iDG controller of each gamma, both under that gamma's trained adversary."""
    out = []
    for goal in cfg.goals:
        ilqg_nom = find_row(rows, goal, "ilqg", None, "none", None)
        for g in cfg.gammas:
            run = next(r for r in runs if r["goal"] == goal and r["gamma"] == g)
            idg_nom = find_row(rows, goal, "idg", g, "none", None)
            il = find_row(rows, goal, "ilqg", None, "adversary", g)
            dg = find_row(rows, goal, "idg", g, "adversary", g)
            rec = {
                "goal": int(goal), "gamma": float(g), "saddle_point": run["saddle_point"],
                "adversary_energy": run["disturbance_energy"],
                "ilqg_nominal_distance": ilqg_nom["final_distance"], "ilqg_nominal_cost": ilqg_nom["cost"],
                "idg_nominal_distance": idg_nom["final_distance"], "idg_nominal_cost": idg_nom["cost"],
                "ilqg_attack_distance": il["final_distance"], "idg_attack_distance": dg["final_distance"],
                "ilqg_attack_cost": il["cost"], "idg_attack_cost": dg["cost"],
                "ilqg_attack_success": il["success_rate"] == 1.0, "idg_attack_success": dg["success_rate"] == 1.0,
                "ilqg_cost_increase": il["cost"] - ilqg_nom["cost"], "idg_cost_increase": dg["cost"] - idg_nom["cost"],
                "idg_lower_attack_distance": dg["final_distance"] < il["final_distance"],
                "idg_lower_attack_cost": dg["cost"] < il["cost"],
                "idg_lower_cost_increase": dg["cost"] - idg_nom["cost"] < il["cost"] - ilqg_nom["cost"],
            }
            ir = find_row(rows, goal, "ilqg", None, "random", g)
            dr = find_row(rows, goal, "idg", g, "random", g)
            if ir is not None and dr is not None:
                rec.update({"ilqg_random_distance": ir["final_distance"], "idg_random_distance": dr["final_distance"],
                            "ilqg_random_cost": ir["cost"], "idg_random_cost": dr["cost"]})
            out.append(rec)
    return out
