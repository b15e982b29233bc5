"""TensorBoard logging with documented tag names.

Every scalar tag the framework writes is listed in `TAGS` (a `{pattern: meaning}` table, `{m}`
standing for a condition index and `{g}` for a gamma label); `docs/tensorboard.md` is generated from
the same table by `python -m gps_idg.monitor`, and a test checks that every tag written by a run
matches a documented pattern.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any, Mapping

import numpy as np

__all__ = ["TAGS", "MEDIA_TAGS", "Monitor", "tag_is_documented", "media_tag_is_documented", "markdown_table",
           "encode_gif"]

TAGS: dict[str, str] = {
    # Local controllers (per GPS iteration, x-axis: iteration).
    "cost/condition_{m}": "mean true cost of the N samples of condition m (local controllers)",
    "cost/mean": "mean over training conditions of cost/condition_{m}",
    "cost/predicted_improvement_{m}": "C-step's predicted cost improvement on condition m",
    "cost/actual_improvement_{m}": "actual cost improvement on condition m (previous to this iteration)",
    # Global policy, run without noise.
    "policy/cost_condition_{m}": "cost of the noiseless network-policy rollout on condition m",
    "policy/cost_mean": "mean of policy/cost_condition_{m} over the training conditions",
    "eval/train_success_rate": "fraction of training conditions where the evaluated controller succeeds",
    "eval/train_final_distance": "mean final distance to the target (m) on the training conditions",
    "eval/heldout_success_rate": "fraction of held-out conditions where the network policy succeeds",
    "eval/heldout_final_distance": "mean final distance (m) on the held-out conditions",
    "eval/final_distance_condition_{m}": "final distance (m) of the evaluated controller on condition m",
    # C-step.
    "cstep/kl_condition_{m}": "KL divergence of the new local controller from its reference, condition m",
    "cstep/epsilon_condition_{m}": "KL bound kl_step * step_mult * T on condition m",
    "cstep/eta_condition_{m}": "Lagrange multiplier eta found by the dual search, condition m",
    "cstep/step_mult_condition_{m}": "step multiplier on condition m",
    "cstep/dual_iterations": "mean dual-search iterations over conditions",
    # Learned dynamics.
    "dynamics/clusters": "mean GMM components used by the dynamics prior over conditions",
    "dynamics/em_iterations": "mean EM iterations of the GMM fit over conditions",
    "dynamics/log_likelihood": "mean per-point log-likelihood lower bound of the GMM fit",
    "dynamics/prediction_error": "one-step mean squared prediction error of the fitted dynamics on this iteration's samples, before they were used for fitting",
    # Guarded step.
    "guard/rejected": "number of conditions whose step was rejected this iteration (diverged samples)",
    "guard/rejected_condition_{m}": "1 if condition m's step was rejected this iteration, else 0",
    "guard/clipped_share": "share of (sample, step) pairs whose command lay outside the actuator range (mean over conditions)",
    "eval/local_success_rate": "fraction of training conditions where the noiseless local controller succeeds (mdgps: the network's teachers)",
    "eval/train_success_rate_noisy": "success rate of the evaluated controller over the noisy evaluation rollouts, training conditions",
    "eval/heldout_success_rate_noisy": "success rate of the network policy over the noisy evaluation rollouts, held-out conditions",
    # S-step.
    "losses/policy": "final precision-weighted regression loss of the S-step",
    "losses/policy_initial": "regression loss at the start of the S-step",
    # Timing.
    "time/sampling": "wall time (s) of sampling in this iteration",
    "time/dynamics": "wall time (s) of the dynamics fit",
    "time/cstep": "wall time (s) of the C-step",
    "time/sstep": "wall time (s) of the S-step (and policy linearisation)",
    "time/evaluation": "wall time (s) of the noiseless evaluation rollouts",
    "time/iteration": "wall time (s) of the whole iteration",
    # Robustness sweep (x-axis: index of gamma in the sweep, sorted increasing).
    "robustness/adversary_objective": "adversary's optimal objective sum_t c - gamma g (mean over conditions)",
    "robustness/policy_cost": "policy task cost under attack (mean over conditions)",
    "robustness/success_rate": "policy success rate under attack, over the noiseless and the noisy evaluation rollouts",
    "robustness/cost_ratio": "policy cost under attack over the nominal cost, both above the cost's floor (the tradeoff curve)",
    "robustness/final_distance": "policy final distance (m) under attack",
    "robustness/effort": "adversary's effort sum_t g(v_t) (mean over conditions)",
    "robustness/log10_gamma": "log10 of the gamma at this sweep index",
    "adversary_{g}/objective": "adversary objective per adversary iteration for gamma g",
    "adversary_{g}/policy_cost": "policy cost under attack per adversary iteration for gamma g",
    # Trajectory optimisation (iLQG / iDG), x-axis: solver iteration.
    "trajopt_{g}/cost": "solver objective per iteration for one run (g names the run)",
    "trajopt_{g}/regularisation": "regularisation mu per iteration for one run",
    "trajopt_{g}/solver_time": "wall time (s) of the solver run g (one value, step 0)",
    # Trajopt stage summary per goal m (x-axis: index of gamma in the stage's sweep, config order).
    "trajopt/log10_gamma": "log10 of the gamma at this sweep index (trajopt stage)",
    "trajopt/idg_final_distance_goal_{m}": "final distance (m) of the iDG solution (with its adversary) on goal m",
    "trajopt/idg_iterations_goal_{m}": "iterations of the iDG run on goal m",
    "trajopt/attack_final_distance_ilqg_goal_{m}": "final distance (m) of the iLQG controller under this gamma's trained adversary, goal m",
    "trajopt/attack_final_distance_idg_goal_{m}": "final distance (m) of this gamma's iDG controller under its trained adversary, goal m",
    "trajopt/attack_cost_ilqg_goal_{m}": "task cost (pose + control) of the iLQG controller under this gamma's adversary, goal m",
    "trajopt/attack_cost_idg_goal_{m}": "task cost of this gamma's iDG controller under its adversary, goal m",
    # Final metrics of a run beside its hyperparameters (`Monitor.hparams`, one value at step 0,
    # written at the end of every run; TensorBoard's HPARAMS tab groups runs by them).
    "hparams/train_success_rate": "final training success rate of the network policy (gps.final)",
    "hparams/heldout_success_rate": "final held-out success rate (gps.final)",
    "hparams/train_success_rate_noisy": "final training success rate over the noisy rollouts (gps.final)",
    "hparams/heldout_success_rate_noisy": "final held-out success rate over the noisy rollouts (gps.final)",
    "hparams/first_full_success_iteration": "first iteration at which every training condition succeeded (NaN: never)",
    "hparams/final_cost_mean": "mean sample cost of the last evaluated GPS iteration (gps.final.cost_mean)",
    "hparams/log10_gamma_star": "log10 of gamma* (of its bound when censored; NaN when there is none)",
    "hparams/gamma_star_censored": "how gamma* is known: 0 measured, -1 at most its value (every gamma passed), 1 above it (the largest gamma failed)",
    "hparams/nominal_cost": "policy cost without disturbance (robustness.nominal_cost)",
}


MEDIA_TAGS: dict[str, str] = {
    # Figures (IMAGES tab), written with `Monitor.png` (via `media.save_figure`).
    "gps/learning_curve": "the GPS stage's learning curve (learning_curve.png): sample and noiseless-policy cost, final distances, per iteration (step: iterations done)",
    "robustness/chart": "the robustness chart of the gamma sweep (robustness.png)",
    "trajopt/trajectories_goal_{m}": "iLQG / iDG trajectories to goal m (trajopt stage)",
    "study/summary": "a study's figure (study.png), under STUDY_DIR/tb",
    # Videos (animated GIFs in the IMAGES tab), written with `Monitor.video`.
    "gps/video": "noiseless rollout of the policy (traj_opt: local controller) on the first training condition, every gps.video_every iterations and after the last (step: iteration)",
    "trajopt/video_{g}": "rollout video of trajopt run g",
}
"""Figure and video tags (`Monitor.png`, `Monitor.image`, `Monitor.video` refuse others)."""


def _pattern(template: str) -> re.Pattern:
    regex = re.escape(template).replace(re.escape("{m}"), r"\d+").replace(re.escape("{g}"), r"[\w.+-]+")
    return re.compile(f"^{regex}$")


_PATTERNS = [_pattern(t) for t in TAGS]
_MEDIA_PATTERNS = [_pattern(t) for t in MEDIA_TAGS]


def tag_is_documented(tag: str) -> bool:
    """Whether `tag` matches one of the documented patterns in `TAGS`."""
    return any(p.match(tag) for p in _PATTERNS)


def media_tag_is_documented(tag: str) -> bool:
    """Whether `tag` matches one of the documented figure / video patterns in `MEDIA_TAGS`."""
    return any(p.match(tag) for p in _MEDIA_PATTERNS)


def _check_media(tag: str) -> None:
    if not media_tag_is_documented(tag):
        raise KeyError(f"undocumented TensorBoard figure/video tag {tag!r}: add it to gps_idg.monitor.MEDIA_TAGS")


def markdown_table(tags: Mapping[str, str] | None = None) -> str:
    """The tag table (`TAGS`, or the given one) as markdown."""
    rows = ["| tag | meaning |", "|---|---|"]
    rows += [f"| `{tag}` | {meaning} |" for tag, meaning in (TAGS if tags is None else tags).items()]
    return "\n".join(rows)


def _hparam_value(value: Any) -> Any:
    """A value TensorBoard's hparams accept: bool, int, float or str (anything else as text)."""
    if isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, np.generic):
        return value.item()
    return str(value)


class Monitor:
    """A thin wrapper over `torch.utils.tensorboard.SummaryWriter` that refuses undocumented tags.

    Args:
      logdir: directory for the event files (the run directory's `tb/`); None disables writing.
    """

    def __init__(self, logdir: str | Path | None):
        self._writer = None
        if logdir is not None:
            from torch.utils.tensorboard import SummaryWriter

            self._writer = SummaryWriter(log_dir=str(logdir))

    def scalars(self, values: Mapping[str, Any], step: int) -> None:
        """Write a dict of scalar tags at `step` (non-finite values are written as they are)."""
        if self._writer is None:
            return
        for tag, value in values.items():
            if not tag_is_documented(tag):
                raise KeyError(f"undocumented TensorBoard tag {tag!r}: add it to gps_idg.monitor.TAGS")
            self._writer.add_scalar(tag, float(value), step)

    def hparams(self, hparams: Mapping[str, Any], metrics: Mapping[str, Any]) -> None:
        """Log a run's hyperparameters beside its final metrics (TensorBoard's HPARAMS tab).

        Written into this writer's own event file (not a sub-run, as `SummaryWriter.add_hparams`
        does), so each run directory is one session named by its path. `hparams` values that are
        not numbers, strings or booleans are written as text (tuples, None); `metrics` are
        documented scalar tags (`TAGS`), written at step 0 (None as NaN).
        """
        if self._writer is None:
            return
        from torch.utils.tensorboard.summary import hparams as hparams_summary

        for tag in metrics:
            if not tag_is_documented(tag):
                raise KeyError(f"undocumented TensorBoard tag {tag!r}: add it to gps_idg.monitor.TAGS")
        values = {k: _hparam_value(v) for k, v in hparams.items()}
        scalars = {tag: float("nan") if v is None else float(v) for tag, v in metrics.items()}
        writer = self._writer._get_file_writer()
        for summary in hparams_summary(values, scalars):
            writer.add_summary(summary)
        for tag, value in scalars.items():
            self._writer.add_scalar(tag, value, 0)

    def text(self, tag: str, text: str, step: int = 0) -> None:
        if self._writer is not None:
            self._writer.add_text(tag, text, step)

    def image(self, tag: str, image: np.ndarray, step: int = 0) -> None:
        """An RGB uint8 image [H, W, 3]."""
        _check_media(tag)
        if self._writer is not None:
            self._writer.add_image(tag, image, step, dataformats="HWC")

    def png(self, tag: str, data: bytes, step: int = 0) -> None:
        """An already encoded PNG image (e.g. a figure saved once for a file and for TensorBoard)."""
        _check_media(tag)
        if self._writer is None:
            return
        if data[:8] != b"\x89PNG\r\n\x1a\n" or data[12:16] != b"IHDR":
            raise ValueError(f"{tag}: not a PNG image")
        from tensorboard.compat.proto.summary_pb2 import Summary

        width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
        channels = {0: 1, 2: 3, 3: 3, 4: 2, 6: 4}[data[25]]  # the IHDR colour type
        image = Summary.Image(height=height, width=width, colorspace=channels, encoded_image_string=data)
        self._writer._get_file_writer().add_summary(Summary(value=[Summary.Value(tag=tag, image=image)]), step)

    def video(self, tag: str, frames: np.ndarray, step: int = 0, fps: float = 20) -> None:
        """Frames uint8 [F, H, W, 3] as an animated GIF image summary (what TensorBoard's
        `add_video` writes, encoded here with imageio / Pillow instead of moviepy)."""
        _check_media(tag)
        if self._writer is None:
            return
        from tensorboard.compat.proto.summary_pb2 import Summary

        frames = np.asarray(frames, dtype=np.uint8)
        _, h, w, c = frames.shape
        image = Summary.Image(height=h, width=w, colorspace=c, encoded_image_string=encode_gif(frames, fps))
        self._writer._get_file_writer().add_summary(Summary(value=[Summary.Value(tag=tag, image=image)]), step)

    def flush(self) -> None:
        if self._writer is not None:
            self._writer.flush()

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None


def encode_gif(frames: np.ndarray, fps: float) -> bytes:
    """An endlessly looping animated GIF of frames uint8 [F, H, W, 3]."""
    import imageio.v3 as iio

    return iio.imwrite("<bytes>", np.asarray(frames, dtype=np.uint8), extension=".gif",
                       duration=1000.0 / float(fps), loop=0)


def _write_docs() -> None:
    print("# TensorBoard tags\n")
    print("Written by `gps_idg.monitor.Monitor`; `{m}` is a condition index, `{g}` a run label.\n")
    print(markdown_table())
    print("\nFigures and videos (IMAGES tab; videos are animated GIFs):\n")
    print(markdown_table(MEDIA_TAGS))


if __name__ == "__main__":
    _write_docs()
