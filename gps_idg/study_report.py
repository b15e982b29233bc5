"""What a study writes: study.csv, study.json, study.png (and tb/), and the printed summary.

`collect` reads every run directory of a study (its `status.json` and `results.json`) into one
record per run, `aggregate` computes study.json from them with `gps_idg.study_stats`,
`plot_study` draws study.png, `write_outputs` writes all of them and `summary_table` is what the
command prints. docs/studies.md says how to read them.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from gps_idg.study_runs import read_spec, read_status

__all__ = ["CSV_COLUMNS", "METRICS", "collect", "aggregate", "plot_study", "write_outputs", "summary_table"]

CSV_COLUMNS = (
    "experiment", "seed", "status",
    "train_success_rate", "heldout_success_rate", "train_success_rate_noisy", "heldout_success_rate_noisy",
    "first_full_success_iteration", "local_success_rate", "final_best_of_last_three", "rejected_steps",
    "final_cost_mean", "train_success_curve_mean", "heldout_success_curve_mean", "nominal_cost",
    "gamma_star", "gamma_star_censored", "gamma_cost_double", "gamma_cost_double_censored", "tradeoff_area",
    "gammas_not_judged", "error", "wall_time_s",
)
"""Columns of study.csv. Everything but `wall_time_s` is a function of the configs and seeds."""

METRICS: dict[str, tuple[str, str]] = {
    "train_success_rate": ("plain", "final noiseless success rate on the training conditions"),
    "heldout_success_rate": ("plain", "final noiseless success rate on the held-out conditions"),
    "train_success_rate_noisy": ("plain", "final success rate over noisy rollouts, training conditions"),
    "heldout_success_rate_noisy": ("plain", "final success rate over noisy rollouts, held-out conditions"),
    "first_full_success_iteration": ("censored", "first iteration with every training condition "
                                     "succeeding; right-censored at the last iteration when never"),
    "local_success_rate": ("plain", "final noiseless success rate of the local controllers (mdgps: "
                           "the network's teachers)"),
    "final_best_of_last_three": ("plain", "1 if the final training success is the best of the last three "
                                 "evaluated iterations, else 0"),
    "rejected_steps": ("plain", "condition-steps the guarded step rejected over the run"),
    "final_cost_mean": ("plain", "mean sample cost of the last evaluated GPS iteration"),
    "train_success_curve_mean": ("plain", "mean over the evaluated GPS iterations of the noiseless "
                                 "training success rate: the height of the whole learning curve"),
    "heldout_success_curve_mean": ("plain", "the same over the held-out conditions"),
    "nominal_cost": ("plain", "policy cost without disturbance (robustness stage)"),
    "gamma_star": ("censored_log", "gamma* of the robustness sweep, on log10; left-censored when every "
                   "gamma passes, right-censored when the largest fails"),
    "gamma_cost_double": ("censored_log", "gamma at which the policy cost under attack doubles, on log10"),
    "tradeoff_area": ("plain", "area of the performance-robustness tradeoff curve"),
}
"""The aggregated metrics: kind (plain, censored, censored on log10) and meaning."""

CURVE_RATES = ("train_success", "heldout_success", "train_success_noisy")
"""Per-iteration success rates of a run's learning curve (the mean over conditions of each
evaluated iteration's record); study.json's ``curves`` summarises them and ``cost_mean`` per
iteration over seeds."""


# --------------------------------------------------------------------------------------------
# Collecting and aggregating
# --------------------------------------------------------------------------------------------


def _record(name: str, seed: int, run_dir: Path) -> dict:
    """The row of one run (CSV_COLUMNS) plus what the figures need (keys starting with _)."""
    from gps_idg.study_stats import censored_value

    status = read_status(run_dir)
    try:
        results = json.loads((run_dir / "results.json").read_text())
    except (OSError, ValueError):
        results = {}
    row: dict[str, Any] = {k: None for k in CSV_COLUMNS}
    row.update(experiment=name, seed=seed, wall_time_s=status.get("wall_time_s"))
    if "summary" in results:
        row["status"] = "done"
    elif status.get("status") == "failed":
        row.update(status="failed", error=status.get("error"))
    else:
        row["status"] = "incomplete"
    row["_censoring"] = {}
    gps = results.get("gps") or {}
    final = gps.get("final") or {}
    for key in ("train_success_rate", "heldout_success_rate", "train_success_rate_noisy",
                "heldout_success_rate_noisy", "first_full_success_iteration"):
        row[key] = final.get(key)
    row["final_cost_mean"] = final.get("cost_mean")
    row["rejected_steps"] = final.get("rejected_steps")
    iterations = gps.get("iterations") or []
    evaluated = [h for h in iterations if h.get("train_success")]
    if final and evaluated:
        counts = [sum(h["train_success"]) for h in evaluated]
        row["final_best_of_last_three"] = int(counts[-1] >= max(counts[-3:]))
        local = evaluated[-1].get("local_success")
        row["local_success_rate"] = float(sum(local) / len(local)) if local else None
    if final and row["first_full_success_iteration"] is None and iterations:
        # Never reached: the true iteration is after the last one.
        row["_censoring"]["first_full_success_iteration"] = ("right", float(len(iterations) - 1))
    elif row["first_full_success_iteration"] is not None:
        row["_censoring"]["first_full_success_iteration"] = ("none", float(row["first_full_success_iteration"]))
    rob = results.get("robustness") or {}
    gammas = rob.get("gammas")
    if rob:
        row["nominal_cost"] = rob.get("nominal_cost")
        row["tradeoff_area"] = rob.get("tradeoff_area")
        if "gammas_not_judged" in rob:  # (older results.json: every gamma was judged or the sweep failed)
            row["gammas_not_judged"] = len(rob["gammas_not_judged"])
        for key, legacy in (("gamma_star", True), ("gamma_cost_double", False)):
            value, censoring = censored_value(rob, key, gammas, none_is_right=legacy)
            row[key], row[f"{key}_censored"] = value, censoring
            if value is not None:
                row["_censoring"][key] = (censoring, value)
    row["_curves"] = {
        "iteration": [h.get("iteration", i) for i, h in enumerate(iterations)],
        **{key: [float(sum(h[key]) / len(h[key])) if h.get(key) else None for h in iterations]
           for key in CURVE_RATES},
        "cost_mean": [h.get("cost_mean") for h in iterations],
    }
    if final:
        for key in ("train_success", "heldout_success"):
            rates = [v for v in row["_curves"][key] if v is not None]
            row[f"{key}_curve_mean"] = float(sum(rates) / len(rates)) if rates else None
    per_gamma = rob.get("per_gamma") or []
    row["_robustness"] = {
        "gamma": [r["gamma"] for r in per_gamma],
        "policy_cost": [r.get("policy_cost") for r in per_gamma],
        "success_rate": [r.get("success_rate") for r in per_gamma],
    }
    return row


def collect(out: Path) -> tuple[list[dict], dict]:
    """The records of every run of the study in `out` (spec order), and the spec."""
    spec = read_spec(out)
    if spec is None:  # a study directory without its spec: every run directory found
        found: dict[str, set[int]] = {}
        for cfg in sorted(out.glob("*/seed*/config.json")):
            found.setdefault(cfg.parent.parent.name, set()).add(int(cfg.parent.name[4:]))
        spec = {"experiments": [{"name": n, "path": ""} for n in found],
                "seeds": sorted(set().union(*found.values())) if found else [], "overrides": []}
    records = []
    for exp in spec["experiments"]:
        for seed in spec["seeds"]:
            run_dir = out / exp["name"] / f"seed{seed}"
            if run_dir.is_dir():
                records.append(_record(exp["name"], seed, run_dir))
    return records, spec


def _metric_values(rows: list[dict], metric: str) -> tuple[list, list]:
    kind = METRICS[metric][0]
    if kind == "plain":
        return [r[metric] for r in rows], [None] * len(rows)
    values, censoring = [], []
    for r in rows:
        c = r["_censoring"].get(metric)
        values.append(None if c is None else c[1])
        censoring.append(None if c is None else c[0])
    return values, censoring


def _summary(done: list[dict], metric: str) -> dict | None:
    """The study.json summary of `metric` over the finished runs `done` (None if no run has it)."""
    from gps_idg import study_stats as st

    kind = METRICS[metric][0]
    values, censoring = _metric_values(done, metric)
    if all(v is None for v in values):
        return None
    if kind == "plain":
        return st.summarise(values)
    return st.summarise_censored(values, censoring, log=kind == "censored_log")


def _curve_bands(done: list[dict]) -> dict:
    """Per iteration, the median and quartiles over the finished runs of each learning-curve
    quantity (None where no run has a value): study.json's ``curves`` of one experiment."""
    import numpy as np

    if not done:
        return {}
    xs = sorted({x for r in done for x in r["_curves"]["iteration"]})
    out: dict[str, Any] = {"iteration": xs, "n_runs": len(done)}
    for key in (*CURVE_RATES, "cost_mean"):
        _, m = _matrix(done, "_curves", key, "iteration")
        out[key] = {name: [None if np.isnan(v) else float(v) for v in values]
                    for name, values in zip(("median", "q25", "q75"), _quartiles(m))}
    return out


def aggregate(records: list[dict], spec: dict) -> dict:
    """study.json: per-experiment summaries and paired comparisons (seeded, deterministic)."""
    from gps_idg import study_stats as st

    names = [e["name"] for e in spec["experiments"]]
    by_exp = {n: [r for r in records if r["experiment"] == n] for n in names}
    experiments = {}
    for name in names:
        rows = by_exp[name]
        done = [r for r in rows if r["status"] == "done"]
        metrics = {m: summary for m in METRICS if (summary := _summary(done, m)) is not None}
        experiments[name] = {
            "path": next((e["path"] for e in spec["experiments"] if e["name"] == name), ""),
            "seeds": [r["seed"] for r in rows],
            "n_runs": len(rows), "n_done": len(done),
            "n_failed": sum(r["status"] == "failed" for r in rows),
            "n_incomplete": sum(r["status"] == "incomplete" for r in rows),
            "metrics": metrics,
            "curves": _curve_bands(done),
        }
    comparisons = []
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            ra = {r["seed"]: r for r in by_exp[a] if r["status"] == "done"}
            rb = {r["seed"]: r for r in by_exp[b] if r["status"] == "done"}
            seeds = sorted(set(ra) & set(rb))
            if not seeds:
                continue
            metrics = {}
            for metric, (kind, _) in METRICS.items():
                va, ca = _metric_values([ra[s] for s in seeds], metric)
                vb, cb = _metric_values([rb[s] for s in seeds], metric)
                if not any(x is not None and y is not None for x, y in zip(va, vb)):
                    continue
                if kind == "plain":
                    metrics[metric] = st.paired(va, vb)
                else:
                    metrics[metric] = st.paired_censored(va, ca, vb, cb, log=kind == "censored_log")
            comparisons.append({"a": a, "b": b, "difference": f"{b} - {a}", "seeds": seeds, "metrics": metrics})
    failed = [{"experiment": r["experiment"], "seed": r["seed"], "error": r["error"]}
              for r in records if r["status"] == "failed"]
    return {"experiment_names": names, "seeds": spec["seeds"], "overrides": spec["overrides"],
            "experiments": experiments,
            "comparisons": comparisons, "failed": failed,
            "metrics": {m: {"kind": k, "meaning": d} for m, (k, d) in METRICS.items()}}


# --------------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------------


def _quartiles(matrix):
    """Per column of a [runs, x] matrix with NaN gaps: (median, q25, q75) over the runs (NaN
    where a column has no value)."""
    import warnings

    import numpy as np

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return (np.nanmedian(matrix, axis=0), np.nanpercentile(matrix, 25, axis=0),
                np.nanpercentile(matrix, 75, axis=0))


def _band(ax, x, matrix, label: str, color) -> None:
    import numpy as np

    med, lo, hi = _quartiles(matrix)
    ok = np.isfinite(med)
    if not ok.any():
        return
    x = np.asarray(x, dtype=float)
    ax.plot(x[ok], med[ok], "o-", color=color, label=f"{label} (n={matrix.shape[0]})", markersize=3)
    ax.fill_between(x[ok], lo[ok], hi[ok], color=color, alpha=0.25, linewidth=0)


def _matrix(rows: list[dict], source: str, key: str, xkey: str):
    """[seeds, x] values of a per-run curve over the union of x (NaN where a run lacks one)."""
    import numpy as np

    xs = sorted({x for r in rows for x in r[source][xkey]})
    m = np.full((len(rows), len(xs)), np.nan)
    for i, r in enumerate(rows):
        for x, v in zip(r[source][xkey], r[source][key]):
            if v is not None:
                m[i, xs.index(x)] = float(v)
    return xs, m


def plot_study(records: list[dict], names: list[str], stats: dict | None = None):
    """study.png: learning curves, robustness curves and gamma* per experiment (median and IQR)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, axes = plt.subplots(2, 3, figsize=(15, 8))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    done = {n: [r for r in records if r["experiment"] == n and r["status"] == "done"] for n in names}
    (a_succ, a_cost, a_star), (a_pcost, a_psucc, a_final) = axes
    any_rob = False
    for i, name in enumerate(names):
        rows, color = done[name], colors[i % len(colors)]
        if not rows:
            continue
        xs, m = _matrix(rows, "_curves", "train_success", "iteration")
        _band(a_succ, xs, m, name, color)
        xs, m = _matrix(rows, "_curves", "cost_mean", "iteration")
        _band(a_cost, xs, m, name, color)
        if any(r["_robustness"]["gamma"] for r in rows):
            any_rob = True
            xs, m = _matrix(rows, "_robustness", "policy_cost", "gamma")
            _band(a_pcost, xs, m, name, color)
            xs, m = _matrix(rows, "_robustness", "success_rate", "gamma")
            _band(a_psucc, xs, m, name, color)
        offsets = np.linspace(-0.2, 0.2, len(rows)) if len(rows) > 1 else np.zeros(1)
        star = (stats or {}).get("experiments", {}).get(name, {}).get("metrics", {}).get("gamma_star")
        if star and star.get("median") is not None:
            dashed = star["median_censored"] != "none"
            a_star.hlines(star["median"], i - 0.3, i + 0.3, colors="black", linestyles="--" if dashed else "-",
                          zorder=4)
        for off, r in zip(offsets, rows):
            c = r["_censoring"].get("gamma_star")
            if c is not None:
                marker = {"none": "o", "right": "^", "left": "v"}[c[0]]
                a_star.scatter(i + off, c[1], marker=marker, color=color, edgecolor="black", zorder=3)
            for key, marker, dx in (("train_success_rate", "o", -0.15), ("heldout_success_rate", "s", 0.15)):
                if r[key] is not None:
                    a_final.scatter(i + dx + 0.3 * off, r[key], marker=marker, color=color, edgecolor="black",
                                    alpha=0.8, zorder=3)
    a_succ.set(title="training success (noiseless policy)", xlabel="GPS iteration", ylabel="success rate",
               ylim=(-0.05, 1.05))
    a_cost.set(title="mean sample cost", xlabel="GPS iteration", ylabel="cost_mean")
    if a_cost.lines and all(np.all(np.asarray(ln.get_ydata()) > 0) for ln in a_cost.lines):
        a_cost.set_yscale("log")
    for ax in (a_pcost, a_psucc):
        ax.set_xscale("log")
        if not any_rob:
            ax.text(0.5, 0.5, "no robustness stage", ha="center", va="center", transform=ax.transAxes)
    a_pcost.set(title="policy cost under attack", xlabel="gamma", ylabel="policy cost")
    if a_pcost.lines and all(np.all(np.asarray(ln.get_ydata()) > 0) for ln in a_pcost.lines):
        a_pcost.set_yscale("log")
    a_psucc.set(title="success under attack", xlabel="gamma", ylabel="success rate", ylim=(-0.05, 1.05))
    a_star.set(title="gamma* per seed (bar: median, dashed: a bound)", ylabel="gamma*")
    a_star.set_yscale("log")
    from matplotlib.lines import Line2D

    a_star.legend(handles=[Line2D([], [], marker=m, color="gray", linestyle="", label=t) for m, t in
                           (("o", "measured"), ("^", "above (largest gamma fails)"),
                            ("v", "at most (every gamma passes)"))], fontsize=7, loc="best")
    from matplotlib.ticker import MaxNLocator

    for ax in (a_succ, a_cost):
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    a_final.set(title="final success per seed (o training, s held out)", ylabel="success rate", ylim=(-0.05, 1.05))
    for ax in (a_star, a_final):
        ax.set_xticks(range(len(names)))
        ax.set_xticklabels(names, rotation=15, fontsize=8)
        ax.set_xlim(-0.6, len(names) - 0.4)
    for ax in (a_succ, a_cost, a_pcost, a_psucc):
        if ax.lines:
            ax.legend(fontsize=7, loc="best")
    fig.suptitle("study: median over seeds, band = interquartile range")
    # Fixed margins: tight_layout measured every tick label (a draw of its own, about a third of
    # the figure's time) for a layout that does not change with the data.
    fig.subplots_adjust(left=0.07, right=0.985, bottom=0.09, top=0.91, wspace=0.28, hspace=0.42)
    return fig


# --------------------------------------------------------------------------------------------
# Outputs and the printed summary
# --------------------------------------------------------------------------------------------


def gamma_star_medians(records: list[dict], spec: dict) -> dict:
    """The `stats` that `plot_study` reads (each experiment's gamma* summary) without the other
    metrics' bootstrap intervals: what the figure needs when it is drawn beside `aggregate`."""
    experiments = {}
    for name in (e["name"] for e in spec["experiments"]):
        done = [r for r in records if r["experiment"] == name and r["status"] == "done"]
        summary = _summary(done, "gamma_star")
        if summary is not None:
            experiments[name] = {"metrics": {"gamma_star": summary}}
    return {"experiments": experiments}


def write_outputs(out: Path, part: str = "all") -> tuple[list[dict], dict] | None:
    """study.csv, study.json, study.png and tb/ of the study in `out`; returns (records, aggregates).

    `part` splits the work in two for two workers (the local backend with `--jobs` >= 2 runs them
    at once): "tables" writes study.csv and study.json and returns (records, aggregates);
    "figure" draws study.png and the TensorBoard image and returns None; "all" does both.
    """
    from gps_idg import checkpoint
    from gps_idg.media import save_figure
    from gps_idg.monitor import Monitor
    from gps_idg.stages.report import write_csv

    records, spec = collect(out)
    result = None
    if part in ("all", "tables"):
        stats = aggregate(records, spec)
        write_csv(out / "study.csv", CSV_COLUMNS, records)
        checkpoint.atomic_write_json(out / "study.json", stats)
        result = records, stats
    if part in ("all", "figure"):
        names = [e["name"] for e in spec["experiments"]]
        fig = plot_study(records, names, result[1] if result else gamma_star_medians(records, spec))
        tb = out / "tb"
        for old in tb.glob("events.out.tfevents.*"):
            old.unlink()  # the figures of an earlier report
        monitor = Monitor(tb)
        save_figure(fig, out / "study.png", monitor, "study/summary")  # drawn once, for the file and TB
        monitor.close()
    return result


def _fmt(summary: dict | None, key: str = "median") -> str:
    if not summary or summary.get(key) is None:
        return "-"
    v = summary[key]
    c = summary.get(f"{key}_censored", "none")
    text = f"{v:.3g}"
    return {"right": ">" + text, "left": "<=" + text}.get(c, text)


def _fmt_iqr(summary: dict | None) -> str:
    if not summary or summary.get("q25") is None:
        return ""
    return f" [{_fmt(summary, 'q25')}, {_fmt(summary, 'q75')}]"


def summary_table(stats: dict) -> str:
    """The printed summary: median [q25, q75] per experiment, then the paired comparisons."""
    cols = ("train_success_rate", "heldout_success_rate", "first_full_success_iteration", "gamma_star")
    lines = ["experiment | runs (done/failed/total) | " + " | ".join(cols)]
    for name in stats["experiment_names"]:
        e = stats["experiments"][name]
        cells = [f"{_fmt(e['metrics'].get(c))}{_fmt_iqr(e['metrics'].get(c))}" for c in cols]
        lines.append(f"{name} | {e['n_done']}/{e['n_failed']}/{e['n_runs']} | " + " | ".join(cells))
    for comp in stats["comparisons"]:
        for metric in ("train_success_rate", "train_success_curve_mean", "gamma_star"):
            m = comp["metrics"].get(metric)
            if not m:
                continue
            unit = " decades" if m.get("scale") == "log10" else ""
            d = m["median_difference"]
            text = "-" if d is None else f"{d:+.3g}{unit}"
            if m.get("median_difference_censored") in ("left", "right"):
                text = {"right": ">", "left": "<="}[m["median_difference_censored"]] + text
            p = m["wilcoxon_p"]
            lines.append(f"{comp['difference']}: {metric} median difference {text} over {m['n_pairs']} seeds, "
                         f"Wilcoxon p = {'-' if p is None else f'{p:.3g}'}")
    for f in stats["failed"]:
        lines.append(f"failed: {f['experiment']}/seed{f['seed']}: {f['error']}")
    return "\n".join(lines)
