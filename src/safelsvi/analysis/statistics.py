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
* the tail of phase 2, where a rate is decided (:func:`tail_trend`, :func:`classify_tail`):
  the local log-log slope of the cumulative regret over the last decade of episodes, the
  ratio of the per-episode regret at the end to that at mid-run, and the per-episode
  regret at the end, each with its bootstrap CI over seeds.  A plateau (per-episode regret
  flat above 0) is linear regret, whatever a fit over the whole run says.

numpy only.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = [
    "BOOTSTRAP_RESAMPLES",
    "BOOTSTRAP_SEED",
    "FINAL_FRACTION",
    "FLAT_RATIO",
    "MIN_SLOPE_POINTS",
    "MIN_TAIL_EPISODES",
    "PERCENTILES",
    "SUBLINEAR_RATE",
    "TAIL_CLASSES",
    "ZERO_REGRET",
    "TailTrend",
    "bootstrap_ci",
    "bootstrap_mean_ci",
    "classify_tail",
    "loglog_slope",
    "phase2_cumulative_regret",
    "phase2_slope",
    "seed_mean_phase2_curve",
    "slope_ci",
    "tail_length",
    "tail_regret",
    "tail_trend",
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
#: A local log-log slope of the cumulative regret below this reads as sublinear.
SUBLINEAR_RATE = 0.9
#: A late-to-mid-run ratio of per-episode regret at or above this reads as flat: the
#: per-episode regret fell by less than 5% over the second half of phase 2 (t^-1/2, the
#: theorems' rate, gives 0.69 between those windows; a plateau gives 1).
FLAT_RATIO = 0.95
#: Per-episode regret at or below this (in the tail, every seed) is none at all.
ZERO_REGRET = 1e-12
#: What :func:`classify_tail` can say of a phase-2 tail.
TAIL_CLASSES = ("converged", "sublinear", "plateau", "not sublinear", "inconclusive")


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
    return loglog_slope_from(curve, 1)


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


@dataclass(frozen=True)
class TailTrend:
    """The tail of phase 2, each number with its 95% bootstrap CI over seeds (low, high).

    * ``rate``: the local log-log slope of the seed-mean phase-2 cumulative regret R(t)
      over the last decade of phase 2, t in [T/10, T] (:func:`loglog_slope` there): the
      exponent alpha of R ~ t^alpha late in the run, not over the transient;
    * ``ratio``: mean per-episode regret over the last :data:`FINAL_FRACTION` of phase 2
      divided by that over the window of the same length that ends at mid-run: about
      (0.95 / 0.45)^(alpha - 1), 1 on a plateau;
    * ``per_episode``: mean per-episode regret over the last :data:`FINAL_FRACTION`.
    """

    episodes: int
    rate: float
    rate_ci: tuple[float, float]
    ratio: float
    ratio_ci: tuple[float, float]
    per_episode: float
    per_episode_ci: tuple[float, float]

    def to_dict(self) -> dict[str, object]:
        return {"tail_episodes": self.episodes, "tail_rate": self.rate,
                "tail_rate_ci95": list(self.rate_ci), "tail_ratio": self.ratio,
                "tail_ratio_ci95": list(self.ratio_ci),
                "tail_regret_per_episode": self.per_episode,
                "tail_regret_per_episode_ci95": list(self.per_episode_ci),
                "tail_class": classify_tail(self)}


#: Fewest phase-2 episodes :func:`tail_trend` reads (a decade of at least 2 points and
#: two windows of at least 1 episode).
MIN_TAIL_EPISODES = 20


def _tail_numbers(r: np.ndarray, t0: int, late: slice, mid: slice) -> tuple[float, ...]:
    """rate, ratio and per-episode regret of per-episode regrets ``r`` (seeds, T)."""
    curve = np.cumsum(r.mean(axis=0))
    rate = loglog_slope_from(curve, t0)
    late_mean, mid_mean = float(r[:, late].mean()), float(r[:, mid].mean())
    ratio = late_mean / mid_mean if mid_mean > 0 else math.nan
    return rate, ratio, late_mean


def loglog_slope_from(curve: np.ndarray, t0: int) -> float:
    """:func:`loglog_slope` of ``curve`` restricted to t = t0..len (1-based t)."""
    y = np.asarray(curve, dtype=np.float64)[t0 - 1:]
    t = np.arange(t0, t0 + y.size, dtype=np.float64)
    keep = np.isfinite(y) & (y > 0)
    if keep.sum() < MIN_SLOPE_POINTS:
        return math.nan
    return float(np.polyfit(np.log(t[keep]), np.log(y[keep]), 1)[0])


def tail_trend(phase2_regret: np.ndarray | None, resamples: int = BOOTSTRAP_RESAMPLES,
               seed: int = BOOTSTRAP_SEED) -> TailTrend | None:
    """The :class:`TailTrend` of per-episode phase-2 regrets (n_seeds, T); None when there
    are fewer than :data:`MIN_TAIL_EPISODES` phase-2 episodes.

    Every CI comes from one draw of seed resamples (the same indices for the three
    numbers); with one seed the intervals collapse to the values.
    """
    if phase2_regret is None:
        return None
    r = np.asarray(phase2_regret, dtype=np.float64)
    n, T = r.shape
    if T < MIN_TAIL_EPISODES or n < 1:
        return None
    t0 = max(1, math.ceil(T / 10))
    length = tail_length(T)
    late = slice(T - length, T)
    mid = slice(T // 2 - length, T // 2)
    values = _tail_numbers(r, t0, late, mid)
    if n < 2:
        cis = [(v, v) for v in values]
    else:
        boot = _tail_bootstrap(r, t0, late, mid, _resamples(n, resamples, seed))
        cis = []
        for col in boot:
            col = col[np.isfinite(col)]
            lo, hi = (np.percentile(col, PERCENTILES) if col.size else (math.nan, math.nan))
            cis.append((float(lo), float(hi)))
    return TailTrend(T, values[0], cis[0], values[1], cis[1], values[2], cis[2])


def _tail_bootstrap(r: np.ndarray, t0: int, late: slice, mid: slice, idx: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`_tail_numbers` of every resample ``idx`` (resamples, n) at once: the mean of
    resampled seeds is a weighted mean (weights: how often each seed is drawn), and the
    least-squares slope over the fixed points log t has a closed form."""
    n = r.shape[0]
    weights = np.zeros((idx.shape[0], n))
    np.add.at(weights, (np.repeat(np.arange(idx.shape[0]), n), idx.ravel()), 1.0 / n)
    curves = weights @ np.cumsum(r, axis=1)[:, t0 - 1:]  # (resamples, decade)
    x = np.log(np.arange(t0, r.shape[1] + 1, dtype=np.float64))
    positive = np.all(curves > 0, axis=1)
    y = np.log(np.where(curves > 0, curves, 1.0))
    xc = x - x.mean()
    rate = (y - y.mean(axis=1, keepdims=True)) @ xc / (xc @ xc)
    for i in np.flatnonzero(~positive):  # a resample with R <= 0 somewhere: skip those points
        rate[i] = loglog_slope_from(np.concatenate([np.zeros(t0 - 1), curves[i]]), t0)
    late_mean = weights @ r[:, late].mean(axis=1)
    mid_mean = weights @ r[:, mid].mean(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(mid_mean > 0, late_mean / np.where(mid_mean > 0, mid_mean, 1.0),
                         np.nan)
    return rate, ratio, late_mean


def classify_tail(trend: TailTrend, rate_threshold: float = SUBLINEAR_RATE,
                  flat_ratio: float = FLAT_RATIO) -> str:
    """What the tail says of the rate, one of :data:`TAIL_CLASSES`, decided in this order:

    * ``converged``: the per-episode regret at the end is 0 (at most ZERO_REGRET) for
      every resample of the seeds;
    * ``plateau``: it is above 0 (the whole CI) and flat (the ratio's whole CI within
      [``flat_ratio``, 1 / ``flat_ratio``]): linear regret, whatever the slope;
    * ``not sublinear`` if it is rising (the ratio's whole CI above 1 / ``flat_ratio``);
    * ``sublinear``: the local rate's whole CI is below ``rate_threshold`` and the
      per-episode regret is still falling (the ratio's whole CI below ``flat_ratio``);
    * ``not sublinear``: the local rate's whole CI is at or above ``rate_threshold``;
    * ``inconclusive``: anything else.
    """
    lo, hi = trend.per_episode_ci
    if hi <= ZERO_REGRET:
        return "converged"
    r_lo, r_hi = trend.ratio_ci
    if lo > ZERO_REGRET and r_lo >= flat_ratio and r_hi <= 1.0 / flat_ratio:
        return "plateau"
    if r_lo > 1.0 / flat_ratio:
        return "not sublinear"
    a_lo, a_hi = trend.rate_ci
    if a_hi < rate_threshold and r_hi < flat_ratio:
        return "sublinear"
    if a_lo >= rate_threshold:
        return "not sublinear"
    return "inconclusive"
