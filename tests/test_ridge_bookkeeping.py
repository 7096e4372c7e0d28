"""RidgeRegression's bookkeeping: the sample count, when the exact refactorisation happens,
targets left alone by a Gram-only update, and round-off below zero in the weighted norms.

The refactorisation is observable: right after it, the inverse is bit-for-bit the one a
fresh ``refactor()`` of the same Gram matrix gives; after a Sherman-Morrison step it is
not (round-off).  ``kernels.exact_quadratic_forms`` gets the same round-off check.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest

from safelsvi import kernels
from safelsvi.agents.storage import quad
from safelsvi.estimators import RidgeRegression, weighted_norms


def _freshly_refactored(reg: RidgeRegression) -> bool:
    twin = copy.deepcopy(reg)
    twin.refactor()
    return bool(np.array_equal(twin.inverse, reg.inverse)
                and twin.logdet == reg.logdet)


@pytest.mark.parametrize("every", [4, 300])  # 300: beyond CPython's cache of small ints
def test_the_exact_refactorisation_happens_every_refactor_every_updates(every):
    rng = np.random.default_rng(4)
    updates = 3 * every + 1
    reg = RidgeRegression(3, 0.7, n_targets=1, refactor_every=every)
    refactored = []
    for _ in range(updates):
        reg.update(rng.standard_normal(3), rng.standard_normal())
        refactored.append(_freshly_refactored(reg))
    expected = [(i + 1) % every == 0 for i in range(updates)]
    assert refactored == expected
    assert reg.n == updates


def test_a_gram_only_update_leaves_the_targets_alone():
    rng = np.random.default_rng(5)
    reg = RidgeRegression(2, 1.0, n_targets=1)
    x1, x2 = rng.standard_normal(2), rng.standard_normal(2)
    reg.update(x1, 0.5)
    reg.update(x2)  # no target: only Lambda moves
    assert np.array_equal(reg.b, 0.5 * x1[:, None])
    assert np.allclose(reg.gram, np.eye(2) + np.outer(x1, x1) + np.outer(x2, x2))
    assert reg.n == 2


def _roundoff_negative_case() -> tuple[np.ndarray, np.ndarray]:
    """A rank-one PSD matrix A = v v^T and x orthogonal to v whose x^T A x, computed in
    floating point, comes out below 0 (its exact value is 0)."""
    rng = np.random.default_rng(0)
    for _ in range(10_000):
        v = rng.standard_normal(3)
        x = np.cross(v, rng.standard_normal(3))
        a = np.outer(v, v)
        raw = np.einsum("...i,ij,...j->...", x[None], a, x[None], optimize=True)[0]
        raw2 = np.sum((a @ x[:, None])[:, 0] * x)
        raw3 = np.einsum("...i,...i->...", x[None] @ a, x[None])[0]
        if raw < 0 and raw2 < 0 and raw3 < 0:  # in each evaluation order the code uses
            return x, a
    raise AssertionError("no round-off-negative case found")


def test_weighted_norms_clip_round_off_below_zero_to_zero():
    x, a = _roundoff_negative_case()
    norms = weighted_norms(x[None], a)
    assert np.all(np.isfinite(norms)) and norms[0] == 0.0


def test_exact_quadratic_forms_clip_round_off_below_zero_to_zero():
    x, a = _roundoff_negative_case()
    q = kernels.exact_quadratic_forms(x[None, :, None], a, centred=False)  # (k, d, n)
    assert q.shape == (1, 1) and q[0, 0] == 0.0


def test_the_agents_cached_quadratic_forms_clip_round_off_below_zero_to_zero():
    x, a = _roundoff_negative_case()
    rows = np.stack([x, -x, 2 * x])  # each below zero before the clip
    q = quad(rows, a)
    assert np.array_equal(q, np.zeros(3))
