"""The summary statistics against independent computations.

The 95% percentile bootstrap CI of the mean over seeds (``results.bootstrap_ci``, and the
bands of ``statistics.bootstrap_mean_ci``) is checked two ways, neither a copy of the code:

* against the exact bootstrap distribution: with n values, the n^n index tuples are
  equally likely, so the distribution of the resampled mean is enumerable for n = 5 or 6;
  the CI ends must sit at its 2.5% and 97.5% quantiles (checked on the exact CDF, to the
  Monte Carlo error of 10,000 resamples);
* against ``scipy.stats.bootstrap(method="percentile")`` with its own random stream, to the
  Monte Carlo error.

Percentiles 5/95 instead of 2.5/97.5, or a median instead of the mean, land far outside
these tolerances.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from scipy import stats

from safelsvi.analysis.statistics import bootstrap_ci, bootstrap_mean_ci, loglog_slope

DATASETS = [
    [0.0, 1.0, 3.0, 7.0, 20.0],
    [5.2, 4.9, 6.1, 5.5, 5.0, 7.3],
    [-2.0, 0.5, 0.25, 1.0, 12.0],
    [100.0, 103.0, 98.0, 150.0, 101.0, 99.0],
    [1.0, 1.0, 1.0, 2.0, 9.0],
]


def exact_bootstrap_means(x: np.ndarray) -> np.ndarray:
    """The mean of every one of the n^n equally likely resamples."""
    n = x.size
    return np.array([x[list(idx)].mean() for idx in itertools.product(range(n), repeat=n)])


def _cdf(sorted_means: np.ndarray, v: float, tol: float) -> tuple[float, float]:
    """P(mean < v - tol) and P(mean <= v + tol) under the exact distribution."""
    lo = np.searchsorted(sorted_means, v - tol, side="left") / sorted_means.size
    hi = np.searchsorted(sorted_means, v + tol, side="right") / sorted_means.size
    return lo, hi


@pytest.mark.parametrize("values", DATASETS)
def test_bootstrap_ci_sits_at_the_exact_bootstrap_quantiles(values):
    x = np.array(values)
    means = np.sort(exact_bootstrap_means(x))
    low, high = bootstrap_ci(x)
    # Monte Carlo error of a quantile from 10,000 resamples: sqrt(p (1 - p) / N) = 0.0016
    slack = 4 * math.sqrt(0.025 * 0.975 / 10_000)
    tol = 1e-9 * max(1.0, float(np.abs(x).max()))
    below, upto = _cdf(means, low, tol)
    assert below <= 0.025 + slack and upto >= 0.025 - slack, (below, upto)
    below, upto = _cdf(means, high, tol)
    assert below <= 0.975 + slack and upto >= 0.975 - slack, (below, upto)
    # the band helper is the same estimator, resample for resample
    _, band_low, band_high = bootstrap_mean_ci(x[:, None])
    assert band_low[0] == pytest.approx(low, rel=1e-12, abs=1e-12)
    assert band_high[0] == pytest.approx(high, rel=1e-12, abs=1e-12)


@pytest.mark.parametrize("seed", range(5))
def test_bootstrap_ci_agrees_with_scipy_percentile_bootstrap(seed):
    rng = np.random.default_rng(100 + seed)
    n = 5 + 3 * seed  # 5 to 17 seeds
    x = rng.gamma(2.0, 3.0, size=n)
    ours = np.array(bootstrap_ci(x))
    res = stats.bootstrap((x,), np.mean, n_resamples=20_000, method="percentile",
                          confidence_level=0.95, random_state=np.random.default_rng(seed))
    theirs = np.array([res.confidence_interval.low, res.confidence_interval.high])
    # two independent Monte Carlo estimates of the same quantiles: a few hundredths of the
    # standard error of the mean apart; 5/95 percentiles would move the ends by ~0.3 of it
    se = x.std(ddof=0) / math.sqrt(n)
    assert np.all(np.abs(ours - theirs) < 0.08 * se), (ours, theirs, se)
    assert ours[0] < x.mean() < ours[1]


def test_bootstrap_ci_degenerate_inputs():
    assert bootstrap_ci([3.0, 3.0, 3.0, 3.0, 3.0]) == (3.0, 3.0)
    assert all(math.isnan(v) for v in bootstrap_ci([]))
    assert all(math.isnan(v) for v in bootstrap_ci([1.0, float("nan"), 2.0]))
    # one value: every resample is that value
    assert bootstrap_ci([2.5]) == (2.5, 2.5)


def test_loglog_slope_recovers_power_laws():
    t = np.arange(1, 201, dtype=float)
    assert loglog_slope(3.0 * t**0.5) == pytest.approx(0.5, abs=1e-12)
    assert loglog_slope(0.2 * t) == pytest.approx(1.0, abs=1e-12)
    # non-positive values are skipped, not clipped: the slope of the rest is kept
    y = 2.0 * t**0.75
    y[:10] = 0.0
    assert loglog_slope(y) == pytest.approx(0.75, abs=1e-12)
    assert math.isnan(loglog_slope([0.0, 0.0, 1.0]))
