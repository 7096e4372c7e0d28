"""Bookkeeping: the per-state shrink of the phase-1 radius, and phi of the applied action."""

from __future__ import annotations

import math

import numpy as np
import pytest

from safelsvi.agents import NCSLSVI, SafeBaseline, make_agent, train
from safelsvi.agents.common import translated_thresholds
from safelsvi.envs.linear_mdp import LinearMDPEnv
from safelsvi.envs.merge import MergeEnv

FAST = {"beta_2_form": "logdet", "lam": 0.05, "beta_1_scale": 0.02}


class RecordingMerge(MergeEnv):
    """Merge-v0 that records the radius of every exploration draw it is asked for."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.draws = []

    def sample_exploration_action(self, state, h, eps, rng):
        self.draws.append((np.array(state), h, eps))
        return super().sample_exploration_action(state, h, eps, rng)


def _radii(env, eps):
    """Slow twin: min(eps, threshold(s)/S) at every state drawn at, S = sqrt(d) (Section 4)."""
    out = []
    for state, h, _ in env.draws:
        _, upper, lower = translated_thresholds(env, state, h)
        out.append(min(eps, float(np.min(np.minimum(upper, -lower))) / math.sqrt(env.feature_dim)))
    return np.array(out)


def _run(eps, algorithm="ncs-lsvi", **kw):
    env = RecordingMerge()
    rec = train(env, algorithm, 6, seed=0, epsilon=eps, **kw)
    return env, rec


@pytest.fixture(scope="module")
def unshrunk_radii():
    env, _ = _run(1e3, k_prime=4, **FAST)  # eps so large that threshold(s)/S always binds
    return _radii(env, 1e3)


def test_a_large_eps_is_shrunk_at_every_draw(unshrunk_radii):
    env, rec = _run(1e3, k_prime=4, **FAST)
    used = np.array([eps for _, _, eps in env.draws])
    assert np.allclose(used, unshrunk_radii) and np.all(used < 1e3)
    assert rec["exploration_steps"].sum() == len(used) == 4 * env.horizon
    assert np.array_equal(rec["exploration_radius_shrunk"], rec["exploration_steps"])
    assert rec.config["exploration_radius_shrunk"] == len(used)
    assert rec.config["min_exploration_radius"] == pytest.approx(used.min())
    assert "at 12 of 12 steps" in rec.config["exploration_radius_note"]


def test_a_mid_eps_is_shrunk_exactly_where_the_threshold_binds(unshrunk_radii):
    eps = float(np.median(unshrunk_radii))  # some states shrink it, others do not
    env, rec = _run(eps, k_prime=4, **FAST)
    used = np.array([e for _, _, e in env.draws])
    expected = _radii(env, eps)
    assert np.allclose(used, expected)
    shrunk = int(np.sum(expected < eps))
    assert 0 < shrunk < len(used)
    assert rec["exploration_radius_shrunk"].sum() == rec.config["exploration_radius_shrunk"] \
        == shrunk
    phase1 = rec["phase"] == 1
    assert np.all(rec["exploration_steps"][~phase1] == 0)
    assert np.all(np.isinf(rec["min_exploration_radius"][~phase1]))
    per_episode = used.reshape(4, env.horizon).min(axis=1)
    assert np.allclose(rec["min_exploration_radius"][phase1], per_episode)
    assert rec.config["min_exploration_radius"] == pytest.approx(per_episode.min())


def test_the_exploring_baseline_counts_the_shrink_too(unshrunk_radii):
    eps = float(np.median(unshrunk_radii))
    env, rec = _run(eps, "safe-baseline", policy="exploration")
    expected = _radii(env, eps)
    assert rec.config["exploration_steps"] == len(expected) == 6 * env.horizon
    assert rec.config["exploration_radius_shrunk"] == int(np.sum(expected < eps))


def test_the_stored_phi_is_that_of_the_applied_action():
    """A Collav override replaces a masked request by a0: phi and x must be a0's."""
    env = MergeEnv()
    s1, _ = env.reset(seed=0)
    masked = env.action_grid[env.is_masked(s1, env.action_grid, 0)][0]
    agent = NCSLSVI(env, k_prime=1, **FAST)
    agent._explore = lambda state, cands, h: masked if h == 0 else cands.actions[0]
    infos = []
    step = env.step

    def spy(action):
        out = step(action)
        infos.append(out[-1])
        return out

    env.step = spy
    agent.run_episode(env)
    assert infos[0]["collav_override"] and np.allclose(infos[0]["applied_action"],
                                                       env.safe_action(s1, 0))
    a0_phi = env.features(s1, env.safe_action(s1, 0)[None], 0)[0]
    requested_phi = env.features(s1, masked[None], 0)[0]
    assert not np.allclose(a0_phi, requested_phi)
    assert np.allclose(agent.steps[0].phi.view[0], a0_phi)
    assert np.allclose(agent.steps[0].x.view[0], 0.0)


def test_the_applied_action_is_reported_at_every_step():
    env = MergeEnv()
    s, _ = env.reset(seed=1)
    a = env.candidate_actions(s, 0)[3]
    _, _, _, _, info = env.step(a)
    assert np.array_equal(info["applied_action"], a) and not info["collav_override"]
    assert SafeBaseline(env).resolved_config().get("exploration_steps") is None


class Recording:
    """An env wrapper that keeps (state, h, info) of every step."""

    def __init__(self, env):
        self.env, self.steps, self._state, self._h = env, [], None, 0

    def reset(self, **kw):
        self._state, info = self.env.reset(**kw)
        self._h = 0
        return self._state, info

    def step(self, action):
        out = self.env.step(action)
        self.steps.append((self._state, self._h, out[-1]))
        self._state, self._h = out[0], self._h + 1
        return out

    def __getattr__(self, name):
        return getattr(self.env, name)


class NudgedMerge(MergeEnv):
    """Merge-v0 whose actuator applies 0.95 of the requested action (not a candidate)."""

    def _applied_action(self, state, action, h):
        applied, extra = super()._applied_action(state, action, h)
        return np.asarray(applied) * 0.95, extra


class WobblyLinearMDP(LinearMDPEnv):
    """LinearMDP-v0 whose actuator, every other step, applies the request mixed 10% toward
    the first vertex: the same candidate is applied as different simplex points."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.calls = 0

    def _applied_action(self, state, action, h):
        self.calls += 1
        if self.calls % 2:
            return action, {}
        vertex = np.zeros_like(action)
        vertex[0] = 1.0
        return 0.9 * action + 0.1 * vertex, {}


class ProductFeatures(LinearMDPEnv):
    """LinearMDP-v0 whose features go through a matrix product, whose batched rows need not
    have the bits of a one-row product: it does not declare ``features_row_by_row``."""

    features_row_by_row = False

    def features(self, state, actions, h):
        mix = np.random.default_rng(5).uniform(0.1, 1.0, (self.feature_dim,) * 2)
        return super().features(state, actions, h) @ (mix / mix.sum(axis=0))


@pytest.mark.parametrize("make", [LinearMDPEnv, MergeEnv, NudgedMerge, WobblyLinearMDP,
                                  ProductFeatures])
def test_phase_two_stores_phi_of_the_applied_action_bit_for_bit(make):
    """Phase 2 takes phi from the candidate set's row when the applied action is that
    candidate: it must be the feature of the applied action alone, to the bit; where the
    environment applies something else, phi is computed from what it applied."""
    env = make()
    agent = make_agent(env, "ncs-lsvi", rng=np.random.default_rng(0), k_prime=2,
                       update_schedule="doubling")
    rec = Recording(env)
    rec.reset(seed=0)
    for _ in range(8):
        agent.run_episode(rec)
    H = env.horizon
    for h in range(H):
        steps = rec.steps[h::H]
        stored = agent.steps[h].phi.view
        assert len(steps) == len(stored) == 8
        for (state, hh, info), phi in zip(steps, stored, strict=True):
            alone = np.asarray(env.features(state, np.asarray(info["applied_action"])[None],
                                            hh), dtype=float)[0]
            assert phi.tobytes() == alone.tobytes()
