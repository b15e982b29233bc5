"""The "trajopt" experiment stage: iLQG and minimax iDG on the youBot, evaluated in closed loop.

For every goal (a youBot condition) the stage runs iLQG from zero torques and, with
``solver='idg'``, the iterative dynamic game for every gamma of the sweep. Each solution is a
feedback controller around its nominal trajectory,

    u_t = u_bar_t + K_t (x_t - x_bar_t)                       (clipped to the +-2 N m bound),

and each iDG solution is also an adversary, v_t = v_bar_t + Kv_t (x_t - x_bar_t). Every
controller (iLQG and each iDG) then runs on the real environment against

- ``none``: no disturbance;
- ``adversary`` (per gamma): the iDG adversary trained at that gamma, with its own feedback;
- ``random`` (per gamma): smoothed Gaussian torques of the same energy sum_t |v_t|^2 as that
  adversary's nominal schedule v_bar (one schedule per seed, the same for every controller).

So the iLQG controller and the iDG controllers are compared under the same attacks. With
``solver='ilqg'`` the stage runs iLQG alone and evaluates it without disturbance. K and Kv are
recomputed at the final trajectory with the least regulariser that works (``final_gains``;
``feedback_gains='solver'`` keeps the solver's last, possibly heavily regularised, gains). A
rollout whose disturbance or state blows up (|v| > 1e8 N m, |x| > 1e6) stops there and is
counted as diverged (MuJoCo would reset such a state silently).

Costs (the seed paper's, scaled for our model; the defaults are those of
``gps_idg.maths.youbot_cost.youbot_cost``):

    l(x, u, v) = sqrt(pose_alpha + (q - q*)' diag(pose_weights) (q - q*))
                 + control_scale * C(u; control_weights)
                 - gamma * disturbance_scale * C(v; disturbance_weights),

q = x[0:3] the pose, C(a; w) = sum_i (cosh(w_i a_i) - 1) (``cosh_elementwise``) or
cosh(w'a) - 1 (the paper's). The paper writes alpha^2 (cosh(wu'u) - gamma cosh(wv'v)) with
alpha = 1e-4, i.e. control_scale = disturbance_scale = 1e-8; docs/youbot_results.md says why we
use 0.1 and 1.0 and per-wheel cosh terms.

Outputs in the run directory: ``trajopt.csv`` (one row per goal x controller x disturbance),
``trajectories_goal{g}.png`` (x-y paths), ``video_goal{g}_ilqg.gif`` and
``video_goal{g}_idg_gamma{gamma}.gif`` (or .mp4 when imageio-ffmpeg is installed). The returned
dict is the ``trajopt`` section of results.json (docs/youbot_results.md lists its keys); wall
times go to ``timings['trajopt']`` only, so the results are deterministic.
"""

from __future__ import annotations

import concurrent.futures
import csv
import importlib.util
import io
import math
import multiprocessing
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from gps_idg import checkpoint
from gps_idg.maths import costs
from gps_idg.maths.action_costs import CoshControlCost, DisturbancePenalty
from gps_idg.maths.idg import game_backward
from gps_idg.maths.ilqg import Model, TrajOptConfig, idg, ilqg, initial_disturbance, lq_expansion
from gps_idg.maths.lqr import lqr_backward
from gps_idg.maths.state_costs import SmoothAbsStateCost
from gps_idg.maths.youbot_cost import YOUBOT_CONTROL_SCALE, YOUBOT_DISTURBANCE_SCALE
from gps_idg.config import require

__all__ = [
    "PAPER_GAMMAS",
    "PAPER_ITERATIONS",
    "TrajOptStageConfig",
    "stage_cost",
    "solver_config",
    "closed_loop",
    "Rollout",
    "final_gains",
    "matched_random_disturbance",
    "run_trajopt",
    "CSV_COLUMNS",
]

PAPER_GAMMAS = (10.0, 5.0, 3.0, 1.5, 0.65, 0.1, 2e-3, 1e-5, 2e-5)
"""The seed paper's youBot gamma sweep (in its order)."""

PAPER_ITERATIONS = {"ilqg": (3, 4), "idg": (5, 7)}
"""Iterations the seed paper reports for reaching the goal: iLQG 3-4, iDG 5-7."""


@dataclass(frozen=True)
class TrajOptStageConfig:
    """The trajopt stage: which solver, goals, gammas, costs, solver settings and evaluation."""

    solver: Literal["ilqg", "idg"] = "idg"
    """'ilqg': iLQG alone, nominal evaluation. 'idg': iLQG baseline plus iDG per gamma, and the
    closed-loop comparison under the trained adversaries."""
    goals: tuple[int, ...] = (0, 1)
    """youBot conditions to drive to (0 far-left (1.5, 1.5), 1 far-right (1.5, -1.5))."""
    T: int = 0
    """Horizon in control steps of 0.1 s; 0 uses the task's own (150)."""
    gammas: tuple[float, ...] = PAPER_GAMMAS
    """Disturbance weights of the game (solver='idg'); larger is a weaker adversary."""
    pose_weights: tuple[float, float, float] = (1.0, 1.0, 0.8)
    """wx of the smooth-abs pose cost on (x, y, theta) (the paper's)."""
    pose_alpha: float = 1e-4
    """alpha of sqrt(alpha + dq' diag(wx) dq) (m^2; the paper's)."""
    control_weights: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0)
    """wu of the cosh control cost (the paper's)."""
    control_scale: float = YOUBOT_CONTROL_SCALE
    """Multiplier alpha_u^2 of the cosh control cost (paper: alpha^2 = 1e-8; ours 0.1, see the
    module docstring)."""
    disturbance_weights: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0)
    """wv of the cosh disturbance penalty (the paper's)."""
    disturbance_scale: float = YOUBOT_DISTURBANCE_SCALE
    """Multiplier alpha_v^2 of the disturbance penalty gamma alpha_v^2 C(v) (paper: 1e-8)."""
    cosh_elementwise: bool = True
    """Per-wheel cosh terms sum_i cosh(w_i a_i) - 1 (diagonal Hessian) instead of the paper's
    cosh(w'a) - 1 (rank-one Hessian)."""
    feedback_gains: Literal["final", "solver"] = "final"
    """Gains of the evaluated controllers: 'final' recomputes the backward pass at the final
    trajectory with the smallest regulariser (0, then 1e-6, 1e-5, ...) that is positive
    definite (iLQG) or a saddle (iDG); 'solver' keeps the solver's last backward pass, whose
    regulariser is wherever the schedule stood when the run stopped (up to ~30 after failed line
    searches, which damps the feedback)."""
    schedule: Literal["tassa", "paper"] = "tassa"
    """Regularisation schedule of both solvers (gps_idg.maths.ilqg)."""
    max_iter: int = 50
    """Iteration limit of each solver run."""
    tol_rel: float = 1e-4
    """Stop when an accepted step changes the objective by less than tol_rel |J|."""
    tol_grad: float = 1e-5
    """Stop when the mean relative feedforward falls below this."""
    mu_init: float = 1.0
    """Initial regulariser (the paper's rho0 = 1)."""
    idg_warm_start: Literal["ilqg", "zero"] = "zero"
    """Initial controls of iDG: zero torques (as iLQG, so the iteration counts compare with the
    paper's), or the goal's iLQG solution."""
    init_disturbance_variance: float = 0.02
    """Variance ((N m)^2) of the initial adversary schedule, Gaussian-filtered noise drawn once
    per goal (the paper: 2.0, which pushes our base tens of metres away before the first
    iteration); 0 starts the adversary from v = 0."""
    init_disturbance_smooth: float = 2.0
    """Standard deviation (control steps) of the Gaussian filter of the initial adversary."""
    random_seeds: int = 3
    """Random matched-energy disturbances per gamma (solver='idg'); 0 skips them."""
    random_smooth: float = 2.0
    """Standard deviation (control steps) of the Gaussian filter of the random disturbances."""
    render: bool = True
    """Render videos of the iLQG run and one iDG run per goal (needs an OpenGL backend, e.g.
    MUJOCO_GL=egl)."""
    video_gamma: float = 1.5
    """Gamma of the rendered iDG run (the nearest sweep gamma in log scale), shown under its
    own adversary."""
    video_fps: int = 5
    """Frames per second of the videos."""
    video_stride: int = 2
    """Render every video_stride-th control step (stride 2 at fps 5 is real time)."""
    video_size: tuple[int, int] = (240, 320)
    """Frame (height, width) in pixels."""

    def __post_init__(self) -> None:
        require(self.solver in ("ilqg", "idg"), "solver", f"must be 'ilqg' or 'idg', got {self.solver!r}")
        require(self.schedule in ("tassa", "paper"), "schedule",
                f"must be 'tassa' or 'paper', got {self.schedule!r}")
        require(self.feedback_gains in ("final", "solver"), "feedback_gains",
                f"must be 'final' or 'solver', got {self.feedback_gains!r}")
        require(self.idg_warm_start in ("ilqg", "zero"), "idg_warm_start",
                f"must be 'ilqg' or 'zero', got {self.idg_warm_start!r}")
        require(len(self.goals) > 0, "goals", "needs at least one goal")
        require(all(g >= 0 for g in self.goals), "goals", f"must be condition indices >= 0, got {self.goals}")
        require(len(set(self.goals)) == len(self.goals), "goals", f"has duplicates: {self.goals}")
        require(self.T >= 0, "T", f"must be >= 0, got {self.T}")
        if self.solver == "idg":
            require(len(self.gammas) > 0, "gammas", "solver 'idg' needs at least one gamma")
        require(all(g > 0 and math.isfinite(g) for g in self.gammas), "gammas",
                f"must be finite and > 0, got {self.gammas}")
        require(len(set(self.gammas)) == len(self.gammas), "gammas", f"has duplicates: {self.gammas}")
        require(self.pose_alpha > 0, "pose_alpha", f"must be > 0, got {self.pose_alpha}")
        require(all(w >= 0 for w in self.pose_weights), "pose_weights", f"must be >= 0, got {self.pose_weights}")
        require(len(self.control_weights) == 4, "control_weights",
                f"needs 4 entries (one per wheel), got {len(self.control_weights)}")
        require(len(self.disturbance_weights) == 4, "disturbance_weights",
                f"needs 4 entries (one per wheel), got {len(self.disturbance_weights)}")
        require(self.control_scale > 0, "control_scale", f"must be > 0, got {self.control_scale}")
        require(self.disturbance_scale > 0, "disturbance_scale", f"must be > 0, got {self.disturbance_scale}")
        require(self.max_iter >= 1, "max_iter", f"must be >= 1, got {self.max_iter}")
        require(self.tol_rel >= 0, "tol_rel", f"must be >= 0, got {self.tol_rel}")
        require(self.tol_grad >= 0, "tol_grad", f"must be >= 0, got {self.tol_grad}")
        require(self.mu_init >= 0, "mu_init", f"must be >= 0, got {self.mu_init}")
        require(self.init_disturbance_variance >= 0, "init_disturbance_variance",
                f"must be >= 0, got {self.init_disturbance_variance}")
        require(self.init_disturbance_smooth >= 0, "init_disturbance_smooth",
                f"must be >= 0, got {self.init_disturbance_smooth}")
        require(self.random_seeds >= 0, "random_seeds", f"must be >= 0, got {self.random_seeds}")
        require(self.random_smooth >= 0, "random_smooth", f"must be >= 0, got {self.random_smooth}")
        require(self.video_gamma > 0, "video_gamma", f"must be > 0, got {self.video_gamma}")
        require(self.video_fps >= 1, "video_fps", f"must be >= 1, got {self.video_fps}")
        require(self.video_stride >= 1, "video_stride", f"must be >= 1, got {self.video_stride}")
        require(len(self.video_size) == 2 and min(self.video_size) >= 16, "video_size",
                f"must be (height, width) of at least 16 pixels, got {self.video_size}")


# --------------------------------------------------------------------------------------------
# Costs, solver settings, closed-loop evaluation
# --------------------------------------------------------------------------------------------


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
                         schedule=cfg.schedule, mu_init=cfg.mu_init, keep_history=keep_history)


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


# --------------------------------------------------------------------------------------------
# Solver runs (one per goal, and per goal x gamma), serial or in spawned worker processes
# --------------------------------------------------------------------------------------------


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


def _label(goal: int, gamma: float | None) -> str:
    """Run name: goal0_ilqg, goal0_idg_gamma1.5 (also the TensorBoard {g} of trajopt_{g}/...)."""
    return f"goal{goal}_ilqg" if gamma is None else f"goal{goal}_idg_gamma{gamma:g}"


def _make_env(cfg: TrajOptStageConfig, goal: int) -> Any:
    from gps_idg import envs

    options = {"T": cfg.T} if cfg.T else {}
    return envs.make("youbot", condition=int(goal), **options)


def _solve(payload: dict) -> dict:
    """One solver run: iLQG (gamma None) or iDG at gamma, on one goal; arrays and diagnostics."""
    from threadpoolctl import threadpool_limits

    cfg: TrajOptStageConfig = payload["cfg"]
    goal, gamma = payload["goal"], payload["gamma"]
    env = _make_env(cfg, goal)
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
        "label": _label(goal, gamma),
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


def _worker_init() -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")


def _map(payloads: list[dict], workers: int, bar: Any) -> list[dict]:
    """_solve over payloads, in order; spawned processes when workers > 1 (same results)."""
    out: list[dict | None] = [None] * len(payloads)
    if workers <= 1 or len(payloads) <= 1:
        for i, p in enumerate(payloads):
            out[i] = _solve(p)
            bar.set_postfix_str(out[i]["record"]["label"])
            bar.update(1)
        return out  # type: ignore[return-value]
    ctx = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(max_workers=min(workers, len(payloads)), mp_context=ctx,
                                                initializer=_worker_init) as pool:
        futures = {pool.submit(_solve, p): i for i, p in enumerate(payloads)}
        for fut in concurrent.futures.as_completed(futures):
            out[futures[fut]] = fut.result()
            bar.set_postfix_str(out[futures[fut]]["record"]["label"])
            bar.update(1)
    return out  # type: ignore[return-value]


# --------------------------------------------------------------------------------------------
# Evaluation
# --------------------------------------------------------------------------------------------


def _evaluate_goal(cfg: TrajOptStageConfig, seed: int, goal: int, solved: dict) -> tuple[list[dict], dict]:
    """Every controller of one goal against every disturbance; (rows, closed-loop paths).

    solved: label -> _solve output. Returns the aggregated rows and, for the figure, the x-y
    paths {(label, attack_gamma): xs} under each adversary.
    """
    env = _make_env(cfg, goal)
    task = stage_cost(cfg, env.goal)
    limit = float(env.action_spec().maximum[0])
    T, dV = env.T, env.dV
    controllers = [(None, solved[_label(goal, None)])]
    attacks: list[tuple[str, float | None, int]] = [("none", None, 0)]
    if cfg.solver == "idg":
        controllers += [(g, solved[_label(goal, g)]) for g in cfg.gammas]
        for i, g in enumerate(cfg.gammas):
            attacks.append(("adversary", g, i))
        if cfg.random_seeds:
            for i, g in enumerate(cfg.gammas):
                attacks.append(("random", g, i))
    random_schedules: dict[float, list[np.ndarray]] = {}
    for kind, g, i in attacks:
        if kind == "random":
            energy = solved[_label(goal, g)]["record"]["disturbance_energy"]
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
                adv = solved[_label(goal, g)]["arrays"]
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


def _find(rows: list[dict], goal: int, controller: str, cgamma: float | None, kind: str,
          agamma: float | None) -> dict | None:
    for r in rows:
        if (r["goal"] == goal and r["controller"] == controller and r["controller_gamma"] == cgamma
                and r["disturbance"] == kind and r["attack_gamma"] == agamma):
            return r
    return None


def _comparison(cfg: TrajOptStageConfig, rows: list[dict], runs: list[dict]) -> list[dict]:
    """iLQG vs the iDG controller of each gamma, both under that gamma's trained adversary."""
    out = []
    for goal in cfg.goals:
        ilqg_nom = _find(rows, goal, "ilqg", None, "none", None)
        for g in cfg.gammas:
            run = next(r for r in runs if r["goal"] == goal and r["gamma"] == g)
            idg_nom = _find(rows, goal, "idg", g, "none", None)
            il = _find(rows, goal, "ilqg", None, "adversary", g)
            dg = _find(rows, goal, "idg", g, "adversary", g)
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
            ir = _find(rows, goal, "ilqg", None, "random", g)
            dr = _find(rows, goal, "idg", g, "random", g)
            if ir is not None and dr is not None:
                rec.update({"ilqg_random_distance": ir["final_distance"], "idg_random_distance": dr["final_distance"],
                            "ilqg_random_cost": ir["cost"], "idg_random_cost": dr["cost"]})
            out.append(rec)
    return out


CSV_COLUMNS = ("goal", "controller", "controller_gamma", "disturbance", "attack_gamma", "samples",
               "final_distance", "final_distance_max", "success_rate", "cost", "cost_max",
               "disturbance_energy", "diverged", "controller_iterations", "controller_converged",
               "controller_saddle_point")


def _write_csv(path: Path, rows: list[dict]) -> None:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=CSV_COLUMNS, lineterminator="\n")
    writer.writeheader()
    for r in rows:
        writer.writerow({k: ("" if r[k] is None else r[k]) for k in CSV_COLUMNS})
    checkpoint.atomic_write_text(path, buf.getvalue())


# --------------------------------------------------------------------------------------------
# Figures and videos
# --------------------------------------------------------------------------------------------


def plot_trajectories(goal: int, goal_xy: np.ndarray, solved: dict, paths: dict,
                      gammas: tuple[float, ...], dt: float):
    """Figure of one goal: the solvers' x-y trajectories (left: iLQG and each gamma's iDG with
    its adversary, start, goal, 0.1 m circle) and, per gamma, the distance to the goal over time
    of the iLQG (dashed) and iDG (solid) controllers under that gamma's trained adversary (right).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = 2 if gammas else 1
    fig, axes = plt.subplots(1, panels, figsize=(5.4 * panels + 1.8, 5.0), squeeze=False)
    axes = axes[0]
    cmap = plt.get_cmap("viridis")
    order = sorted(gammas, reverse=True)
    colour = {g: cmap(i / max(1, len(order) - 1)) for i, g in enumerate(order)}
    ax = axes[0]
    il = solved[_label(goal, None)]["arrays"]["xs"]
    ax.plot(il[:, 0], il[:, 1], color="black", linewidth=2.5, label="iLQG")
    for g in gammas:
        xs = solved[_label(goal, g)]["arrays"]["xs"]
        saddle = solved[_label(goal, g)]["record"]["saddle_point"]
        ax.plot(xs[:, 0], xs[:, 1], "-" if saddle else ":", color=colour[g], label=f"iDG gamma={g:g}")
    ax.plot(0.0, 0.0, "o", color="tab:blue", markersize=7, label="start")
    ax.plot(goal_xy[0], goal_xy[1], "*", color="tab:red", markersize=12, label="goal")
    ax.add_patch(plt.Circle((goal_xy[0], goal_xy[1]), 0.1, fill=False, color="tab:red", linestyle="--"))
    ax.set_xlim(-2.1, 2.1)
    ax.set_ylim(-2.1, 2.1)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, far)")
    ax.set_ylabel("y (m, left)")
    ax.grid(alpha=0.3)
    ax.set_title(f"goal {goal}: solver trajectories (iDG with its adversary)", fontsize=10)
    if not gammas:
        ax.legend(loc="center left", bbox_to_anchor=(1.02, 0.5), fontsize=7)
    else:
        ax = axes[1]
        for g in gammas:
            for label, style in ((_label(goal, None), "--"), (_label(goal, g), "-")):
                p = paths.get((label, g))
                if p is not None:
                    d = np.linalg.norm(p - goal_xy, axis=-1)
                    ax.plot(dt * np.arange(d.shape[0]), d, style, color=colour[g],
                            label=f"gamma={g:g}" if style == "-" else None)
        ax.plot([], [], "-", color="black", linewidth=2.5, label="iLQG (left)")
        ax.plot([], [], "--", color="gray", label="iLQG controller (right)")
        ax.plot([], [], "-", color="gray", label="iDG controller")
        ax.plot([], [], ":", color="gray", label="iDG, no saddle point")
        ax.plot([], [], "o", color="tab:blue", label="start")
        ax.plot([], [], "*", color="tab:red", markersize=10, label="goal")
        ax.axhline(0.1, color="tab:red", linestyle=":", label="0.1 m")
        ax.set_yscale("log")
        ax.set_xlabel("time (s)")
        ax.set_ylabel("distance to the goal (m)")
        ax.grid(alpha=0.3, which="both")
        ax.set_title(f"goal {goal}: closed loop under the trained adversaries", fontsize=10)
        ax.legend(loc="center left", bbox_to_anchor=(1.02, 0.5), fontsize=7)
    fig.tight_layout()
    return fig


def _frames(env: Any, xs: np.ndarray, cfg: TrajOptStageConfig) -> np.ndarray:
    """uint8 [F, H, W, 3] frames of the states xs[::stride] (and the last one)."""
    idx = list(range(0, xs.shape[0], cfg.video_stride))
    if idx[-1] != xs.shape[0] - 1:
        idx.append(xs.shape[0] - 1)
    h, w = cfg.video_size
    out = []
    for t in idx:
        env.set_state(xs[t])
        out.append(env.render(height=h, width=w, camera_id=env.video_camera))  # youBot: tracked
    return np.stack(out)


def _write_video(path_stem: Path, frames: np.ndarray, fps: int) -> Path:
    """MP4 when imageio-ffmpeg is installed, else GIF; written atomically. Returns the path."""
    import imageio.v3 as iio

    ext = ".mp4" if importlib.util.find_spec("imageio_ffmpeg") is not None else ".gif"
    path = path_stem.parent / (path_stem.name + ext)  # not with_suffix: labels hold dots (gamma0.65)
    if ext == ".gif":
        data = iio.imwrite("<bytes>", frames, extension=".gif", duration=1000.0 / fps, loop=0)
    else:
        data = iio.imwrite("<bytes>", frames, extension=".mp4", fps=fps)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def _nearest_gamma(gammas: tuple[float, ...], target: float) -> float:
    return min(gammas, key=lambda g: abs(math.log(g) - math.log(target)))


# --------------------------------------------------------------------------------------------
# The stage
# --------------------------------------------------------------------------------------------


def run_trajopt(config: Any, run_dir: Path, monitor: Any, progress: bool, timings: dict) -> dict:
    """The trajopt stage of an experiment; returns the ``trajopt`` section of results.json.

    Args:
      config: the experiment config (fields ``name``, ``seed``, ``trajopt``: a
        TrajOptStageConfig, ``workers``).
      run_dir: the run directory (outputs are written there).
      monitor: a gps_idg.monitor.Monitor, or None.
      progress: show a tqdm progress bar.
      timings: dict that receives the wall times under ``'trajopt'``.
    """
    from tqdm.auto import tqdm

    cfg: TrajOptStageConfig = config.trajopt
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    workers = int(getattr(config, "workers", 1))
    seed = int(config.seed)
    gammas = tuple(float(g) for g in cfg.gammas) if cfg.solver == "idg" else ()
    stage_times: dict[str, Any] = {"solve": {}}
    timings["trajopt"] = stage_times
    start = time.perf_counter()
    n_runs = len(cfg.goals) * (1 + len(gammas))
    n_render = 2 * len(cfg.goals) if (cfg.render and gammas) else (len(cfg.goals) if cfg.render else 0)
    bar = tqdm(total=n_runs + len(cfg.goals) + n_render, desc=f"{config.name} trajopt",
               disable=not progress, dynamic_ncols=True)
    try:
        # 1. iLQG per goal and (idg) the game per goal x gamma; a warm-started game waits for
        #    its goal's iLQG solution, a cold one runs in the same batch.
        base = [{"cfg": cfg, "goal": g, "gamma": None, "gamma_index": None, "us0": None, "seed": seed}
                for g in cfg.goals]
        warm = cfg.idg_warm_start == "ilqg"

        def games() -> list[dict]:
            out = []
            for goal in cfg.goals:
                us0 = solved[_label(goal, None)]["arrays"]["us"] if warm else None
                out += [{"cfg": cfg, "goal": goal, "gamma": g, "gamma_index": i, "us0": us0, "seed": seed}
                        for i, g in enumerate(gammas)]
            return out

        solved: dict[str, dict] = {}
        batches = [base, games] if warm else [base + games()]
        for batch in batches:
            for out in _map(batch() if callable(batch) else batch, workers, bar):
                solved[out["record"]["label"]] = out
        for label, out in solved.items():
            stage_times["solve"][label] = out["wall_time"]
        runs = [solved[_label(goal, g)]["record"] for goal in cfg.goals for g in (None, *gammas)]

        # 2. Closed-loop evaluation.
        tic = time.perf_counter()
        rows, paths = [], {}
        for goal in cfg.goals:
            bar.set_postfix_str(f"evaluate goal {goal}")
            r, p = _evaluate_goal(cfg, seed, goal, solved)
            rows += r
            paths.update(p)
            bar.update(1)
        stage_times["evaluation"] = time.perf_counter() - tic
        _write_csv(run_dir / "trajopt.csv", rows)
        comparison = _comparison(cfg, rows, runs) if gammas else []

        # 3. Figures, TensorBoard.
        from gps_idg.media import save_figure

        figures = []
        dt = float(_make_env(cfg, cfg.goals[0]).dt)  # (s) control step
        for goal in cfg.goals:
            goal_xy = np.asarray(solved[_label(goal, None)]["record"]["goal_position"])
            fig = plot_trajectories(goal, goal_xy, solved, paths, gammas, dt)
            name = f"trajectories_goal{goal}.png"
            save_figure(fig, run_dir / name, monitor, f"trajopt/trajectories_goal_{goal}")
            figures.append(name)
        if monitor is not None:
            _log_scalars(monitor, cfg, solved, rows, gammas)

        # 4. Videos.
        videos = []
        if cfg.render:
            tic = time.perf_counter()
            vg = _nearest_gamma(gammas, cfg.video_gamma) if gammas else None
            for goal in cfg.goals:
                env = _make_env(cfg, goal)
                shows = [(_label(goal, None), "nominal iLQG run")]
                if vg is not None:
                    shows.append((_label(goal, vg), "iDG run under its own adversary"))
                for label, what in shows:
                    bar.set_postfix_str(f"render {label}")
                    frames = _frames(env, solved[label]["arrays"]["xs"], cfg)
                    path = _write_video(run_dir / f"video_{label}", frames, cfg.video_fps)
                    videos.append({"file": path.name, "goal": int(goal), "run": label, "shows": what,
                                   "frames": int(frames.shape[0]), "fps": cfg.video_fps})
                    if monitor is not None:
                        monitor.video(f"trajopt/video_{label}", frames, fps=cfg.video_fps)
                    bar.update(1)
            stage_times["render"] = time.perf_counter() - tic
        if monitor is not None:
            monitor.flush()
    finally:
        bar.close()
    stage_times["total"] = time.perf_counter() - start
    return {
        "solver": cfg.solver,
        "goals": [int(g) for g in cfg.goals],
        "gammas": list(gammas),
        "runs": runs,
        "evaluations": rows,
        "comparison": comparison,
        "paper_iterations": {k: list(v) for k, v in PAPER_ITERATIONS.items()},
        "summary": _summary(cfg, runs, comparison),
        "figures": figures,
        "videos": videos,
        "csv": "trajopt.csv",
    }


def _summary(cfg: TrajOptStageConfig, runs: list[dict], comparison: list[dict]) -> dict:
    """Headline numbers: success of iLQG and of iDG at gamma >= 1.5, iteration ranges, and how
    often the iDG controller beats iLQG under the trained adversaries (saddle-point gammas)."""
    il = [r for r in runs if r["solver"] == "ilqg"]
    out: dict[str, Any] = {
        "ilqg_success_all": all(r["success"] for r in il),
        "ilqg_iterations": [r["iterations"] for r in il],
        "ilqg_iterations_to_goal": [r["iterations_to_goal"] for r in il],
    }
    dg = [r for r in runs if r["solver"] == "idg"]
    if dg:
        high = [r for r in dg if r["gamma"] >= 1.5]
        out["idg_success_all_gamma_ge_1.5"] = all(r["success"] for r in high) if high else None
        out["idg_iterations_gamma_ge_1.5"] = [r["iterations"] for r in high]
        saddle = [c for c in comparison if c["saddle_point"]]
        out["saddle_point_gammas"] = sorted({c["gamma"] for c in saddle})
        out["idg_lower_attack_distance"] = f"{sum(c['idg_lower_attack_distance'] for c in saddle)}/{len(saddle)}"
        out["idg_lower_attack_cost"] = f"{sum(c['idg_lower_attack_cost'] for c in saddle)}/{len(saddle)}"
        out["idg_lower_cost_increase"] = f"{sum(c['idg_lower_cost_increase'] for c in saddle)}/{len(saddle)}"
    return out


def _log_scalars(monitor: Any, cfg: TrajOptStageConfig, solved: dict, rows: list[dict],
                 gammas: tuple[float, ...]) -> None:
    """Per-run solver curves and, per goal, the per-gamma summary (x-axis: index in the sweep)."""
    for label, out in solved.items():
        rec, mu = out["record"], out["arrays"]["mu"]
        for i, c in enumerate(rec["objective_history"]):
            monitor.scalars({f"trajopt_{label}/cost": c}, i)
        for i, m in enumerate(mu):
            monitor.scalars({f"trajopt_{label}/regularisation": float(m)}, i + 1)
        monitor.scalars({f"trajopt_{label}/solver_time": out["wall_time"]}, 0)
    for goal in cfg.goals:
        for i, g in enumerate(gammas):
            rec = solved[_label(goal, g)]["record"]
            il = _find(rows, goal, "ilqg", None, "adversary", g)
            dg = _find(rows, goal, "idg", g, "adversary", g)
            monitor.scalars({
                "trajopt/log10_gamma": math.log10(g),
                f"trajopt/idg_final_distance_goal_{goal}": rec["final_distance"],
                f"trajopt/idg_iterations_goal_{goal}": rec["iterations"],
                f"trajopt/attack_final_distance_ilqg_goal_{goal}": il["final_distance"],
                f"trajopt/attack_final_distance_idg_goal_{goal}": dg["final_distance"],
                f"trajopt/attack_cost_ilqg_goal_{goal}": il["cost"],
                f"trajopt/attack_cost_idg_goal_{goal}": dg["cost"],
            }, i)
