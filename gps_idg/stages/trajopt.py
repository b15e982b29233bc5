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

The stage's parts: this module (the config and `run_trajopt`), `trajopt_solve` (the costs and
the solver runs, in workers), `trajopt_eval` (the closed-loop evaluation) and `trajopt_report`
(trajopt.csv, figures, videos, TensorBoard, the summary).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from gps_idg.config import require
from gps_idg.maths.youbot_cost import YOUBOT_CONTROL_SCALE, YOUBOT_DISTURBANCE_SCALE
from gps_idg.stages.report import write_csv
from gps_idg.stages.trajopt_eval import comparison, evaluate_goal
from gps_idg.stages.trajopt_report import CSV_COLUMNS, log_scalars, summary, write_figures, write_videos
from gps_idg.stages.trajopt_solve import run_label, solve_runs

__all__ = ["PAPER_GAMMAS", "PAPER_ITERATIONS", "TrajOptStageConfig", "run_trajopt"]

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
    """Initial regulariser (the paper's rho0 = 1; the solvers' own default is 1e-6)."""
    c_accept: float = 0.5
    """Line-search acceptance ratio of both solvers (the paper's 0.5; the solvers' own default
    is crocoddyl's 0.1)."""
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
        require(0 <= self.c_accept < 1, "c_accept", f"must lie in [0, 1), got {self.c_accept}")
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


def run_trajopt(config: Any, run_dir: Path, monitor: Any, progress: bool, timings: dict) -> dict:
    """The trajopt stage of an experiment; returns the ``trajopt`` section of results.json.

    The solver runs, their closed-loop evaluation (trajopt.csv), the figures and TensorBoard,
    then the videos.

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
        solved = solve_runs(cfg, seed, int(getattr(config, "workers", 1)), bar)
        for label, out in solved.items():
            stage_times["solve"][label] = out["wall_time"]
        runs = [solved[run_label(goal, g)]["record"] for goal in cfg.goals for g in (None, *gammas)]
        tic = time.perf_counter()
        rows, paths = [], {}
        for goal in cfg.goals:
            bar.set_postfix_str(f"evaluate goal {goal}")
            r, p = evaluate_goal(cfg, seed, goal, solved)
            rows += r
            paths.update(p)
            bar.update(1)
        stage_times["evaluation"] = time.perf_counter() - tic
        write_csv(run_dir / "trajopt.csv", CSV_COLUMNS, rows)
        compared = comparison(cfg, rows, runs) if gammas else []
        figures = write_figures(run_dir, monitor, cfg, solved, paths, gammas)
        if monitor is not None:
            log_scalars(monitor, cfg, solved, rows, gammas)
        videos = []
        if cfg.render:
            tic = time.perf_counter()
            videos = write_videos(run_dir, monitor, cfg, solved, gammas, bar)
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
        "comparison": compared,
        "paper_iterations": {k: list(v) for k, v in PAPER_ITERATIONS.items()},
        "summary": summary(cfg, runs, compared),
        "figures": figures,
        "videos": videos,
        "csv": "trajopt.csv",
    }
