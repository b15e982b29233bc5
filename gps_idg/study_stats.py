"""Statistics of a study over seeds: medians, interquartile ranges, bootstrap intervals, paired
comparisons, and censored values (numpy and scipy only; pure functions of their arguments).

A *censored* observation is known only up to a bound. gamma* is one: when every gamma of a sweep
passes, the true value is at most the smallest gamma ("left"); when the largest gamma fails, it
is above the largest gamma ("right"). The first iteration with full training success is another
("right" when a run never got there: it is later than the last iteration).

Censored values are never averaged as if they were measured. Every statistic here is a rank
statistic: observations are ordered left-censored < measured < right-censored (each class by its
bound), a quantile is read at its rank (interpolating linearly, as numpy does, between the two
neighbouring order statistics), and a quantile that touches a censored observation is reported as
a bound in that direction: ``{"median": 100.0, "median_censored": "right"}`` reads "the median is
above 100". Interpolating between a left- and a right-censored neighbour gives no bound at all
(``"unknown"``, value None).

Bootstrap intervals resample the observations (scipy.stats.bootstrap, seeded, ``percentile``
method for plain metrics); for censored metrics the interval's ends are the rank quantiles of the
bootstrap distribution of the (possibly censored) median, read without interpolation so that each
end is one bootstrap median, with its censoring.

Paired comparisons (experiment B against A on the same seeds) work on the per-seed differences
B - A (on log10 for gamma*). A censored value enters the difference at its bound; the difference
is then censored in the direction that bound implies. A pair censored the same way on both sides
(say both right: both policies survive the largest gamma) carries no information on the order and
counts as a tie, a zero difference. The Wilcoxon signed-rank test (scipy.stats.wilcoxon,
``zero_method="zsplit"``: zero differences stay in the count, their ranks split evenly between the
signs) runs on the differences at their bounds; being a rank test it uses only the order of the
absolute differences and their signs, which the bounds preserve in the common case.
"""

from __future__ import annotations

import math
import warnings
from typing import Any, Sequence

import numpy as np

__all__ = [
    "CENSORING",
    "censored_value",
    "rank_quantile",
    "summarise",
    "summarise_censored",
    "paired",
    "paired_censored",
]

CENSORING = ("none", "left", "right")
"""How an observation is known: measured, at most its bound, above its bound."""

_CODE = {"left": -1, "none": 0, "right": 1}
_NAME = {-1: "left", 0: "none", 1: "right"}

CONFIDENCE = 0.95
"""Confidence level of every bootstrap interval."""

N_RESAMPLES = 9999
"""Bootstrap resamples."""


def censored_value(section: dict | None, key: str, bounds: Sequence[float] | None = None,
                   none_is_right: bool = False) -> tuple[float | None, str | None]:
    """(value, censoring) of ``section[key]`` with its ``<key>_censored`` marker.

    A missing marker reads as "none" when the value is a number. A None value with a "left" or
    "right" marker sits at ``min(bounds)`` or ``max(bounds)``; with ``none_is_right`` a None
    value without a marker reads as "right" at ``max(bounds)`` (gamma* in results.json before
    the marker existed: None meant that the largest gamma failed). Returns (None, None) when
    ``section`` lacks the key, or when a None value has no direction or no bound.
    """
    if not section or key not in section:
        return None, None
    value = section.get(key)
    censoring = section.get(f"{key}_censored")
    if censoring is not None and censoring not in CENSORING:
        raise ValueError(f"{key}_censored must be one of {CENSORING}, got {censoring!r}")
    if value is None:
        if censoring is None and none_is_right:
            censoring = "right"
        if censoring == "right" and bounds:
            return float(max(bounds)), "right"
        if censoring == "left" and bounds:
            return float(min(bounds)), "left"
        return None, None
    return float(value), censoring or "none"


# --------------------------------------------------------------------------------------------
# Order statistics of censored data
# --------------------------------------------------------------------------------------------


def _clean(values: Sequence[float | None], censoring: Sequence[str | None] | None
           ) -> tuple[np.ndarray, np.ndarray]:
    """Finite values and their censoring codes (-1, 0, 1), dropping missing entries."""
    if censoring is None:
        censoring = ["none"] * len(values)
    if len(censoring) != len(values):
        raise ValueError(f"{len(values)} values but {len(censoring)} censoring markers")
    x, c = [], []
    for v, k in zip(values, censoring):
        if v is None or not math.isfinite(float(v)):
            continue
        if (k or "none") not in _CODE:
            raise ValueError(f"censoring must be one of {CENSORING}, got {k!r}")
        x.append(float(v))
        c.append(_CODE[k or "none"])
    return np.asarray(x, dtype=float), np.asarray(c, dtype=int)


def _offset(x: np.ndarray) -> float:
    """A shift that puts every class of the encoding x + code * offset in its own range."""
    return 4.0 * (1.0 + float(np.max(np.abs(x)))) if x.size else 4.0


def _encode(x: np.ndarray, c: np.ndarray, offset: float) -> np.ndarray:
    """Numbers whose order is the rank order (left < measured < right, then by bound)."""
    return x + c * offset


def _decode(e: np.ndarray, offset: float) -> tuple[np.ndarray, np.ndarray]:
    c = np.rint(np.nan_to_num(e) / offset).astype(int)
    return e - c * offset, c


def _quantile_encoded(e: np.ndarray, p: float, offset: float) -> np.ndarray:
    """The rank quantile p along the last axis of encoded observations, encoded (NaN: unknown).

    Linear interpolation between the order statistics at floor and ceil of (n - 1) p; a
    censored neighbour with non-zero weight makes the result a bound in its direction.
    """
    s = np.sort(e, axis=-1)
    n = s.shape[-1]
    h = (n - 1) * p
    lo, hi = int(math.floor(h)), int(math.ceil(h))
    w = h - lo
    x_lo, c_lo = _decode(s[..., lo], offset)
    x_hi, c_hi = _decode(s[..., hi], offset)
    if w == 0.0:
        return s[..., lo]
    x = (1.0 - w) * x_lo + w * x_hi
    conflict = (c_lo * c_hi) < 0
    code = np.where(c_lo != 0, c_lo, c_hi)
    return np.where(conflict, np.nan, x + code * offset)


def rank_quantile(values: Sequence[float | None], censoring: Sequence[str | None] | None,
                  p: float) -> tuple[float | None, str]:
    """The quantile ``p`` of (possibly censored) observations: (value, censoring).

    ``censoring`` holds "none", "left" or "right" per value (None: all measured); missing or
    non-finite values are dropped. Returns (None, "unknown") for an empty sample or when the
    quantile sits between a left- and a right-censored observation.
    """
    x, c = _clean(values, censoring)
    if not x.size:
        return None, "unknown"
    offset = _offset(x)
    e = float(_quantile_encoded(_encode(x, c, offset), p, offset))
    if not math.isfinite(e):
        return None, "unknown"
    v, k = _decode(np.asarray(e), offset)
    return float(v), _NAME[int(k)]


# --------------------------------------------------------------------------------------------
# Summaries
# --------------------------------------------------------------------------------------------


def _bootstrap(data: tuple[np.ndarray, ...], statistic, seed: int, method: str = "percentile"):
    from scipy import stats

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return stats.bootstrap(data, statistic, n_resamples=N_RESAMPLES, vectorized=True,
                               confidence_level=CONFIDENCE, method=method,
                               rng=np.random.default_rng(seed))


def _float(v: Any) -> float | None:
    return None if v is None or not math.isfinite(float(v)) else float(v)


def summarise(values: Sequence[float | None], seed: int = 0) -> dict:
    """n, median, quartiles, IQR and the bootstrap 95% interval of the median of plain values.

    Missing (None) and non-finite values are dropped; the interval needs two values.
    """
    x, _ = _clean(values, None)
    out: dict[str, Any] = {"n": int(x.size), "median": None, "q25": None, "q75": None, "iqr": None,
                           "ci_low": None, "ci_high": None}
    if not x.size:
        return out
    q25, med, q75 = (float(np.quantile(x, p)) for p in (0.25, 0.5, 0.75))
    out.update(median=med, q25=q25, q75=q75, iqr=q75 - q25, mean=float(np.mean(x)))
    if np.all((x >= 0) & (x <= 1)):  # a rate: how many seeds reach it fully, or 3/4 of it
        out.update(n_at_1=int(np.sum(x >= 1 - 1e-12)), n_at_least_075=int(np.sum(x >= 0.75 - 1e-12)))
    if x.size >= 2:
        if np.all(x == x[0]):
            out.update(ci_low=float(x[0]), ci_high=float(x[0]))
        else:
            res = _bootstrap((x,), lambda a, axis: np.median(a, axis=axis), seed)
            out.update(ci_low=_float(res.confidence_interval.low), ci_high=_float(res.confidence_interval.high))
    return out


def _censored_block(e: np.ndarray, offset: float, log: bool, seed: int) -> dict:
    """Quartiles, median and its bootstrap interval of encoded observations."""

    def value(enc: float) -> tuple[float | None, str]:
        if not math.isfinite(enc):
            return None, "unknown"
        v, k = _decode(np.asarray(enc), offset)
        v = float(v)
        return (10.0 ** v if log else v), _NAME[int(k)]

    out: dict[str, Any] = {}
    for name, p in (("q25", 0.25), ("median", 0.5), ("q75", 0.75)):
        v, k = value(float(_quantile_encoded(e, p, offset)))
        out[name], out[f"{name}_censored"] = v, k
    q25 = float(_quantile_encoded(e, 0.25, offset))
    q75 = float(_quantile_encoded(e, 0.75, offset))
    spread = None
    if math.isfinite(q25) and math.isfinite(q75):
        (a, ka), (b, kb) = _decode(np.asarray(q25), offset), _decode(np.asarray(q75), offset)
        if int(ka) == 0 and int(kb) == 0:
            spread = float(b - a)
    out["iqr_decades" if log else "iqr"] = spread
    out.update(ci_low=None, ci_low_censored=None, ci_high=None, ci_high_censored=None)
    if e.size >= 2:
        if np.all(e == e[0]):
            dist = e[:1]
        else:
            res = _bootstrap((e,), lambda a, axis: _quantile_encoded(np.moveaxis(a, axis, -1), 0.5, offset),
                             seed)
            dist = np.asarray(res.bootstrap_distribution, dtype=float)
            dist = dist[np.isfinite(dist)]
        if dist.size:
            alpha = (1.0 - CONFIDENCE) / 2.0
            low = float(np.quantile(dist, alpha, method="lower"))
            high = float(np.quantile(dist, 1.0 - alpha, method="higher"))
            (out["ci_low"], out["ci_low_censored"]), (out["ci_high"], out["ci_high_censored"]) = value(low), value(high)
    return out


def summarise_censored(values: Sequence[float | None], censoring: Sequence[str | None], log: bool = False,
                       seed: int = 0) -> dict:
    """The rank summary of censored observations.

    Returns n, the number censored each way (``n_censored``), and the quartiles and median, each
    with its ``*_censored`` marker ("none", "left", "right", "unknown"); the IQR (``iqr``, or
    ``iqr_decades`` with ``log``) when both quartiles are measured; the bootstrap interval of the
    median, ``ci_low``/``ci_high`` with their markers. With ``log`` the statistics are computed on
    log10 of the values (which must be > 0) and reported back in the values' units.
    """
    x, c = _clean(values, censoring)
    if log:
        if np.any(x <= 0):
            raise ValueError("log scale needs positive values")
        x = np.log10(x)
    out: dict[str, Any] = {"n": int(x.size), "scale": "log10" if log else "linear",
                           "n_censored": {"left": int(np.sum(c < 0)), "right": int(np.sum(c > 0))}}
    if not x.size:
        out.update({k: None for k in ("median", "q25", "q75", "ci_low", "ci_high")})
        out["iqr_decades" if log else "iqr"] = None
        return out
    offset = _offset(x)
    out.update(_censored_block(_encode(x, c, offset), offset, log, seed))
    return out


# --------------------------------------------------------------------------------------------
# Paired comparisons
# --------------------------------------------------------------------------------------------


def _wilcoxon(d: np.ndarray) -> float | None:
    """Two-sided Wilcoxon signed-rank p-value of differences d (zero differences split)."""
    from scipy import stats

    if not d.size:
        return None
    if np.all(d == 0):
        return 1.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        p = stats.wilcoxon(d, zero_method="zsplit").pvalue
    return _float(p)


def paired(a: Sequence[float | None], b: Sequence[float | None], seed: int = 0) -> dict:
    """B against A on the same seeds (aligned sequences): differences b - a, their median with a
    bootstrap 95% interval, and the Wilcoxon signed-rank p-value. Pairs with a missing side are
    dropped (``differences`` keeps them as None)."""
    if len(a) != len(b):
        raise ValueError(f"paired samples differ in length: {len(a)} and {len(b)}")
    diffs = [None if (x is None or y is None) else float(y) - float(x) for x, y in zip(a, b)]
    d = np.asarray([v for v in diffs if v is not None and math.isfinite(v)], dtype=float)
    s = summarise(list(d), seed)
    return {"n_pairs": int(d.size), "differences": diffs, "median_difference": s["median"],
            "ci_low": s["ci_low"], "ci_high": s["ci_high"], "wilcoxon_p": _wilcoxon(d)}


def _difference(xa: float, ka: int, xb: float, kb: int) -> tuple[float, int]:
    """b - a of two (value, code) observations at their bounds, and the difference's code."""
    if ka == kb and ka != 0:
        return 0.0, 0  # censored the same way on both sides: a tie
    d = xb - xa
    # b above its bound or a below its bound push the difference up (it is above d), and the
    # reverse pushes it down; the two never conflict once the ties are taken out.
    up = (kb > 0) or (ka < 0)
    down = (kb < 0) or (ka > 0)
    return d, (1 if up else -1 if down else 0)


def paired_censored(a: Sequence[float | None], a_censoring: Sequence[str | None],
                    b: Sequence[float | None], b_censoring: Sequence[str | None], log: bool = False,
                    seed: int = 0) -> dict:
    """The paired comparison of censored observations (B against A, aligned per seed).

    Differences b - a (of log10 values with ``log``, in decades) are taken at the bounds and
    censored in the direction the bounds imply; a pair censored the same way on both sides is a
    tie (zero difference, counted in ``n_tied_censored``). The median difference and its bootstrap
    interval are rank statistics of these censored differences; the Wilcoxon signed-rank test runs
    on the differences at their bounds.
    """
    if not (len(a) == len(b) == len(a_censoring) == len(b_censoring)):
        raise ValueError("paired samples and their censoring markers must have the same length")
    diffs: list[float | None] = []
    kinds: list[str | None] = []
    tied = 0
    for xa, ka, xb, kb in zip(a, a_censoring, b, b_censoring):
        if xa is None or xb is None:
            diffs.append(None)
            kinds.append(None)
            continue
        xa, xb = float(xa), float(xb)
        if log:
            if xa <= 0 or xb <= 0:
                raise ValueError("log scale needs positive values")
            xa, xb = math.log10(xa), math.log10(xb)
        ca, cb = _CODE[ka or "none"], _CODE[kb or "none"]
        if ca == cb and ca != 0:
            tied += 1
        d, k = _difference(xa, ca, xb, cb)
        diffs.append(d)
        kinds.append(_NAME[k])
    x, c = _clean(diffs, [k or "none" for k in kinds])
    out: dict[str, Any] = {"n_pairs": int(x.size), "scale": "log10" if log else "linear",
                           "differences": diffs, "differences_censored": kinds, "n_tied_censored": tied,
                           "median_difference": None, "median_difference_censored": "unknown",
                           "ci_low": None, "ci_low_censored": None, "ci_high": None, "ci_high_censored": None,
                           "wilcoxon_p": _wilcoxon(x)}
    if x.size:
        offset = _offset(x)
        block = _censored_block(_encode(x, c, offset), offset, False, seed)
        out.update(median_difference=block["median"], median_difference_censored=block["median_censored"],
                   ci_low=block["ci_low"], ci_low_censored=block["ci_low_censored"],
                   ci_high=block["ci_high"], ci_high_censored=block["ci_high_censored"])
    return out
