"""The paper's constants and bounds, each named after the paper and cited.

* :func:`beta_2_paper`   safety radius of Section 4 (below Eq. (Lambda^{k,gamma}_h, gamma^k_h))
* :func:`beta_2_logdet`  the same guarantee in log-determinant form (Abbasi-Yadkori et al.
  2011, Theorem 2, restated as the safety lemma of Appendix D)
* :func:`beta_1_paper`   Q-bonus radius of Theorem 5.4 (Regret under Local Point Assumption)
  and Theorem 5.1
* :func:`beta_lsvi_ucb`  LSVI-UCB's radius (Jin et al. 2020, Theorem 3.1)
* :func:`nu_paper`       nu = 2 / tau (Theorems 5.1 and 5.4)
* :func:`k_prime_lower_bound`        the K' condition of Theorem 5.4
* :func:`iota_default`               the iota of the safe-set lemma when none is given
* :func:`safe_set_certificate`       the data's own check of that lemma's hypothesis
* :func:`regret_bound_local_point`   Theorem 5.4's regret bound
* :func:`regret_bound_star_convex`   Theorem 5.1's regret bound
"""

from __future__ import annotations

import math

import numpy as np

from safelsvi.validation import check_positive, check_probability

__all__ = [
    "C_BETA_DEFAULT",
    "IOTA_FRACTION",
    "beta_1_paper",
    "beta_2_logdet",
    "beta_2_paper",
    "beta_lsvi_ucb",
    "iota_default",
    "k_prime_lower_bound",
    "log_det_ratio_bound",
    "nu_paper",
    "regret_bound_local_point",
    "regret_bound_star_convex",
    "safe_set_certificate",
]

#: c_beta of Theorems 5.1 and 5.4.  The paper proves "there exists a constant c_beta > 0"
#: and never gives it; 1.0 is the theorem's form with a unit constant, the one choice that
#: adds nothing of our own.  Practice scales the radius through the agents'
#: ``beta_1_scale`` (which does not touch the safety guarantee, only the regret bound).
C_BETA_DEFAULT = 1.0


def beta_2_paper(sigma: float, d: int, episodes: int, horizon: int, lam: float,
                 delta: float, gamma_norm_bound: float | None = None) -> float:
    """beta_2 = sigma sqrt(d log((2 + 2 K H / lambda) / delta)) + sqrt(lambda) S (Section 4).

    The paper writes the last term sqrt(lambda d), i.e. S = sqrt(d), the norm bound of
    Assumption 2.1; ``gamma_norm_bound`` is S (default sqrt(d)).  The radius holds for one
    regression with probability 1 - delta; the safety lemma of Appendix D takes the union
    over the H steps (and, here, the m constraints): safe with probability >= 1 - H m delta.
    """
    check_probability("delta", delta)
    s = math.sqrt(d) if gamma_norm_bound is None else gamma_norm_bound
    return sigma * math.sqrt(d * math.log((2.0 + 2.0 * episodes * horizon / lam) / delta)) + (
        math.sqrt(lam) * s
    )


def beta_2_logdet(sigma: float, log_det_ratio: float, lam: float, delta: float,
                  gamma_norm_bound: float) -> float:
    """sigma sqrt(2 log(det(Lambda)^{1/2} det(lambda I)^{-1/2} / delta)) + sqrt(lambda) S.

    Abbasi-Yadkori, Pal and Szepesvari (2011), Theorem 2; ``log_det_ratio`` is
    ``log det Lambda - d log lambda``.  Valid for every k simultaneously, like the paper's
    form, and much tighter while the data are few.
    """
    check_probability("delta", delta)
    inner = 0.5 * log_det_ratio + math.log(1.0 / delta)
    return sigma * math.sqrt(2.0 * inner) + math.sqrt(lam) * gamma_norm_bound


def log_det_ratio_bound(trace: float, remaining: int, row_norm: float, lam: float,
                        d: int) -> float:
    """An upper bound on log(det(Lambda_K) / det(lambda I)) after ``remaining`` more rows.

    Determinant-trace inequality (Abbasi-Yadkori et al. 2011, Lemma 10):
    det(Lambda) <= (tr(Lambda) / d)^d, and each later row x adds ||x||^2 <= ``row_norm``^2
    to the trace, so with tr(Lambda_k) = ``trace`` now,
    log det(Lambda_K) - d log lambda <= d log((trace + remaining row_norm^2) / (d lambda)).
    The log-determinant beta_2 is increasing in it, so :func:`beta_2_logdet` of this bound
    is the radius's largest value up to episode K: what a certificate issued now needs to
    hold at every later episode (the lemma's Lambda only grows, so ||x||_{Lambda^-1} only
    shrinks).
    """
    if remaining < 0:
        raise ValueError(f"remaining must be an integer >= 0, got {remaining}")
    total = float(trace) + remaining * float(row_norm) ** 2
    return max(0.0, d * math.log(total / (d * lam)))


def beta_1_paper(d: int, horizon: int, episodes: int, tau: float, delta: float,
                 c_beta: float = C_BETA_DEFAULT) -> float:
    """beta_1 = c_beta d H sqrt(log(d K / (tau delta))) (Theorems 5.1 and 5.4)."""
    check_probability("delta", delta)
    return c_beta * d * horizon * math.sqrt(math.log(d * episodes / (tau * delta)))


def beta_lsvi_ucb(d: int, horizon: int, episodes: int, delta: float,
                  c_beta: float = C_BETA_DEFAULT) -> float:
    """beta = c d H sqrt(iota), iota = log(2 d T / delta), T = K H (Jin et al. 2020, Thm 3.1)."""
    check_probability("delta", delta)
    return c_beta * d * horizon * math.sqrt(math.log(2.0 * d * episodes * horizon / delta))


def nu_paper(tau: float) -> float:
    """nu = 2 / tau, the weight of the safety bonus g (Theorems 5.1 and 5.4)."""
    check_positive("tau", tau)
    return 2.0 / tau


def k_prime_lower_bound(d: int, horizon: int, epsilon: float, iota: float, beta_2: float,
                        delta: float, lam: float = 1.0) -> int:
    """The K' of Theorem 5.4, rounded up to an integer:

    K' >= max{8d/eps^2 log(dH/delta), 2d/eps^2 (16 beta_2^2/iota^2 - lambda)}.
    """
    check_probability("delta", delta)
    check_positive("epsilon", epsilon)
    check_positive("iota", iota)
    first = 8.0 * d / epsilon**2 * math.log(d * horizon / delta)
    second = 2.0 * d / epsilon**2 * (16.0 * beta_2**2 / iota**2 - lam)
    return math.ceil(max(first, second, 0.0))


#: iota of the safe-set lemma when none is given, as a fraction of tau: iota = tau / 10,
#: the same default as ``LinearMDPEnv`` uses for the iota of Assumption 3.2.  iota < tau is
#: the assumption's own range; a larger iota certifies sooner but only promises the
#: actions whose margin is at least iota / 2.
IOTA_FRACTION = 0.1


def iota_default(tau: float) -> float:
    """iota = IOTA_FRACTION * tau (the safe-set lemma needs 0 < iota < tau)."""
    check_positive("tau", tau)
    return IOTA_FRACTION * tau


def safe_set_certificate(beta_2: float, gram_inverse: np.ndarray, moment: np.ndarray,
                         radius: float, lam: float, rtol: float = 1e-9) -> float:
    """A certified upper bound on beta_2 max_x ||x||_{(Lambda^gamma_h)^-1} over a set X.

    The hypothesis of the lemma "safe set after pure exploration" (stated in Appendix C,
    proved in Appendix D; the lemma behind Theorem 5.4's K') is
    ``beta_2 ||x||_{(Lambda^{k,gamma}_h)^-1} <= iota / 4`` for the differences
    x = phi(s,a) - phi(s,a0_s) that matter.  Its proof then runs, on the
    event E that every gamma^k_h lies in its beta_2 ellipsoid,
    ``<x, gamma^k_h> + beta_2 ||x|| <= <x, gamma*_h> + 2 beta_2 ||x|| <= <x, gamma*_h> + iota/2``,
    so every action whose true margin is at least iota / 2 passes the test of A^k_h(s):
    A^{iota/2}_h(s) ⊂ A^k_h(s) (the lower side of a two-sided constraint is symmetric).
    Theorem 5.4 reaches the hypothesis through lambda_min of the exploration covariance,
    which needs K' of order d beta_2^2 / (eps^2 iota^2); this function checks it on the
    data instead.

    X is given by its second moment ``moment`` M = sum_{x in X} x x^T and its largest norm
    ``radius`` r = max_{x in X} ||x||.  With U the eigenvectors of M whose eigenvalues
    exceed ``rtol`` times the largest (the subspace the differences span; on Merge-v0 only
    the action part of phi moves, so it is 2 of the 6 dimensions), P = U U^T and
    rho^2 = tr((I - P) M), every x in X has x x^T <= M, so ||(I - P) x||^2 <= rho^2 and
    ||P x|| <= r; with Lambda >= lam I and the triangle inequality,

        ||x||_{Lambda^-1} <= r sqrt(lambda_max(U^T Lambda^-1 U)) + rho / sqrt(lam).

    The value returned is beta_2 times the right-hand side: an eigenvalue bound on the
    subspace, never below the exact maximum over X (up to floating-point rounding).  It
    binds only the differences X stands for: the agents give it every state's
    (:mod:`safelsvi.agents.certificate`: a declared subspace and radius, or every state
    of a finite problem), and ``beta_2`` at its largest value up to episode K
    (:func:`log_det_ratio_bound`), so that it holds at every state and every later
    episode.  On the
    full space lambda_min(Lambda) stays lam in the directions no difference moves, so the
    full-space bound r / sqrt(lambda_min) would never certify.

    Probability: the value is a deterministic function of the data; the lemma's conclusion
    needs only the event E of beta_2, the very event of the safety guarantee (probability
    >= 1 - H m delta by the union bound of Appendix D).  The log-determinant and the
    paper's beta_2 hold for every k simultaneously, so stopping phase 1 at a data-dependent
    episode leaves the guarantee untouched.

    Args:
        beta_2: the safety radius at step h (as the estimated safe set uses it).
        gram_inverse: (Lambda^{k,gamma}_h)^-1, shape (d, d).
        moment: M, shape (d, d), symmetric positive semi-definite.
        radius: r >= 0.
        lam: the ridge regulariser lambda (Lambda >= lambda I).
        rtol: relative eigenvalue threshold of the subspace.
    """
    moment = np.asarray(moment, dtype=float)
    if radius <= 0 or not np.any(moment):
        return 0.0
    mu, vecs = np.linalg.eigh(0.5 * (moment + moment.T))
    keep = mu > rtol * mu[-1]
    u = vecs[:, keep]
    rho_sq = max(0.0, float(np.trace(moment)) - float(np.sum(mu[keep])))
    compressed = u.T @ np.asarray(gram_inverse, dtype=float) @ u
    top = float(np.linalg.eigvalsh(0.5 * (compressed + compressed.T))[-1])
    return float(beta_2 * (radius * math.sqrt(max(top, 0.0)) + math.sqrt(rho_sq / lam)))


def regret_bound_local_point(episodes: int, k_prime: int, horizon: int, d: int, delta: float,
                             beta_1: float, beta_2: float, tau: float, lam: float = 1.0,
                             feature_bound: float = 1.0) -> float:
    """Theorem 5.4's bound on Regret(K), valid with probability >= 1 - 3 delta.

    K'H + 2H sqrt((K-K') H log(d (K-K') H / delta))
        + 2 (beta_1 H + beta_2 H^2 / tau) H sqrt(2 (K-K') d log((d lambda + 2 K L^2)/(lambda d))).

    As stated in the theorem.  The last display of its proof (Appendix D) has no factor H
    before the square root, a bound H times smaller; the statement is kept, the looser of
    the two, so that the comparison with measured regret never flatters the measurement.
    """
    check_probability("delta", delta)
    k2 = episodes - k_prime
    if k2 <= 0:
        return float(episodes * horizon)
    h = horizon
    first = 2 * h * math.sqrt(k2 * h * math.log(d * k2 * h / delta))
    log_term = math.log((d * lam + 2 * episodes * feature_bound**2) / (lam * d))
    second = 2 * (beta_1 * h + beta_2 * h**2 / tau) * h * math.sqrt(2 * k2 * d * log_term)
    return k_prime * h + first + second


def regret_bound_star_convex(episodes: int, horizon: int, d: int, delta: float, beta_1: float,
                             beta_2: float, tau: float, lam: float = 1.0,
                             feature_bound: float = 1.0) -> float:
    """Theorem 5.1's bound on Regret(K) (K' = 0), valid with probability >= 1 - 3 delta.

    As stated in the theorem (its proof in Appendix E ends with a bound that is no larger
    for L <= 1).

    2H sqrt(K H log(d K H / delta))
        + 2 (beta_1 H + 3 beta_2 H^2 / (tau L)) sqrt(2 d K log(1 + K/(d lambda))).
    """
    check_probability("delta", delta)
    h, k = horizon, episodes
    first = 2 * h * math.sqrt(k * h * math.log(d * k * h / delta))
    second = 2 * (beta_1 * h + 3 * beta_2 * h**2 / (tau * feature_bound)) * math.sqrt(
        2 * d * k * math.log(1 + k / (d * lam))
    )
    return first + second
