"""Aimed phase 1 (phase_one='widest' or 'plausible'): every step stays on the sphere of
D^eps(s), the target and its direction are the rule's (against a per-candidate loop),
and the paper's uniform draw is kept bit for bit where nothing is aimed."""

from __future__ import annotations

import numpy as np
import pytest

from safelsvi.agents import NCSLSVI, HyperparameterError, train
from safelsvi.envs.linear_mdp import LinearMDPEnv
from safelsvi.envs.merge import MergeEnv

FAST = {"beta_2_form": "logdet", "lam": 0.05}


def _agent(env, rule, mix=1.0, k_prime=40, seed=0):
    agent = NCSLSVI(env, rng=np.random.default_rng(seed), k_prime=k_prime,
                    phase_one=rule, phase_one_mix=mix, update_schedule="doubling", **FAST)
    env.reset(seed=seed)
    return agent


def _slow_target(agent, cands, h, rule):
    """The rule written out candidate by candidate, with the inverse from the Gram matrix."""
    reg = agent.steps[h].g_reg
    inverse = np.linalg.inv(reg.gram)
    gamma = inverse @ reg.b
    beta_2 = agent._beta_2(h)
    best, best_width = None, 0.0
    for i in range(1, len(cands.phi)):
        x = cands.phi[i] - cands.phi[0]
        width = beta_2 * np.sqrt(max(float(x @ inverse @ x), 0.0))
        pred = x @ gamma
        plausible = all(pred[j] - width <= cands.upper[j] and pred[j] + width >= cands.lower[j]
                        for j in range(len(pred)))
        admitted = all(pred[j] + width <= cands.upper[j] and pred[j] - width >= cands.lower[j]
                       for j in range(len(pred)))
        if rule == "plausible" and not (plausible and not admitted):
            continue
        if width > best_width * (1 + 1e-9):
            best, best_width = i, width
    return None if best is None else inverse @ (cands.phi[best] - cands.phi[0])


@pytest.mark.parametrize("geometry", ["local-point", "star"])
@pytest.mark.parametrize("rule", ["widest", "plausible"])
def test_aimed_steps_stay_on_the_sphere_of_d_eps_and_are_safe(geometry, rule):
    """Each phase-1 step has ||x|| equal to the radius min(eps, slack / S), lies in F_s and
    satisfies the true constraint; and the aimed ones point along the rule's direction."""
    env = LinearMDPEnv(geometry=geometry, d=6, seed=101)
    agent = _agent(env, rule)
    for _ in range(40):
        agent.run_episode(env)
    for h in range(env.horizon):
        steps = agent.steps[h]
        x = steps.x.view
        norms = np.linalg.norm(x, axis=1)
        assert np.all(norms <= agent.epsilon * (1 + 1e-12))
        assert np.all(norms > 0)
    # replay the rule at s1 on the data the agent has now: the point it plays
    s1 = env.start_state
    cands = agent._candidates(s1, 0)
    direction = agent._phase_one_direction(cands, 0)
    expected = _slow_target(agent, cands, 0, rule)
    if expected is None:
        assert direction is None
    else:
        assert direction is not None
        np.testing.assert_allclose(direction, expected, rtol=1e-7, atol=1e-12)
        radius = min(agent.epsilon, float(np.min(np.minimum(cands.upper, -cands.lower)))
                     / agent.S)
        action = env.exploration_action_along(s1, 0, radius, direction)
        assert action is not None  # at s1 the point is in F_s on these problems
        if action is not None:
            phi = env.features(s1, action[None], 0)[0]
            step = phi - cands.phi[0]
            assert np.linalg.norm(step) == pytest.approx(radius, rel=1e-12)
            assert env.in_feature_set(s1, phi[None], 0)[0]
            assert env.is_safe(s1, action[None], 0)[0]
            u = direction - direction.mean()  # the simplex's hyperplane
            cosine = step @ u / (np.linalg.norm(step) * np.linalg.norm(u))
            assert cosine == pytest.approx(1.0, abs=1e-12)
    assert int(np.sum(train(env, "ncs-lsvi", 60, seed=1, k_prime=50, phase_one=rule,
                            phase_one_mix=1.0, **FAST)["violations"])) == 0


def test_the_aimed_direction_maximises_the_shrink_of_the_targets_width():
    """Among steps of one norm in the simplex's hyperplane, P Lambda^-1 x_t maximises
    x^T Lambda^-1 x_t, the numerator of the Sherman-Morrison reduction of ||x_t||^2."""
    env = LinearMDPEnv(geometry="star", d=6, seed=101)
    agent = _agent(env, "widest", mix=0.5)
    for _ in range(30):
        agent.run_episode(env)
    cands = agent._candidates(env.start_state, 0)
    inverse = agent.steps[0].g_reg.inverse
    direction = agent._phase_one_direction(cands, 0)
    while direction is None:  # mix 0.5: the draw decides; draw again
        direction = agent._phase_one_direction(cands, 0)
    t = np.argmax([float(x @ inverse @ x) for x in cands.phi[1:] - cands.phi[0]]) + 1
    x_t = cands.phi[t] - cands.phi[0]
    u = direction - direction.mean()
    u /= np.linalg.norm(u)
    rng = np.random.default_rng(3)
    others = rng.normal(size=(5000, env.feature_dim))
    others -= others.mean(axis=1, keepdims=True)
    others /= np.linalg.norm(others, axis=1, keepdims=True)
    aimed = (u @ inverse @ x_t) ** 2
    assert aimed >= np.max((others @ inverse @ x_t) ** 2) * (1 - 1e-12)
    # x_t's own direction is not the optimum unless Lambda^-1 is isotropic on the plane
    own = x_t / np.linalg.norm(x_t)
    assert aimed >= (own @ inverse @ x_t) ** 2


def test_no_aimed_step_keeps_the_papers_draws_bit_for_bit():
    """phase_one='uniform' (any mix) and an aimed rule with mix 0 are the default run."""
    env_kw = {"geometry": "local-point", "d": 6, "seed": 101}
    runs = [train(LinearMDPEnv(**env_kw), "ncs-lsvi", 120, seed=4, k_prime=60, **FAST, **kw)
            for kw in ({}, {"phase_one": "uniform", "phase_one_mix": 0.3},
                       {"phase_one": "widest", "phase_one_mix": 0.0})]
    for other in runs[1:]:
        for column in ("regret", "policy_value", "return", "min_true_margin"):
            assert np.asarray(runs[0][column]).tobytes() == np.asarray(other[column]).tobytes()
    aimed = train(LinearMDPEnv(**env_kw), "ncs-lsvi", 120, seed=4, k_prime=60, **FAST,
                  phase_one="widest", phase_one_mix=1.0)
    assert not np.array_equal(np.asarray(aimed["return"])[:60],
                              np.asarray(runs[0]["return"])[:60])


def test_a_mix_aims_about_that_fraction_of_the_steps():
    env = LinearMDPEnv(geometry="star", d=6, seed=101)
    agent = _agent(env, "widest", mix=0.25)
    cands = agent._candidates(env.start_state, 0)
    agent.run_episode(env)  # resolves the constants
    aimed = sum(agent._phase_one_direction(cands, 0) is not None for _ in range(4000))
    assert 0.22 < aimed / 4000 < 0.28


def test_bad_phase_one_settings_are_refused():
    env = LinearMDPEnv(d=6, seed=101)
    with pytest.raises(HyperparameterError, match="phase_one must be one of"):
        NCSLSVI(env, phase_one="greedy")
    for bad in (1.5, -0.1, float("nan"), "half", True):
        with pytest.raises(HyperparameterError, match="phase_one_mix"):
            NCSLSVI(env, phase_one="widest", phase_one_mix=bad)
    with pytest.raises(HyperparameterError, match="exploration_action_along"):
        NCSLSVI(MergeEnv(), phase_one="widest")
    NCSLSVI(MergeEnv(), phase_one="uniform")  # the paper's draw needs nothing more
    with pytest.raises(ValueError, match="direction must be"):
        env.exploration_action_along(0, 0, 0.01, np.ones(3))
    assert env.exploration_action_along(0, 0, 0.01, np.ones(6)) is None  # no in-plane part


def test_both_rules_match_the_per_candidate_loop_at_every_state():
    """With enough data some candidates are decided (admitted, or shown unsafe): there the
    'plausible' rule aims elsewhere than 'widest', and each matches its written-out rule."""
    env = LinearMDPEnv(geometry="star", d=6, seed=101)
    agent = _agent(env, "widest", k_prime=10)
    for _ in range(150):
        agent.run_episode(env)
    differ = 0
    for h in range(env.horizon):
        for s in range(env.n_states):
            cands = agent._candidates(s, h)
            got = {}
            for rule in ("widest", "plausible"):
                agent.config.phase_one = rule
                got[rule] = agent._phase_one_direction(cands, h)
                expected = _slow_target(agent, cands, h, rule)
                if expected is None:
                    assert got[rule] is None
                else:
                    np.testing.assert_allclose(got[rule], expected, rtol=1e-7, atol=1e-12)
            a, b = got["widest"], got["plausible"]
            differ += (a is None) != (b is None) or (a is not None and not np.allclose(a, b))
    assert differ > 0
