"""The phase-2 statistics of experiments.statistics against hand values, closed forms and
a slow, obvious twin of the documented bootstrap.

The twin follows the contract the module documents (and summary.json records): the
resamples are ``default_rng(seed).integers(0, n, size=(resamples, n))``, the interval ends
are the 2.5 and 97.5 percentiles; the slope is fitted here by the closed-form least-squares
formula, not by ``numpy.polyfit``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from safelsvi.analysis.statistics import (
    bootstrap_ci,
    bootstrap_mean_ci,
    loglog_slope,
    phase2_cumulative_regret,
    phase2_slope,
    seed_mean_phase2_curve,
    slope_ci,
    tail_length,
    tail_regret,
)


def _ols_slope(x: np.ndarray, y: np.ndarray) -> float:
    xm, ym = x.mean(), y.mean()
    return float(np.sum((x - xm) * (y - ym)) / np.sum((x - xm) ** 2))


def _slow_loglog(curve) -> float:
    pts = [(math.log(t), math.log(v)) for t, v in enumerate(curve, start=1)
           if math.isfinite(v) and v > 0]
    if len(pts) < 2:
        return math.nan
    x, y = np.array(pts).T
    return _ols_slope(x, y)


def _slow_slope_ci(r2: np.ndarray, resamples: int, seed: int):
    idx = np.random.default_rng(seed).integers(0, r2.shape[0], size=(resamples, r2.shape[0]))
    slopes = []
    for row in idx:
        curve = [sum(r2[i, t] for i in row) / len(row) for t in range(r2.shape[1])]
        s = _slow_loglog(curve)
        if math.isfinite(s):
            slopes.append(s)
    if not slopes:
        return None
    return tuple(float(v) for v in np.percentile(slopes, [2.5, 97.5]))


def test_phase2_cumulative_regret_counts_from_the_first_phase2_episode():
    regret = np.array([[1.0, 2.0, 3.0, 4.0], [0.0, 1.0, 0.0, 1.0]])
    assert np.array_equal(phase2_cumulative_regret(regret, 1), [[2.0, 5.0, 9.0], [1.0, 1.0, 2.0]])
    assert np.array_equal(phase2_cumulative_regret(regret, 0), np.cumsum(regret, axis=1))
    assert phase2_cumulative_regret(regret, None) is None


def test_loglog_slope_matches_the_closed_form_and_skips_only_non_positive_points():
    y = [0.5, 1.5, 2.0, 2.2, 3.1]  # not a power law; the first point lies below 1
    assert loglog_slope(y) == pytest.approx(_slow_loglog(y), abs=1e-12)
    with_negative = [-1.0, 2.0, 3.0, 5.0]
    assert loglog_slope(with_negative) == pytest.approx(_slow_loglog(with_negative), abs=1e-12)
    assert math.isfinite(loglog_slope(with_negative))
    two = [1.0, 4.0]  # two points are enough: slope log 4 / log 2 = 2
    assert loglog_slope(two) == pytest.approx(2.0, abs=1e-12)


def test_phase2_slope_is_the_slope_of_the_mean_curve():
    t = np.arange(1, 51, dtype=float)
    r2 = np.stack([1.0 * t**0.6, 3.0 * t**0.6])  # mean 2 t^0.6
    assert phase2_slope(r2) == pytest.approx(0.6, abs=1e-12)
    r2 = np.stack([t, t**0.5])  # the mean is not a power law: the closed form decides
    assert phase2_slope(r2) == pytest.approx(_slow_loglog(r2.mean(axis=0)), abs=1e-12)
    assert phase2_slope(np.array([[1.0, 4.0]])) == pytest.approx(2.0, abs=1e-12)
    assert phase2_slope(np.array([[5.0]])) is None  # one episode: no slope
    assert phase2_slope(np.zeros((3, 10))) is None  # no positive regret
    assert phase2_slope(None) is None


@pytest.mark.parametrize("seed", [0, 7])
def test_slope_ci_is_the_percentile_bootstrap_of_the_seed_mean_slope(seed):
    rng = np.random.default_rng(seed)
    t = np.arange(1, 31, dtype=float)
    exponents = rng.uniform(0.4, 1.0, size=6)
    r2 = np.stack([rng.uniform(0.5, 2.0) * t**a for a in exponents])
    lo, hi = slope_ci(r2, resamples=400, seed=11)
    ref = _slow_slope_ci(r2, 400, 11)
    assert (lo, hi) == pytest.approx(ref, abs=1e-10)
    assert exponents.min() - 1e-9 <= lo < hi <= exponents.max() + 1e-9


def test_slope_ci_with_the_fewest_seeds_and_episodes_that_have_one():
    r2 = np.array([[1.0, 4.0], [2.0, 4.0]])  # two seeds, two phase-2 episodes
    got = slope_ci(r2, resamples=100, seed=5)
    assert got is not None
    assert got == pytest.approx(_slow_slope_ci(r2, 100, 5), abs=1e-12)


def test_slope_ci_degenerate_cases():
    t = np.arange(1, 21, dtype=float)
    same = np.stack([2.0 * t**0.7] * 4)
    lo, hi = slope_ci(same, resamples=50)
    assert lo == pytest.approx(0.7, abs=1e-12) and hi == pytest.approx(0.7, abs=1e-12)
    assert slope_ci(same[:1]) is None  # one seed
    assert slope_ci(same[:, :1]) is None  # one phase-2 episode
    assert slope_ci(np.zeros((3, 5)), resamples=20) is None  # no resample has a slope
    assert slope_ci(None) is None


@pytest.mark.parametrize(("episodes", "expected"), [
    (1000, 100), (30, 3), (26, 3), (25, 2), (15, 2), (5, 1), (4, 1), (1, 1)])
def test_tail_length_is_a_tenth_rounded_and_at_least_one(episodes, expected):
    assert tail_length(episodes) == expected


def test_tail_regret_averages_exactly_the_last_tenth_of_phase_2():
    start, phase2 = 5, 40  # tail: the last 4 episodes
    regret = np.zeros((3, start + phase2))
    regret[:, :start] = 100.0  # phase 1: never counted
    regret[:, -5] = 50.0  # the episode just before the tail: not counted
    regret[:, -4:] = np.array([[1.0, 1.0, 1.0, 5.0],  # per seed: 2, 3, 1
                               [2.0, 2.0, 4.0, 4.0],
                               [1.0, 1.0, 1.0, 1.0]])
    mean, lo, hi = tail_regret(regret, start, resamples=300, seed=3)
    assert mean == pytest.approx(2.0, abs=1e-12)
    ref_lo, ref_hi = bootstrap_ci([2.0, 3.0, 1.0], seed=3, resamples=300)
    assert (lo, hi) == (ref_lo, ref_hi)
    assert 1.0 <= lo < 2.0 < hi <= 3.0
    assert tail_regret(regret, None) is None


def test_bootstrap_mean_ci_is_bootstrap_ci_at_every_index():
    rng = np.random.default_rng(2)
    values = rng.normal(size=(5, 2, 3))
    mean, lo, hi = bootstrap_mean_ci(values, resamples=200, seed=9)
    assert mean.shape == lo.shape == hi.shape == (2, 3)
    assert np.array_equal(mean, values.mean(axis=0))
    for j in np.ndindex(2, 3):
        assert (lo[j], hi[j]) == bootstrap_ci(values[(slice(None), *j)], seed=9, resamples=200)
    two = values[:2]  # two seeds already resample
    m2, l2, h2 = bootstrap_mean_ci(two, resamples=200, seed=9)
    for j in np.ndindex(2, 3):
        assert (l2[j], h2[j]) == bootstrap_ci(two[(slice(None), *j)], seed=9, resamples=200)
        assert l2[j] < m2[j] < h2[j]
    one = values[:1]
    m1, l1, h1 = bootstrap_mean_ci(one)
    assert np.array_equal(m1, one[0]) and np.array_equal(l1, one[0]) and np.array_equal(h1, one[0])
    l1[0, 0] = 99.0  # the bounds are copies, not the mean itself
    assert m1[0, 0] == one[0, 0, 0]


def test_seed_mean_phase2_curve_aligns_each_seed_at_its_own_start():
    # seed 0 entered phase 2 two episodes later than seed 1: its curve is shorter
    a = np.array([1.0, 0.5, 0.25])
    b = np.array([2.0, 2.0, 1.0, 1.0, 3.0])
    got = seed_mean_phase2_curve([a, b])
    assert got.tolist() == [(1 + 2) / 2, (1.5 + 4) / 2, (1.75 + 5) / 2]
    assert seed_mean_phase2_curve([a, np.zeros(0)]).size == 0  # a seed without phase 2
    assert seed_mean_phase2_curve([]).size == 0
