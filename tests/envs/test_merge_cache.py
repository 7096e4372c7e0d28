"""V*(s1) of Merge is computed once per model and process, and keyed by the whole model."""

from __future__ import annotations

import pytest

from safelsvi.envs import merge
from safelsvi.envs.merge import MergeEnv


def test_the_cached_optimal_value_is_the_tree_search_of_its_own_model():
    merge._V_STAR.clear()
    base = MergeEnv(grid_step=0.5)
    assert base.optimal_value() == float(base._tree_q(base.start_state[None, :], 0, True).max())
    assert len(merge._V_STAR) == 1
    again = MergeEnv(grid_step=0.5, reward_noise=0.2, cost_noise=0.1)  # noise: same model
    assert again.optimal_value() == base.optimal_value() and len(merge._V_STAR) == 1
    other = MergeEnv(grid_step=0.5, goal=(2.0, 1.0))
    fresh = float(other._tree_q(other.start_state[None, :], 0, True).max())
    assert other.optimal_value() == pytest.approx(fresh, abs=0) != base.optimal_value()
    assert len(merge._V_STAR) == 2
