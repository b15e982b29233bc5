"""What the robustness stage reports: the judged sweep (`SweepOutcome`), robustness.csv, the
robustness chart (`plot_robustness`, robustness.png and TensorBoard) and its results.json section.

`summarise_sweep` judges a finished sweep: one row per sweep gamma (its numbers, its verdict,
its `status`), gamma* and the cost figures with their censoring, from the gammas that could be
judged. `write_sweep_report` writes the CSV, the chart and the TensorBoard scalars;
`results_section` is the `robustness` section of results.json (docs/results.md lists its keys).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np

from gps_idg.stages.robustness_verdict import (
    COST_DOUBLE, _PER_CONDITION, Acceptance, Censored, _mean, censored_gamma_star, cost_double_gamma, judged,
    tradeoff_area, verdict,
)

if TYPE_CHECKING:
    from gps_idg.stages.robustness import RobustnessConfig

__all__ = ["SweepOutcome", "summarise_sweep", "write_sweep_report", "results_section", "plot_robustness",
           "CSV_COLUMNS", "STATUSES"]

STATUSES = ("ok", "nonfinite", "failed")
"""A sweep gamma's `status`: `ok` (finished, every number finite), `nonfinite` (finished; the
numbers listed in `nonfinite` are not finite and written as null), `failed` (its adversary
could not be trained: the run raised or its worker process died, twice)."""


@dataclass(frozen=True, eq=False)
class SweepOutcome:
    """A finished sweep, judged: what robustness.csv, robustness.png and results.json report."""

    gammas: list
    """The sweep gammas, sorted."""
    done: dict
    """gamma -> its own result (`robustness_gamma.run_gamma`), sweep and bisection gammas."""
    failures: list
    """The gammas whose adversary failed twice: gamma, stage, attempts, both errors."""
    nominal: dict
    """The nominal policy's evaluation (`robustness_gamma.evaluate_nominal`)."""
    nominal_cost: float
    """Mean over conditions of the nominal policy's noiseless cost."""
    accept: Acceptance
    """The sweep's acceptance rule."""
    rows: list
    """One row per sweep gamma (`STATUSES`; a failed gamma's row has no numbers)."""
    known: list
    """The sweep gammas with a verdict: gamma* and the cost figures come from these."""
    unjudged: list
    """Finished sweep gammas whose evaluation is not finite (no verdict)."""
    failed: list
    """Sweep gammas whose adversary could not be trained."""
    note: str | None
    """Which gammas the figures come from, when some could not be judged (else None)."""
    star: Censored
    """gamma* over the sweep gammas."""
    refined: Censored
    """gamma* over every gamma evaluated (the bisection points included)."""
    cost_double: Censored
    """The gamma at which the excess cost under attack doubles."""
    area: float | None
    """`tradeoff_area` of the sweep (None: a ratio is not finite)."""
    tradeoff: list
    """Per gamma evaluated: its own adversary's effort and cost ratio (the chart's grey points)."""
    bisection: list
    """[gamma, verdict] of each bisection point."""


def summarise_sweep(done: dict[float, dict], failures: dict[float, dict], gammas: list[float],
                    nominal: dict, accept: Acceptance, pool: bool, name: str, partial: Path) -> SweepOutcome:
    """Judge a finished sweep (each gamma by the pooled view with `pool`); RuntimeError when no
    sweep gamma can be judged (the finished ones stay in `partial`, for --resume)."""
    final = judged(done, pool)
    rows = [_row(final[g], accept) if g in final else _failed_row(failures[g]) for g in gammas]
    known = [r["gamma"] for r in rows if r["accepted"] is not None]
    unjudged = [r["gamma"] for r in rows if r["accepted"] is None and r["status"] != "failed"]
    failed = [r["gamma"] for r in rows if r["status"] == "failed"]
    if not known:
        raise RuntimeError(f"{name}: no gamma of the sweep could be judged (failed: "
                           f"{', '.join(f'{g:g}' for g in failed) or 'none'}; not finite: "
                           f"{', '.join(f'{g:g}' for g in unjudged) or 'none'}); the finished ones "
                           f"are kept in {partial} (--resume retries the rest)")
    note = None
    if len(known) < len(gammas):
        parts = [f"failed: {', '.join(f'{g:g}' for g in failed)}"] if failed else []
        parts += [f"not finite: {', '.join(f'{g:g}' for g in unjudged)}"] if unjudged else []
        note = f"from {len(known)} of {len(gammas)} sweep gammas ({'; '.join(parts)})"
    evaluated = [g for g in sorted(done) if verdict(accept, final[g]) is not None]
    star = censored_gamma_star(known, [r["accepted"] for r in rows if r["accepted"] is not None],
                               accept.nominal_ok)
    refined = censored_gamma_star(evaluated, [verdict(accept, final[g]) for g in evaluated], accept.nominal_ok)
    ratios = [r["cost_ratio"] for r in rows if r["accepted"] is not None]
    tradeoff = [{"gamma": g, "effort": _mean(done[g]["effort"]),
                 "cost_ratio": accept.cost_ratio(np.asarray(done[g]["eval_cost"], dtype=float))}
                for g in sorted(done)]
    return SweepOutcome(
        gammas=gammas, done=done, failures=[failures[g] for g in sorted(failures)], nominal=nominal,
        nominal_cost=float(np.mean(nominal["policy_cost"])), accept=accept, rows=rows, known=known,
        unjudged=unjudged, failed=failed, note=note, star=star, refined=refined,
        cost_double=cost_double_gamma(known, ratios), area=tradeoff_area(known, ratios), tradeoff=tradeoff,
        bisection=[[g, verdict(accept, final[g])] for g in sorted(done) if g not in gammas])




def _row(result: dict, accept: Acceptance) -> dict:
    """The row of a finished gamma: its means over conditions, verdict, status and per-condition values."""
    success = np.asarray(result["success"], dtype=bool)
    row = {
        "gamma": float(result["gamma"]),
        "adversary_objective": _mean(result["objective"]),
        "adversary_cost": -_mean(result["objective"]),
        "policy_cost": _mean(result["policy_cost"]),
        "eval_cost": _mean(result["eval_cost"]),
        "cost_ratio": accept.cost_ratio(np.asarray(result["eval_cost"], dtype=float)),
        "success_rate": _mean(result["success_rate"]),
        "noiseless_success_rate": float(success.mean()),
        "successes": int(success.sum()),
        "final_distance": _mean(result["final_distance"]),
        "effort": _mean(result["effort"]),
        "sample_objective_last": _mean(result["history"][-1]["sample_objective"]),
        "accepted": verdict(accept, result),
        "per_condition": {k: result[k] for k in _PER_CONDITION + ("source_gamma",) if k in result},
    }
    nonfinite = [k for k, v in row.items() if isinstance(v, float) and not math.isfinite(v)]
    nonfinite += [f"per_condition.{k}" for k, v in row["per_condition"].items()
                  if not np.all(np.isfinite(np.asarray(v, dtype=float)))]
    row.update(status="nonfinite" if nonfinite else "ok", attempts=int(result.get("attempts", 1)),
               error=None, nonfinite=nonfinite)
    return row


_ROW_NUMBERS = ("adversary_objective", "adversary_cost", "policy_cost", "eval_cost", "cost_ratio", "success_rate",
                "noiseless_success_rate", "successes", "final_distance", "effort", "sample_objective_last")


def _failed_row(failure: dict) -> dict:
    """The row of a gamma whose adversary could not be trained: no numbers, the error."""
    row: dict[str, Any] = {k: None for k in _ROW_NUMBERS}
    row.update(gamma=float(failure["gamma"]), accepted=None, per_condition=None, status="failed",
               attempts=failure["attempts"], error=failure["error"], nonfinite=[])
    return row


CSV_COLUMNS = ("gamma", "adversary_objective", "adversary_cost", "policy_cost", "eval_cost", "cost_ratio",
               "success_rate", "noiseless_success_rate", "successes", "final_distance", "effort",
               "sample_objective_last", "accepted", "status", "attempts", "gamma_star", "gamma_star_censored",
               "gamma_cost_double", "gamma_cost_double_censored")
"""robustness.csv: one row per sweep gamma (empty cells: not finite, or a failed gamma); the last
four columns repeat the sweep's figures and their censoring on every row."""



def write_sweep_report(run_dir: Path, monitor: Any, title: str, outcome: SweepOutcome,
                       config: RobustnessConfig) -> None:
    """robustness.csv and robustness.png in `run_dir`; with a monitor, the chart and the
    per-gamma scalars (x-axis: index in the sweep) and each adversary's training curve."""
    from gps_idg.media import save_figure
    from gps_idg.stages.report import write_csv

    star, cost_double = outcome.star, outcome.cost_double
    figures = {"gamma_star": star.value, "gamma_star_censored": star.censored,
               "gamma_cost_double": cost_double.value, "gamma_cost_double_censored": cost_double.censored}
    write_csv(run_dir / "robustness.csv", CSV_COLUMNS, [{**r, **figures} for r in outcome.rows])
    fig = plot_robustness(outcome.rows, outcome.nominal_cost, star, title=title, cost_double=cost_double,
                          tradeoff=outcome.tradeoff, nominal_success_rate=outcome.accept.nominal_success_rate,
                          cost_factor=config.cost_factor if config.acceptance == "relative" else None,
                          note=outcome.note)
    # drawn once, for the file and the TensorBoard image
    save_figure(fig, run_dir / "robustness.png", monitor, "robustness/chart", dpi=120)
    if monitor is not None:
        _log_sweep(monitor, outcome)


def _log_sweep(monitor: Any, outcome: SweepOutcome) -> None:
    """The per-gamma scalars and each gamma's adversary training curve (finite values only)."""
    done = outcome.done
    for i, r in enumerate(outcome.rows):
        scalars = {
            "robustness/adversary_objective": r["adversary_objective"],
            "robustness/policy_cost": r["policy_cost"],
            "robustness/success_rate": r["success_rate"],
            "robustness/final_distance": r["final_distance"],
            "robustness/effort": r["effort"],
            "robustness/cost_ratio": r["cost_ratio"],
            "robustness/log10_gamma": float(np.log10(r["gamma"])),
        }
        monitor.scalars({k: v for k, v in scalars.items() if v is not None and math.isfinite(v)}, i)
        label = f"{r['gamma']:g}"
        for j, h in enumerate(done[r["gamma"]]["history"] if r["gamma"] in done else []):
            monitor.scalars({k: v for k, v in {
                f"adversary_{label}/objective": _mean(h["sample_objective"]),
                f"adversary_{label}/policy_cost": _mean(h["sample_policy_cost"])}.items()
                if math.isfinite(v)}, j)
    monitor.flush()


def _finite(values: Sequence[float]) -> np.ndarray:
    a = np.asarray(values, dtype=float)
    return np.where(np.isfinite(a), a, np.nan)


def _positive(values: Sequence[float]) -> np.ndarray:
    """Finite positive values, NaN elsewhere (what a log axis can draw)."""
    a = _finite(values)
    return np.where(a > 0, a, np.nan)


def plot_robustness(rows: list[dict], nominal_cost: float, star: Censored | float | None, title: str = "",
                    cost_double: Censored | None = None, tradeoff: Sequence[dict] = (),
                    nominal_success_rate: float | None = None, cost_factor: float | None = None,
                    note: str | None = None):
    """The robustness chart: the adversary's cost per gamma (bars, log gamma axis); the policy's
    cost and success rate under attack against gamma; and the performance-robustness tradeoff,
    the cost ratio under attack against the adversary's effort. gamma* and the cost-doubling
    gamma are annotated with their censoring ("gamma* <= x", "gamma* > x"), and with ``note``
    (which gammas they come from, when some could not be judged). A row whose `status` is not
    `ok` is marked on the bar chart ("failed", or "not finite" where its verdict is unknown);
    bars of gammas without a verdict are grey."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if star is not None and not isinstance(star, Censored):
        star = Censored(float(star), "none")
    fig, (ax0, ax1, ax2) = plt.subplots(1, 3, figsize=(16, 4.4))
    _adversary_panel(ax0, rows)
    twin = _attack_panel(ax1, rows, nominal_cost, nominal_success_rate, ax0.get_xlim())
    if star is not None:
        for ax in (ax0, ax1):
            ax.axvline(star.value, color="gray", linestyle="--")
        text = star.label("gamma*") + (f"\n({star.reason})" if star.censored == "right" and star.reason else "")
        text += f"\n{note}" if note else ""
        ax1.annotate(text, xy=(star.value, 0.88), xycoords=("data", "axes fraction"), fontsize=9,
                     ha="right" if star.censored == "right" else "left")
    ax1.set_title("Policy under attack vs gamma")
    lines = ax1.get_legend_handles_labels()[0] + twin.get_legend_handles_labels()[0]
    labels = ax1.get_legend_handles_labels()[1] + twin.get_legend_handles_labels()[1]
    ax1.legend(lines, labels, loc="lower right", fontsize=7)
    _tradeoff_panel(ax2, rows, tradeoff, cost_double, cost_factor)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def _adversary_panel(ax: Any, rows: list[dict]) -> None:
    """The adversary's optimal cost per gamma: bars coloured by verdict, failed gammas marked."""
    g = np.array([r["gamma"] for r in rows])
    adv = _finite([r["adversary_cost"] for r in rows])
    width = 0.35 * g  # bars of equal width on the log axis
    ax.bar(g, np.nan_to_num(adv), width=width,
           color=["lightgray" if r["accepted"] is None else "tab:green" if r["accepted"] else "tab:red"
                  for r in rows], edgecolor="black")
    for r in rows:
        status = r.get("status", "ok")
        if status == "failed" or (status == "nonfinite" and r["accepted"] is None):
            ax.annotate("failed" if status == "failed" else "not finite", xy=(r["gamma"], 0.03),
                        xycoords=("data", "axes fraction"), rotation=90, ha="center", va="bottom",
                        fontsize=8, color="dimgray")
    ax.set_xscale("log")
    nonzero = np.abs(adv[np.isfinite(adv) & (adv != 0)])
    ax.set_yscale("symlog", linthresh=max(1.0, float(nonzero.min())) if nonzero.size else 1.0)
    ax.set_xlabel("gamma (penalty on the adversary's effort)")
    ax.set_ylabel("adversary's optimal cost  sum -c + gamma g")
    ax.set_title("Optimal adversarial cost vs gamma (green: accepted"
                 + ("; grey: no verdict)" if any(r["accepted"] is None for r in rows) else ")"),
                 fontsize=10 if any(r["accepted"] is None for r in rows) else None)
    ax.axhline(0.0, color="black", linewidth=0.5)


def _attack_panel(ax: Any, rows: list[dict], nominal_cost: float, nominal_success_rate: float | None,
                  xlim: tuple[float, float]) -> Any:
    """The policy's cost (left axis) and success rate (right axis, returned) under attack
    against gamma, beside the nominal ones; `xlim`: the bar chart's gammas."""
    g = np.array([r["gamma"] for r in rows])
    cost = _finite([r["policy_cost"] for r in rows])
    ax.plot(g, cost, "o-", color="tab:blue", label="policy cost under attack")
    ax.axhline(nominal_cost, color="tab:blue", linestyle=":", label="nominal cost")
    ax.set_xscale("log")
    ax.set_xlim(xlim)  # (a sweep with no finite cost draws no line)
    shown = np.append(cost[np.isfinite(cost)], nominal_cost if np.isfinite(nominal_cost) else [])
    ax.set_yscale("log" if shown.size and np.all(shown > 0) else "symlog")
    ax.set_xlabel("gamma")
    ax.set_ylabel("policy cost", color="tab:blue")
    twin = ax.twinx()
    twin.plot(g, _finite([r["success_rate"] for r in rows]), "s--", color="tab:orange",
              label="success rate under attack")
    if nominal_success_rate is not None:
        twin.axhline(nominal_success_rate, color="tab:orange", linestyle=":", label="nominal success rate")
    twin.set_ylim(-0.05, 1.05)
    twin.set_ylabel("success rate under attack", color="tab:orange")
    return twin


def _tradeoff_panel(ax: Any, rows: list[dict], tradeoff: Sequence[dict], cost_double: Censored | None,
                    cost_factor: float | None) -> None:
    """The tradeoff: every adversary found (grey) and the pooled attack per sweep gamma (line).
    (log axes: an effort of 0, the attack that does nothing, and ratios <= 0 are not drawn)"""
    g = np.array([r["gamma"] for r in rows])
    effort = _positive([r["effort"] for r in rows])
    ratio = _positive([r["cost_ratio"] for r in rows])
    if tradeoff:
        ax.plot(_positive([p["effort"] for p in tradeoff]), _positive([p["cost_ratio"] for p in tradeoff]),
                "o", color="lightgray", markeredgecolor="gray", label="each adversary found")
    ax.plot(effort, ratio, "o-", color="tab:purple", label="attack per sweep gamma (labels: gamma)")
    for e, rr, gg in zip(effort, ratio, g):
        if np.isfinite(e) and np.isfinite(rr):
            ax.annotate(f"{gg:g}", (e, rr), textcoords="offset points", xytext=(3, 3), fontsize=7)
    ax.axhline(1.0, color="black", linestyle=":", linewidth=0.8, label="nominal")
    ax.axhline(COST_DOUBLE, color="black", linestyle="--", linewidth=0.8, label="cost doubled")
    if cost_factor is not None and cost_factor != COST_DOUBLE:
        ax.axhline(cost_factor, color="gray", linestyle=":", linewidth=0.8, label="acceptance cost factor")
    if np.isfinite(effort).any() or any(np.isfinite(_positive([p["effort"] for p in tradeoff]))):
        ax.set_xscale("log")  # (with no attack of positive effort, the panel stays linear and empty)
    ax.set_yscale("log")
    drawn = ratio[np.isfinite(ratio)]
    ax.set_ylim(min(0.8, float(drawn.min()) / 1.2) if drawn.size else 0.8,
                max(2.5, float(drawn.max()) * 1.5) if drawn.size else 2.5)
    ax.set_xlabel("adversary's effort  sum_t g(v_t)")
    ax.set_ylabel("cost ratio  (c - floor) / (c_nominal - floor)")
    title = "Performance-robustness tradeoff"
    if cost_double is not None:
        title += "\ncost doubles at " + cost_double.label("gamma")
    ax.set_title(title, fontsize=10)
    ax.legend(loc="upper left", fontsize=7)


def _jsonable(value: Any) -> Any:
    """Plain Python values for results.json; non-finite numbers become None."""
    from gps_idg.loop.metrics import _jsonable as plain

    return plain(value)


def results_section(outcome: SweepOutcome, config: RobustnessConfig) -> dict:
    """The `robustness` section of results.json (docs/results.md)."""
    o, accept, nominal, nominal_cost = outcome, outcome.accept, outcome.nominal, outcome.nominal_cost
    largest = o.rows[-1]
    nominal_nonfinite = [k for k, v in nominal.items() if not np.all(np.isfinite(np.asarray(v, dtype=float)))]
    return _jsonable({
        "gammas": o.gammas,
        "per_gamma": o.rows,
        "nominal": nominal,
        "nominal_cost": nominal_cost,
        "nominal_nonfinite": nominal_nonfinite,
        "nominal_success_rate": accept.nominal_success_rate,
        "nominal_eval_cost": accept.nominal_cost,
        "cost_floor": accept.cost_floor,
        "nominal_acceptable": accept.nominal_ok,
        "acceptance": config.acceptance,
        "success_tolerance": config.success_tolerance,
        "cost_factor": config.cost_factor,
        "min_success": config.min_success,
        "eval_rollouts": config.eval_rollouts,
        "eval_noise": config.eval_noise.scale,
        "gamma_star": o.star.value,
        "gamma_star_censored": o.star.censored,
        "gamma_star_reason": o.star.reason,
        "gamma_star_from": o.known,
        "gamma_star_note": o.note,
        "gammas_failed": o.failed,
        "gammas_not_judged": o.unjudged,
        "failures": o.failures,
        "gamma_star_refined": o.refined.value,
        "gamma_star_refined_censored": o.refined.censored,
        "robustness_margin": 1.0 / o.star.value,
        "gamma_cost_double": o.cost_double.value,
        "gamma_cost_double_censored": o.cost_double.censored,
        "tradeoff_area": o.area,
        "tradeoff": o.tradeoff,
        "largest_gamma_cost_ratio": (largest["policy_cost"] / nominal_cost
                                     if nominal_cost and largest["policy_cost"] is not None else None),
        "bisection": o.bisection,
    })
