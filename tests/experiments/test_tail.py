"""The tail of phase 2 (statistics.tail_trend, classify_tail): curves with known answers,
the vectorised bootstrap against a slow loop, and summary.json's tail keys."""

from __future__ import annotations

import math

import numpy as np
import pytest

from safelsvi.analysis import statistics
from safelsvi.analysis.statistics import classify_tail, loglog_slope, tail_trend
from safelsvi.running import results


def _per_episode(cumulative, T: int) -> np.ndarray:
    t = np.arange(1, T + 1, dtype=float)
    return np.diff(np.concatenate([[0.0], cumulative(t)]))


def _seeds(r: np.ndarray) -> np.ndarray:
    """Three seeds: the curve and two copies scaled by 1 +- 1% (a CI that is not a point)."""
    return np.vstack([r, 1.01 * r, 0.99 * r])


@pytest.mark.parametrize(("name", "T", "cumulative", "expected"), [
    ("sqrt(k)", 1000, np.sqrt, "sublinear"),
    ("k^0.8", 1000, lambda t: t ** 0.8, "sublinear"),
    ("k^1.1", 1000, lambda t: t ** 1.1, "not sublinear"),
    # the linear part dominates the last decade once T >> 1 / (4 c^2)
    ("sqrt(k) + 0.05 k", 10_000, lambda t: np.sqrt(t) + 0.05 * t, "plateau"),
    ("plateau after an early transient", 1000,
     lambda t: 4.0 * (1.0 - np.exp(-t / 50.0)) + 0.037 * t, "plateau"),
    ("no regret after 50 episodes", 1000, lambda t: np.minimum(t, 50.0), "converged"),
])
def test_known_curves_get_their_class(name, T, cumulative, expected):
    trend = tail_trend(_seeds(_per_episode(cumulative, T)))
    assert classify_tail(trend) == expected, (name, trend)


def test_the_local_rate_and_ratio_of_a_power_law():
    for alpha in (0.5, 0.8):
        trend = tail_trend(_seeds(_per_episode(lambda t, a=alpha: t ** a, 1000)))
        assert trend.rate == pytest.approx(alpha, abs=2e-3)
        # per-episode regret ~ t^(alpha - 1) between window centres ~0.95 T and ~0.45 T
        assert trend.ratio == pytest.approx((949.5 / 449.5) ** (alpha - 1), rel=5e-3)
        lo, hi = trend.rate_ci
        assert lo <= trend.rate <= hi


def test_k_to_the_0_9_sits_on_the_threshold_and_is_not_called_sublinear():
    trend = tail_trend(_seeds(_per_episode(lambda t: t ** 0.9, 1000)))
    assert trend.rate == pytest.approx(0.9, abs=2e-3)
    assert classify_tail(trend) in ("inconclusive", "not sublinear")
    assert classify_tail(trend, rate_threshold=0.95) == "sublinear"


def test_a_plateau_passes_the_whole_run_fit_but_not_the_tail():
    """The failure the tail exists for: 37 of 41 units of regret on a plateau."""
    r = _per_episode(lambda t: 4.0 * (1.0 - np.exp(-t / 50.0)) + 0.037 * t, 1000)
    assert loglog_slope(np.cumsum(r)) < 0.9  # the old criterion said "sublinear"
    trend = tail_trend(_seeds(r))
    assert classify_tail(trend) == "plateau"
    assert trend.per_episode == pytest.approx(0.037, rel=1e-3)
    assert trend.ratio == pytest.approx(1.0, abs=1e-3)


def test_short_or_empty_phase_2_has_no_tail():
    assert tail_trend(None) is None
    assert tail_trend(np.ones((3, statistics.MIN_TAIL_EPISODES - 1))) is None
    one = tail_trend(np.ones((1, 100)))  # one seed: the intervals collapse to the values
    assert one.rate_ci == (one.rate, one.rate) and one.ratio == pytest.approx(1.0)


def _slow_tail_bootstrap(r, resamples, seed):
    """The obvious twin: each resample's mean curve, its polyfit slope, its windows."""
    n, T = r.shape
    t0 = math.ceil(T / 10)
    length = statistics.tail_length(T)
    idx = np.random.default_rng(seed).integers(0, n, size=(resamples, n))
    rates, ratios, lates = [], [], []
    for i in idx:
        sample = r[i]
        curve = np.cumsum(sample.mean(axis=0))
        t = np.arange(t0, T + 1, dtype=float)
        rates.append(np.polyfit(np.log(t), np.log(curve[t0 - 1:]), 1)[0])
        late = sample[:, T - length:].mean()
        mid = sample[:, T // 2 - length:T // 2].mean()
        ratios.append(late / mid)
        lates.append(late)
    return [tuple(np.percentile(v, statistics.PERCENTILES)) for v in (rates, ratios, lates)]


def test_the_vectorised_bootstrap_matches_the_slow_loop():
    rng = np.random.default_rng(4)
    r = np.abs(_per_episode(np.sqrt, 300)[None, :] + 0.05 * rng.standard_normal((5, 300)))
    trend = tail_trend(r, resamples=300, seed=9)
    slow = _slow_tail_bootstrap(r, 300, 9)
    for got, want in zip((trend.rate_ci, trend.ratio_ci, trend.per_episode_ci), slow,
                         strict=True):
        assert got == pytest.approx(want, rel=1e-9, abs=1e-12)


def test_summary_tail_keys_cut_the_seeds_to_the_shortest_phase_2():
    rng = np.random.default_rng(0)
    curves = [np.abs(rng.normal(0.1, 0.02, size=n)) for n in (120, 100, 140)]
    entry = results._tail_entry(curves)
    want = tail_trend(np.array([c[:100] for c in curves])).to_dict()
    assert entry == want and entry["tail_episodes"] == 100
    assert entry["tail_class"] in statistics.TAIL_CLASSES
    short = results._tail_entry([np.ones(5), np.ones(8)])
    assert short["tail_class"] is None and math.isnan(short["tail_rate"])
