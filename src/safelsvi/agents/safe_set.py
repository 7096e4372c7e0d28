"""The safety side of Algorithm 1: thresholds, the phase-1 draw, the estimated safe set.

* :func:`translated_thresholds` -- tau0(s) = the known constraint values of a0 and the
  bounds translated by them (Assumption 2.3, Remark 2.4), which everything below compares
  with <x, gamma> for x = phi(s, a) - phi(s, a0).
* :func:`explore_action` -- lines 3-5: a draw from D^eps(s) with its radius capped by
  Cauchy-Schwarz, so that phase 1 is safe; :class:`RadiusShrinks` counts the cap.
* :func:`evaluate` -- lines 11-12 at a batch of candidate sets: Q^k_h = <phi, w> + b^k_h
  and the membership of A^k_h(s) ∪ {a0}.  Its fused twin over all stored next states is
  :func:`safelsvi.kernels.next_state_values`; its slow, obvious twin lives in
  ``tests/agents/reference.py``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from safelsvi.agents.storage import quad
from safelsvi.problem import ProblemError, translated_bounds

__all__ = ["Params", "RadiusShrinks", "evaluate", "explore_action", "translated_thresholds"]


def translated_thresholds(problem: Any, state: Any, h: int
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """tau0(s) and the translated bounds ``upper - tau0``, ``lower - tau0`` (Remark 2.4)."""
    m = len(problem.constraints)
    tau0 = np.asarray(problem.safe_action_constraint_values(state, h), dtype=float).reshape(-1)
    if tau0.shape != (m,) or not np.all(np.isfinite(tau0)):
        raise ProblemError(f"safe_action_constraint_values(state, h={h}) must be {m} "
                           f"finite numbers, got {tau0.tolist()}")
    lower, upper = translated_bounds(problem.constraints, h, tau0)
    return tau0, upper, lower


class RadiusShrinks:
    """How often the per-state shrink min(eps, threshold(s)/S) of the phase-1 radius binds.

    Counted per episode (the record's columns) and over the agent's life (its config).
    """

    def __init__(self) -> None:
        self.steps = self.shrunk = 0  # this episode: exploration draws, shrunk radii
        self.smallest = math.inf  # this episode's smallest radius
        self.total_steps = self.total_shrunk = 0
        self.total_smallest = math.inf

    def new_episode(self) -> None:
        self.steps = self.shrunk = 0
        self.smallest = math.inf

    def add(self, radius: float, eps: float) -> None:
        radius = max(radius, 0.0)  # no slack at all: radius 0, a0 is played
        shrunk = int(radius < eps)
        self.steps, self.shrunk = self.steps + 1, self.shrunk + shrunk
        self.total_steps, self.total_shrunk = self.total_steps + 1, self.total_shrunk + shrunk
        self.smallest = min(self.smallest, radius)
        self.total_smallest = min(self.total_smallest, radius)

    def row(self) -> dict[str, Any]:
        return {"exploration_steps": self.steps, "exploration_radius_shrunk": self.shrunk,
                "min_exploration_radius": self.smallest}  # inf: no draw (min over none)

    def summary(self, eps: float) -> dict[str, Any]:
        """The run config's entries: totals and a one-line note."""
        smallest = self.total_smallest if self.total_steps else None
        if not self.total_steps:
            note = "no phase-1 exploration step"
        elif not self.total_shrunk:
            note = f"the phase-1 radius was eps = {eps:.4g} at all {self.total_steps} steps"
        else:
            note = (f"the per-state shrink min(eps, threshold(s)/S) bound the phase-1 radius "
                    f"at {self.total_shrunk} of {self.total_steps} steps (eps = {eps:.4g}, "
                    f"smallest radius {smallest:.4g})")
        return {"exploration_steps": self.total_steps,
                "exploration_radius_shrunk": self.total_shrunk,
                "min_exploration_radius": smallest, "exploration_radius_note": note}


def explore_action(problem: Any, state: Any, h: int, eps: float, norm_bound: float,
                   upper: np.ndarray, lower: np.ndarray, a0: Any,
                   rng: np.random.Generator, shrinks: RadiusShrinks | None = None) -> Any:
    """Lines 3-5 of Algorithm 1: an action drawn uniformly from D^eps(s), else a0.

    The radius is min(eps, threshold(s) / S): by Cauchy-Schwarz |<x, gamma*>| <= eps S,
    so D^eps(s) is safe when eps S <= tau - tau0(s) (Section 4, below Eq. D^eps; the
    paper's eps < tau / sqrt(d) with a state-dependent threshold).  ``shrinks`` counts
    how often the second term binds.
    """
    slack = float(np.min(np.minimum(upper, -lower)))
    radius = min(eps, slack / norm_bound) if norm_bound > 0 else eps
    if shrinks is not None:
        shrinks.add(radius, eps)
    if not radius > 0:
        return a0
    action = problem.sample_exploration_action(state, h, radius, rng)
    return a0 if action is None else action


@dataclass
class Params:
    """What Q^k_h and A^k_h(s) need at step h (Algorithm 1, lines 10-12)."""

    w: np.ndarray  # w^k_h, (d,)
    q_inverse: np.ndarray  # (Lambda^{k,Q}_h)^-1 frozen at the last update
    gamma: np.ndarray  # gamma^k_h, (d, m)
    g_inverse: np.ndarray  # (Lambda^{k,gamma}_h)^-1
    beta_2: float


def evaluate(phi: np.ndarray, valid: np.ndarray, upper: np.ndarray, lower: np.ndarray,
             p: Params, beta_1: float, nu: Any, horizon: int, with_safe_set: bool
             ) -> tuple[np.ndarray, np.ndarray]:
    """Q^k_h and the admissibility of A^k_h(s) ∪ {a0} for batches of candidate sets.

    Args:
        phi: (..., n, d) features, a0 at index 0 of the candidate axis.
        valid: (..., n) which entries are real candidates (padding is False).
        upper, lower: (..., m) thresholds translated by a0's value.
        with_safe_set: False for the planner without a safe set (LSVI-UCB): Q has the
            bonus beta_1 ||phi|| alone and every valid candidate is admissible (the
            kernel's ``safe``).

    Returns:
        Q of shape (..., n) and admissible of shape (..., n).
    """
    # Q^k_h(s,a) = <phi, w> + beta_1 ||phi||_{(Lambda^Q)^-1} + g   (line 12, bonus b^k_h)
    q = phi @ p.w + beta_1 * np.sqrt(quad(phi, p.q_inverse))
    if not with_safe_set:
        return q, valid
    x = phi - phi[..., :1, :]  # x = phi(s,a) - phi(s,a0)
    width = p.beta_2 * np.sqrt(quad(x, p.g_inverse))  # beta_2 ||x||_{(Lambda^gamma)^-1}
    # g^k_{h,nu} = nu beta_2 ||x|| H   (Eq. bonus_term_non_Convex); nu: one, or per state
    q = q + np.asarray(nu, dtype=float)[..., None] * width * horizon
    pred = x @ p.gamma  # <x, gamma^k_h>, (..., n, m)
    w = width[..., None]
    # A^k_h(s): <x, gamma> + beta_2 ||x|| <= tau - tau0 (and the lower side when two-sided)
    ok = (pred + w <= upper[..., None, :]) & (pred - w >= lower[..., None, :])
    admissible = valid & np.all(ok, axis=-1)
    admissible[..., 0] = True  # a0 is always admissible
    return q, admissible
