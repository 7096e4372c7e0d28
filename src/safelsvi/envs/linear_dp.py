"""The exact dynamic programs of a finite linear MDP, as functions of its model.

With P_h(s'|s, a) = <phi(s, a), mu_h(s')>, r_h(s, a) = <phi(s, a), theta_h> and
c_h(s, a) = <phi(s, a), gamma_h>: :func:`optimal_values` is the backward induction over
finite action sets restricted to the safe actions (c <= tau), and :func:`policy_values` the
exact value of a deterministic policy given as a table of features.  ``LinearMDPEnv`` calls
them for V*, V*_A and V^pi.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

__all__ = ["optimal_values", "policy_values"]


def optimal_values(features: Sequence[np.ndarray], theta: np.ndarray, mu: np.ndarray,
                   gamma: np.ndarray, tau: float,
                   allowed: Callable[[int, int], np.ndarray] | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Backward DP: V*_1 over the states and the argmax indices.

    Args:
        features: per state s, the (n_s, d) features of its action set; its last row (a0)
            is always allowed.
        theta, gamma: (H, d); mu: (H, d, S).
        tau: the constraint's bound (an action with c_h(s, a) > tau is never taken).
        allowed: ``allowed(s, h)``, a boolean mask over the action set of s but its last row.

    Returns:
        V^*_1(s) for every s, shape (S,), and the argmax index per (h, s), shape (H, S).
    """
    horizon, n_states = theta.shape[0], len(features)
    V = np.zeros(n_states)
    choice = np.zeros((horizon, n_states), dtype=int)
    for h in reversed(range(horizon)):
        new_v = np.empty(n_states)
        for s, phi in enumerate(features):
            q = phi @ theta[h] + (phi @ mu[h]) @ V
            ok = phi @ gamma[h] <= tau
            if allowed is not None:
                ok[:-1] &= np.asarray(allowed(s, h), dtype=bool)
            q = np.where(ok, q, -np.inf)
            j = int(np.argmax(q))
            choice[h, s], new_v[s] = j, q[j]
        V = new_v
    return V, choice


def policy_values(phi: np.ndarray, theta: np.ndarray, mu: np.ndarray) -> np.ndarray:
    """V^pi_1(s) for every s of the policy whose feature at (h, s) is ``phi[h, s]``,
    shape (H, S, d): the backward recursion V_h = <phi_h, theta_h> + <phi_h, mu_h> V_{h+1}."""
    V = np.zeros(phi.shape[1])
    for h in reversed(range(phi.shape[0])):
        V = phi[h] @ theta[h] + (phi[h] @ mu[h]) @ V
    return V
