"""The statistics of a results directory, one copy each: summary.json, the report and the
figures all call these.

* :func:`bootstrap_ci` / :func:`bootstrap_mean_ci`: the 95% percentile bootstrap CI of the
  mean over seeds.  The resamples are ``numpy.random.default_rng(seed).integers(0, n,
  size=(resamples, n))`` (:data:`BOOTSTRAP_SEED`, :data:`BOOTSTRAP_RESAMPLES`), drawn anew
  for every call; the CI ends are the :data:`PERCENTILES` of the resampled means.
  :func:`bootstrap_mean_ci` is the same estimator at every index of an (n_seeds, ...)
  array, one draw shared by all indices, and each index computed exactly as
  :func:`bootstrap_ci` computes one vector (so a regret band's last point *is*
  summary.json's interval, bit for bit).
* :func:`loglog_slope`: least-squares slope (``numpy.polyfit`` of degree 1) of log R(t)
  against log t, t = 1, 2, ...; points with R <= 0 are skipped; NaN with fewer than
  :data:`MIN_SLOPE_POINTS` points.
* phase 2: :func:`phase2_cumulative_regret` (per seed, the cumulative regret counted from
  the first phase-2 episode), :func:`phase2_slope` (the slope of its mean over seeds),
  :func:`slope_ci` (the slope's bootstrap CI over seeds) and :func:`tail_regret` (the mean
  per-episode regret over the last :data:`FINAL_FRACTION` of phase 2, with its CI).

numpy only.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = [
    "BOOTSTRAP_RESAMPLES",
    "BOOTSTRAP_SEED",
    "FINAL_FRACTION",
    "MIN_SLOPE_POINTS",
    "PERCENTILES",
    "bootstrap_ci",
    "bootstrap_mean_ci",
    "loglog_slope",
    "phase2_cumulative_regret",
    "phase2_slope",
    "seed_mean_phase2_curve",
    "slope_ci",
    "tail_length",
    "tail_regret",
]

#: Seed of the bootstrap's Generator (recorded in every summary.json entry).
BOOTSTRAP_SEED = 12345
#: Bootstrap resamples of the seeds (recorded in every summary.json entry).
BOOTSTRAP_RESAMPLES = 10000
#: The percentiles of the resampled means that bound the 95% interval.
PERCENTILES = (2.5, 97.5)
#: Fewest positive points :func:`loglog_slope` fits.
MIN_SLOPE_POINTS = 2
#: Fraction of phase 2 (at its end) over which :func:`tail_regret` averages.
FINAL_FRACTION = 0.1


def _resamples(n: int, resamples: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, n, size=(int(resamples), n))


def _percentile_ci(x: np.ndarray, idx: np.ndarray) -> tuple[float, float]:
    low, high = np.percentile(x[idx].mean(axis=1), PERCENTILES)
    return float(low), float(high)


def bootstrap_ci(values: Sequence[float], *, seed: int = BOOTSTRAP_SEED,
                 resamples: int = BOOTSTRAP_RESAMPLES) -> tuple[float, float]:
    """95% percentile bootstrap CI of the mean; (nan, nan) if empty or not all finite.

    ``seed`` and ``resamples`` are keyword-only: the band and phase-2 functions take
    ``(resamples, seed)`` positionally (``Group.bootstrap_params``), and a positional call
    here would swap them silently."""
    x = np.asarray(values, dtype=np.float64)
    if x.size == 0 or not np.all(np.isfinite(x)):
        return (math.nan, math.nan)
    return _percentile_ci(x, _resamples(x.size, resamples, seed))


def bootstrap_mean_ci(values: np.ndarray, resamples: int = BOOTSTRAP_RESAMPLES,
                      seed: int = BOOTSTRAP_SEED
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean over axis 0 and its 95% percentile-bootstrap CI, per remaining index.

    ``values`` has shape (n_seeds, ...).  One draw of resamples serves every index, and
    each index is computed as :func:`bootstrap_ci` computes a vector.  With one seed the
    interval collapses to the value.
    """
    values = np.asarray(values, dtype=float)
    n = values.shape[0]
    mean = values.mean(axis=0)
    if n < 2:
        return mean, mean.copy(), mean.copy()
    idx = _resamples(n, resamples, seed)
    flat = values.reshape(n, -1)
    low = np.empty(flat.shape[1])
    high = np.empty(flat.shape[1])
    for j in range(flat.shape[1]):
        low[j], high[j] = _percentile_ci(flat[:, j], idx)
    return mean, low.reshape(mean.shape), high.reshape(mean.shape)


def loglog_slope(curve: Sequence[float]) -> float:
    """Slope of log R(t) against log t, t = 1.. (non-positive R skipped; NaN if too few)."""
    y = np.asarray(curve, dtype=np.float64)
    t = np.arange(1, y.size + 1, dtype=np.float64)
    keep = np.isfinite(y) & (y > 0)
    if keep.sum() < MIN_SLOPE_POINTS:
        return math.nan
    return float(np.polyfit(np.log(t[keep]), np.log(y[keep]), 1)[0])


def phase2_cumulative_regret(regret: np.ndarray, phase2_start: int | None) -> np.ndarray | None:
    """Per seed, the cumulative regret of phase 2: shape (n_seeds, phase-2 episodes).

    ``regret`` is (n_seeds, episodes); None when there is no phase 2 (``phase2_start``
    None).
    """
    if phase2_start is None:
        return None
    return np.cumsum(regret[:, phase2_start:], axis=1)


def seed_mean_phase2_curve(phase2_regrets: Sequence[np.ndarray]) -> np.ndarray:
    """The seed-mean phase-2 cumulative regret from each seed's own phase-2 regrets.

    Each seed's curve starts at its own phase-2 start (they differ with ``k_prime="auto"``)
    and the mean runs over the shortest; empty when a seed has no phase 2.  summary.json's
    ``loglog_slope_phase2`` is :func:`loglog_slope` of it.  (:func:`phase2_cumulative_regret`
    aligns the seeds at one common start instead, the table's.)
    """
    curves = [np.cumsum(np.asarray(r, dtype=float)) for r in phase2_regrets]
    length = min((len(c) for c in curves), default=0)
    return np.mean([c[:length] for c in curves], axis=0) if length else np.zeros(0)


def phase2_slope(phase2_regret: np.ndarray | None) -> float | None:
    """:func:`loglog_slope` of the seed-mean phase-2 cumulative regret (None if NaN)."""
    if phase2_regret is None or phase2_regret.shape[1] < MIN_SLOPE_POINTS:
        return None
    slope = loglog_slope(phase2_regret.mean(axis=0))
    return None if math.isnan(slope) else slope


def slope_ci(phase2_regret: np.ndarray | None, resamples: int = BOOTSTRAP_RESAMPLES,
             seed: int = BOOTSTRAP_SEED) -> tuple[float, float] | None:
    """95% percentile-bootstrap CI over seeds of the phase-2 log-log slope.

    Each resample of the seeds gives a mean phase-2 cumulative-regret curve and its slope
    (:func:`loglog_slope`); resamples without a slope are dropped.  None with fewer than
    two seeds or two phase-2 episodes.
    """
    r2 = phase2_regret
    if r2 is None or r2.shape[0] < 2 or r2.shape[1] < 2:
        return None
    idx = _resamples(r2.shape[0], resamples, seed)
    slopes = np.array([loglog_slope(r2[i].mean(axis=0)) for i in idx])
    slopes = slopes[np.isfinite(slopes)]
    if not slopes.size:
        return None
    lo, hi = np.percentile(slopes, PERCENTILES)
    return float(lo), float(hi)


def tail_length(phase2_episodes: int) -> int:
    """Episodes in the last :data:`FINAL_FRACTION` of a phase 2 (at least 1)."""
    return max(1, round(FINAL_FRACTION * phase2_episodes))


def tail_regret(regret: np.ndarray, phase2_start: int | None,
                resamples: int = BOOTSTRAP_RESAMPLES, seed: int = BOOTSTRAP_SEED
                ) -> tuple[float, float, float] | None:
    """Mean [95% CI over seeds] of the per-episode regret over the last FINAL_FRACTION of
    phase 2: a plateau above 0 means linear regret in the long run, whatever the slope."""
    if phase2_start is None:
        return None
    r = regret[:, phase2_start:]
    per_seed = r[:, -tail_length(r.shape[1]):].mean(axis=1)
    mean, lo, hi = bootstrap_mean_ci(per_seed, resamples, seed)
    return float(mean), float(lo), float(hi)
