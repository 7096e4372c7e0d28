"""The phase-1 draw and its cap min(eps, threshold(s) / S) (Algorithm 1, lines 3-5).

On :class:`cap_env.DriftLaneEnv` the declared eps is too large for every reachable state,
so phase 1 is safe only because of the cap: the uncapped draw breaks the lane.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from cap_env import DriftLaneEnv
from reference import TransitionLog

from safelsvi.agents import NCSLSVI, train
from safelsvi.agents.common import explore_action

GUARANTEED = {"beta_2_form": "logdet", "lam": 0.05, "beta_1_scale": 0.02}


def _phase_one(episodes=150, seed=0):
    env = TransitionLog(DriftLaneEnv())
    env.reset(seed=seed)
    agent = NCSLSVI(env, k_prime=episodes, episodes=episodes,
                    rng=np.random.default_rng(seed), **GUARANTEED)
    rows = [agent.run_episode(env) for _ in range(episodes)]
    return env, agent, rows


def test_the_cap_binds_at_every_reachable_state_and_the_uncapped_draw_is_unsafe():
    env, agent, _ = _phase_one(episodes=60)
    lane = env.unwrapped
    eps, s_bound = agent.epsilon, agent.S
    assert eps == lane.exploration_radius == 0.45 and s_bound == pytest.approx(math.sqrt(3))
    rng = np.random.default_rng(1)
    unsafe_uncapped = np.zeros(lane.horizon, dtype=int)
    for h, s, *_ in env.log:
        assert min(lane.thresholds(s)) / s_bound < eps  # the cap binds here
        a = lane.sample_exploration_action(s, h, eps, rng)
        unsafe_uncapped[h] += not lane.is_safe(s, np.array([a]), h)[0]
    # without the cap about half the draws leave the lane at h = 0 (below) and h = 2 (above)
    n = len(env.log) // lane.horizon
    assert unsafe_uncapped[0] > n / 4 and unsafe_uncapped[2] > n / 4
    assert unsafe_uncapped[1] == 0


def test_phase_one_on_drift_lane_never_violates():
    _, agent, rows = _phase_one(episodes=150)
    assert sum(r["violations"] for r in rows) == 0
    assert min(r["min_true_margin"] for r in rows) >= 0.0
    # the capped draws still move: every stored x has the capped norm min(eps, thr / S)
    for step in agent.steps:
        assert np.all(np.linalg.norm(step.x.view, axis=1) > 0.1)


def test_slucb_on_drift_lane_keeps_the_lane():
    rec = train(DriftLaneEnv(), "slucb-qvi", episodes=40, seed=0, **GUARANTEED)
    assert rec["violations"].sum() == 0
    assert rec["unsafe_in_safe_set"].sum() == 0
    assert rec.optimal_value == pytest.approx(DriftLaneEnv().optimal_value())


class _Recorder:
    """A problem whose sampler records the radius it is asked for."""

    def __init__(self, answer="point"):
        self.radii, self.answer = [], answer

    def sample_exploration_action(self, s, h, eps, rng):
        self.radii.append(eps)
        return None if self.answer is None else ("drawn", eps)


@pytest.mark.parametrize(
    ("eps", "s_bound", "upper", "lower", "expected"),
    [
        (0.3, 2.0, [1.0], [-1.0], 0.3),  # eps binds: 0.3 < 1/2
        (0.3, 2.0, [0.4], [-1.0], 0.2),  # upper threshold binds: 0.4 / 2
        (0.3, 2.0, [1.0], [-0.1], 0.05),  # lower threshold binds: 0.1 / 2
        (0.3, 4.0, [0.8, 0.6], [-0.9, -2.0], 0.15),  # the smallest of m constraints
        (0.3, 0.0, [0.01], [-0.01], 0.3),  # S = 0: no cap needed
        (0.3, 0.5, [0.1], [-1.0], 0.2),  # S < 1 divides: 0.1 / 0.5
        (0.3, 1.0, [0.1], [-1.0], 0.1),  # S = 1
    ],
)
def test_explore_action_draws_at_the_cauchy_schwarz_radius(eps, s_bound, upper, lower,
                                                           expected):
    p = _Recorder()
    out = explore_action(p, None, 0, eps, s_bound, np.array(upper), np.array(lower), "a0",
                         np.random.default_rng(0))
    assert p.radii == [pytest.approx(expected, rel=1e-12)]
    assert out == ("drawn", p.radii[0])


@pytest.mark.parametrize(("upper", "lower"), [([0.0], [-1.0]), ([1.0], [0.0]),
                                              ([-0.1], [-1.0]), ([1.0], [0.2])])
def test_explore_action_plays_a0_without_slack(upper, lower):
    p = _Recorder()
    out = explore_action(p, None, 0, 0.3, 2.0, np.array(upper), np.array(lower), "a0",
                         np.random.default_rng(0))
    assert out == "a0" and p.radii == []


def test_explore_action_plays_a0_when_the_sampler_finds_nothing():
    p = _Recorder(answer=None)
    out = explore_action(p, None, 0, 0.3, 2.0, np.array([1.0]), np.array([-1.0]), "a0",
                         np.random.default_rng(0))
    assert out == "a0" and p.radii == [0.3]


def test_drift_lane_model_is_what_its_docstring_says():
    env = DriftLaneEnv()
    a = np.linspace(-1, 1, 5)
    for s in (0.0, 0.3, 0.6):
        assert np.allclose(env.true_constraint_values(s, a, 0)[:, 0], s + 0.5 * a)
        assert np.all(np.linalg.norm(env.features(s, a, 0), axis=1) <= 1.0)
        assert np.allclose(env.features(s, a, 0) @ np.array([0, 1, 1]), (1 + a) / 2)
    # V* by hand: a = 1, 1 (y: 0 -> 0.4 -> 0.8), then c = 0.8 + a/2 <= 1 allows a = 1/4 on
    # the grid: rewards 1 + 1 + 5/8
    assert env.optimal_value() == pytest.approx(2.625)
    assert env.policy_value(lambda s, h: [1.0, 1.0, 0.25][h]) == pytest.approx(2.625)
