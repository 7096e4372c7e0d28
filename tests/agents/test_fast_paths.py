"""The fast paths of the agents against the plain ones, run for run.

* a finite state space: cached candidate sets, the greedy step batched over every state,
  pi_k evaluated as a table (LinearMDPEnv's vectorised DP, recomputed only when the table
  changed) -- against the same problem with its finiteness hidden, where every greedy step
  is computed per state and V^pi by calling the policy on every state and step;
* a deterministic environment (Merge-v0): V^{pi_k}(s1) read off the episode pi_k played --
  against the environment's exact rollout;
* the 2^k schedule's shared-block storage: the kernel's batches rebuilt bit for bit.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from gymnasium import spaces

from safelsvi.agents import train
from safelsvi.agents.storage import SharedCandidates
from safelsvi.envs.linear_mdp import LinearMDPEnv
from safelsvi.envs.merge import MergeEnv
from safelsvi.problem import TabularPolicy

COLUMNS = ("regret", "policy_value", "safe_set_size", "unsafe_in_safe_set", "violations",
           "return")


def _hidden(env: LinearMDPEnv) -> LinearMDPEnv:
    """The same instance, its state space no longer declared finite."""
    env.observation_space = spaces.Box(0.0, float(env.n_states), shape=(1,))
    return env


@pytest.mark.parametrize(("kwargs", "algorithm", "hyper"), [
    # expansion off: the preset's sphere expansion needs the finite state space that the
    # plain path hides (test_expansion.py compares expansion's two paths)
    ({"seed": 2}, "ncs-lsvi", {"k_prime": 15, "update_schedule": "doubling",
                               "safe_set_expansion": False}),
    ({"seed": 5, "geometry": "star", "n_states": 6}, "slucb-qvi",
     {"safe_set_expansion": False}),
    ({"seed": 1, "d": 8, "n_actions": 30, "horizon": 4, "safe_action_cost": 0.01},
     "ncs-lsvi", {"k_prime": 10, "nu_form": "per-state", "safe_set_expansion": False}),
    ({"seed": 3}, "lsvi-ucb", {"update_schedule": "doubling"}),
])
def test_the_finite_state_fast_path_gives_the_plain_paths_record(kwargs, algorithm, hyper):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fast = train(LinearMDPEnv(**kwargs), algorithm, 80, seed=4, **hyper)
        plain = train(_hidden(LinearMDPEnv(**kwargs)), algorithm, 80, seed=4, **hyper)
    for col in COLUMNS:
        assert np.allclose(fast[col], plain[col], rtol=0, atol=1e-12), col
    assert np.array_equal(fast["safe_set_size"], plain["safe_set_size"])


def test_a_tabular_policy_has_the_callable_policys_value():
    env = LinearMDPEnv(seed=6, n_states=7, horizon=4)
    rng = np.random.default_rng(0)
    table = rng.uniform(size=(env.horizon, env.n_states, env.feature_dim))
    table[1, 2] = 0.0  # the centroid
    policy = TabularPolicy(table)
    assert env.policy_value(policy) == env.policy_value(lambda s, h: table[h, s])
    with pytest.raises(ValueError, match="shape"):
        env.policy_value(TabularPolicy(table[:, :3]))
    bad = table.copy()
    bad[0, 0, 0] = 1.5
    with pytest.raises(ValueError, match="action space"):
        env.policy_value(TabularPolicy(bad))


@pytest.mark.parametrize("collav", [True, False])
def test_a_deterministic_environment_reads_v_pi_off_the_episode(collav):
    fast = train(MergeEnv(collav=collav, grid_step=0.25), "ncs-lsvi", 60, seed=1, k_prime=8,
                 update_schedule="doubling")
    env = MergeEnv(collav=collav, grid_step=0.25)
    env.deterministic = False  # the exact rollout of pi_k after every episode
    plain = train(env, "ncs-lsvi", 60, seed=1, k_prime=8, update_schedule="doubling")
    for col in COLUMNS:
        assert np.array_equal(fast[col], plain[col]), col


def test_shared_blocks_rebuild_the_per_pair_layout_bit_for_bit():
    rng = np.random.default_rng(3)
    d, grid = 6, rng.normal(size=(9, 2))
    store, rows = SharedCandidates(d), []
    for i in range(40):
        state = rng.normal(size=4)
        if i % 7 == 3:  # a smaller candidate set, and a -0.0 that must not merge with 0.0
            cands = grid[:5].copy()
            cands[0, 0] = -0.0 if i % 2 else 0.0
        else:
            cands = grid
        phi = np.empty((len(cands) + 1, d))
        phi[:, :4] = state
        phi[0, 4:] = rng.normal(size=2)
        phi[1:, 4:] = cands
        store.add(phi)
        rows.append(phi)
    n_max = max(len(p) for p in rows)
    got, valid = store.chunk(0, len(rows), n_max)
    for r, phi in enumerate(rows):
        want = np.zeros((d, n_max))
        want[:, :len(phi)] = phi.T
        assert np.array_equal(got[r].view(np.int64), want.view(np.int64))
        assert valid[r].sum() == len(phi) and valid[r, :len(phi)].all()
    assert len(store.blocks) <= 4  # the grid, and the small sets (with 0.0 or -0.0)
    part, _ = store.chunk(5, 12, n_max)
    assert np.array_equal(part, got[5:12])


def test_the_next_state_draw_is_generator_choice_without_its_checks():
    from safelsvi.envs.linear_mdp import _draw

    rng = np.random.default_rng(11)
    for trial in range(300):
        p = rng.dirichlet(np.full(int(rng.integers(2, 30)), 0.3))
        a, b = np.random.default_rng(trial), np.random.default_rng(trial)
        draws = [_draw(a, p) for _ in range(20)]
        assert draws == [int(b.choice(len(p), p=p)) for _ in range(20)]
        assert a.random() == b.random()  # the streams stay aligned
