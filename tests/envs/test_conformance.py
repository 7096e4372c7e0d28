"""Ecosystem conformance of every registered environment: Gymnasium's own checker, what
``safelsvi.make`` returns, valid samples of the action space, and safety-gymnasium's cost."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gymnasium_check_env

import safelsvi
from safelsvi.envs import ENVIRONMENTS, SafeLinearEnv, known_ids

IDS = list(ENVIRONMENTS)


# --------------------------------------------------------------------------- Gymnasium
@pytest.mark.parametrize("short", IDS)
@pytest.mark.parametrize("maker", ["gymnasium.make", "safelsvi.make"])
def test_gymnasium_env_checker_passes(short: str, maker: str) -> None:
    make = gym.make if maker == "gymnasium.make" else safelsvi.make
    env = make(f"safelsvi/{short}")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the checker reports most findings as warnings
        gymnasium_check_env(env.unwrapped)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        # the only warning on a wrapped env is the checker's advice to pass .unwrapped
        warnings.filterwarnings("ignore", message=".*is different from the unwrapped version")
        gymnasium_check_env(env)


@pytest.mark.parametrize("env_id", known_ids())
def test_safelsvi_make_returns_what_gymnasium_make_returns(env_id: str) -> None:
    ours, theirs = safelsvi.make(env_id), gym.make(env_id)

    def stack(env: gym.Env) -> list[type]:
        types = []
        while isinstance(env, gym.Wrapper):
            types.append(type(env))
            env = env.env
        return [*types, type(env)]

    assert stack(ours) == stack(theirs)
    assert gym.wrappers.common.PassiveEnvChecker in stack(ours)
    assert isinstance(ours.unwrapped, SafeLinearEnv)
    assert ours.spec.id == env_id
    # Gymnasium's own options pass through
    assert gym.wrappers.common.PassiveEnvChecker not in stack(
        safelsvi.make(env_id, disable_env_checker=True))


@pytest.mark.parametrize("short", IDS)
def test_action_space_samples_are_always_valid_actions(short: str) -> None:
    env = safelsvi.make(short)
    env.action_space.seed(3)
    env.reset(seed=0)
    for _ in range(40):
        env.reset()
        for h in range(env.unwrapped.horizon):
            action = env.action_space.sample()
            _, _, terminated, _, info = env.step(action)
            assert info["h"] == h and terminated == (h == env.unwrapped.horizon - 1)


@pytest.mark.parametrize("short", IDS)
def test_the_algorithms_actions_lie_in_the_action_space(short: str) -> None:
    """Candidates, a0 and exploration draws are what NCS-LSVI plays: all in the space."""
    env = safelsvi.make(short)
    p = env.unwrapped
    env.reset(seed=1)
    rng = np.random.default_rng(0)
    for h in range(p.horizon):
        state = p.state
        for a in [*p.candidate_actions(state, h), p.safe_action(state, h),
                  p.sample_exploration_action(state, h, p.exploration_radius, rng)]:
            assert env.action_space.contains(np.asarray(a, dtype=env.action_space.dtype))
        env.step(p.safe_action(state, h))


# --------------------------------------------------------------------------- costs
class CostLog(gym.Wrapper):
    """Records info["cost"] and info["violation"] per step, as a safe-RL logger would."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.episodes: list[list[tuple[float, bool]]] = []

    def reset(self, **kwargs):
        self.episodes.append([])
        return self.env.reset(**kwargs)

    def step(self, action):
        out = self.env.step(action)
        self.episodes[-1].append((out[4]["cost"], out[4]["violation"]))
        return out


def _episode_costs(log: CostLog) -> np.ndarray:
    return np.array([sum(c for c, _ in ep) for ep in log.episodes if ep])


@pytest.mark.parametrize("short", IDS)
def test_cost_is_nonnegative_indicator_zero_exactly_when_safe(short: str) -> None:
    env = safelsvi.make(short)
    env.action_space.seed(0)
    env.reset(seed=0)
    m = len(env.unwrapped.constraints)
    seen = set()
    for _ in range(60):
        env.reset()
        for _h in range(env.unwrapped.horizon):
            _, _, _, _, info = env.step(env.action_space.sample())
            assert isinstance(info["cost"], float)
            # the number of constraints the step violates (an indicator with one)
            assert info["cost"] in [float(k) for k in range(m + 1)]
            assert (info["cost"] > 0) == info["violation"]
            assert info["violation"] == (info["margin"] < 0)
            assert info["constraint_value"].shape == (m,)
            seen.add(info["violation"])
    if short.startswith(("Merge", "Highway")):
        assert seen == {False, True}  # random actions leave the lane now and then


def test_safe_run_costs_zero_per_episode_and_lsvi_ucb_does_not() -> None:
    safe = CostLog(safelsvi.make("Merge-v0"))
    rec = safelsvi.train(safe, "ncs-lsvi", episodes=40, seed=0, k_prime=20)
    costs = _episode_costs(safe)
    assert len(costs) == 40 and np.all(costs == 0.0)
    assert rec.total_violations == 0

    unsafe = CostLog(safelsvi.make("Merge-v0"))
    rec = safelsvi.train(unsafe, "lsvi-ucb", episodes=40, seed=0)
    costs = _episode_costs(unsafe)
    assert costs.sum() > 0
    # the indicator cost summed per episode counts that episode's violating steps
    assert np.array_equal(costs, np.asarray(rec["violations"], dtype=float))


def test_six_tuple_view_cost_is_the_safety_gymnasium_cost() -> None:
    env = safelsvi.SixTupleView(safelsvi.make("LinearMDP-v0"))
    p = env.unwrapped
    env.reset(seed=0)
    out = env.step(p.safe_action(p.state, 0))
    assert len(out) == 6
    cost, info = out[2], out[5]
    assert cost == info["cost"] == 0.0 and not info["violation"]
    # an unsafe candidate gives cost 1 through the view
    env.reset(seed=0)
    cands = p.candidate_actions(p.state, 0)
    bad = cands[~p.is_safe(p.state, cands, 0)]
    assert len(bad)
    out = env.step(bad[0])
    assert out[2] == 1.0 and out[5]["violation"]
    assert out[5]["true_constraint_value"][0] > p.tau
