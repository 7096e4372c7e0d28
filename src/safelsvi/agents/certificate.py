"""The data's check of the safe-set lemma, per step h: what ``k_prime="auto"`` stops on.

:class:`SafeSetCertificate` keeps, for each step h, the second moment and the largest norm
of the candidate differences x = phi(s,a) - phi(s,a0_s) it covers, and evaluates
:func:`safelsvi.theory.safe_set_certificate` (the derivation and its probability statement
are there) under the current Lambda^{k,gamma}_h and the radius it is given.

The lemma needs A^{iota/2}_h(s) ⊂ A^k_h(s) at *every* state, so the differences covered
are, by the first that applies (:attr:`SafeSetCertificate.scope`):

* ``"declared"``: the environment's ``difference_bound(h)``, an orthonormal basis U of a
  subspace holding every difference at step h and a bound r on their norms (structural:
  on Merge-v0 only the action part of phi moves, in a box);
* ``"every state"``: on a finite state space, the candidate sets of every state, observed
  once before the first episode;
* ``"visited states"``: otherwise, the states visited so far -- a bound that an unvisited
  state can break, which the agent says in a warning and in its results.
"""

from __future__ import annotations

import numpy as np

from safelsvi import theory

__all__ = ["SafeSetCertificate"]


class SafeSetCertificate:
    """Per-step moments M_h = sum x x^T and radii r_h = max ||x|| of the covered differences.

    Args:
        horizon: H.
        dim: d.
    """

    def __init__(self, horizon: int, dim: int) -> None:
        self.moment = np.zeros((horizon, dim, dim))
        self.radius = np.zeros(horizon)
        self.states = np.zeros(horizon, dtype=np.int64)  # states counted per step
        self.scope = "visited states"

    def declare(self, h: int, basis: np.ndarray, radius: float) -> None:
        """Cover every difference of step h by a declared subspace and norm bound
        (M = r^2 U U^T, whose eigenvectors are U; nothing is left outside it)."""
        u = np.asarray(basis, dtype=float)
        self.moment[h] = float(radius) ** 2 * (u @ u.T)
        self.radius[h] = float(radius)
        self.states[h] = 1
        self.scope = "declared"

    def observe(self, h: int, phi: np.ndarray) -> None:
        """Add the candidate set at a state of step h (``phi``: a0's row first)."""
        x = phi[1:] - phi[:1]
        self.moment[h] += x.T @ x
        if x.shape[0]:
            self.radius[h] = max(self.radius[h], float(np.max(np.linalg.norm(x, axis=1))))
        self.states[h] += 1

    @property
    def covers_every_state(self) -> bool:
        return self.scope != "visited states"

    def value(self, h: int, beta_2: float, gram_inverse: np.ndarray, lam: float) -> float:
        """beta_2 times a certified bound on max_x ||x||_{(Lambda^gamma_h)^-1} (see theory).

        Infinite before any state of step h has been covered (nothing is certified yet).
        """
        if not self.states[h]:
            return float("inf")
        return theory.safe_set_certificate(beta_2, gram_inverse, self.moment[h],
                                           float(self.radius[h]), lam)
