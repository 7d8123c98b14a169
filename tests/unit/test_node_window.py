"""common.stats.Window / Hops: the percentiles a node reports, as numpy computes them."""

import time

import numpy as np
import pytest

from common.stats import Histogram, Hops, Window


@pytest.mark.parametrize("n", [1, 2, 3, 7, 49, 50, 51, 137])
def test_percentiles_of_the_last_keep_samples_equal_numpys(n):
    xs = np.random.default_rng(n).normal(size=n)
    w = Window(keep=50)
    for x in xs:
        w.append(float(x))
    kept = xs[-50:]
    got = w.percentiles()
    assert got["n"] == len(w) == len(kept)
    assert got["p50"] == pytest.approx(np.percentile(kept, 50), abs=1e-12)
    assert got["p99"] == pytest.approx(np.percentile(kept, 99), abs=1e-12)
    assert sorted(w.values()) == sorted(kept)


def test_empty_window_has_no_percentiles():
    assert Window(10).percentiles() == {"p50": None, "p99": None, "n": 0}


def test_hops_keep_one_window_per_hop_in_ms():
    h = Hops(keep=100)
    for lag_ns in (1_000_000, 3_000_000):  # messages stamped 1 ms and 3 ms ago
        h.add("a->b", time.time_ns() - lag_ns, "k")
    s = h.summary()
    assert set(s) == {"a->b"} and s["a->b"]["n"] == 2
    # p50 interpolates to 2 ms plus the microseconds between stamping and add(); the upper
    # bound leaves room for a scheduler pause on a loaded CI machine. It fails if Hops stopped
    # converting ns to ms (p50 would be ~2e6 or ~2e-3) or lost a sample.
    assert 1.0 <= s["a->b"]["p50"] < 10.0 and s["a->b"]["p99"] >= s["a->b"]["p50"]


def test_the_longest_gap_is_per_key_not_between_keys(monkeypatch):
    """Two robots' states on one hop, each every 10 ms, one of them silent for 2 s: the hop's gap
    is that robot's 2 s, not the 10 ms between the two keys' arrivals."""
    now = [0]
    monkeypatch.setattr(time, "time_ns", lambda: now[0])
    h = Hops()
    for t_ms in range(0, 3000, 10):
        now[0] = t_ms * 1_000_000
        h.add("driver->controller", now[0], "robot/0/state")
        if not 500 <= t_ms < 2500:
            h.add("driver->controller", now[0], "robot/1/state")
    assert h.summary()["driver->controller"]["gap_max_ms"] == 2010.0


def test_histogram_percentiles_are_bin_edges_over_the_whole_series():
    h = Histogram(bin_ms=0.1, top_ms=5.0)
    assert h.summary() == {"p50": None, "p99": None, "max": None, "n": 0}
    for ms in [0.05] * 60 + [0.25] * 39 + [7.5]:  # 100 samples, one past the top bin
        h.add(ms)
    h.add(-0.01)  # a loop that started early counts as on time
    s = h.summary()
    assert s["n"] == 101 and s["max"] == 7.5
    assert s["p50"] == 0.1  # the bin [0, 0.1) holds the median (61 of 101)
    assert s["p99"] == 0.3  # 100 of 101 are at or below the bin [0.2, 0.3)
    h.add(7.5)
    h.add(7.5)
    assert h.summary()["p99"] == 5.1  # the top bin [5.0, inf) reports its edge, below max


def test_histogram_never_reports_a_percentile_above_its_largest_sample():
    h = Histogram(bin_ms=0.05)
    h.add(0.012)
    assert h.summary() == {"p50": 0.012, "p99": 0.012, "max": 0.012, "n": 1}
