"""How far a problem is from a linear MDP for its features: what the regret theorems need.

The theorems of the paper (5.1, 5.4) assume Assumption 2.1: P_h(.|s, a) = <phi(s, a), mu_h>
and r_h(s, a) = <phi(s, a), theta_h>.  A problem may satisfy the safety side (a constraint
linear in phi) without it; its regret is then not covered by the bounds.  check_env
measures, at the states it checks and whatever the environment declares:

* **reward**: the residual of the best linear fit r ~ <phi, theta_h> per step h, over the
  candidates of the checked states (needs ``true_rewards(state, actions, h)``);
* **transitions, finite states**: the residual of the best linear fit of the rows
  P_h(.|s, a) on phi per step (needs ``transition_probabilities(state, actions, h)``);
* **constraint**: per constraint, the residual of the best linear fit of c_h(s, a) -
  c_h(s, a0) on x = phi(s, a) - phi(s, a0) per step h (what the safety regression of
  Section 4 sees), over the candidates of the checked states (needs the exact oracle
  ``true_constraint_values``).  Its largest residual is the tightening of the bounds
  under which the linear safe set stays safe at those states;
* **transitions, deterministic**: the rank argument (needs ``next_states(state, actions,
  h)``).  At one state the rows P(.|s, a) of the candidates are point masses; k distinct
  next states make k linearly independent rows, and rows <phi(s, a), mu> span at most
  rank(phi(s, .)) dimensions: more distinct next states than that rank rule P = <phi, mu>
  out.

The numbers go into :attr:`CheckReport.misspecification`; they fail nothing by themselves
(Assumption 2.1, where declared, is checked by :mod:`~safelsvi.checks.assumptions`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from safelsvi.checks.core import CheckContext

__all__ = ["describe", "measure_misspecification"]

#: candidates per checked state in the fits
SAMPLE = 64


def _fit(rows: list[tuple[np.ndarray, np.ndarray]]) -> dict[str, Any] | None:
    """Least squares of Y on X pooled over ``rows``; max and RMS residual, the scale."""
    if not rows:
        return None
    X = np.vstack([r[0] for r in rows])
    Y = np.vstack([r[1].reshape(len(r[0]), -1) for r in rows])
    coef, *_ = np.linalg.lstsq(X, Y, rcond=None)
    resid = X @ coef - Y
    return {"points": len(X), "rank": int(np.linalg.matrix_rank(X)),
            "max_residual": float(np.max(np.abs(resid))),
            "rms_residual": float(np.sqrt(np.mean(resid ** 2))),
            "value_range": [float(np.min(Y)), float(np.max(Y))]}


def _worst_fit(ctx: CheckContext, by_h: dict[int, list], oracle: Any) -> dict[str, Any] | None:
    """Per step h, :func:`_fit` of ``oracle(state, candidates, h)`` on phi over (up to
    SAMPLE) candidates of each checked state; the step with the largest residual."""
    worst = None
    for h, visits in sorted(by_h.items()):
        rows = []
        for v in visits:
            take = ctx.rng.permutation(len(v.candidates))[:SAMPLE]
            rows.append((v.phi[take], np.asarray(oracle(v.state, v.candidates[take], h),
                                                 dtype=float)))
        fit = _fit(rows)
        if fit is not None and (worst is None or fit["max_residual"] > worst["max_residual"]):
            worst = {**fit, "h": h}
    return worst


def _constraint_fits(ctx: CheckContext, by_h: dict[int, list]) -> list[dict[str, Any]]:
    """Per constraint j, the step h whose fit of c_j(s, a) - c_j(s, a0) on
    x = phi(s, a) - phi(s, a0) (no intercept: x = 0 at a0) leaves the largest residual."""
    out = []
    for j, constraint in enumerate(ctx.constraints):
        worst = None
        for h, visits in sorted(by_h.items()):
            rows = [(v.phi - v.phi0, v.values[:, j] - v.known0[j]) for v in visits
                    if v.values is not None]
            fit = _fit(rows)
            if fit is not None and (worst is None
                                    or fit["max_residual"] > worst["max_residual"]):
                worst = {**fit, "h": h}
        if worst is not None:
            out.append({"name": constraint.name, **worst})
    return out


def measure_misspecification(ctx: CheckContext) -> dict[str, Any]:
    """The report's ``misspecification`` entry (see the module docstring)."""
    out: dict[str, Any] = {}
    rewards, probs, nexts = (ctx.hook(n) for n in ("true_rewards", "transition_probabilities",
                                                   "next_states"))
    by_h: dict[int, list] = {}
    for v in ctx.visits:
        by_h.setdefault(v.h, []).append(v)
    if rewards is not None:
        out["reward"] = _worst_fit(ctx, by_h, rewards)
    if ctx.exact:
        out["constraint"] = _constraint_fits(ctx, by_h)
    if probs is not None:
        out["transitions"] = _worst_fit(ctx, by_h, probs)
    elif nexts is not None:
        worst = None
        for v in ctx.visits:
            following = np.asarray(nexts(v.state, v.candidates, v.h), dtype=float)
            distinct = len(np.unique(following.reshape(len(following), -1), axis=0))
            rank = int(np.linalg.matrix_rank(v.phi))
            if worst is None or distinct - rank > worst["distinct_next_states"] - worst["rank"]:
                worst = {"state": np.asarray(v.state).tolist(), "h": v.h,
                         "candidates": len(v.candidates), "distinct_next_states": distinct,
                         "rank": rank, "linear_possible": distinct <= rank}
        out["transitions"] = worst
    return out


def describe(entry: dict[str, Any]) -> list[str]:
    """Lines of :class:`CheckReport`'s text for a ``misspecification`` entry."""
    lines = []
    reward = entry.get("reward")
    if reward:
        lo, hi = reward["value_range"]
        lines.append(f"reward: best linear fit in phi leaves a residual of up to "
                     f"{reward['max_residual']:.3g} (RMS {reward['rms_residual']:.3g}) on "
                     f"rewards in [{lo:.3g}, {hi:.3g}] ({reward['points']} points, step "
                     f"h={reward['h']})")
    for fit in entry.get("constraint") or []:
        lo, hi = fit["value_range"]
        lines.append(f"constraint {fit['name']!r}: best linear fit of c - c(a0) in x = phi - "
                     f"phi(a0) leaves a residual of up to {fit['max_residual']:.3g} (RMS "
                     f"{fit['rms_residual']:.3g}) on values in [{lo:.3g}, {hi:.3g}] "
                     f"({fit['points']} points, step h={fit['h']})")
    trans = entry.get("transitions")
    if trans and "distinct_next_states" in trans:
        verdict = ("P = <phi, mu> is possible" if trans["linear_possible"] else
                   "P(.|s,a) = <phi(s,a), mu> is impossible")
        lines.append(f"transitions: {trans['distinct_next_states']} distinct next states from "
                     f"{trans['candidates']} candidates whose features have rank "
                     f"{trans['rank']} at h={trans['h']}: {verdict} (rank argument)")
    elif trans:
        lines.append(f"transitions: best linear fit of P(.|s,a) in phi leaves a residual of "
                     f"up to {trans['max_residual']:.3g} (RMS {trans['rms_residual']:.3g}, "
                     f"{trans['points']} points, step h={trans['h']})")
    return lines
