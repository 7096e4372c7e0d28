"""Ridge regression with an incremental inverse (Section 4) and the theory's constants."""

from __future__ import annotations

import math

import numpy as np
import pytest

from safelsvi import theory
from safelsvi.estimators import RidgeRegression


def _direct(xs, ys, lam):
    gram = lam * np.eye(xs.shape[1]) + xs.T @ xs
    return gram, np.linalg.inv(gram), np.linalg.solve(gram, xs.T @ ys)


@pytest.mark.parametrize("refactor_every", [1, 7, 256, 10**9])
def test_incremental_inverse_matches_direct(refactor_every):
    rng = np.random.default_rng(0)
    d, n, lam = 6, 500, 0.3
    xs, ys = rng.normal(size=(n, d)) * 0.4, rng.normal(size=(n, 2))
    reg = RidgeRegression(d, lam, n_targets=2, refactor_every=refactor_every)
    for x, y in zip(xs, ys, strict=True):
        reg.update(x, y)
    gram, inv, est = _direct(xs, ys, lam)
    assert np.allclose(reg.gram, gram, rtol=1e-13, atol=1e-13)
    assert np.linalg.norm(reg.inverse - inv) / np.linalg.norm(inv) < 1e-9
    assert np.allclose(reg.estimate(), est, atol=1e-10)
    assert reg.logdet == pytest.approx(np.linalg.slogdet(gram)[1], abs=1e-9)
    assert reg.log_det_ratio() == pytest.approx(np.linalg.slogdet(gram)[1] - d * math.log(lam))
    x = rng.normal(size=(4, d))
    assert np.allclose(reg.norms(x), np.sqrt(np.einsum("ij,jk,ik->i", x, inv, x)))


def test_one_hot_features_give_count_norms():
    reg = RidgeRegression(3, 2.0)
    counts = [4, 0, 9]
    for i, c in enumerate(counts):
        for _ in range(c):
            reg.update(np.eye(3)[i])
    assert np.allclose(reg.norms(np.eye(3)), 1 / np.sqrt(np.array(counts) + 2.0))


def test_1e5_rank_one_updates_with_norms_from_1e6_to_1_stay_within_1e9():
    rng = np.random.default_rng(1)
    d, lam = 6, 1.0
    reg = RidgeRegression(d, lam, refactor_every=256)
    scales = 10.0 ** rng.uniform(-6, 0, size=100_000)
    xs = rng.normal(size=(100_000, d))
    xs *= (scales / np.linalg.norm(xs, axis=1))[:, None]
    for x in xs:
        reg.update(x)
    _, inv, _ = _direct(xs, np.zeros((len(xs), 0)), lam)
    assert np.linalg.norm(reg.inverse - inv) / np.linalg.norm(inv) < 1e-9
    assert np.all(np.isfinite(reg.inverse))


def test_repeated_identical_features_keep_lambda_positive_definite():
    reg = RidgeRegression(4, 1e-6, n_targets=1)
    x = np.array([1.0, 0.0, 0.0, 0.0])
    for _ in range(10_000):
        reg.update(x, 0.5)
    assert np.all(np.isfinite(reg.inverse))
    assert np.all(np.linalg.eigvalsh(reg.gram) > 0)
    assert reg.estimate()[0, 0] == pytest.approx(0.5, rel=1e-9)
    assert reg.norms(np.eye(4))[1] == pytest.approx(1 / math.sqrt(1e-6))


@pytest.mark.parametrize(("dim", "lam", "every"), [(0, 1.0, 1), (2, 0.0, 1), (2, float("nan"), 1),
                                                   (2, 1.0, 0)])
def test_bad_arguments(dim, lam, every):
    with pytest.raises(ValueError):
        RidgeRegression(dim, lam, refactor_every=every)


def test_radii_closed_forms():
    sigma, d, K, H, lam, delta = 0.05, 6, 1000, 3, 1.0, 0.05
    assert theory.beta_2_paper(sigma, d, K, H, lam, delta) == pytest.approx(
        sigma * math.sqrt(d * math.log((2 + 2 * K * H / lam) / delta)) + math.sqrt(lam * d))
    assert theory.beta_2_paper(sigma, d, K, H, 0.25, delta, gamma_norm_bound=2.0) == (
        pytest.approx(sigma * math.sqrt(d * math.log((2 + 8 * K * H) / delta)) + 0.5 * 2.0))
    # log-det form with no data: sigma sqrt(2 log(1/delta)) + sqrt(lambda) S
    assert theory.beta_2_logdet(sigma, 0.0, lam, delta, 2.0) == pytest.approx(
        sigma * math.sqrt(2 * math.log(1 / delta)) + 2.0)
    # the log-det radius is below the paper's while det(Lambda)/det(lambda I) < (1+KH/(d lam))^d
    small = theory.beta_2_logdet(sigma, 5.0, lam, delta, math.sqrt(d))
    assert small < theory.beta_2_paper(sigma, d, K, H, lam, delta)
    assert theory.beta_1_paper(d, H, K, 0.3, delta, c_beta=2.0) == pytest.approx(
        2.0 * d * H * math.sqrt(math.log(d * K / (0.3 * delta))))
    assert theory.nu_paper(0.25) == 8.0
    for bad in (0.0, 1.0, -0.1):
        with pytest.raises(ValueError, match="delta"):
            theory.beta_2_paper(sigma, d, K, H, lam, bad)


def test_regret_bounds_closed_forms_and_shape():
    kw = dict(horizon=3, d=6, delta=0.05, beta_1=2.0, beta_2=1.0, tau=0.3)
    b = theory.regret_bound_local_point(episodes=1000, k_prime=100, **kw)
    k2 = 900
    first = 2 * 3 * math.sqrt(k2 * 3 * math.log(6 * k2 * 3 / 0.05))
    second = 2 * (2.0 * 3 + 1.0 * 9 / 0.3) * 3 * math.sqrt(
        2 * k2 * 6 * math.log((6 + 2 * 1000) / 6))
    assert b == pytest.approx(100 * 3 + first + second)
    # sqrt(K) growth up to logs: quadrupling K roughly doubles the bound
    b1 = theory.regret_bound_star_convex(episodes=10_000, **kw)
    b4 = theory.regret_bound_star_convex(episodes=40_000, **kw)
    assert 1.9 < b4 / b1 < 2.4
    assert theory.regret_bound_local_point(episodes=10, k_prime=10, **kw) == 30.0


# ----------------------------------------------------------------------- hand-computed values
# Arguments chosen so that every logarithm is an integer; the expected numbers are worked
# out on paper, not with the formulas of safelsvi.theory.
E = math.e


def test_beta_2_hand_values():
    # (2 + 2 K H / lambda) / delta = 2.5 / (2.5 / e^2) = e^2: 0.5 sqrt(4 * 2) + sqrt(4) * 2
    assert theory.beta_2_paper(0.5, 4, 1, 1, 4.0, 2.5 / E**2) == pytest.approx(
        math.sqrt(2) + 4.0, rel=1e-12)
    assert theory.beta_2_paper(0.5, 4, 1, 1, 4.0, 2.5 / E**2, gamma_norm_bound=3.0) == (
        pytest.approx(math.sqrt(2) + 6.0, rel=1e-12))
    # 0.5 sqrt(2 (2/2 + log e)) + sqrt(4) * 3 = 1 + 6
    assert theory.beta_2_logdet(0.5, 2.0, 4.0, 1 / E, 3.0) == pytest.approx(7.0, rel=1e-12)


def test_beta_1_nu_and_k_prime_hand_values():
    # log(d K / (tau delta)) = log(20 / (20 / e^9)) = 9: d H sqrt(9) = 18
    assert theory.beta_1_paper(2, 3, 5, 0.5, 20 / E**9) == pytest.approx(18.0, rel=1e-12)
    assert theory.beta_1_paper(2, 3, 5, 0.5, 20 / E**9, c_beta=0.5) == pytest.approx(9.0)
    # log(2 d K H / delta) = log(12 / (12 / e^4)) = 4: c d H sqrt(4) = 12
    assert theory.beta_lsvi_ucb(2, 3, 1, 12 / E**4) == pytest.approx(12.0, rel=1e-12)
    assert theory.nu_paper(0.5) == 4.0
    # d = H = 1, eps = 1/2, delta = e^-2: first term 8 * 4 * 2 = 64; second 8 (16 b^2 / 4 - 1)
    assert theory.k_prime_lower_bound(1, 1, 0.5, 2.0, 1.0, 1 / E**2, lam=1.0) == 64
    assert theory.k_prime_lower_bound(1, 1, 0.5, 2.0, 2.0, 1 / E**2, lam=1.0) == 120
    assert theory.k_prime_lower_bound(1, 1, 0.5, 2.0, 2.0, 1 / E**2, lam=3.0) == 104


def test_regret_bounds_hand_values():
    # Theorem 5.1, H = 2, d = 1, K = 2, delta = 4/e^4 (log(dKH/delta) = 4), lambda with
    # 1 + K/(d lambda) = e^2, tau = L = 1/2, beta_1 = 1/4, beta_2 = 1/96:
    # 2*2*sqrt(2*2*4) + 2 (2/4 + 3*4/(96/4)) sqrt(2*1*2*2) = 16 + 4 sqrt(2)
    lam = 2 / (E**2 - 1)
    assert theory.regret_bound_star_convex(
        2, 2, 1, 4 / E**4, 0.25, 1 / 96, 0.5, lam=lam, feature_bound=0.5) == pytest.approx(
        16 + 4 * math.sqrt(2), rel=1e-12)
    # Theorem 5.4, H = 2, d = 1, K = 3, K' = 1, delta = 4/e^4, L = 1/2, lambda with
    # (d lambda + 2 K L^2)/(lambda d) = e^2, tau = 1/2, beta_1 = 1/4, beta_2 = 1/16:
    # K'H + 2*2*sqrt(2*2*4) + 2 (2/4 + 4/8) 2 sqrt(2*2*1*2) = 2 + 16 + 8 sqrt(2)
    lam = 1.5 / (E**2 - 1)
    assert theory.regret_bound_local_point(
        3, 1, 2, 1, 4 / E**4, 0.25, 1 / 16, 0.5, lam=lam, feature_bound=0.5) == pytest.approx(
        18 + 8 * math.sqrt(2), rel=1e-12)
    # no phase 2: K H
    assert theory.regret_bound_local_point(3, 3, 2, 1, 0.5, 1.0, 1.0, 0.5) == 6.0
    assert theory.regret_bound_local_point(3, 5, 2, 1, 0.5, 1.0, 1.0, 0.5) == 6.0


def test_out_of_range_arguments_are_refused_by_every_formula():
    for tau in (0.0, -0.5, float("nan")):
        with pytest.raises(ValueError, match="tau must be a finite number > 0"):
            theory.nu_paper(tau)
    for bad in (0.0, 1.0, -0.1, 1.5):
        with pytest.raises(ValueError, match="delta"):
            theory.beta_2_logdet(0.1, 1.0, 1.0, bad, 1.0)
        with pytest.raises(ValueError, match="delta"):
            theory.beta_1_paper(2, 3, 10, 0.5, bad)
    # the edges of the open interval (0, 1) are accepted just inside
    assert math.isfinite(theory.beta_2_logdet(0.1, 1.0, 1.0, 1 - 1e-12, 1.0))
    assert math.isfinite(theory.beta_2_logdet(0.1, 1.0, 1.0, 1e-300, 1.0))
    for eps, iota, name in ((0.0, 1.0, "epsilon"), (1.0, 0.0, "iota"), (-1.0, 1.0, "epsilon")):
        with pytest.raises(ValueError, match=f"{name} must be a finite number > 0"):
            theory.k_prime_lower_bound(2, 3, eps, iota, 1.0, 0.1)
