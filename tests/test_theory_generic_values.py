"""The regret-side formulas of theory.py at non-degenerate values (d = 3, H = 4, K = 50).

The hand values of tests/test_estimators.py use d = 1 and H = 2, where d x = x / d,
2^H = 2 H and several other slips agree with the right formula.  Here each formula is
written out again from the statement it cites (the docstrings: Jin et al. 2020 Thm 3.1,
Theorems 5.1 and 5.4 of the paper) and evaluated at values where no two operators agree.
"""

from __future__ import annotations

import math

import pytest

from safelsvi import theory

D, H, K, K_PRIME = 3, 4, 50, 7
DELTA, LAM, L = 0.05, 0.4, 0.9
EPS, IOTA, TAU = 0.3, 0.2, 0.7
BETA_1, BETA_2 = 0.8, 1.3


def test_beta_lsvi_ucb_at_generic_values():
    expected = 1.7 * D * H * math.sqrt(math.log(2 * D * K * H / DELTA))
    assert theory.beta_lsvi_ucb(D, H, K, DELTA, c_beta=1.7) == pytest.approx(expected, rel=1e-12)


def test_k_prime_lower_bound_at_generic_values():
    first = 8 * D / EPS**2 * math.log(D * H / DELTA)
    second = 2 * D / EPS**2 * (16 * BETA_2**2 / IOTA**2 - LAM)
    assert second > first  # the beta_2 term decides here
    assert theory.k_prime_lower_bound(D, H, EPS, IOTA, BETA_2, DELTA, lam=LAM) == math.ceil(
        second)
    small_beta = 0.01  # and here the first term
    assert theory.k_prime_lower_bound(D, H, EPS, IOTA, small_beta, DELTA, lam=LAM) == math.ceil(
        first)
    # the default regulariser is lambda = 1
    assert theory.k_prime_lower_bound(D, H, EPS, IOTA, BETA_2, DELTA) == math.ceil(
        2 * D / EPS**2 * (16 * BETA_2**2 / IOTA**2 - 1.0))
    with pytest.raises(ValueError, match="iota"):
        theory.k_prime_lower_bound(D, H, EPS, -0.1, BETA_2, DELTA)


def test_regret_bound_star_convex_at_generic_values():
    expected = (2 * H * math.sqrt(K * H * math.log(D * K * H / DELTA))
                + 2 * (BETA_1 * H + 3 * BETA_2 * H**2 / (TAU * L))
                * math.sqrt(2 * D * K * math.log(1 + K / (D * LAM))))
    got = theory.regret_bound_star_convex(K, H, D, DELTA, BETA_1, BETA_2, TAU, lam=LAM,
                                          feature_bound=L)
    assert got == pytest.approx(expected, rel=1e-12)
    # defaults: lambda = 1, L = 1
    assert theory.regret_bound_star_convex(K, H, D, DELTA, BETA_1, BETA_2, TAU) == pytest.approx(
        theory.regret_bound_star_convex(K, H, D, DELTA, BETA_1, BETA_2, TAU, lam=1.0,
                                        feature_bound=1.0), rel=0)
    assert theory.regret_bound_star_convex(K, H, D, DELTA, BETA_1, BETA_2, TAU) != pytest.approx(
        theory.regret_bound_star_convex(K, H, D, DELTA, BETA_1, BETA_2, TAU, lam=2.0,
                                        feature_bound=2.0), rel=1e-6)


@pytest.mark.parametrize("k_prime", [K_PRIME, K - 1])  # K - 1: one phase-2 episode
def test_regret_bound_local_point_at_generic_values(k_prime):
    k2 = K - k_prime
    expected = (k_prime * H + 2 * H * math.sqrt(k2 * H * math.log(D * k2 * H / DELTA))
                + 2 * (BETA_1 * H + BETA_2 * H**2 / TAU) * H
                * math.sqrt(2 * k2 * D * math.log((D * LAM + 2 * K * L**2) / (LAM * D))))
    got = theory.regret_bound_local_point(K, k_prime, H, D, DELTA, BETA_1, BETA_2, TAU,
                                          lam=LAM, feature_bound=L)
    assert got == pytest.approx(expected, rel=1e-12)
