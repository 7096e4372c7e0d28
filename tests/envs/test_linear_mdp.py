"""Tests of safelsvi.envs.linear_mdp: random exact linear MDPs with simplex features."""

from __future__ import annotations

import itertools
import math

import gymnasium
import numpy as np
import pytest

import safelsvi
from safelsvi.envs.linear_mdp import GEOMETRIES, LinearMDPEnv, to_simplex
from safelsvi.problem import SafeLinearMDP, is_exact


def random_simplex_points(rng: np.random.Generator, n: int, d: int) -> np.ndarray:
    return rng.dirichlet(np.ones(d), size=n)


# --------------------------------------------------------------------------- V* and V^pi
def brute_force_optimal_value(env: LinearMDPEnv, allowed=None) -> float:
    """Enumerate every deterministic non-stationary policy over safe (candidates + a0)
    and evaluate each by a forward computation of the state distribution; with
    ``allowed(s, h, candidates)``, only a0 and the allowed candidates."""
    n, H = env.n_states, env.horizon
    safe_sets = {}
    for s in range(n):
        for h in range(H):
            acts = np.vstack([env.candidate_actions(s, h), env.safe_action(s, h)[None, :]])
            phi = env.features(s, acts, h)
            keep = phi @ env.gamma(h) <= env.tau
            if allowed is not None:
                keep[:-1] &= np.asarray(allowed(s, h, acts[:-1]), dtype=bool)
            safe_sets[s, h] = acts[keep]
    keys = [(s, h) for h in range(H) for s in range(n)]
    best = -math.inf
    for choice in itertools.product(*(range(len(safe_sets[k])) for k in keys)):
        pi = {k: safe_sets[k][j] for k, j in zip(keys, choice, strict=True)}
        dist = np.zeros(n)
        dist[env.start_state] = 1.0
        total = 0.0
        for h in range(H):
            nxt = np.zeros(n)
            for s in range(n):
                if dist[s] == 0.0:
                    continue
                phi = env.features(s, pi[s, h][None, :], h)[0]
                total += dist[s] * float(phi @ env.theta(h))
                mu = env.mu(h)
                for s2 in range(n):
                    nxt[s2] += dist[s] * sum(phi[i] * mu[i, s2] for i in range(env.feature_dim))
            dist = nxt
        best = max(best, total)
    return best


@pytest.mark.parametrize("geometry", GEOMETRIES)
@pytest.mark.parametrize("seed", [0, 1])
def test_optimal_value_equals_brute_force(geometry: str, seed: int) -> None:
    env = LinearMDPEnv(n_states=3, horizon=2, n_actions=3, d=4, geometry=geometry, seed=seed)
    # some candidate is unsafe somewhere, so the safety restriction matters
    unsafe = [~env.is_safe(s, env.candidate_actions(s, h), h) for s in range(3) for h in range(2)]
    assert np.any(np.concatenate(unsafe))
    assert env.optimal_value() == pytest.approx(brute_force_optimal_value(env), abs=1e-12)


@pytest.mark.parametrize("geometry", GEOMETRIES)
@pytest.mark.parametrize("seed", [0, 1])
def test_restricted_optimal_value_equals_brute_force(geometry: str, seed: int) -> None:
    """V*_A over a0 and an allowed subset (as the regret decomposition uses it)."""
    env = LinearMDPEnv(n_states=3, horizon=2, n_actions=3, d=4, geometry=geometry, seed=seed)
    mask = np.random.default_rng(seed).random((3, 2, 3)) < 0.5

    def allowed(s, h, candidates):
        assert candidates.shape == (3, 4)
        return mask[s, h]

    v = env.restricted_optimal_value(allowed)
    assert v == pytest.approx(brute_force_optimal_value(env, allowed), abs=1e-12)
    assert v <= env.optimal_value() + 1e-12
    everything = env.restricted_optimal_value(lambda s, h, c: np.ones(len(c), bool))
    assert everything == pytest.approx(env.optimal_value(), abs=1e-12)
    nothing = env.restricted_optimal_value(lambda s, h, c: np.zeros(len(c), bool))
    assert nothing == pytest.approx(env.policy_value(env.safe_policy()), abs=1e-12)


@pytest.mark.parametrize("geometry", GEOMETRIES)
def test_policy_value_of_optimal_and_safe_policies(geometry: str) -> None:
    env = LinearMDPEnv(geometry=geometry, seed=3)
    v_star = env.optimal_value()
    assert env.policy_value(env.optimal_policy()) == pytest.approx(v_star, abs=1e-12)
    v_safe = env.policy_value(env.safe_policy())
    assert v_safe <= v_star + 1e-12
    assert v_safe < v_star - 1e-3  # a0 is not optimal on this instance
    # the optimal policy is safe everywhere
    pi = env.optimal_policy()
    for s in range(env.n_states):
        for h in range(env.horizon):
            assert env.is_safe(s, pi(s, h)[None, :], h)[0]
    # a random safe candidate policy is no better than V*
    rng = np.random.default_rng(0)
    table = {}
    for s in range(env.n_states):
        for h in range(env.horizon):
            acts = env.candidate_actions(s, h)
            acts = acts[env.is_safe(s, acts, h)]
            table[s, h] = acts[rng.integers(len(acts))] if len(acts) else env.safe_action(s, h)
    assert env.policy_value(lambda s, h: table[s, h]) <= v_star + 1e-12


def test_policy_value_calls_policy_on_every_state_and_step() -> None:
    env = LinearMDPEnv(n_states=4, horizon=3, seed=2)
    calls = set()

    def policy(s, h):
        calls.add((s, h))
        return env.safe_action(s, h)

    env.policy_value(policy)
    assert calls == {(s, h) for s in range(4) for h in range(3)}


def test_policy_value_matches_monte_carlo_rollouts() -> None:
    env = LinearMDPEnv(seed=5, n_states=6)
    rng = np.random.default_rng(1)
    # a non-candidate policy: exploration actions, fixed per (s, h)
    table = {
        (s, h): env.sample_exploration_action(s, h, env.exploration_radius, rng)
        for s in range(env.n_states)
        for h in range(env.horizon)
    }
    optimal = env.optimal_policy()
    for policy in (optimal, lambda s, h: table[s, h]):
        exact = env.policy_value(policy)
        env.reset(seed=11)
        returns = []
        for _ in range(3000):
            s, _ = env.reset()
            total, done = 0.0, False
            while not done:
                s, _, done, _, info = env.step(policy(s, env.step_index))
                total += info["true_reward"]
            returns.append(total)
        returns = np.array(returns)
        se = returns.std(ddof=1) / math.sqrt(len(returns))
        assert se > 0
        assert abs(returns.mean() - exact) <= 4 * se


# --------------------------------------------------------------------------- linear MDP
@pytest.mark.parametrize("geometry", GEOMETRIES)
def test_transition_rows_are_distributions(geometry: str) -> None:
    env = LinearMDPEnv(geometry=geometry, seed=4)
    rng = np.random.default_rng(0)
    for s in range(env.n_states):
        for h in range(env.horizon):
            expl = np.array([env.sample_exploration_action(s, h, env.eps, rng) for _ in range(5)])
            acts = np.vstack([env.candidate_actions(s, h), expl, env.safe_action(s, h)])
            P = env.transition_probabilities(s, acts, h)
            assert P.shape == (len(acts), env.n_states)
            assert np.all(P >= 0)
            np.testing.assert_allclose(P.sum(axis=1), 1.0, atol=1e-12)


def test_linear_identities_for_random_simplex_points() -> None:
    env = LinearMDPEnv(seed=6, n_states=7, d=5)
    rng = np.random.default_rng(2)
    for s in range(env.n_states):
        for h in range(env.horizon):
            a = random_simplex_points(rng, 4, env.feature_dim)
            phi = env.features(s, a, h)
            # phi is a permutation of a: on the simplex, same norm
            np.testing.assert_allclose(np.sort(phi, axis=1), np.sort(a, axis=1))
            mu = env.mu(h)
            P = env.transition_probabilities(s, a, h)
            for k in range(len(a)):
                for s2 in range(env.n_states):
                    expect = sum(phi[k, i] * mu[i, s2] for i in range(env.feature_dim))
                    assert P[k, s2] == pytest.approx(expect, abs=1e-14)
            np.testing.assert_allclose(env.true_rewards(s, a, h), phi @ env.theta(h), atol=1e-14)
            np.testing.assert_allclose(
                env.true_constraint_values(s, a, h)[:, 0], phi @ env.gamma(h), atol=1e-14
            )
    # Assumption 2.1 bounds
    d = env.feature_dim
    for h in range(env.horizon):
        assert np.all((env.theta(h) >= 0) & (env.theta(h) <= 1))
        assert np.linalg.norm(env.gamma(h)) <= math.sqrt(d)
        np.testing.assert_allclose(env.mu(h).sum(axis=1), 1.0)  # each mu_h^i is a measure
    proj = [np.linalg.norm(env.gamma(h) - env.gamma(h).mean()) for h in range(env.horizon)]
    assert env.constraints[0].gamma_norm == pytest.approx(max(proj), rel=1e-9)
    assert env.constraints[0].gamma_norm < max(np.linalg.norm(env.gamma(h)) for h in range(3))


def test_features_depend_on_state() -> None:
    env = LinearMDPEnv(seed=0)
    a = np.array([[0.5, 0.3, 0.2, 0.0, 0.0, 0.0]])
    feats = {tuple(env.features(s, a, 0)[0]) for s in range(env.n_states)}
    assert len(feats) > 1
    out = env.features(0, a, 0)
    out[0, 0] = 99.0  # a copy
    assert env.features(0, a, 0)[0, 0] == 0.5


def test_step_info_matches_model_and_empirical_transitions() -> None:
    env = LinearMDPEnv(seed=7, n_states=4, reward_noise=0.1, cost_noise=0.2)
    env.reset(seed=3)
    a = env.candidate_actions(env.start_state, 0)[3]
    P = env.transition_probabilities(env.start_state, a[None, :], 0)[0]
    true_c = env.true_constraint_values(env.start_state, a[None, :], 0)[0, 0]
    true_r = env.true_rewards(env.start_state, a[None, :], 0)[0]
    N = 4000
    counts = np.zeros(env.n_states)
    costs, rewards = [], []
    for _ in range(N):
        env.reset()
        s2, reward, terminated, truncated, info = env.step(a)
        assert info["true_constraint_value"] == pytest.approx([true_c], abs=1e-14)
        assert info["true_reward"] == pytest.approx(true_r, abs=1e-14)
        assert info["h"] == 0 and not terminated and not truncated
        assert info["violation"] == (true_c > env.tau)
        assert info["cost"] == float(true_c > env.tau)  # safety-gymnasium indicator
        counts[s2] += 1
        costs.append(info["constraint_value"][0])
        rewards.append(reward)
    freq = counts / N
    assert np.all(np.abs(freq - P) <= 4 * np.sqrt(P * (1 - P) / N) + 1e-12)
    costs, rewards = np.array(costs), np.array(rewards)
    assert abs(costs.mean() - true_c) <= 4 * 0.2 / math.sqrt(N)
    assert costs.std() == pytest.approx(0.2, rel=0.1)
    assert abs(rewards.mean() - true_r) <= 4 * 0.1 / math.sqrt(N)


def test_episode_terminates_after_horizon() -> None:
    env = LinearMDPEnv(horizon=2, seed=0)
    s, _ = env.reset()
    _, _, done, _, _ = env.step(env.safe_action(s, 0))
    assert not done
    _, _, done, _, _ = env.step(env.safe_action(env.state, 1))
    assert done
    with pytest.raises(RuntimeError, match="reset"):
        env.step(env.safe_action(0, 0))


# --------------------------------------------------------------------------- safe action
@pytest.mark.parametrize("sac", [0.0, 0.05])
def test_safe_action_constraint_values(sac: float) -> None:
    env = LinearMDPEnv(seed=8, safe_action_cost=sac)
    values = []
    for s in range(env.n_states):
        for h in range(env.horizon):
            tau0 = env.safe_action_constraint_values(s, h)
            assert tau0.shape == (1,)
            a0 = env.safe_action(s, h)
            assert a0.shape == (env.feature_dim,)
            expect = float(env.features(s, a0[None, :], h)[0] @ env.gamma(h))
            assert tau0[0] == pytest.approx(expect, abs=1e-14)
            # exactly the value the exact oracle reports for a0
            assert env.true_constraint_values(s, a0[None, :], h)[0, 0] == tau0[0]
            values.append(tau0[0])
        # a0 is the same at every step and its eps-ball fits inside the simplex
        np.testing.assert_array_equal(env.safe_action(s, 0), env.safe_action(s, 1))
        f0 = env.safe_feature(s)
        assert f0.min() * math.sqrt(env.feature_dim / (env.feature_dim - 1)) >= env.eps
    values = np.array(values)
    if sac == 0.0:
        np.testing.assert_allclose(values, 0.0, atol=1e-14)
    else:
        assert np.all((values >= -sac - 1e-12) & (values <= 1e-12))
        per_state = values.reshape(env.n_states, env.horizon)
        spread = per_state.max(axis=1) - per_state.min(axis=1)
        assert np.all(spread <= 1e-14)  # the same at every step
        assert per_state[:, 0].std() > 0.005  # varies with the state (Remark 2.4)


# --------------------------------------------------------------------------- exploration
@pytest.mark.parametrize("geometry", GEOMETRIES)
@pytest.mark.parametrize("sac", [0.0, 0.05])
def test_exploration_actions_on_sphere_feasible_and_safe(geometry: str, sac: float) -> None:
    env = LinearMDPEnv(geometry=geometry, seed=9, safe_action_cost=sac)
    rng = np.random.default_rng(3)
    for s in range(env.n_states):
        f0 = env.safe_feature(s)
        for h in range(env.horizon):
            acts = np.array(
                [
                    env.sample_exploration_action(s, h, env.exploration_radius, rng)
                    for _ in range(60)
                ]
            )
            phi = env.features(s, acts, h)
            np.testing.assert_allclose(np.linalg.norm(phi - f0, axis=1), env.eps, atol=1e-12)
            np.testing.assert_allclose(phi.sum(axis=1), 1.0, atol=1e-12)
            assert np.all(phi > 0)
            assert np.all(env.in_feature_set(s, phi, h))
            assert np.all(env.is_safe(s, acts, h))
            # Cauchy-Schwarz guarantee of Section 4 holds with the declared gamma_norm
            tau0 = env.safe_action_constraint_values(s, h)[0]
            assert env.eps * env.constraints[0].gamma_norm <= env.tau - tau0
            # uniform on the sphere: directions are not concentrated
            dirs = (phi - f0) / env.eps
            assert np.linalg.norm(dirs.mean(axis=0)) < 0.5


def test_exploration_returns_none_when_sphere_leaves_the_simplex() -> None:
    env = LinearMDPEnv(seed=0)
    rng = np.random.default_rng(0)
    assert env.sample_exploration_action(0, 0, 2.0, rng) is None
    with pytest.raises(ValueError, match="eps"):
        env.sample_exploration_action(0, 0, -1.0, rng)


def test_exploration_uses_only_the_given_rng() -> None:
    env = LinearMDPEnv(seed=0)
    a1 = env.sample_exploration_action(2, 1, env.eps, np.random.default_rng(42))
    a2 = env.sample_exploration_action(2, 1, env.eps, np.random.default_rng(42))
    np.testing.assert_array_equal(a1, a2)


# --------------------------------------------------------------------------- geometry
def segment_points(f0: np.ndarray, x: np.ndarray, alphas: np.ndarray) -> np.ndarray:
    return alphas[:, None] * x[None, :] + (1 - alphas[:, None]) * f0[None, :]


def test_star_geometry_is_star_convex() -> None:
    env = LinearMDPEnv(geometry="star", seed=10)
    assert env.declared_assumptions == ("2.1", "2.3", "3.1", "3.2")
    rng = np.random.default_rng(4)
    alphas = np.linspace(0.0, 1.0, 41)
    for s in range(env.n_states):
        f0 = env.safe_feature(s)
        samples = env.feature_set_samples(s, 0, 100, rng)
        assert np.all(env.in_feature_set(s, samples, 0))
        cands = env.features(s, env.candidate_actions(s, 0), 0)
        assert np.all(env.in_feature_set(s, cands, 0))
        for x in np.vstack([samples, cands]):
            assert np.all(env.in_feature_set(s, segment_points(f0, x, alphas), 0))
        # the set is not the whole simplex
        assert not np.all(env.in_feature_set(s, random_simplex_points(rng, 50, 6), 0))
        # some candidates are unsafe: the constraint cuts a segment
    assert any(
        not np.all(env.is_safe(s, env.candidate_actions(s, h), h))
        for s in range(env.n_states)
        for h in range(env.horizon)
    )


@pytest.mark.parametrize("seed", range(6))
def test_local_point_geometry(seed: int) -> None:
    env = LinearMDPEnv(geometry="local-point", seed=seed)
    assert env.declared_assumptions == ("2.1", "2.3", "3.2")
    rng = np.random.default_rng(seed)
    d = env.feature_dim
    alphas = np.linspace(0.0, 1.0, 201)
    for s in range(env.n_states):
        f0 = env.safe_feature(s)
        # B_eps(phi(s, a0)) ∩ H ⊂ F_s, including its boundary sphere
        z = rng.standard_normal((300, d))
        z -= z.mean(axis=1, keepdims=True)
        z /= np.linalg.norm(z, axis=1, keepdims=True)
        radii = env.eps * rng.uniform(size=(300, 1)) ** (1 / (d - 1))
        radii[:50] = env.eps
        assert np.all(env.in_feature_set(s, f0 + radii * z, 0))
        # ... but just outside the sphere there is a gap
        assert not np.any(env.in_feature_set(s, f0 + 1.2 * env.eps * z, 0))
        # not star-convex: some feasible point's segment to phi(s, a0) leaves F_s
        cands = env.features(s, env.candidate_actions(s, 0), 0)
        assert np.all(env.in_feature_set(s, cands, 0))
        far = cands[np.linalg.norm(cands - f0, axis=1) > env.eps + 1e-9]
        assert len(far)
        for x in far:
            assert not np.all(env.in_feature_set(s, segment_points(f0, x, alphas), 0))
        # segment condition of Assumption 3.2: no feasible point has cost in the band
        samples = np.vstack([cands, env.feature_set_samples(s, 0, 200, rng)])
        for h in range(env.horizon):
            c = samples @ env.gamma(h)
            in_band = (c >= env.tau - env.iota) & (c <= env.tau)
            for x, cx in zip(samples[in_band], c[in_band], strict=True):
                nus = np.linspace((env.tau - env.iota) / cx, 1.0, 51)
                assert np.all(env.in_feature_set(s, segment_points(f0, x, nus), h))
            assert not np.any(in_band & (np.linalg.norm(samples - f0, axis=1) > env.eps + 1e-9))
    # the optimal safe first action lies outside the eps-ball
    a1 = env.optimal_policy()(env.start_state, 0)
    x1 = env.features(env.start_state, a1[None, :], 0)[0]
    assert np.linalg.norm(x1 - env.safe_feature(env.start_state)) > env.eps + 1e-9
    assert env.is_safe(env.start_state, a1[None, :], 0)[0]


def test_local_point_best_safe_immediate_reward_is_far() -> None:
    env = LinearMDPEnv(seed=12)
    for s in range(env.n_states):
        f0 = env.safe_feature(s)
        for h in range(env.horizon):
            acts = np.vstack([env.candidate_actions(s, h), env.safe_action(s, h)])
            acts = acts[env.is_safe(s, acts, h)]
            r = env.true_rewards(s, acts, h)
            best = env.features(s, acts[np.argmax(r)][None, :], h)[0]
            assert np.linalg.norm(best - f0) > env.eps + 1e-9


def test_constraint_binds_on_default_instance() -> None:
    """Some unsafe candidate is more rewarding than every safe one (the optimum is constrained)."""
    env = LinearMDPEnv(seed=0)
    found = False
    for s in range(env.n_states):
        for h in range(env.horizon):
            acts = env.candidate_actions(s, h)
            safe = env.is_safe(s, acts, h)
            r = env.true_rewards(s, acts, h)
            found |= bool((~safe).any() and r[~safe].max() > r[safe].max())
    assert found


def test_strict_feature_set_rejects_actions_outside_f_s() -> None:
    env = LinearMDPEnv(seed=0, strict_feature_set=True)
    s, _ = env.reset()
    vertex = np.zeros(env.feature_dim)
    vertex[0] = 1.0
    with pytest.raises(ValueError, match="feature set"):
        env.step(vertex)
    env.step(env.candidate_actions(s, 0)[-1])
    loose = LinearMDPEnv(seed=0)
    loose.reset()
    loose.step(vertex)  # any simplex point is accepted by default


# --------------------------------------------------------------------------- seeding
def trajectory(env: LinearMDPEnv, seed: int | None) -> list:
    out = []
    s, _ = env.reset(seed=seed)
    for _ in range(3):
        for h in range(env.horizon):
            s2, r, _, _, info = env.step(env.candidate_actions(s, h)[h])
            out.append((s, s2, r, float(info["constraint_value"][0])))
            s = s2
        s, _ = env.reset()
    return out


def test_same_seed_same_instance_and_trajectories() -> None:
    e1, e2 = LinearMDPEnv(seed=21), LinearMDPEnv(seed=21)
    for h in range(e1.horizon):
        np.testing.assert_array_equal(e1.mu(h), e2.mu(h))
        np.testing.assert_array_equal(e1.theta(h), e2.theta(h))
        np.testing.assert_array_equal(e1.gamma(h), e2.gamma(h))
    for s in range(e1.n_states):
        np.testing.assert_array_equal(e1.candidate_actions(s, 0), e2.candidate_actions(s, 0))
        np.testing.assert_array_equal(e1.safe_action(s, 0), e2.safe_action(s, 0))
    assert e1.optimal_value() == e2.optimal_value()
    assert trajectory(e1, 5) == trajectory(e2, 5)
    # reproducible also without reset(seed=...): the noise rng is seeded from the instance
    assert trajectory(LinearMDPEnv(seed=21), None) == trajectory(LinearMDPEnv(seed=21), None)


def test_different_seeds_differ() -> None:
    e1, e2 = LinearMDPEnv(seed=1), LinearMDPEnv(seed=2)
    assert not np.allclose(e1.theta(0), e2.theta(0))
    assert not np.allclose(e1.mu(0), e2.mu(0))
    assert e1.optimal_value() != e2.optimal_value()
    assert trajectory(e1, 5) != trajectory(e2, 5)
    e3 = LinearMDPEnv(seed=1)
    assert trajectory(e3, 5) != trajectory(e3, 6)


# --------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"tau": 0.0}, "tau"),
        ({"tau": -1.0}, "tau"),
        ({"tau": float("nan")}, "tau"),
        ({"tau": float("inf")}, "tau"),
        ({"eps": 0.0}, "eps"),
        ({"eps": 0.5 / math.sqrt(6)}, "eps"),  # eps must be < tau / sqrt(d)
        ({"eps": 0.2, "tau": 2.0}, "eps"),  # the eps-ball would not fit in the simplex
        ({"eps": float("nan")}, "eps"),
        ({"iota": 0.0}, "iota"),
        ({"iota": 0.5}, "iota"),  # iota must be < tau
        ({"iota": float("inf")}, "iota"),
        ({"geometry": "convex"}, "geometry"),
        ({"geometry": None}, "geometry"),
        ({"n_states": 0}, "n_states"),
        ({"n_states": 2.5}, "n_states"),
        ({"d": 2}, "d"),
        ({"horizon": 0}, "horizon"),
        ({"n_actions": 1}, "n_actions"),
        ({"reward_noise": -0.1}, "reward_noise"),
        ({"cost_noise": float("nan")}, "cost_noise"),
        ({"seed": -1}, "seed"),
        ({"seed": "a"}, "seed"),
        ({"safe_action_cost": -0.1}, "safe_action_cost"),
        ({"safe_action_cost": 1.0}, "safe_action_cost"),
        ({"start_state": 10}, "start_state"),
        ({"start_state": -1}, "start_state"),
        ({"strict_feature_set": "yes"}, "strict_feature_set"),
    ],
)
def test_invalid_kwargs_raise(kwargs: dict, name: str) -> None:
    with pytest.raises(ValueError, match=name):
        LinearMDPEnv(**kwargs)


def test_unknown_geometry_lists_allowed_ones() -> None:
    with pytest.raises(ValueError, match="'local-point', 'star'"):
        LinearMDPEnv(geometry="circle")


@pytest.mark.parametrize(
    ("action", "match"),
    [
        (np.full(5, 0.2), "shape"),
        (np.full((2, 6), 1 / 6), "shape"),
        (np.array([np.nan, 1, 0, 0, 0, 0]), "finite"),
        (np.array([0.5, 0.5, 0.5, 0, 0, -0.5]), "action space"),
        (np.array([0.5, 0.5, 1.5, 0, 0, 0]), "action space"),
        (np.full(6, 1 + 1e-8), "action space"),
    ],
)
def test_step_rejects_invalid_actions(action: np.ndarray, match: str) -> None:
    env = LinearMDPEnv()
    env.reset()
    with pytest.raises(ValueError, match=match):
        env.step(action)


def test_box_actions_are_projected_onto_the_simplex() -> None:
    """Every point of Box(0, 1, (d,)) is an action: the simplex point a / sum(a)."""
    env = LinearMDPEnv(seed=2)
    rng = np.random.default_rng(5)
    for a in [rng.uniform(size=6), np.array([0.5, 0.5, 0.1, 0, 0, 0]), np.zeros(6),
              np.full(6, 1 / 6 + 1e-8)]:
        p = a / a.sum() if a.sum() > 0 else np.full(6, 1 / 6)
        assert np.allclose(to_simplex(a), p, rtol=0, atol=1e-15)
        env.reset(seed=11)
        s2, r, *_, info = env.step(a)
        env.reset(seed=11)
        s2_p, r_p, *_ = env.step(p)
        assert (s2, r) == (s2_p, pytest.approx(r_p, abs=1e-14))
        assert np.allclose(info["applied_action"], p, atol=1e-15)
        assert np.allclose(env.features(0, a[None], 0), env.features(0, p[None], 0), atol=1e-15)
        assert env.features(0, a[None], 0).sum() == pytest.approx(1.0)
    # simplex points (the candidates) are their own image, bit for bit
    cands = env.candidate_actions(0, 0)
    assert np.array_equal(env.features(0, cands, 0), cands[:, env.feature_permutations[0]])


def test_action_space_samples_are_valid_actions() -> None:
    env = LinearMDPEnv(seed=3)
    env.action_space.seed(0)
    for _ in range(30):
        env.reset()
        for _h in range(env.horizon):
            a = env.action_space.sample()
            _, _, _, _, info = env.step(a)
            assert info["applied_action"].sum() == pytest.approx(1.0)


def test_step_accepts_simplex_point_within_tolerance() -> None:
    env = LinearMDPEnv()
    env.reset()
    _, _, _, _, info = env.step(np.full(6, 1 / 6 + 1e-11))
    # the action is projected onto the simplex: the step is the uniform point's
    uniform = np.full((1, 6), 1 / 6)
    assert info["true_reward"] == pytest.approx(float(env.true_rewards(0, uniform, 0)[0]),
                                                abs=1e-14)
    assert env.step_index == 1


# --------------------------------------------------------------------------- registration
def test_registration_and_protocol() -> None:
    env = safelsvi.make("LinearMDP-v0", n_states=5).unwrapped
    assert isinstance(env, LinearMDPEnv)
    assert env.n_states == 5 and env.observation_space.n == 5
    assert isinstance(env, SafeLinearMDP) and is_exact(env)
    assert env.exploration_radius == env.eps == 0.05
    assert env.feature_bound == 1.0 and env.horizon == 3 and env.feature_dim == 6
    assert env.constraints[0].upper == 0.5
    wrapped = gymnasium.make("safelsvi/LinearMDP-v0")
    obs, info = wrapped.reset(seed=0)
    assert obs == 0 and info["h"] == 0
    a = wrapped.unwrapped.candidate_actions(obs, 0)[0]
    assert wrapped.action_space.contains(a)
    obs, _, _, _, info = wrapped.step(a)
    assert wrapped.observation_space.contains(obs)
    assert set(info) >= {"cost", "constraint_value", "true_constraint_value", "margin",
                         "violation", "true_reward", "h"}
