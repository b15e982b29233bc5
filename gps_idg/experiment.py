"""An experiment: its config tree and the stages `python -m gps_idg.run` runs in order.

Stages (each present when its config section is set):

1. `gps`: train local controllers (traj_opt) or a network policy (mdgps) with GPS;
2. `robustness`: hold the trained policy fixed and sweep gamma with a trained adversary;
3. `trajopt`: model-based iLQG / iDG runs and their closed-loop evaluation (youBot).

The results of every stage go into `results.json` under the stage's name (keys documented in
`docs/results.md`), and a short `summary`. Wall times are kept out of `results.json` (so two runs
with the same seed give identical files) and written to `timings.json` and TensorBoard.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gps_idg import checkpoint
from gps_idg.config import require, to_text_table
from gps_idg.algorithms.gps import GPS, GPSConfig
from gps_idg.algorithms.robustness import RobustnessConfig, run_sweep
from gps_idg.tasks import TaskConfig
from gps_idg.trajopt import TrajOptStageConfig, run_trajopt

__all__ = ["ExperimentConfig", "run_experiment", "train_gps"]


@dataclass(frozen=True)
class ExperimentConfig:
    """The whole configuration of one experiment (`experiments/<name>/config.py: CONFIG`)."""

    name: str
    """Experiment name (the run directory's prefix)."""
    task: TaskConfig = TaskConfig()
    """Environment, conditions, horizon and cost."""
    gps: GPSConfig | None = None
    """The GPS stage, or None to skip it."""
    robustness: RobustnessConfig | None = None
    """The gamma sweep against the trained (or loaded) policy, or None."""
    trajopt: TrajOptStageConfig | None = None
    """Model-based iLQG / iDG runs (youBot), or None."""
    seed: int = 0
    """Seed of every random draw of the run."""
    workers: int = 1
    """Worker processes for independent work (the gammas of a sweep); results do not depend on it."""

    def __post_init__(self) -> None:
        require(bool(self.name), "name", "must not be empty")
        require(self.workers >= 1, "workers", f"must be >= 1, got {self.workers}")
        require(self.gps is not None or self.robustness is not None or self.trajopt is not None,
                "gps", "an experiment needs at least one stage (gps, robustness or trajopt)")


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


def run_experiment(config: ExperimentConfig, run_dir: Path, resume: bool = False, progress: bool = True,
                   hparams: dict[str, Any] | None = None) -> dict:
    """Run every stage of `config` into `run_dir`; returns the results dict (also results.json).

    At the end the run logs its hyperparameters to TensorBoard (`Monitor.hparams`): the
    experiment name, the seed and `hparams` (the overridden fields, see `gps_idg.run`), beside
    its final metrics (`hparam_metrics`).
    """
    from gps_idg.monitor import Monitor

    run_dir = Path(run_dir)
    results_path = run_dir / "results.json"
    results: dict[str, Any] = {"experiment": config.name, "seed": config.seed}
    if resume and results_path.is_file():
        import json

        results = json.loads(results_path.read_text())
    timings: dict[str, Any] = {}
    monitor = Monitor(run_dir / "tb")
    monitor.text("config", to_text_table(config))
    try:
        start = time.perf_counter()
        gps = None
        if config.gps is not None:
            gps = train_gps(config, run_dir, monitor, resume, progress, results, timings)
        if config.robustness is not None:
            results["robustness"] = run_sweep(config, gps, run_dir, monitor, resume, progress, timings)
        if config.trajopt is not None:
            results["trajopt"] = run_trajopt(config, run_dir, monitor, progress, timings)
        results["summary"] = summarise(results)
        timings["total"] = time.perf_counter() - start
        checkpoint.atomic_write_json(results_path, results)
        checkpoint.atomic_write_json(run_dir / "timings.json", timings)
        monitor.hparams({"experiment": config.name, "seed": config.seed, **(hparams or {})},
                        hparam_metrics(results))
    finally:
        monitor.close()
    return results


def hparam_metrics(results: dict) -> dict[str, float | None]:
    """The final metrics logged beside a run's hyperparameters (tags `hparams/*`), where present."""
    from gps_idg.study_stats import censored_value

    out: dict[str, float | None] = {}
    final = results.get("gps", {}).get("final", {})
    for key in ("train_success_rate", "heldout_success_rate", "train_success_rate_noisy",
                "heldout_success_rate_noisy", "first_full_success_iteration"):
        if key in final:
            out[f"hparams/{key}"] = final[key]
    if "cost_mean" in final:
        out["hparams/final_cost_mean"] = final["cost_mean"]
    rob = results.get("robustness")
    if rob:
        star, censored = censored_value(rob, "gamma_star", rob.get("gammas"), none_is_right=True)
        out["hparams/log10_gamma_star"] = None if star is None else float(np.log10(star))
        out["hparams/gamma_star_censored"] = {"none": 0, "left": -1, "right": 1}.get(censored)
        out["hparams/nominal_cost"] = rob.get("nominal_cost")
    return out


def summarise(results: dict) -> dict:
    """A few headline numbers of a run."""
    out: dict[str, Any] = {}
    final = results.get("gps", {}).get("final", {})
    for key in ("train_success_rate", "heldout_success_rate", "train_success_rate_noisy",
                "heldout_success_rate_noisy", "first_full_success_iteration", "rejected_steps"):
        if key in final:
            out[f"gps_{key}"] = final[key]
    if results.get("trajopt", {}).get("summary"):
        out["trajopt"] = results["trajopt"]["summary"]
    rob = results.get("robustness")
    if rob:
        out["gamma_star"] = rob.get("gamma_star")
        out["gamma_star_censored"] = rob.get("gamma_star_censored")
        out["robustness_margin"] = rob.get("robustness_margin")
    return out
