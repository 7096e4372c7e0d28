"""beta_2 as the agent resolves it, against the formulas written out by hand (Section 4;
Abbasi-Yadkori et al. 2011, Theorem 2), and the bookkeeping of a voided guarantee."""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np
import pytest

from safelsvi import theory
from safelsvi.agents import NCSLSVI, GuaranteeWarning
from safelsvi.envs.linear_mdp import LinearMDPEnv
from safelsvi.envs.merge import MergeEnv


def _agent(env=None, episodes=50, **kw):
    env = env or LinearMDPEnv(n_states=4, d=5, horizon=3, n_actions=6, seed=2)
    kw.setdefault("lam", 1.0)  # the constants the expected values assume, set explicitly
    kw.setdefault("beta_2_form", "paper")
    env.reset(seed=0)
    agent = NCSLSVI(env, k_prime=8, episodes=episodes, rng=np.random.default_rng(0), **kw)
    for _ in range(10):
        agent.run_episode(env)  # the first episode resolves the radii
    return env, agent


#: the line that plays the first episode, where guarantee warnings must point
RUN_LINE = next(i for i, line in enumerate(Path(__file__).read_text().splitlines(), 1)
                if "the first episode resolves the radii" in line)


def _paper(sigma, d, K, H, lam, delta, s):
    return sigma * math.sqrt(d * math.log((2 + 2 * K * H / lam) / delta)) + math.sqrt(lam) * s


def _logdet(sigma, gram, lam, delta, s):
    d = gram.shape[0]
    ratio = np.linalg.slogdet(gram)[1] - d * math.log(lam)
    return sigma * math.sqrt(2 * (0.5 * ratio + math.log(1 / delta))) + math.sqrt(lam) * s


@pytest.mark.parametrize("scale", [1.0, 1.7])
def test_paper_form(scale):
    env, agent = _agent(lam=0.5, delta=0.02, beta_2_scale=scale)
    expected = _paper(env.cost_noise, 5, 50, 3, 0.5, 0.02, math.sqrt(5)) * scale
    for h in range(3):
        assert agent._beta_2(h) == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize(("scale", "s_bound"), [(1.0, None), (2.5, 3.0)])
def test_log_determinant_form_follows_each_steps_gram_matrix(scale, s_bound):
    kw = {} if s_bound is None else {"gamma_norm_bound": s_bound}
    form = "".join(["log", "det"])  # a string built at run time, as a parsed config's is
    env, agent = _agent(beta_2_form=form, lam=0.05, delta=0.1, beta_2_scale=scale, **kw)
    s = math.sqrt(5) if s_bound is None else s_bound
    values = []
    for h in range(3):
        gram = 0.05 * np.eye(5) + agent.steps[h].x.view.T @ agent.steps[h].x.view
        values.append(agent._beta_2(h))
        assert values[-1] == pytest.approx(_logdet(env.cost_noise, gram, 0.05, 0.1, s) * scale,
                                           rel=1e-9)
    assert agent.resolved_config()["beta_2_initial"] == pytest.approx(
        (env.cost_noise * math.sqrt(2 * math.log(10)) + math.sqrt(0.05) * s) * scale, rel=1e-12)


def test_explicit_radius_is_used_as_given_times_the_scale():
    _, agent = _agent(beta_2=7.0, beta_2_scale=1.5, beta_2_form="logdet")
    assert [agent._beta_2(h) for h in range(3)] == [pytest.approx(10.5)] * 3


def _notes(**kw):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", GuaranteeWarning)
        _, agent = _agent(**kw)
    warned = [w for w in caught if issubclass(w.category, GuaranteeWarning)]
    assert len(warned) == len(agent.guarantee_notes)
    # attributed to the line that played the first episode
    assert all((w.filename, w.lineno) == (__file__, RUN_LINE) for w in warned), [
        (w.filename, w.lineno) for w in warned]
    return agent.guarantee_notes


def test_guarantee_notes_name_each_voiding_setting_and_only_those():
    env = LinearMDPEnv(n_states=4, d=5, horizon=3, n_actions=6, seed=2)
    formula = _paper(env.cost_noise, 5, 50, 3, 1.0, 0.05, math.sqrt(5))
    declared = env.constraints[0].gamma_norm
    assert _notes() == []
    assert _notes(beta_2_scale=1.7) == []  # a larger radius keeps the guarantee
    assert _notes(beta_2=formula / 5, beta_2_scale=6.0) == []  # the product is what counts
    exact = theory.beta_2_paper(env.cost_noise, 5, 50, 3, 1.0, 0.05, math.sqrt(5))
    assert _notes(beta_2=exact) == []  # equal to the paper's radius keeps it
    assert _notes(sigma=env.cost_noise * 2) == []  # a larger sigma keeps it
    assert _notes(beta_2_scale=1.0, beta_2=formula * 1.001) == []
    assert _notes(gamma_norm_bound=declared) == []
    assert _notes(sigma=env.cost_noise) == []
    (note,) = _notes(beta_2_scale=0.999)
    assert "beta_2_scale" in note
    (note,) = _notes(beta_2=formula * 0.999)
    assert "below the paper's radius" in note
    # an explicit radius is checked whatever the form it replaces (0.01 is below even the
    # log-determinant radius before any data, sigma sqrt(2 log(1/delta)) + sqrt(lambda) S)
    (note,) = _notes(beta_2=0.01, beta_2_form="logdet")
    assert "below the paper's radius" in note
    (note,) = _notes(gamma_norm_bound=declared * 0.999)
    assert "gamma_norm_bound" in note
    (note,) = _notes(sigma=env.cost_noise * 0.999)
    assert "sigma" in note
    assert len(_notes(beta_2_scale=0.5, sigma=0.0)) == 2


def test_merge_guarantee_uses_the_declared_difference_space_norm():
    env = MergeEnv()
    assert env.constraints[0].gamma_norm == pytest.approx(0.5 * 3)
    assert _notes(env=MergeEnv(), gamma_norm_bound=1.5) == []
    (note,) = _notes(env=MergeEnv(), gamma_norm_bound=1.49)
    assert "1.49" in note and "1.5" in note
