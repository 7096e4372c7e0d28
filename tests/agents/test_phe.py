"""Randomised optimism (exploration='phe', LSVI-PHE in the linear case) over the same safe
set as Algorithm 1."""

from __future__ import annotations

import numpy as np
import pytest

from safelsvi.agents import NCSLSVI, HyperparameterError, train
from safelsvi.envs.linear_mdp import LinearMDPEnv
from safelsvi.envs.merge import MergeEnv

FAST = {"beta_2_form": "logdet", "lam": 0.05}


def test_no_noise_is_the_greedy_ucb_run():
    """phe_scale = 0: every draw is w_hat, so Q is <phi, w_hat> + g, as UCB with beta_1 = 0."""
    env_kw = {"seed": 4, "n_states": 6}
    phe = train(LinearMDPEnv(**env_kw), "ncs-lsvi", 120, seed=2, k_prime=20,
                exploration="phe", phe_samples=3, phe_scale=0.0, beta_1_scale=0.1, **FAST)
    ucb = train(LinearMDPEnv(**env_kw), "ncs-lsvi", 120, seed=2, k_prime=20, beta_1=0.0,
                **FAST)
    for col in ("regret", "safe_set_size", "return"):
        assert np.array_equal(phe[col], ucb[col]), col


def test_the_draws_have_the_stated_covariance():
    env = LinearMDPEnv(seed=1)
    env.reset(seed=0)
    agent = NCSLSVI(env, k_prime=20, episodes=50, exploration="phe", phe_scale=0.5,
                    rng=np.random.default_rng(0), **FAST)
    for _ in range(10):  # phase 1: data, no plan yet
        agent.run_episode(env)
    agent.config = agent.config.replace(phe_samples=40_000)
    inverse = agent.steps[1].q_reg.inverse
    offsets = agent._perturbation()(1, inverse)
    sigma = 0.5 * agent.beta_1
    assert offsets.shape == (40_000, agent.d)
    assert np.allclose(offsets.mean(axis=0), 0.0, atol=4 * sigma * np.sqrt(
        np.diag(inverse).max() / 40_000))
    cov = np.cov(offsets.T)
    assert np.allclose(cov, sigma ** 2 * inverse, rtol=0, atol=0.05 * sigma ** 2 *
                       np.abs(inverse).max())


@pytest.mark.parametrize("make_env", [lambda: LinearMDPEnv(seed=3, geometry="star"),
                                      lambda: MergeEnv(grid_step=0.25)])
def test_phe_keeps_the_safe_set_and_violates_nothing(make_env):
    rec = train(make_env(), "ncs-lsvi", 150, seed=0, k_prime=30, update_schedule="doubling",
                exploration="phe", phe_scale=1.0)
    assert rec.total_violations == 0
    assert int(np.sum(rec["unsafe_in_safe_set"])) == 0  # the safety event, every step
    assert rec.config["exploration"] == "phe" and rec.config["guarantee_void"] is False


def test_phe_q_is_the_max_over_the_draws():
    env = LinearMDPEnv(seed=2)
    env.reset(seed=0)
    agent = NCSLSVI(env, k_prime=3, episodes=40, exploration="phe", phe_samples=4,
                    rng=np.random.default_rng(5), **FAST)
    for _ in range(12):
        agent.run_episode(env)
    agent._plan()
    h, s = 1, 2
    cands = agent._candidates(s, h)
    q, _ = agent._greedy_arrays(cands, h)
    w = agent.planner.w[h]
    assert w.shape == (4, agent.d)
    params = agent.planner.params(h)
    x = cands.phi - cands.phi[:1]
    g = agent.nu * params.beta_2 * np.sqrt(np.einsum("ni,ij,nj->n", x, params.g_inverse, x)) \
        * agent.H
    assert np.allclose(q, np.max(cands.phi @ w.T, axis=1) + g, rtol=0, atol=1e-12)


def test_bad_phe_settings_are_refused():
    with pytest.raises(HyperparameterError, match="exploration"):
        NCSLSVI(LinearMDPEnv(), exploration="thompson")
    with pytest.raises(HyperparameterError, match="phe_samples"):
        NCSLSVI(LinearMDPEnv(), exploration="phe", phe_samples=0)


@pytest.mark.parametrize("schedule", ["every", "doubling", "det-doubling"])
def test_plan_if_due_shows_the_policy_played_and_does_not_change_the_run(schedule):
    """Evaluating pi_k between episodes (plan_if_due, as the diagnostics do) plans once for
    episode k: the episode does not plan again (LSVI-PHE would draw new offsets), so the
    policy evaluated is the one played and the run is the run without the evaluation."""
    from safelsvi.agents import make_agent
    kw = dict(k_prime=20, exploration="phe", phe_samples=3, update_schedule=schedule, **FAST)

    def run(observe: bool):
        env = LinearMDPEnv(seed=4, n_states=6)
        agent = make_agent(env, "ncs-lsvi", episodes=80, rng=np.random.default_rng(3), **kw)
        env.reset(seed=5)
        regrets, shown = [], []
        for _ in range(80):
            value = None
            if observe and agent.k >= 20:
                agent.plan_if_due()
                value = env.policy_value(agent.greedy_policy())
            row = agent.run_episode(env)
            regrets.append(row["regret"])
            if value is not None:
                shown.append(row["policy_value"] - value)
        return np.array(regrets), np.array(shown)

    plain, _ = run(False)
    watched, gaps = run(True)
    assert np.array_equal(plain, watched)
    assert len(gaps) == 60 and np.max(np.abs(gaps)) <= 1e-12
