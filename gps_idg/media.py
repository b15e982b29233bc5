"""What a person watches: rollout videos and the GPS learning curve.

- `render_states(env, X)`: frames [F, H, W, 3] of a state trajectory, from the environment's
  `video_camera` (peg: the `side` camera on the workspace; youBot: `track`, following the base
  from behind and above with the goal in view). Needs an OpenGL backend (MUJOCO_GL=egl headless).
- `write_video(path, frames, fps)`: an H.264 mp4 through imageio's ffmpeg plugin (imageio-ffmpeg
  ships the ffmpeg binary).
- `policy_video(gps, ...)`: the noiseless rollout of the current policy (local controllers for
  traj_opt) on the first training condition, rendered in an environment of its own (the
  training environments and every random draw of the run are untouched).
- `learning_curve(history)`: the figure of a GPS run's per-iteration records: sample cost and the
  noiseless policy cost, and the final distances on training and held-out conditions.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

__all__ = ["render_states", "write_video", "policy_video", "learning_curve", "write_learning_curve",
           "VIDEO_SIZE", "EVAL_VIDEO_SIZE"]

VIDEO_SIZE = (240, 320)
"""(height, width) of the videos a GPS run writes (TensorBoard and the run directory)."""
EVAL_VIDEO_SIZE = (360, 480)
"""(height, width) of `python -m gps_idg.evaluate --video`."""


def render_states(env: Any, X: np.ndarray, height: int = VIDEO_SIZE[0], width: int = VIDEO_SIZE[1],
                  camera: str | int | None = None) -> np.ndarray:
    """uint8 frames [F, height, width, 3] of the states X [F, dX] (sets env's physics state)."""
    cam = env.video_camera if camera is None else camera
    frames = np.empty((len(X), height, width, 3), dtype=np.uint8)
    for i, x in enumerate(np.asarray(X, dtype=np.float64)):
        env.set_state(x)
        frames[i] = env.render(height=height, width=width, camera_id=cam)
    return frames


def write_video(path: str | Path, frames: np.ndarray, fps: float) -> Path:
    """Write frames [F, H, W, 3] uint8 as an mp4 (H.264, yuv420p; H and W should be even)."""
    import imageio.v2 as imageio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with imageio.get_writer(path, format="FFMPEG", mode="I", fps=float(fps), codec="libx264",
                            pixelformat="yuv420p", macro_block_size=1, quality=6) as writer:
        for frame in frames:
            writer.append_data(np.asarray(frame, dtype=np.uint8))
    return path


def policy_video(gps: Any, height: int = VIDEO_SIZE[0], width: int = VIDEO_SIZE[1]) -> tuple[np.ndarray, float]:
    """Frames of the current policy's noiseless rollout on the first training condition, and the
    frame rate (one frame per control step, real time)."""
    from gps_idg import sampling
    from gps_idg.maths.linear_gaussian import LinearGaussianPolicy
    from gps_idg.tasks import Observation, make_envs

    task = gps.task
    env = make_envs(task, task.train_conditions[:1], gps.seed)[0]
    if gps.policy is not None:
        observation = Observation.for_envs(task, [env])
        policy = gps.policy

        def controller(t: int, x: np.ndarray, noise: np.ndarray | None) -> np.ndarray:
            return policy.act(t, observation(x), None)
    else:
        controller = LinearGaussianPolicy.stack([gps.local.controllers[0]])
    samples = sampling.sample_noiseless([env], controller)
    return render_states(env, samples.X_all[0, 0], height, width), 1.0 / float(env.dt)


def _mean_of(history: Sequence[dict], key: str) -> np.ndarray:
    out = []
    for h in history:
        values = [v for v in (h.get(key) or []) if v is not None]
        out.append(float(np.mean(values)) if values else np.nan)
    return np.asarray(out)


def learning_curve(history: Sequence[dict], title: str = "") -> Any:
    """Matplotlib figure of a GPS run's records (`GPS.history`): costs and final distances."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    itr = np.array([h["iteration"] for h in history])
    fig, (ax_c, ax_d) = plt.subplots(1, 2, figsize=(9, 3.4), constrained_layout=True)
    ax_c.plot(itr, [h["cost_mean"] for h in history], "o-", label="samples (mean)")
    policy_cost = _mean_of(history, "train_cost")
    if np.isfinite(policy_cost).any():
        ax_c.plot(itr, policy_cost, "s-", label="noiseless controller / policy")
    ax_c.set_xlabel("iteration")
    ax_c.set_ylabel("cost")
    ax_c.legend(fontsize=8)
    for key, label in (("train_final_distance", "training"), ("heldout_final_distance", "held out"),
                       ("local_final_distance", "local controllers")):
        d = _mean_of(history, key)
        if np.isfinite(d).any():
            ax_d.plot(itr, d, "o-", label=label)
    ax_d.set_xlabel("iteration")
    ax_d.set_ylabel("final distance (m), mean")
    ax_d.legend(fontsize=8)
    for ax in (ax_c, ax_d):
        ax.grid(alpha=0.3)
        ax.xaxis.get_major_locator().set_params(integer=True)
    if title:
        fig.suptitle(title, fontsize=10)
    return fig


def save_figure(fig: Any, path: str | Path, monitor: Any = None, tag: str | None = None, step: int = 0,
                dpi: int = 110, close: bool = True) -> Path:
    """Write `fig` to the PNG file `path` (atomically) and, with a monitor, the same PNG as the
    TensorBoard image `tag`: the figure is drawn once (drawing, not encoding, is what costs:
    a second render for TensorBoard's `add_figure` doubled the time a run spent on figures)."""
    import io

    from gps_idg import checkpoint

    png = io.BytesIO()
    fig.savefig(png, format="png", dpi=dpi)
    if close:
        import matplotlib.pyplot as plt

        plt.close(fig)
    path = Path(path)
    checkpoint.atomic_write_bytes(path, png.getvalue())
    if monitor is not None and tag is not None:
        monitor.png(tag, png.getvalue(), step)
        monitor.flush()
    return path


def write_learning_curve(history: Sequence[dict], path: str | Path, monitor: Any = None,
                         title: str = "") -> Path:
    """Save `learning_curve` as a PNG and, with a monitor, as the figure `gps/learning_curve`."""
    return save_figure(learning_curve(history, title), path, monitor, "gps/learning_curve", step=len(history))
