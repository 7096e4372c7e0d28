"""The plain reference: Algorithm 1's backward induction written the way papers' code is.

A direct transcription of lines 9-12 of Algorithm 1: every Gram matrix is rebuilt from the
stored samples and inverted with ``np.linalg.inv``, and the value of every stored next
state is computed with a Python loop over its candidate actions, one NumPy call per
quadratic form, O(k n d^2) per step with Python overhead per (transition, candidate)
pair.  It is based on ``tests/agents/reference.py``'s ``ReferencePlanner`` but reads the
same stored data as the agent (the candidate features of each next state as computed when
the transition was stored, the translated thresholds, the cost targets), so that the
benchmark compares the same computation on the same data.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["StoredStep", "plan", "stored_steps"]


@dataclass
class StoredStep:
    """What is stored for step h: one entry per transition (lists, as a paper's code keeps)."""

    phi: list[np.ndarray]  # phi(s_tau, a_tau), (d,)
    x: list[np.ndarray]  # phi(s_tau, a_tau) - phi(s_tau, a0), (d,)
    reward: list[float]
    cost: list[np.ndarray]  # observed constraint values minus tau0 (Remark 2.4), (m,)
    next_phi: list[np.ndarray | None]  # candidate features at s'_tau, (n + 1, d), a0 first
    next_upper: list[np.ndarray | None]  # translated thresholds at s'_tau, (m,)
    next_lower: list[np.ndarray | None]


def stored_steps(problem, episodes, horizon: int) -> list[StoredStep]:
    """The per-step lists from recorded ``_store`` calls ``(h, cands, a, r, cost, nxt)``."""
    steps = [StoredStep([], [], [], [], [], [], []) for _ in range(horizon)]
    for episode in episodes:
        for h, cands, action, reward, cost, nxt in episode:
            phi = np.asarray(problem.features(cands.state, np.asarray(action)[None, ...], h),
                             dtype=float)[0]
            st = steps[h]
            st.phi.append(phi)
            st.x.append(phi - cands.phi[0])
            st.reward.append(float(reward))
            st.cost.append(np.atleast_1d(np.asarray(cost, dtype=float)) - cands.tau0)
            st.next_phi.append(None if nxt is None else nxt.phi)
            st.next_upper.append(None if nxt is None else nxt.upper)
            st.next_lower.append(None if nxt is None else nxt.lower)
    return steps


def _value(phis, upper, lower, w, q_inv, gamma, g_inv, beta_1, beta_2, nu, horizon, safe):
    """V_{h+1}(s') = min(max over A(s') ∪ {a0} of Q(s', a), H), one action at a time."""
    best = -math.inf
    phi0 = phis[0]
    for i in range(phis.shape[0]):
        phi = phis[i]
        q = phi @ w + beta_1 * math.sqrt(max(phi @ q_inv @ phi, 0.0))
        ok = True
        if safe:
            x = phi - phi0
            width = beta_2 * math.sqrt(max(x @ g_inv @ x, 0.0))
            q += nu * width * horizon
            pred = x @ gamma
            ok = bool(np.all(pred + width <= upper) and np.all(pred - width >= lower))
        if (ok or i == 0) and q > best:
            best = q
    return min(best, horizon)


def plan(steps: list[StoredStep], lam: float, beta_1: float, beta_2: list[float], nu: float,
         safe: bool) -> list[np.ndarray]:
    """Lines 9-12 of Algorithm 1 from scratch; returns w_h for h = 0..H-1."""
    horizon = len(steps)
    d = steps[0].phi[0].shape[0]
    gamma, g_inv = [], []
    for st in steps:  # Lambda^gamma_h and gamma_h
        gram = lam * np.eye(d)
        rhs = np.zeros((d, st.cost[0].shape[0]))
        for x, c in zip(st.x, st.cost, strict=True):
            gram += np.outer(x, x)
            rhs += np.outer(x, c)
        g_inv.append(np.linalg.inv(gram))
        gamma.append(np.linalg.solve(gram, rhs))
    w: list[np.ndarray] = [np.zeros(d)] * horizon
    q_inv: list[np.ndarray] = [np.eye(d) / lam] * horizon
    for h in reversed(range(horizon)):
        st = steps[h]
        gram = lam * np.eye(d)
        rhs = np.zeros(d)
        for tau, phi in enumerate(st.phi):
            gram += np.outer(phi, phi)
            y = st.reward[tau]
            if h + 1 < horizon:
                y += _value(st.next_phi[tau], st.next_upper[tau], st.next_lower[tau], w[h + 1],
                            q_inv[h + 1], gamma[h + 1], g_inv[h + 1], beta_1, beta_2[h + 1],
                            nu, horizon, safe)
            rhs += phi * y
        q_inv[h] = np.linalg.inv(gram)
        w[h] = q_inv[h] @ rhs
    return w
