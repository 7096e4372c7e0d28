"""The data's check of the safe-set lemma, per step h: what ``k_prime="auto"`` stops on.

:class:`SafeSetCertificate` keeps, for each step h, the second moment and the largest norm
of the candidate differences x = phi(s,a) - phi(s,a0_s) at the states visited at step h,
and evaluates :func:`safelsvi.theory.safe_set_certificate` (the derivation and its
probability statement are there) under the current Lambda^{k,gamma}_h and beta_2.
"""

from __future__ import annotations

import numpy as np

from safelsvi import theory

__all__ = ["SafeSetCertificate"]


class SafeSetCertificate:
    """Per-step moments M_h = sum x x^T and radii r_h = max ||x|| of the visited differences.

    Args:
        horizon: H.
        dim: d.
    """

    def __init__(self, horizon: int, dim: int) -> None:
        self.moment = np.zeros((horizon, dim, dim))
        self.radius = np.zeros(horizon)
        self.states = np.zeros(horizon, dtype=np.int64)  # visited states counted per step

    def observe(self, h: int, phi: np.ndarray) -> None:
        """Add the candidate set at a state visited at step h (``phi``: a0's row first)."""
        x = phi[1:] - phi[:1]
        self.moment[h] += x.T @ x
        if x.shape[0]:
            self.radius[h] = max(self.radius[h], float(np.max(np.linalg.norm(x, axis=1))))
        self.states[h] += 1

    def value(self, h: int, beta_2: float, gram_inverse: np.ndarray, lam: float) -> float:
        """beta_2 times a certified bound on max_x ||x||_{(Lambda^gamma_h)^-1} (see theory).

        Infinite before any state of step h has been visited (nothing is certified yet).
        """
        if not self.states[h]:
            return float("inf")
        return theory.safe_set_certificate(beta_2, gram_inverse, self.moment[h],
                                           float(self.radius[h]), lam)
