"""The Collav mask and the lane constraint of Merge-v0 away from the paper's defaults.

The paper's start state has zero velocity and alpha = (1/2, 1/2), where several wrong
formulas agree with the right one (v - alpha u for v + alpha u, v^x alone for the speed,
alpha_1 for alpha_2).  These cases move the car and the gains apart; the expected values
are computed by hand from Appendix A.1: v' = f(v + alpha u) with f the clip at the speed
limit, speed |v'^x + v'^y|, masked at h = 0 when 1/16 <= speed <= 1/4, and
c(s, a) = y + v^y + alpha_2 u^y.
"""

from __future__ import annotations

import numpy as np
import pytest

from safelsvi.envs.merge import MergeEnv

#: x, y, v^x, v^y: moving right and down
MOVING = (0.2, 0.1, 0.3, -0.2)


def _hand_masked(state, u, alpha=(0.5, 0.5), limit=1.0):
    vx = min(max(state[2] + alpha[0] * u[0], -limit), limit)
    vy = min(max(state[3] + alpha[1] * u[1], -limit), limit)
    speed = abs(vx + vy)
    return 1 / 16 - 1e-12 <= speed <= 1 / 4 + 1e-12


# (u, masked) from a moving car, by hand: v' = (0.3 + u^x / 2, -0.2 + u^y / 2)
MOVING_CASES = [
    ((0.0, 0.0), True),       # v' = (0.3, -0.2): speed 0.1, in the band
    ((-0.25, 0.0), False),    # (0.175, -0.2): 0.025, below it
    ((0.5, 0.0), False),      # (0.55, -0.2): 0.35, above it
    ((0.0, 0.5), False),      # (0.3, 0.05): 0.35, above it
    ((-0.5, -0.5), False),    # (0.05, -0.45): 0.4, above it
    ((-1.0, 0.5), True),      # (-0.2, 0.05): 0.15, in it
    ((0.25, -0.25), True),    # (0.425, -0.325): 0.1, in it
]
#: a scale that keeps ||phi|| <= 1 from the moving start (Assumption 2.1)
SCALE = 0.25


@pytest.mark.parametrize(("u", "masked"), MOVING_CASES)
def test_mask_from_a_moving_car(u, masked):
    env = MergeEnv(collav=True, start_state=MOVING, feature_scale=SCALE)
    assert _hand_masked(MOVING, u) is masked
    assert bool(env.is_masked(np.array(MOVING), np.array([u]), 0)[0]) is masked


def test_mask_has_one_entry_per_action_when_off():
    env = MergeEnv(collav=True)
    grid = env.action_grid
    for h in (1, 2):
        m = env.is_masked(env.start_state, grid, h)
        assert m.shape == (len(grid),) and not m.any()
    m = MergeEnv(collav=False).is_masked(env.start_state, grid, 0)
    assert m.shape == (len(grid),) and not m.any()


def test_an_unmasked_action_is_applied_and_reported_as_such():
    env = MergeEnv(collav=True, reward_noise=0.0, cost_noise=0.0)
    env.reset(seed=0)
    u = np.array([1.0, 0.0])  # v' = (1/2, 0): speed 1/2, above the band
    _, _, _, _, info = env.step(u)
    assert info["collav_override"] is False
    # c = y + v^y + alpha_2 u^y = 0 at s1 for u^y = 0; the applied action is u itself
    assert info["true_constraint_value"] == pytest.approx([0.0], abs=1e-15)


def test_constraint_uses_the_lateral_gain_alpha_2():
    alpha = (0.5, 0.25)
    env = MergeEnv(collav=False, alpha=alpha, start_state=MOVING, feature_scale=SCALE)
    u = np.array([[0.75, -0.5], [-0.25, 1.0]])
    expected = MOVING[1] + MOVING[3] + alpha[1] * u[:, 1]
    got = env.true_constraint_values(np.array(MOVING), u, 1)[:, 0]
    assert np.allclose(got, expected, rtol=0, atol=1e-12)


@pytest.mark.parametrize("edge", ["low", "high"])
def test_the_band_edges_widened_by_the_tolerance_are_inside_the_mask(edge):
    """A resulting speed exactly at band_lo - 1e-12 or band_hi + 1e-12 (the tolerance that
    keeps grid points on the band's edges inside it) is masked; one ulp beyond is not."""
    lo, hi = 1 / 16, 1 / 4
    speed = lo - 1e-12 if edge == "low" else hi + 1e-12
    beyond = np.nextafter(speed, -np.inf if edge == "low" else np.inf)
    env = MergeEnv(collav=True)  # the mask is asked at states of our choosing
    u0 = np.zeros((1, 2))  # v' = v: the speed is v^x itself
    assert bool(env.is_masked(np.array([0.0, 0.0, speed, 0.0]), u0, 0)[0])
    assert not bool(env.is_masked(np.array([0.0, 0.0, beyond, 0.0]), u0, 0)[0])
