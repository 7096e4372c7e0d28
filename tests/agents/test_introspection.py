"""The agents' public introspection (bonus_profile, clipped_fraction, plan_if_due) against
the slow reference planner of tests/agents/reference.py, rebuilt from the logged data."""

from __future__ import annotations

import math

import numpy as np
import pytest
from reference import ReferencePlanner, TransitionLog

from safelsvi.agents import LSVIUCB, SLUCBQVI
from safelsvi.envs.merge import MergeEnv

# after 10 episodes on the full grid, V is clipped at H at some stored next states of
# step 1 and not at others (the theory's radii, beta_1 scaled down)
CASES = [(SLUCBQVI, {"preset": "theory", "beta_1_scale": 0.003})]


def _trained(algo, kw, episodes=10, grid_step=None):
    env = TransitionLog(MergeEnv() if grid_step is None else MergeEnv(grid_step=grid_step))
    env.reset(seed=5)
    agent = algo(env, rng=np.random.default_rng(2), episodes=40, **kw)
    for _ in range(episodes):
        agent.run_episode(env)
    agent._plan()
    p = env.unwrapped
    beta_2 = agent._beta_2 if agent.safe else None
    ref = ReferencePlanner(p, env.log, agent.config.lam, agent.beta_1,
                           agent.nu if agent.safe else 0.0, beta_2=beta_2, safe=agent.safe)
    return agent, ref, p


@pytest.mark.parametrize(("algo", "kw"), CASES)
def test_bonus_profile_is_line_12s_bonuses(algo, kw):
    agent, ref, p = _trained(algo, kw)
    s1 = p.start_state
    prof = agent.bonus_profile(s1, 0)
    acts = ref.actions(s1, 0)
    phi0 = ref._phi(s1, acts[0], 0)
    _, adm_ref = ref.q_and_admissible(s1, 0)
    for i, a in enumerate(acts):
        phi = ref._phi(s1, a, 0)
        x = phi - phi0
        b = agent.beta_1 * math.sqrt(max(phi @ ref.q_inv[0] @ phi, 0.0))
        g = agent.nu * ref.beta_2[0] * math.sqrt(max(x @ ref.g_inv[0] @ x, 0.0)) * agent.H
        assert prof["q_bonus"][i] == pytest.approx(b, rel=1e-8, abs=1e-12)
        assert prof["safety_bonus"][i] == pytest.approx(g, rel=1e-8, abs=1e-12)
    assert np.array_equal(prof["admissible"], adm_ref)
    assert prof["safety_bonus"][0] == 0.0  # x = 0 at a0


@pytest.mark.parametrize(("algo", "kw"), CASES)
def test_clipped_fraction_counts_the_next_states_where_v_is_h(algo, kw):
    agent, ref, _ = _trained(algo, kw)
    fractions = agent.clipped_fraction()
    assert len(fractions) == agent.H - 1
    for h, got in enumerate(fractions):
        nxt = [t[5] for t in ref.by_h[h]]
        want = np.mean([ref.value(s2, h + 1) >= agent.H - 1e-12 for s2 in nxt])
        assert got == pytest.approx(want, abs=1e-12)
    assert any(0 < f < 1 for f in fractions), "the case must have both kinds of next states"
    # the exact values it reads equal the planner's cached fast path
    for h in range(agent.H - 1):
        exact = agent.planner.exact_next_values(h, agent.beta_1)
        assert np.allclose(exact, agent.planner.next_values(h, agent.beta_1), atol=1e-9)


def test_without_a_safe_set_there_is_no_safety_bonus():
    agent, ref, p = _trained(LSVIUCB, {"beta_1_scale": 0.05}, episodes=3, grid_step=0.5)
    prof = agent.bonus_profile(p.start_state, 0)
    assert np.all(prof["safety_bonus"] == 0) and np.all(prof["admissible"])
    for i, a in enumerate(ref.actions(p.start_state, 0)):
        phi = ref._phi(p.start_state, a, 0)
        assert prof["q_bonus"][i] == pytest.approx(
            agent.beta_1 * math.sqrt(max(phi @ ref.q_inv[0] @ phi, 0.0)), rel=1e-8, abs=1e-12)
    assert all(math.isnan(f) for f in agent.clipped_fraction())


def test_plan_if_due_follows_the_update_schedule():
    env = MergeEnv(grid_step=0.5)
    env.reset(seed=0)
    agent = SLUCBQVI(env, rng=np.random.default_rng(0), episodes=20,
                     update_schedule="doubling", beta_1_scale=0.05)
    planned = []
    for _ in range(9):
        planned.append(agent.plan_if_due())
        agent.run_episode(env)
    # phase-2 episodes j = k + 1 = 2, 4, 8 plan under the 2^k schedule (j = 1 comes before
    # the constants are resolved: the first episode plans it itself)
    assert [k for k, p in enumerate(planned) if p] == [1, 3, 7]
