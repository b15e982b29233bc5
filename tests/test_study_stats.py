"""Study statistics on hand-made data: plain summaries, censored ranks, paired comparisons."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from gps_idg import study_stats as st


def test_plain_summary_matches_numpy_and_is_seeded():
    x = [0.25, 0.5, 0.5, 0.75, 1.0, 1.0, 0.0]
    s = st.summarise(x)
    assert s["n"] == 7
    assert s["median"] == np.median(x)
    assert s["q25"] == np.quantile(x, 0.25) and s["q75"] == np.quantile(x, 0.75)
    assert s["iqr"] == pytest.approx(s["q75"] - s["q25"])
    assert min(x) <= s["ci_low"] <= s["median"] <= s["ci_high"] <= max(x)
    assert st.summarise(x) == s, "the bootstrap is seeded"
    assert st.summarise(x, seed=1)["median"] == s["median"]
    # Missing values are dropped; one value has no interval; a constant sample has a point one.
    assert st.summarise([1.0, None, float("nan"), 3.0])["n"] == 2
    one = st.summarise([2.0])
    assert one["median"] == 2.0 and one["ci_low"] is None
    const = st.summarise([1.0, 1.0, 1.0])
    assert const["ci_low"] == const["ci_high"] == 1.0
    assert st.summarise([])["median"] is None


def test_censored_all_measured_is_the_plain_summary_on_log10():
    g = [1e-3, 1e-2, 0.1, 1.0, 10.0]
    s = st.summarise_censored(g, ["none"] * 5, log=True)
    assert s["n"] == 5 and s["n_censored"] == {"left": 0, "right": 0}
    assert s["median"] == pytest.approx(0.1) and s["median_censored"] == "none"
    assert s["q25"] == pytest.approx(1e-2) and s["q75"] == pytest.approx(1.0)
    assert s["iqr_decades"] == pytest.approx(2.0)
    plain = st.summarise(list(np.log10(g)))
    assert math.log10(s["median"]) == pytest.approx(plain["median"])
    assert s["ci_low_censored"] == s["ci_high_censored"] == "none"
    assert 1e-3 <= s["ci_low"] <= s["median"] <= s["ci_high"] <= 10.0


def test_some_right_censored_values_rank_above_the_measured_ones():
    # The right-censored bound (1.0) is below a measured value (10): it still ranks on top.
    g = [1e-2, 0.1, 10.0, 1.0, 1.0]
    c = ["none", "none", "none", "right", "right"]
    s = st.summarise_censored(g, c, log=True)
    assert s["n_censored"] == {"left": 0, "right": 2}
    assert s["median"] == pytest.approx(10.0) and s["median_censored"] == "none"
    assert s["q75"] == pytest.approx(1.0) and s["q75_censored"] == "right"
    assert s["iqr_decades"] is None, "no spread from a censored quartile"
    assert s["ci_high_censored"] == "right"


def test_median_on_a_censored_value_is_a_bound():
    s = st.summarise_censored([1e-2, 0.1, 100.0, 100.0, 100.0], ["none", "none", "right", "right", "right"], log=True)
    assert s["median"] == pytest.approx(100.0) and s["median_censored"] == "right"
    s = st.summarise_censored([1e-6, 1e-6, 1e-6, 1.0, 10.0], ["left", "left", "left", "none", "none"], log=True)
    assert s["median"] == pytest.approx(1e-6) and s["median_censored"] == "left"
    assert s["n_censored"] == {"left": 3, "right": 0}
    # Even n, the two middle ones measured (1e-2) and right-censored (1e2): the median is above
    # the mean of their log10 values.
    v, k = st.rank_quantile(np.log10([1e-4, 1e-2, 1e2, 1e2]), ["none", "none", "right", "right"], 0.5)
    assert (v, k) == (pytest.approx(0.0), "right")
    # Between a left- and a right-censored value nothing is known.
    assert st.rank_quantile([1.0, 2.0], ["left", "right"], 0.5) == (None, "unknown")
    assert st.rank_quantile([1.0, 2.0, 3.0, 4.0], ["left", "none", "none", "right"], 0.5) == (2.5, "none")


def test_censored_value_reads_markers_and_the_legacy_none():
    rob = {"gammas": [1e-2, 1.0, 100.0], "gamma_star": None}
    assert st.censored_value(rob, "gamma_star", rob["gammas"], none_is_right=True) == (100.0, "right")
    assert st.censored_value({"gamma_star": 1.0}, "gamma_star", None) == (1.0, "none")
    assert st.censored_value({"gamma_star": 0.01, "gamma_star_censored": "left"}, "gamma_star") == (0.01, "left")
    assert st.censored_value({"x": None, "x_censored": "left"}, "x", [0.5, 2.0]) == (0.5, "left")
    assert st.censored_value({"x": None}, "x", [0.5, 2.0]) == (None, None)
    assert st.censored_value({}, "gamma_star", [1.0], none_is_right=True) == (None, None)
    with pytest.raises(ValueError):
        st.censored_value({"x": 1.0, "x_censored": "up"}, "x")


def test_paired_plain_matches_scipy():
    a = [0.0, 0.25, 0.5, 0.5, 1.0, 0.75]
    b = [0.5, 0.75, 0.5, 1.0, 1.0, 1.0]
    p = st.paired(a, b)
    d = np.subtract(b, a)
    assert p["differences"] == list(d) and p["n_pairs"] == 6
    assert p["median_difference"] == np.median(d)
    assert p["wilcoxon_p"] == pytest.approx(stats.wilcoxon(d, zero_method="zsplit").pvalue)
    assert p["ci_low"] <= p["median_difference"] <= p["ci_high"]
    assert st.paired([1.0, None], [2.0, 3.0])["n_pairs"] == 1


def test_paired_censored_ties_and_bounds():
    # Seeds 0-1 measured; seed 2 both right-censored (a tie); seed 3: B survives the sweep
    # (right-censored at 100) where A measured 1.0, a difference of more than 2 decades.
    a = [1.0, 10.0, 100.0, 1.0]
    b = [0.1, 1.0, 100.0, 100.0]
    p = st.paired_censored(a, ["none", "none", "right", "none"], b, ["none", "none", "right", "right"], log=True)
    assert p["n_pairs"] == 4 and p["n_tied_censored"] == 1
    assert p["differences"] == pytest.approx([-1.0, -1.0, 0.0, 2.0])
    assert p["differences_censored"] == ["none", "none", "none", "right"]
    assert p["wilcoxon_p"] == pytest.approx(stats.wilcoxon([-1.0, -1.0, 0.0, 2.0], zero_method="zsplit").pvalue)
    # Median of [-1, -1, 0, >2]: the middle pair is (-1, 0), both measured.
    assert p["median_difference"] == pytest.approx(-0.5) and p["median_difference_censored"] == "none"
    # Censored the same way on every seed: all ties, p = 1.
    t = st.paired_censored([100.0] * 3, ["right"] * 3, [100.0] * 3, ["right"] * 3, log=True)
    assert t["differences"] == [0.0] * 3 and t["n_tied_censored"] == 3 and t["wilcoxon_p"] == 1.0
    # A's left-censored value against a measured B: B - A is at least the difference at the bound.
    m = st.paired_censored([1e-2], ["left"], [1.0], ["none"], log=True)
    assert m["differences"] == pytest.approx([2.0]) and m["differences_censored"] == ["right"]
    assert m["median_difference_censored"] == "right"
