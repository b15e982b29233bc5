"""The `gps` stage of an experiment: train with `GPS`, checkpoint every iteration, then the outputs.

`train_gps` runs the loop (`gps_idg.loop.gps.GPS`) with a checkpoint after every iteration (and
continues from it on `--resume`), writes results.json and timings.json as it goes, renders the
policy's videos (`gps_video`) and ends with the learning curve and the policy's exports
(`finish_gps`); `gps_results` is the `gps` section of results.json.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from gps_idg import checkpoint
from gps_idg.loop.gps import GPS

if TYPE_CHECKING:
    from gps_idg.experiment import ExperimentConfig

__all__ = ["train_gps", "gps_video", "finish_gps", "gps_results"]


def _progress(total: int, desc: str, enabled: bool, initial: int = 0):
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, disable=not enabled, initial=initial, dynamic_ncols=True, leave=True)


def train_gps(config: ExperimentConfig, run_dir: Path, monitor: Any, resume: bool, progress: bool,
              results: dict, timings: dict) -> Any:
    """The GPS stage with a checkpoint after every iteration; returns the trained `GPS`."""
    gps = GPS(config.gps, config.task, config.seed, monitor=monitor)
    ck_path = run_dir / "checkpoint.pt"
    if resume and ck_path.is_file():
        state = checkpoint.load(ck_path)
        if "gps" in state:
            gps.load_state_dict(state["gps"])
    bar = _progress(config.gps.iterations, f"{config.name} {config.gps.algorithm}", progress,
                    initial=gps.iteration_index)
    stage_times = timings.setdefault("gps", [])
    del stage_times[gps.iteration_index:]  # the times of the iterations the checkpoint holds
    while gps.iteration_index < config.gps.iterations:
        tic = time.perf_counter()
        record = gps.iteration()
        stage_times.append(time.perf_counter() - tic)
        results["gps"] = gps_results(gps)
        checkpoint.save(ck_path, {"gps": gps.state_dict()})
        # Continue from exactly what was written (array layouts included), so a resumed run
        # reproduces an uninterrupted one bit for bit.
        gps.load_state_dict(checkpoint.load(ck_path)["gps"])
        checkpoint.atomic_write_json(run_dir / "results.json", results)
        checkpoint.atomic_write_json(run_dir / "timings.json", timings)
        gps_video(config, gps, run_dir, monitor)
        postfix = {"cost": f"{record['cost_mean']:.4g}"}
        if "train_success" in record:
            postfix["success"] = f"{np.mean(record['train_success']):.2f}"
        bar.set_postfix(postfix)
        bar.update(1)
    bar.close()
    results["gps"] = gps_results(gps)
    finish_gps(config, gps, run_dir, monitor)
    return gps


def gps_video(config: ExperimentConfig, gps: Any, run_dir: Path, monitor: Any) -> Path | None:
    """After iteration i (gps.iteration_index = i + 1): with `gps.video_every` > 0, every
    video_every iterations (i = 0, video_every, ...) and after the last, the policy's noiseless
    rollout on the first training condition as videos/iteration_<i>.mp4 and the TensorBoard
    video `gps/video` at step i (every second frame, tiny). Rendering touches no training state."""
    every, i = config.gps.video_every, gps.iteration_index - 1
    if every <= 0 or not (i % every == 0 or gps.iteration_index == config.gps.iterations):
        return None
    from gps_idg import media

    frames, fps = media.policy_video(gps)
    path = media.write_video(run_dir / "videos" / f"iteration_{i:03d}.mp4", frames, fps)
    if monitor is not None:
        monitor.video("gps/video", frames[::2], step=i, fps=fps / 2)
        monitor.flush()
    return path


def finish_gps(config: ExperimentConfig, gps: Any, run_dir: Path, monitor: Any) -> None:
    """The GPS stage's outputs for a person: the learning curve (learning_curve.png and the
    TensorBoard figure `gps/learning_curve`) and, with a network policy, its exports policy.pt
    and policy.ts (`gps_idg.export`, docs/evaluate.md)."""
    from gps_idg import export, media

    media.write_learning_curve(gps.history, run_dir / "learning_curve.png", monitor,
                               title=f"{config.name} ({config.gps.algorithm})")
    if gps.policy is not None:
        export.write_policy(run_dir, gps.policy, config.task, experiment=config.name, seed=config.seed,
                            iteration=gps.iteration_index, algorithm=config.gps.algorithm)


def gps_results(gps: Any) -> dict:
    """The `gps` section of results.json: per-iteration records and the final metrics."""
    history = gps.history
    evaluated = [h for h in history if "train_success" in h]
    final: dict[str, Any] = {}
    if evaluated:
        last = evaluated[-1]
        final = {
            "iteration": last["iteration"],
            "train_success": last["train_success"],
            "train_success_rate": float(np.mean(last["train_success"])),
            "train_final_distance": last["train_final_distance"],
            "train_cost": last["train_cost"],
            "cost_mean": last["cost_mean"],
        }
        if "heldout_success" in last:
            final["heldout_success"] = last["heldout_success"]
            final["heldout_success_rate"] = float(np.mean(last["heldout_success"])) if last["heldout_success"] else None
            final["heldout_final_distance"] = last["heldout_final_distance"]
        for part in ("train", "heldout"):
            noisy = last.get(f"{part}_success_noisy")
            if noisy:
                final[f"{part}_success_noisy"] = noisy
                final[f"{part}_success_rate_noisy"] = float(np.mean(noisy))
        first = [h["iteration"] for h in evaluated if all(h["train_success"])]
        final["first_full_success_iteration"] = first[0] if first else None
    final["rejected_steps"] = int(sum(int(np.sum(h.get("rejected", []))) for h in history))
    return {"algorithm": gps.config.algorithm, "iterations": history, "final": final}
