"""Lemma 5.3 (covering number in non-star-convex settings): closed forms and cover sizes."""

from __future__ import annotations

import numpy as np
import pytest

from safelsvi.envs.covering import (
    LEMMA_TAU,
    covering_value,
    greedy_cover,
    greedy_cover_size,
    lemma_5_3_family,
    sup_distances,
)

SIZES = [1, 2, 5, 20, 100]
KAPPAS = [0.05, 0.1, 0.15, 1 / 6 - 1e-9]


def _family_table(n: int, tau: float = LEMMA_TAU, action_set: str = "non-star-convex"):
    states = np.arange(1, n + 1)
    return covering_value(lemma_5_3_family(n, tau)[:, None], states[None, :], tau, action_set)


def test_values_closed_form():
    # f(b) = max{a in [0,1/3] ∪ [2/3,1] : a <= b} with b = tau / (gamma s)
    tau = 0.5
    b = np.array([0.1, 1 / 3, 0.5, 2 / 3 - 1e-12, 2 / 3, 0.9, 1.0, 4.0])
    got = covering_value(tau / b, 1.0, tau)
    np.testing.assert_allclose(got, [0.1, 1 / 3, 1 / 3, 1 / 3, 2 / 3, 0.9, 1.0, 1.0])
    np.testing.assert_allclose(covering_value(tau / b, 1.0, tau, "star-convex"),
                               np.minimum(b, 1.0))
    # gamma <= 0: every action in the set is safe, the max is 1
    assert np.all(covering_value(np.array([-1.0, 0.0]), 7.0, tau) == 1.0)
    # broadcasting: a (gamma, state) table
    assert covering_value(np.ones((3, 1)), np.arange(1, 5)[None, :], tau).shape == (3, 4)


def test_proof_claims_at_tau_two_thirds():
    # V_{1/j}(j) = 2/3 and V_{1/i}(j) = min(1/3, 2i/(3j)) <= 1/3 for i < j
    n = 30
    V = _family_table(n)  # V[i-1, s-1] = V_{1/i}(s)
    np.testing.assert_allclose(np.diag(V), 2 / 3)
    i, j = np.triu_indices(n, k=1)  # i < j (0-based)
    np.testing.assert_allclose(V[i, j], np.minimum(1 / 3, 2 * (i + 1) / (3 * (j + 1))))


@pytest.mark.parametrize("n", SIZES)
def test_family_is_one_third_separated(n):
    V = _family_table(n)
    D = sup_distances(V, V)
    off = ~np.eye(n, dtype=bool)
    assert np.all(D[off] >= 1 / 3 - 1e-12)


@pytest.mark.parametrize("n", SIZES)
@pytest.mark.parametrize("kappa", KAPPAS)
def test_any_cover_has_at_least_n_elements(n, kappa):
    states = np.arange(1, n + 1)
    fam = lemma_5_3_family(n)
    V = _family_table(n)
    # the greedy cover of the family itself: each center covers only itself
    assert greedy_cover_size(kappa, fam, states, LEMMA_TAU) == n
    # a richer class: a fine grid of |gamma| <= 1 plus the family; its greedy cover covers the
    # family, and no kappa-ball (kappa < 1/6) around any member holds two family members
    grid = np.concatenate([np.linspace(-1.0, 1.0, 801), fam])
    W = covering_value(grid[:, None], states[None, :], LEMMA_TAU)
    members_per_ball = np.sum(sup_distances(W, V) <= kappa, axis=1)
    assert members_per_ball.max() <= 1
    centers = greedy_cover(kappa, grid, states, LEMMA_TAU)
    assert np.all(sup_distances(W, W[centers]).min(axis=1) <= kappa)  # it is a cover
    assert len(centers) >= n


def test_greedy_cover_is_a_cover_with_separated_centers():
    states = np.arange(1, 41)
    gammas = np.linspace(0.0, 1.0, 300)
    for action_set in ("non-star-convex", "star-convex"):
        W = covering_value(gammas[:, None], states[None, :], LEMMA_TAU, action_set)
        centers = greedy_cover(0.1, gammas, states, LEMMA_TAU, action_set)
        assert np.all(sup_distances(W, W[centers]).min(axis=1) <= 0.1)
        D = sup_distances(W[centers], W[centers])
        assert np.all(D[~np.eye(len(centers), dtype=bool)] > 0.1)


def optimal_cover_size(values: np.ndarray, kappa: float) -> int:
    """The smallest kappa-cover (sup norm, centres from the class) of a pointwise monotone
    class of value functions, rows of ``values`` (the classes here are: V_gamma(s) moves
    one way with gamma at every s).  Along the order the distance from a fixed row grows,
    so each ball is an interval of rows, and the sweep that extends each ball as far as
    possible is optimal (interval covering)."""
    w = values[np.argsort(values.sum(axis=1), kind="stable")]
    assert np.all(np.diff(w, axis=0) >= -1e-12), "class not pointwise monotone"

    def dist(i, j):
        return float(np.max(np.abs(w[i] - w[j])))

    n, i, count = len(w), 0, 0
    while i < n:
        c = i  # the farthest centre that still covers row i
        while c + 1 < n and dist(i, c + 1) <= kappa:
            c += 1
        r = c  # everything that centre covers
        while r + 1 < n and dist(c, r + 1) <= kappa:
            r += 1
        count, i = count + 1, r + 1
    return count


def test_optimal_cover_size_on_closed_forms():
    # rows 0, 0.1, ..., 1 (constant functions): kappa = 0.1 covers three per ball
    rows = np.repeat(np.linspace(0, 1, 11)[:, None], 4, axis=1)
    assert optimal_cover_size(rows, 0.1 + 1e-12) == 4
    assert optimal_cover_size(rows, 0.05) == 11
    assert optimal_cover_size(rows, 1.0) == 1


def test_star_convex_cover_grows_much_more_slowly():
    """The greedy cover's centres are kappa-separated, so its size lies between the
    optimal cover sizes at kappa and at kappa / 2 (a kappa-separated set has at most one
    member in each ball of radius kappa / 2); both are computed exactly, independently of
    the library's greedy cover."""
    kappa = 0.15
    for n in (50, 100, 200, 400):
        states, fam = np.arange(1, n + 1), lemma_5_3_family(n)
        tables = {a: covering_value(fam[:, None], states[None, :], LEMMA_TAU, a)
                  for a in ("non-star-convex", "star-convex")}
        non_star = greedy_cover_size(kappa, fam, states, LEMMA_TAU, "non-star-convex")
        star = greedy_cover_size(kappa, fam, states, LEMMA_TAU, "star-convex")
        assert non_star == optimal_cover_size(tables["non-star-convex"], kappa) == n
        lo = optimal_cover_size(tables["star-convex"], kappa)
        hi = optimal_cover_size(tables["star-convex"], kappa / 2)
        assert lo <= star <= hi
        # Lemma 5.3's contrast: linear in n against logarithmic (log n / -log(1 - kappa/2)
        # balls of ratio 1 / (1 - kappa/2) each side suffice)
        assert hi <= 2 * np.log(n) / -np.log(1 - kappa / 2) + 2
    # also over a fine grid of gamma in [-1, 1] (with the family) at |S| = 200
    states = np.arange(1, 201)
    grid = np.concatenate([np.linspace(-1.0, 1.0, 2001), lemma_5_3_family(200)])
    star_table = covering_value(grid[:, None], states[None, :], LEMMA_TAU, "star-convex")
    star = greedy_cover_size(kappa, grid, states, LEMMA_TAU, "star-convex")
    assert optimal_cover_size(star_table, kappa) <= star <= optimal_cover_size(star_table,
                                                                               kappa / 2)
    assert star <= 2 * np.log(200) / -np.log(1 - kappa / 2) + 2
    non_table = covering_value(grid[:, None], states[None, :], LEMMA_TAU, "non-star-convex")
    assert greedy_cover_size(kappa, grid, states, LEMMA_TAU, "non-star-convex") >= (
        optimal_cover_size(non_table, kappa)) >= 200


def test_tau_range_of_the_proof():
    # the argument at s = j holds iff 2/3 <= tau < 2n / (3(n-1))
    lemma_5_3_family(20, 0.7)  # 0.7 < 40/57
    for n, tau in [(50, 0.7), (20, 0.6), (5, 0.5)]:
        with pytest.raises(ValueError, match="2/3 <= tau"):
            lemma_5_3_family(n, tau)
    # where it is invalid, the family is indeed not 1/3-separated for large n
    for n, tau in [(50, 0.7), (20, 0.6)]:
        states = np.arange(1, n + 1)
        V = covering_value((1.0 / states)[:, None], states[None, :], tau)
        D = sup_distances(V, V)
        assert D[~np.eye(n, dtype=bool)].min() < 1 / 3 - 0.2


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: covering_value(1.0, 1.0, 0.0), "tau must be a finite number > 0"),
        (lambda: covering_value(1.0, 1.0, 0.5, "convex"), "action_set must be one of"),
        (lambda: lemma_5_3_family(0), "n must be an integer >= 1"),
        (lambda: greedy_cover_size(-0.1, [1.0], [1.0], 0.5), "kappa must be"),
    ],
)
def test_invalid_arguments(call, match):
    with pytest.raises(ValueError, match=match):
        call()
