"""What the trajopt stage reports: trajopt.csv (`CSV_COLUMNS`), the trajectory figures, the
videos, the TensorBoard scalars and the headline numbers of results.json (`summary`).

Figures: ``trajectories_goal{g}.png`` (x-y paths, and the distance to the goal under each
trained adversary). Videos: ``video_goal{g}_ilqg`` and ``video_goal{g}_idg_gamma{gamma}``, .mp4
when imageio-ffmpeg is installed, else .gif.
"""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from gps_idg.stages.trajopt_eval import find_row
from gps_idg.stages.trajopt_solve import goal_env, run_label

if TYPE_CHECKING:
    from gps_idg.stages.trajopt import TrajOptStageConfig

__all__ = ["CSV_COLUMNS", "plot_trajectories", "write_figures", "write_videos", "log_scalars", "summary"]

CSV_COLUMNS = ("goal", "controller", "controller_gamma", "disturbance", "attack_gamma", "samples",
               "final_distance", "final_distance_max", "success_rate", "cost", "cost_max",
               "disturbance_energy", "diverged", "controller_iterations", "controller_converged",
               "controller_saddle_point")



def write_figures(run_dir: Path, monitor: Any, cfg: TrajOptStageConfig, solved: dict, paths: dict,
                  gammas: tuple[float, ...]) -> list[str]:
    """``trajectories_goal{g}.png`` of every goal (and the same TensorBoard image); their names."""
    from gps_idg.media import save_figure

    names = []
    dt = float(goal_env(cfg, cfg.goals[0]).dt)  # (s) control step
    for goal in cfg.goals:
        goal_xy = np.asarray(solved[run_label(goal, None)]["record"]["goal_position"])
        fig = plot_trajectories(goal, goal_xy, solved, paths, gammas, dt)
        name = f"trajectories_goal{goal}.png"
        save_figure(fig, run_dir / name, monitor, f"trajopt/trajectories_goal_{goal}")
        names.append(name)
    return names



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
    il = solved[run_label(goal, None)]["arrays"]["xs"]
    ax.plot(il[:, 0], il[:, 1], color="black", linewidth=2.5, label="iLQG")
    for g in gammas:
        xs = solved[run_label(goal, g)]["arrays"]["xs"]
        saddle = solved[run_label(goal, g)]["record"]["saddle_point"]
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
            for label, style in ((run_label(goal, None), "--"), (run_label(goal, g), "-")):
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


def write_videos(run_dir: Path, monitor: Any, cfg: TrajOptStageConfig, solved: dict, gammas: tuple[float, ...],
                 bar: Any) -> list[dict]:
    """Per goal, the video of the iLQG run and (idg) of the iDG run at the gamma nearest
    `video_gamma` under its own adversary (and the same TensorBoard videos); their records."""
    from gps_idg.media import render_states

    videos = []
    vg = _nearest_gamma(gammas, cfg.video_gamma) if gammas else None
    h, w = cfg.video_size
    for goal in cfg.goals:
        env = goal_env(cfg, goal)
        shows = [(run_label(goal, None), "nominal iLQG run")]
        if vg is not None:
            shows.append((run_label(goal, vg), "iDG run under its own adversary"))
        for label, what in shows:
            bar.set_postfix_str(f"render {label}")
            xs = solved[label]["arrays"]["xs"]
            idx = list(range(0, xs.shape[0], cfg.video_stride))  # every stride-th state and the last
            if idx[-1] != xs.shape[0] - 1:
                idx.append(xs.shape[0] - 1)
            frames = render_states(env, xs[idx], h, w)  # youBot: the tracking camera
            path = _write_video(run_dir / f"video_{label}", frames, cfg.video_fps)
            videos.append({"file": path.name, "goal": int(goal), "run": label, "shows": what,
                           "frames": int(frames.shape[0]), "fps": cfg.video_fps})
            if monitor is not None:
                monitor.video(f"trajopt/video_{label}", frames, fps=cfg.video_fps)
            bar.update(1)
    return videos


def _write_video(path_stem: Path, frames: np.ndarray, fps: int) -> Path:
    """MP4 when imageio-ffmpeg is installed, else GIF; written atomically. Returns the path."""
    import imageio.v3 as iio

    from gps_idg import checkpoint

    ext = ".mp4" if importlib.util.find_spec("imageio_ffmpeg") is not None else ".gif"
    path = path_stem.parent / (path_stem.name + ext)  # not with_suffix: labels hold dots (gamma0.65)
    if ext == ".gif":
        data = iio.imwrite("<bytes>", frames, extension=".gif", duration=1000.0 / fps, loop=0)
    else:
        data = iio.imwrite("<bytes>", frames, extension=".mp4", fps=fps)
    checkpoint.atomic_write_bytes(path, data)
    return path


def _nearest_gamma(gammas: tuple[float, ...], target: float) -> float:
    return min(gammas, key=lambda g: abs(math.log(g) - math.log(target)))


def summary(cfg: TrajOptStageConfig, runs: list[dict], comparison: list[dict]) -> dict:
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


def log_scalars(monitor: Any, cfg: TrajOptStageConfig, solved: dict, rows: list[dict],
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
            rec = solved[run_label(goal, g)]["record"]
            il = find_row(rows, goal, "ilqg", None, "adversary", g)
            dg = find_row(rows, goal, "idg", g, "adversary", g)
            monitor.scalars({
                "trajopt/log10_gamma": math.log10(g),
                f"trajopt/idg_final_distance_goal_{goal}": rec["final_distance"],
                f"trajopt/idg_iterations_goal_{goal}": rec["iterations"],
                f"trajopt/attack_final_distance_ilqg_goal_{goal}": il["final_distance"],
                f"trajopt/attack_final_distance_idg_goal_{goal}": dg["final_distance"],
                f"trajopt/attack_cost_ilqg_goal_{goal}": il["cost"],
                f"trajopt/attack_cost_idg_goal_{goal}": dg["cost"],
            }, i)
