"""Regularised least squares with an incrementally maintained inverse (Section 4).

Both regressions of Algorithm 1 are ridge regressions with Gram matrix
``Lambda = lambda I + sum_tau x_tau x_tau^T``:

* the safety estimate on feature differences, Eq. (Lambda^{k,gamma}_h, gamma^k_h):
  ``x = phi(s, a) - phi(s, a0)``, targets the observed constraint values minus the known
  value of a0 (Remark 2.4);
* the Q regression, Eq. (w^k_h): ``x = phi(s, a)``, targets ``r + V^k_{h+1}(s')`` that
  change with every backward induction (so only the Gram matrix is kept here).

The inverse is updated by Sherman-Morrison after each sample and refactorised exactly
(Cholesky) every ``refactor_every`` updates, which keeps the drift of the incremental
inverse far below 1e-9 relative; ``log det Lambda`` is tracked alongside for the
log-determinant confidence radius of Abbasi-Yadkori et al. (2011, Theorem 2).
"""

from __future__ import annotations

import math

import numpy as np

from safelsvi.validation import check_int, check_positive

__all__ = ["RidgeRegression", "weighted_norms"]


def weighted_norms(x: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Row-wise ``||x_i||_A = sqrt(x_i^T A x_i)`` for x of shape (..., d), A symmetric PSD."""
    q = np.einsum("...i,ij,...j->...", x, a, x, optimize=True)
    return np.sqrt(np.maximum(q, 0.0))


class RidgeRegression:
    """``Lambda = lam I + sum x x^T``, its inverse, ``log det Lambda`` and ``b = sum x y``.

    Args:
        dim: d.
        lam: the regulariser lambda > 0 (the paper's default is 1).
        n_targets: number of fixed-target regressions sharing the Gram matrix (for example
            one per constraint); 0 when the targets are supplied at solve time.
        refactor_every: exact refactorisation period of the incremental inverse.
    """

    def __init__(self, dim: int, lam: float, n_targets: int = 0, refactor_every: int = 256):
        self.dim = dim = check_int("dim", dim, 1)
        self.lam = check_positive("lambda", lam)
        self.refactor_every = check_int("refactor_every", refactor_every, 1)
        self.gram = lam * np.eye(dim)
        self.inverse = np.eye(dim) / lam
        self.logdet = dim * math.log(lam)
        self.b = np.zeros((dim, n_targets))
        self.n = 0
        self._since_refactor = 0

    def update(self, x: np.ndarray, y: np.ndarray | float | None = None) -> None:
        """Add one sample x (shape (d,)) with fixed targets y (shape (n_targets,))."""
        x = np.asarray(x, dtype=float)
        column = x[:, None]  # outer products as broadcasts (np.outer's own arithmetic)
        self.gram += column * x
        ax = self.inverse @ x
        denom = 1.0 + float(x @ ax)
        # Sherman-Morrison: (A + x x^T)^-1 = A^-1 - A^-1 x x^T A^-1 / (1 + x^T A^-1 x)
        self.inverse -= (ax[:, None] * ax) / denom
        self.logdet += math.log(denom)  # matrix determinant lemma
        if y is not None and self.b.shape[1]:
            self.b += column * np.atleast_1d(np.asarray(y, dtype=float))
        self.n += 1
        self._since_refactor += 1
        if self._since_refactor >= self.refactor_every:
            self.refactor()

    def refactor(self) -> None:
        """Recompute the inverse and log-determinant exactly from the Gram matrix."""
        chol = np.linalg.cholesky(self.gram)
        inv_chol = np.linalg.solve(chol, np.eye(self.dim))
        self.inverse = inv_chol.T @ inv_chol
        self.logdet = 2.0 * float(np.sum(np.log(np.diag(chol))))
        self._since_refactor = 0

    def estimate(self) -> np.ndarray:
        """The ridge estimates for the fixed targets, shape (d, n_targets)."""
        return self.inverse @ self.b

    def solve(self, xty: np.ndarray) -> np.ndarray:
        """``Lambda^-1 @ xty`` for supplied ``sum x y`` vectors."""
        return self.inverse @ xty

    def norms(self, x: np.ndarray) -> np.ndarray:
        """``||x||_{Lambda^-1}`` row-wise."""
        return weighted_norms(x, self.inverse)

    def log_det_ratio(self) -> float:
        """``log(det(Lambda) / det(lam I))``, the information gain of the data."""
        return self.logdet - self.dim * math.log(self.lam)
