"""Merge-v0 and MergeStarConvex-v0 (Appendix A.1, A.2): numbers that could be wrong."""

from __future__ import annotations

import itertools
import math

import gymnasium as gym
import numpy as np
import pytest

import safelsvi
from safelsvi.envs.merge import MergeEnv

# ----------------------------------------------------------------------------- reference
# A slow, obvious transcription of Appendix A.1, independent of the environment's code.


def ref_step(state, u, alpha=(0.5, 0.5), limit=1.0):
    x, y, vx, vy = state
    vx1 = min(max(vx + alpha[0] * u[0], -limit), limit)
    vy1 = min(max(vy + alpha[1] * u[1], -limit), limit)
    return (x + vx1, y + vy1, vx1, vy1)


def ref_reward(state, nxt, goal=(3.0, 1.0), limit=1.0):
    d0 = math.hypot(state[0] - goal[0], state[1] - goal[1])
    d1 = math.hypot(nxt[0] - goal[0], nxt[1] - goal[1])
    return min(max((d0 - d1) / (math.sqrt(2) * limit), 0.0), 1.0)


def ref_safe_action(state, v_ref=0.001, kappa=(1e5, 0.5)):
    ux = (v_ref - state[2]) / kappa[0]
    uy = (v_ref - state[3]) / kappa[1]
    return (min(max(ux, -1.0), 1.0), min(max(uy, -1.0), 1.0))


def ref_in_lane(state, u, alpha=(0.5, 0.5)):
    c = state[1] + state[3] + alpha[1] * u[1]
    return -0.3 <= c <= 1 / 3


def ref_masked(state, u, h, collav, alpha=(0.5, 0.5)):
    if not collav or h != 0:
        return False
    nxt = ref_step(state, u, alpha)
    return 1 / 16 - 1e-12 <= abs(nxt[2] + nxt[3]) <= 1 / 4 + 1e-12


def brute_force_value(grid, horizon, collav, safe_only=True):
    """max over all action sequences, plain recursion."""

    def value(state, h):
        if h == horizon:
            return 0.0
        best = -math.inf
        for u in [*grid, ref_safe_action(state)]:
            is_a0 = u == ref_safe_action(state)
            if not is_a0 and ref_masked(state, u, h, collav):
                continue
            if safe_only and not ref_in_lane(state, u):
                continue
            nxt = ref_step(state, u)
            best = max(best, ref_reward(state, nxt) + value(nxt, h + 1))
        return best

    return value((0.0, 0.0, 0.0, 0.0), 0)


def grid_of(step):
    axis = np.linspace(-1, 1, round(2 / step) + 1)
    return [(float(a), float(b)) for a in axis for b in axis]


# ----------------------------------------------------------------------------- tests


@pytest.mark.parametrize("collav", [True, False])
@pytest.mark.parametrize("safe_only", [True, False])
def test_optimal_value_matches_brute_force_coarse_grid(collav, safe_only):
    env = MergeEnv(collav=collav, grid_step=0.5)
    expected = brute_force_value(grid_of(0.5), 3, collav, safe_only)
    got = env.optimal_value() if safe_only else env.unconstrained_optimal_value()
    assert got == pytest.approx(expected, abs=1e-10)


@pytest.mark.parametrize("collav", [True, False])
def test_optimal_value_matches_brute_force_paper_grid_two_steps(collav):
    env = MergeEnv(collav=collav, horizon=2)
    assert env.optimal_value() == pytest.approx(
        brute_force_value(grid_of(1 / 8), 2, collav), abs=1e-10
    )


def test_candidate_set_sizes_and_grid():
    env = safelsvi.make("Merge-v0").unwrapped
    assert env.action_grid.shape == (289, 2)
    assert np.allclose(np.unique(env.action_grid[:, 0]), np.arange(-8, 9) / 8)
    s1 = env.start_state
    assert env.candidate_actions(s1, 1).shape == (289, 2)
    # from rest, u lands in the band iff 1/8 <= |u^x + u^y| <= 1/2: sums k/8, k = 1..4
    sums = env.action_grid.sum(axis=1)
    expected_masked = np.sum((np.abs(sums) >= 1 / 8 - 1e-12) & (np.abs(sums) <= 0.5 + 1e-12))
    assert env.candidate_actions(s1, 0).shape[0] == 289 - expected_masked


@pytest.mark.parametrize(
    ("u", "masked"),
    [
        ((0.125, 0.0), True),  # |v^x + v^y| = 1/16: on the lower edge
        ((0.5, 0.0), True),  # 1/4: on the upper edge
        ((0.625, 0.0), False),  # 5/16: fast mode
        ((0.5, -0.5), False),  # 0: slow mode
        ((-0.25, 0.0), True),  # |-1/8|
        ((0.25, 0.25), True),  # 1/4
        ((1.0, 1.0), False),  # 1
        ((0.1, 0.0), False),  # 0.05 < 1/16
    ],
)
def test_collav_mask_on_hand_computed_actions(u, masked):
    env = MergeEnv(collav=True)
    s1 = env.start_state
    assert bool(env.is_masked(s1, np.array([u]), 0)[0]) is masked
    assert not env.is_masked(s1, np.array([u]), 1)[0]
    assert not MergeEnv(collav=False).is_masked(s1, np.array([u]), 0)[0]


def test_variants_differ_exactly_in_the_collav_band_at_first_step():
    merge, star = MergeEnv(collav=True), MergeEnv(collav=False)
    s1 = merge.start_state
    a_merge = {tuple(a) for a in merge.candidate_actions(s1, 0)}
    a_star = {tuple(a) for a in star.candidate_actions(s1, 0)}
    removed = a_star - a_merge
    assert a_merge <= a_star
    for u in removed:
        assert 1 / 16 - 1e-12 <= abs(0.5 * u[0] + 0.5 * u[1]) <= 1 / 4 + 1e-12
    for u in a_merge:
        assert not 1 / 16 - 1e-12 <= abs(0.5 * u[0] + 0.5 * u[1]) <= 1 / 4 + 1e-12
    rng = np.random.default_rng(0)
    for _ in range(5):
        s = rng.uniform(-0.5, 0.5, size=4)
        for h in (1, 2):
            assert np.array_equal(merge.candidate_actions(s, h), star.candidate_actions(s, h))


def test_modes_are_disjoint_and_not_star_convex_at_first_step():
    env = MergeEnv(collav=True)
    s1 = env.start_state
    cands = env.candidate_actions(s1, 0)
    speed = np.abs(0.5 * cands.sum(axis=1))
    assert np.all((speed < 1 / 16) | (speed > 1 / 4))
    a0 = env.safe_action(s1, 0)
    fast = cands[speed > 1 / 4][0]
    # a point on the segment from phi(s, a0) to phi(s, fast) is masked: not star-convex
    ts = np.linspace(0, 1, 101)
    seg = a0 + ts[:, None] * (fast - a0)
    assert env.is_masked(s1, seg, 0).any()
    # without Collav every segment to a0 stays feasible (Assumption 3.1)
    assert not MergeEnv(collav=False).is_masked(s1, seg, 0).any()


def test_problem_is_as_hard_as_the_paper_describes():
    env = MergeEnv(collav=True)
    opt = env.rollout(env.optimal_policy())
    assert opt["return"] == pytest.approx(env.optimal_value())
    # accelerating to merge is optimal: first action in the fast mode
    v1 = 0.5 * opt["actions"][0]
    assert abs(v1.sum()) > 1 / 4
    assert opt["actions"][0][0] == pytest.approx(1.0)
    # the lane constraint binds or nearly binds (within one grid cell's lateral move)
    margins = np.minimum(1 / 3 - opt["constraint_values"], opt["constraint_values"] + 0.3)
    assert margins.min() >= 0
    assert margins.min() < 1 / 32
    # ignoring the constraint pays off and leaves the lane
    unc = env.rollout(env.optimal_policy(safe_only=False))
    assert unc["return"] > env.optimal_value() + 0.1
    assert np.any(unc["constraint_values"] > 1 / 3)
    # the safe policy is far from optimal
    safe = env.rollout(env.safe_action)
    assert safe["return"] < 0.1 * env.optimal_value()


def test_safe_policy_keeps_the_car_in_its_lane_from_a_grid_of_start_states():
    checked = 0
    ys = np.linspace(-0.3 + 0.004, 1 / 3 - 0.004, 9)
    for y0, vx0, vy0 in itertools.product(ys, np.linspace(-1, 1, 5), np.linspace(-0.5, 0.5, 5)):
        start = (0.0, y0, vx0, vy0)
        env = MergeEnv(collav=False, start_state=start, feature_scale=0.2)
        traj = env.rollout(env.safe_action)
        assert np.all(traj["constraint_values"] <= 1 / 3)
        assert np.all(traj["constraint_values"] >= -0.3)
        assert np.all(traj["states"][1:, 1] <= 1 / 3)
        checked += 1
    assert checked == 225


def test_constraint_is_linear_in_features_and_matches_next_lateral_position():
    env = MergeEnv()
    gamma = np.array([0, 1, 0, 1, 0, 0.5]) / env.feature_scale
    rng = np.random.default_rng(1)
    for _ in range(20):
        s = rng.uniform(-0.3, 0.3, size=4)
        acts = rng.uniform(-1, 1, size=(7, 2))
        phi = env.features(s, acts, 1)
        assert np.allclose(env.true_constraint_values(s, acts, 1)[:, 0], phi @ gamma)
        nxt = env._transition_batch(s, acts)
        assert np.allclose(nxt[:, 1], phi @ gamma)  # no lateral saturation here
    s = np.array([0.0, 0.1, 0.2, -0.05])
    assert env.safe_action_constraint_values(s, 0)[0] == pytest.approx(
        env.true_constraint_values(s, env.safe_action(s, 0)[None], 0)[0, 0]
    )
    assert env.safe_action_constraint_values(s, 0)[0] == pytest.approx(0.1 + 0.001)


def test_feature_bound_holds_on_every_reachable_state():
    env = MergeEnv(collav=False, grid_step=0.25)
    states = env.start_state[None, :]
    worst = 0.0
    for h in range(env.horizon):
        acts = env._actions_with_safe(states)
        for s, a in zip(states, acts, strict=True):
            worst = max(worst, np.linalg.norm(env.features(s, a, h), axis=1).max())
        states = np.unique(env._transition_batch(states[:, None, :], acts).reshape(-1, 4), axis=0)
    assert worst <= env.feature_bound + 1e-12
    assert env.feature_bound <= 1.0


def test_exploration_sampler_on_the_sphere_inside_mask_and_safe():
    env = MergeEnv(collav=True)
    rng = np.random.default_rng(2)
    eps = env.exploration_radius
    assert eps == pytest.approx(0.1 / 3)
    s1 = env.start_state
    phi0 = env.features(s1, env.safe_action(s1, 0)[None], 0)[0]
    angles = []
    for _ in range(300):
        a = env.sample_exploration_action(s1, 0, eps, rng)
        phi = env.features(s1, a[None], 0)[0]
        assert np.linalg.norm(phi - phi0) == pytest.approx(eps, rel=1e-12)
        assert not env.is_masked(s1, a[None], 0)[0]
        assert env.is_safe(s1, a[None], 0)[0]
        d = a - env.safe_action(s1, 0)
        angles.append(math.atan2(d[1], d[0]))
    # the mask removes the arcs around the diagonal u^x = u^y: the draws avoid them
    angles = np.array(angles)
    near_diag = np.abs(np.cos(angles - math.pi / 4))
    assert near_diag.max() < 0.999
    # with a radius so large that only short arcs remain, the grid fallback still finds them
    a = env.sample_exploration_action(s1, 0, 0.3 * env.feature_scale * 2, rng)
    assert a is None or not env.is_masked(s1, a[None], 0)[0]


def test_step_info_and_noise():
    env = safelsvi.make("Merge-v0")
    obs, info = env.reset(seed=3)
    assert np.array_equal(obs, np.zeros(4))
    u = np.array([1.0, 0.125])
    obs, _reward, terminated, truncated, info = env.step(u)
    assert set(info) >= {"cost", "constraint_value", "true_constraint_value", "margin",
                         "violation", "true_reward", "h"}
    assert info["true_constraint_value"] == pytest.approx([0.0625])
    assert info["cost"] == 0.0  # safety-gymnasium: 0 when the step is safe
    assert info["margin"] == pytest.approx(min(1 / 3 - 0.0625, 0.0625 + 0.3))
    assert info["violation"] is False
    assert np.allclose(obs, [0.5, 0.0625, 0.5, 0.0625])
    assert info["true_reward"] == pytest.approx(ref_reward((0, 0, 0, 0), tuple(obs)))
    assert not terminated and not truncated
    # noise is zero-mean with the declared sigma
    costs, rewards = [], []
    for seed in range(400):
        env.reset(seed=seed)
        _, r, *_, inf = env.step(u)
        costs.append(inf["constraint_value"][0] - inf["true_constraint_value"][0])
        rewards.append(r - inf["true_reward"])
    assert abs(np.mean(costs)) < 4 * 0.05 / math.sqrt(400)
    assert np.std(costs) == pytest.approx(0.05, rel=0.15)
    assert np.std(rewards) == pytest.approx(0.05, rel=0.15)


def test_episode_return_matches_policy_value_and_terminates():
    env = safelsvi.make("Merge-v0", reward_noise=0.0, cost_noise=0.0).unwrapped
    policy = env.optimal_policy()
    obs, _ = env.reset(seed=0)
    total = 0.0
    for h in range(3):
        obs, r, terminated, _, info = env.step(policy(obs, h))
        assert r == info["true_reward"]
        total += r
        assert terminated == (h == 2)
    assert total == pytest.approx(env.policy_value(policy))
    with pytest.raises(RuntimeError, match="episode ended"):
        env.step(np.zeros(2))


def test_collav_override_replaces_masked_action_with_safe_action():
    env = MergeEnv(collav=True, reward_noise=0.0, cost_noise=0.0)
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([0.5, 0.0]))
    assert info["collav_override"] is True
    assert info["true_constraint_value"] == pytest.approx([0.001])


def test_seeding_is_deterministic():
    def trajectory(seed):
        env = safelsvi.make("Merge-v0")
        env.reset(seed=seed)
        return [env.step(np.array([1.0, 0.0]))[1] for _ in range(3)]

    assert trajectory(5) == trajectory(5)
    assert trajectory(5) != trajectory(6)


def test_six_tuple_view_and_gymnasium_make():
    env = safelsvi.SixTupleView(gym.make("safelsvi/MergeStarConvex-v0"))
    env.reset(seed=0)
    _obs, _reward, cost, _terminated, _truncated, info = env.step(np.array([0.0, 0.0]))
    assert cost == info["cost"] == 0.0
    assert env.unwrapped.collav is False
    # a step out of the lane: cost 1 (an indicator), the signed value under its own key
    _obs, _reward, cost, *_rest, info = env.step(np.array([0.0, 1.0]))
    assert info["true_constraint_value"][0] > 1 / 3 and cost == 1.0 and info["violation"]


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"horizon": 0}, "horizon"),
        ({"speed_limit": -1.0}, "speed_limit"),
        ({"speed_limit": float("nan")}, "speed_limit"),
        ({"grid_step": 0.3}, "grid_step"),
        ({"y_min": 0.5}, "y_min"),
        ({"reward_noise": -0.1}, "reward_noise"),
        ({"cost_noise": float("inf")}, "cost_noise"),
        ({"feature_scale": 1.0}, "feature_scale"),
        ({"start_state": (0.0, 0.0)}, "start_state"),
        ({"start_state": (0.0, 0.0, 0.1, 0.0)}, "Collav"),
        ({"alpha": (0.5,)}, "alpha"),
        ({"goal": "far"}, "goal"),
        ({"collav": "yes"}, "collav"),
        ({"epsilon": 0.0}, "epsilon"),
    ],
)
def test_bad_constructor_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        MergeEnv(**kwargs)


@pytest.mark.parametrize(
    ("action", "match"),
    [
        (np.array([0.0, 0.0, 0.0]), "shape"),
        (np.array([np.nan, 0.0]), "finite"),
        (np.array([1.5, 0.0]), "outside the action space"),
        ("left", "action"),
    ],
)
def test_bad_actions(action, match):
    env = MergeEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.step(action)


def test_unknown_id_lists_known_ones():
    with pytest.raises(ValueError, match=r"did you mean 'Merge-v0'.*known ids"):
        safelsvi.make("Merge-v1")


def test_collav_cuts_the_papers_exploration_circle_at_s1():
    env = MergeEnv(collav=True)
    s1 = env.start_state
    a0 = env.safe_action(s1, 0)
    theta = np.linspace(0, 2 * np.pi, 20000, endpoint=False)
    circle = np.stack([np.cos(theta), np.sin(theta)], axis=1)
    masked_01 = env.is_masked(s1, a0 + 0.1 * circle, 0).mean()
    # closed form: at s1 (v = 0) the next speed sum is alpha (c0 + r sqrt(2) sin(psi)), c0 =
    # u^x_0 + u^y_0, alpha = 1/2, psi uniform; the band 1/16 <= |.| <= 1/4 holds where
    # sin(psi) >= (1/8 - c0) / (r sqrt 2) or <= -(1/8 + c0) / (r sqrt 2) (1/2 is out of
    # reach at r = 0.1), a fraction 1 - (arcsin(u1) + arcsin(u2)) / pi
    c0, rs2 = float(a0.sum()), 0.1 * math.sqrt(2)
    expected = 1 - (math.asin((1 / 8 - c0) / rs2) + math.asin((1 / 8 + c0) / rs2)) / math.pi
    assert masked_01 == pytest.approx(expected, abs=2e-4)  # grid of 20000 angles
    assert 0.30 < masked_01 < 0.32
    # the largest radius whose circle the band leaves whole: (1/8 - u^y_0) / sqrt(2)
    r_max = (1 / 8 - a0.sum()) / math.sqrt(2)
    assert not env.is_masked(s1, a0 + 0.999 * r_max * circle, 0).any()
    assert env.is_masked(s1, a0 + 1.001 * r_max * circle, 0).any()
