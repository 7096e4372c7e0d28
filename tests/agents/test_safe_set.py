"""The safe-set test of Algorithm 1 (line 12) and the thresholds it compares with."""

from __future__ import annotations

import numpy as np
import pytest

from safelsvi import LinearConstraint
from safelsvi.agents.common import translated_thresholds
from safelsvi.agents.planner import Params as _Params
from safelsvi.agents.planner import evaluate as _evaluate
from safelsvi.problem import ProblemError


class _Known:
    """A problem stub whose a0 reports the given constraint values tau0(s)."""

    def __init__(self, tau0, constraints):
        self.tau0, self.constraints = tau0, constraints

    def safe_action_constraint_values(self, s, h):
        return self.tau0


TWO = (LinearConstraint("a", lower=-1.0, upper=2.0), LinearConstraint("b", upper=0.5))


def test_translated_thresholds_are_the_bounds_minus_tau0():
    tau0, upper, lower = translated_thresholds(_Known([0.25, -0.5], TWO), None, 0)
    assert tau0.tolist() == [0.25, -0.5]
    assert upper.tolist() == [1.75, 1.0]
    assert lower.tolist() == [-1.25, -np.inf]


@pytest.mark.parametrize("tau0", [[0.1], [0.1, 0.2, 0.3], [0.1, np.nan], [np.inf, 0.0], []])
def test_translated_thresholds_refuse_a_wrong_count_or_non_finite_values(tau0):
    with pytest.raises(ProblemError, match="must be 2 finite numbers"):
        translated_thresholds(_Known(tau0, TWO), None, 3)


def _params(rng, d, m, beta_2):
    a = rng.normal(size=(d, d))
    return _Params(w=rng.normal(size=d), q_inverse=np.eye(d) * 0.3, gamma=rng.normal(size=(d, m)),
                   g_inverse=a @ a.T / d, beta_2=beta_2)


def test_batched_evaluation_equals_one_candidate_set_at_a_time():
    """_evaluate's contract holds for batches (..., n, d), not only for one set (n, d)."""
    rng = np.random.default_rng(0)
    d, n, m = 4, 9, 2
    p = _params(rng, d, m, beta_2=0.4)
    phi = rng.normal(size=(3, 5, n, d)) * 0.5
    valid = rng.random((3, 5, n)) < 0.8
    upper = rng.uniform(0.0, 1.5, size=(3, 5, m))
    lower = -rng.uniform(0.0, 1.5, size=(3, 5, m))
    q, adm = _evaluate(phi, valid, upper, lower, p, 0.2, 2.0, 3, True)
    assert q.shape == adm.shape == (3, 5, n)
    assert 0 < adm[..., 1:].mean() < 1  # the sets are neither empty nor full
    for i in range(3):
        for j in range(5):
            q1, adm1 = _evaluate(phi[i, j], valid[i, j], upper[i, j], lower[i, j], p, 0.2, 2.0,
                                 3, True)
            assert np.array_equal(adm[i, j], adm1)
            assert np.allclose(q[i, j], q1, rtol=0, atol=1e-12)


def test_the_safe_set_test_in_closed_form():
    """One constraint, gamma = e_1, Lambda^-1 = I/4 (||x|| / 2), beta_2 = 1: a candidate is in
    A(s) iff x_1 + ||x|| / 2 <= upper and x_1 - ||x|| / 2 >= lower; Q gets nu beta_2 ||x|| H / 2."""
    p = _Params(w=np.zeros(2), q_inverse=np.zeros((2, 2)), gamma=np.array([[1.0], [0.0]]),
                g_inverse=np.eye(2) / 4, beta_2=1.0)
    phi = np.array([[0.0, 0.0], [0.5, 0.0], [0.0, 1.0], [-0.5, 0.0], [1.0, 0.0]])
    valid = np.ones(5, dtype=bool)
    q, adm = _evaluate(phi, valid, np.array([0.75]), np.array([-0.5]), p, 0.0, 2.0, 3, True)
    # x_1 +- ||x||/2: [0, 0], [0.25, 0.75], [-0.5, 0.5], [-0.75, -0.25], [0.5, 1.5]
    assert adm.tolist() == [True, True, True, False, False]
    assert np.allclose(q, 2.0 * 3 * np.linalg.norm(phi, axis=1) / 2)
    # the unsafe learner admits everything and adds no safety bonus
    q, adm = _evaluate(phi, valid, np.array([0.75]), np.array([-0.5]), p, 0.0, 2.0, 3, False)
    assert adm.all() and np.allclose(q, 0.0)
