"""Property-based tests (hypothesis) of the estimators and the safe-set test."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from safelsvi.agents.planner import Params as _Params
from safelsvi.agents.planner import evaluate as _evaluate
from safelsvi.estimators import RidgeRegression

finite = st.floats(-2.0, 2.0, allow_nan=False, allow_infinity=False, width=64)


@st.composite
def data(draw, max_n=60):
    d = draw(st.integers(1, 6))
    n = draw(st.integers(0, max_n))
    xs = draw(arrays(np.float64, (n, d), elements=finite))
    ys = draw(arrays(np.float64, (n,), elements=finite))
    lam = draw(st.floats(1e-3, 10.0))
    every = draw(st.integers(1, 40))
    return xs, ys, lam, every


@settings(max_examples=60, deadline=None)
@given(data())
def test_gram_stays_positive_definite_and_inverse_matches_direct_solve(sample):
    xs, ys, lam, every = sample
    d = xs.shape[1]
    reg = RidgeRegression(d, lam, n_targets=1, refactor_every=every)
    for x, y in zip(xs, ys, strict=True):
        reg.update(x, y)
    gram = lam * np.eye(d) + xs.T @ xs
    assert np.all(np.linalg.eigvalsh(reg.gram) > 0)
    direct = np.linalg.solve(gram, xs.T @ ys)
    scale = max(1.0, np.abs(direct).max())
    assert np.allclose(reg.estimate()[:, 0], direct, atol=1e-9 * scale * np.linalg.cond(gram))
    assert np.isfinite(reg.logdet)


@st.composite
def safe_set_problem(draw):
    d = draw(st.integers(2, 6))
    m = draw(st.integers(1, 2))
    n = draw(st.integers(1, 25))
    phi = draw(arrays(np.float64, (n + 1, d), elements=st.floats(-1, 1, width=64)))
    gamma = draw(arrays(np.float64, (d, m), elements=finite))
    w = draw(arrays(np.float64, (d,), elements=finite))
    a = draw(arrays(np.float64, (d, d), elements=st.floats(-1, 1, width=64)))
    upper = draw(arrays(np.float64, (m,), elements=st.floats(0.0, 1.0, width=64)))
    lower = -draw(arrays(np.float64, (m,), elements=st.floats(0.0, 1.0, width=64)))
    inv = a @ a.T + 0.1 * np.eye(d)  # an inverse Gram matrix: symmetric positive definite
    return phi, gamma, w, inv, upper, lower


def _adm(phi, gamma, w, inv, upper, lower, beta_2):
    p = _Params(w, inv, gamma, inv, beta_2)
    valid = np.ones(phi.shape[0], dtype=bool)
    return _evaluate(phi, valid, upper, lower, p, 0.5, 2.0, 3, True)


@settings(max_examples=80, deadline=None)
@given(safe_set_problem(), st.floats(0.0, 3.0), st.floats(0.0, 3.0))
def test_safe_set_shrinks_as_beta_2_grows_and_a0_is_always_admissible(problem, b1, b2):
    phi, gamma, w, inv, upper, lower = problem
    small, big = min(b1, b2), max(b1, b2)
    _, adm_small = _adm(phi, gamma, w, inv, upper, lower, small)
    _, adm_big = _adm(phi, gamma, w, inv, upper, lower, big)
    assert np.all(adm_big <= adm_small)  # A(beta_big) is a subset of A(beta_small)
    assert adm_small[0] and adm_big[0]  # a0 (index 0)


@settings(max_examples=50, deadline=None)
@given(safe_set_problem(), st.integers(1, 7))
def test_batches_of_any_size_give_the_same_answers_as_one_at_a_time(problem, batch):
    phi, gamma, w, inv, upper, lower = problem
    q_all, adm_all = _adm(phi, gamma, w, inv, upper, lower, 0.7)
    for lo in range(1, phi.shape[0], batch):
        chunk = np.concatenate([phi[:1], phi[lo:lo + batch]])
        q, adm = _adm(chunk, gamma, w, inv, upper, lower, 0.7)
        assert np.allclose(q[1:], q_all[lo:lo + batch], rtol=1e-12, atol=1e-12)
        assert np.array_equal(adm[1:], adm_all[lo:lo + batch])
    # and a stacked batch of several candidate sets equals each set alone
    stacked_q, stacked_adm = _evaluate(
        np.stack([phi, phi]), np.ones((2, phi.shape[0]), dtype=bool),
        np.stack([upper, upper]), np.stack([lower, lower]), _Params(w, inv, gamma, inv, 0.7),
        0.5, 2.0, 3, True)
    assert np.allclose(stacked_q[1], q_all) and np.array_equal(stacked_adm[0], adm_all)


@settings(max_examples=40, deadline=None)
@given(safe_set_problem())
def test_with_true_gamma_and_zero_radius_the_safe_set_is_the_true_one(problem):
    phi, gamma, w, inv, upper, lower = problem
    _, adm = _adm(phi, gamma, w, inv, upper, lower, 0.0)
    x = phi - phi[:1]
    values = x @ gamma
    truly = np.all((values <= upper) & (values >= lower), axis=1)
    truly[0] = True
    assert np.array_equal(adm, truly)
