"""The covering-number example of Lemma 5.3 (covering number in non-star-convex settings).

Section 5.2 of the paper shows why, without the pure-exploration phase of Algorithm 1, the
value functions of a safe learner cannot be covered by few functions when the feature set
is not star-convex (Assumption 3.1 fails).  The example is one-dimensional:

* Q(s, a) = a, states S = {1, ..., n};
* the action (= feature) set is ``[0, 1/3] ∪ [2/3, 1]`` (not star-convex around a0 = 0:
  the segment from 0 to 1 leaves the set), or, for contrast, the star-convex ``[0, 1]``;
* the safe set of a parameter gamma is A_gamma(s) = {a in the set : gamma * s * a <= tau}, and
  V_gamma(s) = max_{a in A_gamma(s)} Q(s, a) = max A_gamma(s).

Lemma 5.3 states that for kappa < 1/6 every kappa-cover (in the sup norm over S) of
{V_gamma : |gamma| <= 1} has at least |S| elements.  Its proof (Appendix C) uses the n
functions V_{1/i}, i = 1..n, and claims that for i < j, at s = j, V_{1/i}(j) = 1/3 and
V_{1/j}(j) = 2/3, so that these functions are pairwise 1/3 apart in the sup norm; a kappa-ball
with kappa < 1/6 then holds at most one of them (triangle inequality), hence |cover| >= n.

The paper leaves tau unspecified, and the claim holds only for some tau.  Write
f(b) = max{a in [0, 1/3] ∪ [2/3, 1] : a <= b}, so that V_gamma(s) = f(tau / (gamma s)):
f(b) = b on [0, 1/3), 1/3 on [1/3, 2/3), b on [2/3, 1), 1 above.  At s = j,

* V_{1/j}(j) = f(tau) >= 2/3  iff  tau >= 2/3  (f jumps from 1/3 to 2/3 at b = 2/3);
* V_{1/i}(j) = f(tau i / j) <= 1/3 for every i < j <= n  iff  tau (n-1)/n < 2/3, i.e.
  tau < 2n / (3(n-1)) (the worst pair is i = n-1, j = n).

So the argument is valid exactly for 2/3 <= tau < 2n / (3(n-1)), and tau = 2/3 is the one
threshold that works for every n: then V_{1/j}(j) = 2/3 and V_{1/i}(j) = min(1/3, 2i/(3j))
<= 1/3 (the paper's "= 1/3" holds only for j <= 2i).  With any other tau the family stops
being 1/3-separated once n is large: for tau = 0.7 and n = 50, V_{1/49} and V_{1/50} are only
0.02 apart; for tau = 0.6 and n = 20, V_{1/10} and V_{1/11} are 0.086 apart (for tau < 2/3,
V_{1/j}(j) = min(tau, 1/3) and small n may still be separated at other states, but not by
the proof's argument).  This module uses ``LEMMA_TAU = 2/3``.

With the star-convex set [0, 1] instead, V_gamma(s) = min(1, tau / (gamma s)) depends
continuously on gamma, and covers grow only logarithmically in |S| (see the tests).
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np

from safelsvi.validation import check_int, check_positive

__all__ = [
    "ACTION_SETS",
    "LEMMA_TAU",
    "covering_value",
    "greedy_cover",
    "greedy_cover_size",
    "lemma_5_3_family",
    "sup_distances",
]

ActionSet = Literal["non-star-convex", "star-convex"]
#: the two action sets: [0, 1/3] ∪ [2/3, 1] of Lemma 5.3 and the star-convex [0, 1].
ACTION_SETS: tuple[str, ...] = ("non-star-convex", "star-convex")
#: the threshold for which the proof of Lemma 5.3 is valid for every |S| (module docstring).
LEMMA_TAU = 2.0 / 3.0


def _check_tau(tau: float) -> float:
    return check_positive("tau", tau, why="a0 = 0 must be safe")


def covering_value(
    gamma: float | np.ndarray,
    states: float | np.ndarray,
    tau: float,
    action_set: ActionSet = "non-star-convex",
) -> np.ndarray:
    """V_gamma(s) = max{a in the action set : gamma * s * a <= tau} (Lemma 5.3).

    Args:
        gamma: constraint parameter(s); broadcast against ``states`` (numpy rules), e.g.
            ``gamma[:, None]`` and ``states[None, :]`` give the table V[gamma, s].
        states: state(s) s (the lemma uses s in {1, ..., n}).
        tau: the safety threshold, > 0 (so that a0 = 0 is always safe).
        action_set: ``"non-star-convex"`` for [0, 1/3] ∪ [2/3, 1], ``"star-convex"`` for [0, 1].

    Returns:
        The values, an array of the broadcast shape.
    """
    tau = _check_tau(tau)
    if action_set not in ACTION_SETS:
        raise ValueError(f"action_set must be one of {ACTION_SETS}, got {action_set!r}")
    load = np.asarray(gamma, dtype=float) * np.asarray(states, dtype=float)
    # the largest admissible action b = tau / (gamma s); every a >= 0 is admissible if gamma s <= 0
    b = np.divide(tau, load, out=np.full(load.shape, np.inf), where=load > 0)
    if action_set == "star-convex":
        return np.minimum(b, 1.0)
    gap = (b >= 1.0 / 3.0) & (b < 2.0 / 3.0)  # b falls in the hole (1/3, 2/3): take 1/3
    return np.where(gap, 1.0 / 3.0, np.minimum(b, 1.0))


def sup_distances(values: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """Sup-norm distances ``max_s |values[i, s] - centers[k, s]|``.

    Returns:
        Array of shape ``(len(values), len(centers))``.
    """
    values, centers = np.atleast_2d(values), np.atleast_2d(centers)
    return np.max(np.abs(values[:, None, :] - centers[None, :, :]), axis=2)


def greedy_cover(
    kappa: float,
    gammas: np.ndarray,
    states: np.ndarray,
    tau: float,
    action_set: ActionSet = "non-star-convex",
) -> np.ndarray:
    """Indices into ``gammas`` of a greedy kappa-cover of {V_gamma : gamma in gammas}.

    The distance is the sup norm over ``states``.  Greedy: scan ``gammas`` in order; each
    function farther than kappa from every center chosen so far becomes a new center.  The
    centers are members of the class (as in Lemma 5.3, V_kappa ⊂ V), every member is within
    kappa of one of them, and they are pairwise more than kappa apart.
    """
    kappa = check_positive("kappa", kappa, allow_zero=True)
    gammas = np.asarray(gammas, dtype=float).reshape(-1)
    states = np.asarray(states, dtype=float).reshape(-1)
    if states.size == 0:
        raise ValueError("states must be non-empty")
    table = covering_value(gammas[:, None], states[None, :], tau, action_set)
    uncovered = np.ones(len(gammas), dtype=bool)
    centers: list[int] = []
    while uncovered.any():
        c = int(np.argmax(uncovered))  # first uncovered function
        centers.append(c)
        rest = np.flatnonzero(uncovered)
        near = np.max(np.abs(table[rest] - table[c]), axis=1) <= kappa
        uncovered[rest[near]] = False
    return np.array(centers, dtype=int)


def greedy_cover_size(
    kappa: float,
    gammas: np.ndarray,
    states: np.ndarray,
    tau: float,
    action_set: ActionSet = "non-star-convex",
) -> int:
    """Size of the greedy kappa-cover of :func:`greedy_cover`."""
    return len(greedy_cover(kappa, gammas, states, tau, action_set))


def lemma_5_3_family(n: int, tau: float = LEMMA_TAU) -> np.ndarray:
    """The parameters gamma = 1/i, i = 1..n, of the proof of Lemma 5.3 (for S = {1..n}).

    Raises:
        ValueError: if n < 1, or if the proof's argument is invalid at this tau and n, that is
            unless 2/3 <= tau < 2n / (3(n-1)) (see the module docstring).
    """
    n = check_int("n", n, 1)
    tau = _check_tau(tau)
    upper = math.inf if n == 1 else 2.0 * n / (3.0 * (n - 1))
    if not (2.0 / 3.0 <= tau < upper):
        raise ValueError(
            f"the proof of Lemma 5.3 needs V_(1/j)(j) >= 2/3 and V_(1/i)(j) <= 1/3 for i < j <= n, "
            f"which holds iff 2/3 <= tau < 2n/(3(n-1)) = {upper:.6g}; got tau = {tau} "
            f"(use tau = 2/3, valid for every n)"
        )
    return 1.0 / np.arange(1, n + 1, dtype=float)
