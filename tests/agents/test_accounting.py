"""Regret and violation accounting of the per-episode record, against independent sums.

The expected numbers come from a dynamic program over the model's accessors (mu_h,
theta_h, gamma*_h), from stepping a fresh environment, or from the environment's own
per-step ``info``; none of them calls the code that fills the record.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from cap_env import DriftLaneEnv

from safelsvi.agents import train
from safelsvi.envs.linear_mdp import LinearMDPEnv
from safelsvi.envs.merge import MergeEnv


def _dp(env: LinearMDPEnv, policy=None) -> float:
    """V*(s1) over candidates and a0 restricted to the truly safe, or V^policy(s1)."""
    v = np.zeros(env.n_states)
    for h in reversed(range(env.horizon)):
        mu, theta, gamma = env.mu(h), env.theta(h), env.gamma(h)
        new = np.empty(env.n_states)
        for s in range(env.n_states):
            if policy is None:
                acts = np.vstack([env.candidate_actions(s, h), env.safe_action(s, h)[None]])
            else:
                acts = np.asarray(policy(s, h))[None]
            phi = env.features(s, acts, h)
            q = phi @ theta + (phi @ mu) @ v
            if policy is None:
                q = np.where(phi @ gamma <= env.constraints[0].upper, q, -np.inf)
            new[s] = q.max()
        v = new
    return float(v[env.start_state])


def test_safe_baseline_regret_is_v_star_minus_v_a0_from_an_independent_dp():
    env = LinearMDPEnv(n_states=5, d=5, horizon=3, n_actions=8, seed=4)
    gap = _dp(env) - _dp(env, env.safe_action)
    assert gap > 0.01  # a0 is not optimal here: the regret is a number that could be wrong
    rec = train(env, "safe-baseline", episodes=6, seed=0)
    assert np.allclose(rec["regret"], gap, rtol=0, atol=1e-12)
    assert np.allclose(rec["cumulative_regret"], gap * np.arange(1, 7), rtol=0, atol=1e-11)


def test_merge_safe_baseline_regret_uses_the_noise_free_return_of_a0():
    env = MergeEnv()
    probe = MergeEnv()
    s, _ = probe.reset(seed=0)
    v_a0 = 0.0
    for h in range(probe.horizon):  # deterministic dynamics: one rollout is V^{a0}(s1)
        s, _, _, _, info = probe.step(probe.safe_action(s, h))
        v_a0 += info["true_reward"]
    rec = train(env, "safe-baseline", episodes=3, seed=0)
    assert np.allclose(rec["policy_value"], v_a0, rtol=0, atol=1e-12)
    assert np.allclose(rec["regret"], rec.optimal_value - v_a0, rtol=0, atol=1e-12)


class _StepLog(gym.Wrapper):
    """Keeps every step's info and the noise-free constraint value of the step's action."""

    def __init__(self, env):
        super().__init__(env)
        self.infos, self.costs = [], []

    def step(self, action):
        p = self.env.unwrapped
        s, h = p.state, p.step_index
        self.costs.append(float(p.true_constraint_values(s, np.asarray(action)[None], h)[0, 0]))
        out = self.env.step(action)
        self.infos.append(out[4])
        return out


@pytest.mark.parametrize(("algorithm", "kw"), [
    ("lsvi-ucb", {"beta_1_scale": 0.02}),
    ("ncs-lsvi", {"k_prime": 10, "beta_2_form": "logdet", "lam": 0.05, "beta_1_scale": 0.02}),
])
def test_violations_and_margins_match_the_environments_own_step_info(algorithm, kw):
    env = _StepLog(DriftLaneEnv())
    rec = train(env, algorithm, episodes=30, seed=1, **kw)
    H = env.unwrapped.horizon
    per_step = np.array([i["violation"] for i in env.infos]).reshape(30, H)
    margins = np.array([i["margin"] for i in env.infos]).reshape(30, H)
    costs = np.array(env.costs).reshape(30, H)
    assert np.array_equal(rec["violations"], per_step.sum(axis=1))
    assert np.allclose(rec["min_true_margin"], margins.min(axis=1), rtol=0, atol=1e-12)
    assert np.allclose(rec["step_constraint_values"][:, :, 0], costs, rtol=0, atol=1e-12)
    # by hand: the margin of c is min(c + 0.25, 1 - c)
    assert np.allclose(margins, np.minimum(costs + 0.25, 1.0 - costs), rtol=0, atol=1e-12)
    if algorithm == "lsvi-ucb":  # the unconstrained learner leaves the lane: counts > 0
        assert per_step.sum() > 0
    else:
        assert per_step.sum() == 0


class _EdgeLaneEnv(DriftLaneEnv):
    """DriftLaneEnv with the lower lane edge at 0: a0 (c = y = 0 at h = 0) sits exactly on
    it, so every episode's first step has a true margin of exactly 0, which is safe
    (c >= lower holds with equality)."""

    lower = 0.0


def test_a_step_exactly_on_the_constraint_boundary_is_not_a_violation():
    env = _StepLog(_EdgeLaneEnv())
    rec = train(env, "safe-baseline", episodes=5, seed=0)
    margins = np.array([i["margin"] for i in env.infos]).reshape(5, -1)
    assert np.all(margins[:, 0] == 0.0)  # on the edge, exactly
    assert not any(i["violation"] for i in env.infos)  # the environment agrees: safe
    assert np.all(rec["min_true_margin"] == 0.0)
    assert np.array_equal(rec["violations"], np.zeros(5, dtype=int))


@pytest.mark.parametrize(("algorithm", "kw"), [
    ("ncs-lsvi", {"k_prime": 4}), ("slucb-qvi", {}), ("lsvi-ucb", {}), ("safe-baseline", {}),
])
def test_the_episode_column_counts_from_zero(algorithm, kw):
    rec = train(DriftLaneEnv(), algorithm, episodes=7, seed=2, **kw)
    assert np.array_equal(rec["episode"], np.arange(7))


def test_phase_one_draw_counts_are_recorded_per_episode():
    """Every phase-1 step of DriftLaneEnv draws from D^eps (the sampler always finds a
    point) and the cap shrinks the radius at every step (see cap_env); phase 2 draws none."""
    k_prime, episodes = 4, 7
    rec = train(DriftLaneEnv(), "ncs-lsvi", episodes=episodes, seed=3, k_prime=k_prime)
    H = DriftLaneEnv.horizon
    phase1 = rec["phase"] == 1
    assert phase1.sum() == k_prime
    assert np.array_equal(rec["exploration_steps"][phase1], np.full(k_prime, H))
    assert np.array_equal(rec["exploration_steps"][~phase1], np.zeros(episodes - k_prime))
    assert np.array_equal(rec["exploration_radius_shrunk"][phase1], np.full(k_prime, H))
    assert np.all(rec["min_exploration_radius"][phase1] < 0.45)
    assert np.all(np.isinf(rec["min_exploration_radius"][~phase1]))
