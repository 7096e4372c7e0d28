"""check_env's measurement of how far a problem is from a linear MDP (Assumption 2.1)."""

from __future__ import annotations

import numpy as np
import pytest

import safelsvi
from safelsvi.checks.misspecification import _fit


def test_the_fit_recovers_an_exact_linear_model_and_an_orthogonal_residual():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(40, 4))
    coef = rng.normal(size=4)
    assert _fit([(X, X @ coef)])["max_residual"] < 1e-12
    e = rng.normal(size=40)
    e -= X @ np.linalg.lstsq(X, e, rcond=None)[0]  # orthogonal to the columns of X
    fit = _fit([(X[:25], (X @ coef + e)[:25]), (X[25:], (X @ coef + e)[25:])])
    assert fit["max_residual"] == pytest.approx(np.max(np.abs(e)), rel=1e-9)
    assert fit["rms_residual"] == pytest.approx(np.sqrt(np.mean(e ** 2)), rel=1e-9)
    assert fit["points"] == 40 and fit["rank"] == 4


def test_linear_mdp_is_exactly_linear():
    report = safelsvi.check_env(safelsvi.make("LinearMDP-v0"))
    mis = report.misspecification
    assert mis["reward"]["max_residual"] < 1e-12
    assert mis["transitions"]["max_residual"] < 1e-12
    assert "best linear fit of P" in str(report)
    # the constraint, fitted on the differences x = phi - phi(a0) the safe set sees
    (cost,) = mis["constraint"]
    assert cost["name"] == "cost" and cost["max_residual"] < 1e-12


def test_a_constraint_that_is_not_linear_leaves_the_residual_of_its_best_fit():
    """The example robot with its wear squared: the fit of c - c(a0) on x (no intercept)
    leaves a residual (the fit itself is checked against a closed form above)."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
    from custom_env import RingRobotEnv

    class Squared(RingRobotEnv):
        declared_assumptions = ("2.3",)  # no longer a linear constraint: 2.1 not claimed
        mu = theta = gamma = None  # no exact model to check either

        def true_constraint_values(self, state, actions, h):
            wear = self.features(state, actions, h) @ (self.step_factor[h] * self._gamma)
            return (wear ** 2)[:, None]

        def safe_action_constraint_values(self, state, h):
            return self.true_constraint_values(state, self.safe_action(state, h)[None], h)[0]

    env = Squared()
    report = safelsvi.check_env(env)
    (fit,) = report.misspecification["constraint"]
    assert fit["max_residual"] > 1e-3 and fit["rank"] >= 1
    assert "constraint 'wear'" in str(report)


@pytest.mark.parametrize("env_id", ["Merge-v0", "MergeStarConvex-v0"])
def test_merge_is_not_a_linear_mdp_and_says_so(env_id):
    env = safelsvi.make(env_id)
    assert env.unwrapped.linear_mdp is False and "2.1" not in env.unwrapped.declared_assumptions
    report = safelsvi.check_env(env)
    trans = report.misspecification["transitions"]
    # one state's candidates: as many distinct next states as candidates, features of rank
    # at most 3 (the state part is the same for all, the action part is 2-D)
    assert trans["distinct_next_states"] == trans["candidates"] == 289
    assert trans["rank"] <= 3 and trans["linear_possible"] is False
    assert report.misspecification["reward"]["max_residual"] > 0.05
    assert "impossible (rank argument)" in str(report)


def test_next_states_and_true_rewards_agree_with_step():
    env = safelsvi.make("Merge-v0")
    problem = env.unwrapped
    obs, _ = env.reset(seed=0)
    grid = problem.candidate_actions(obs, 0)[:5]
    nxt = problem.next_states(obs, grid, 0)
    rewards = problem.true_rewards(obs, grid, 0)
    for a, s_next, r in zip(grid, nxt, rewards, strict=True):
        env.reset(seed=0)
        got, _, _, _, info = env.step(a)
        assert np.array_equal(got, s_next) and info["true_reward"] == r
