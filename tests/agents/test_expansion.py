"""safe_set_expansion: line 13 steered toward the best plausibly safe candidate, inside the
same estimated safe set (planner.choose against a per-state loop)."""

from __future__ import annotations

import os

import numpy as np
import pytest

from safelsvi.agents import NCSLSVI, HyperparameterError, train
from safelsvi.agents.planner import Params, choose, evaluate
from safelsvi.envs.linear_mdp import LinearMDPEnv
from safelsvi.envs.merge import MergeEnv

FAST = {"beta_2_form": "logdet", "lam": 0.05}


def _slow_target(q, adm, x, valid, upper, lower, p, estimated=False):
    """Expansion's target for one state, written out: the plausibly safe candidate outside
    the safe set of largest Q (None if there is none), and its Q; with ``estimated``, only
    among those whose point estimate is within the bounds."""
    g = p.g_inverse
    target, q_target = None, -np.inf
    for i in range(len(q)):
        w = p.beta_2 * np.sqrt(x[i] @ g @ x[i])
        pred = x[i] @ p.gamma
        plausible = all(pred[j] - w <= upper[j] and pred[j] + w >= lower[j]
                        for j in range(len(upper)))
        if estimated:
            plausible = plausible and all(lower[j] <= pred[j] <= upper[j]
                                          for j in range(len(upper)))
        if valid[i] and not adm[i] and plausible and q[i] > q_target:
            target, q_target = i, q[i]
    return target, q_target


def _slow_choice(q, adm, phi, valid, upper, lower, p, estimated=False):
    """The rule of planner.choose written out for one state, candidate by candidate."""
    n = len(q)
    best = max((i for i in range(n) if adm[i]), key=lambda i: q[i])
    x = [phi[i] - phi[0] for i in range(n)]
    g = p.g_inverse
    target, q_target = _slow_target(q, adm, x, valid, upper, lower, p, estimated)
    if target is None or q_target <= q[best]:
        return best
    info = {i: float(x[i] @ g @ x[target]) ** 2 / (1.0 + float(x[i] @ g @ x[i]))
            for i in range(n) if adm[i]}
    expander = max(info, key=lambda i: (info[i], -i))
    return expander if info[expander] > 0.0 else best


@pytest.mark.parametrize("estimated", [False, True])
def test_choose_matches_the_per_state_loop_and_stays_in_the_safe_set(estimated):
    rng = np.random.default_rng(0)
    d, n, m, states = 4, 9, 1, 200
    expanded = 0
    for _ in range(5):
        a = rng.normal(size=(d, d))
        p = Params(w=rng.normal(size=d), q_inverse=np.eye(d) * 0.5,
                   gamma=rng.normal(size=(d, m)) * 0.3, g_inverse=a @ a.T * 0.2,
                   beta_2=0.4)
        phi = rng.normal(size=(states, n, d))
        valid = rng.random((states, n)) < 0.9
        valid[:, 0] = True
        upper = np.full((states, m), 0.5) + rng.random((states, m))
        lower = np.full((states, m), -np.inf)
        q, adm = evaluate(phi, valid, upper, lower, p, 0.3, 0.1, 3, True)
        fast = choose(q, adm, phi, valid, upper, lower, p, True, estimated)
        plain = choose(q, adm, phi, valid, upper, lower, p, False)
        assert np.array_equal(plain, np.argmax(np.where(adm, q, -np.inf), axis=1))
        for s in range(states):
            assert fast[s] == _slow_choice(q[s], adm[s], phi[s], valid[s], upper[s],
                                           lower[s], p, estimated)
            assert adm[s, fast[s]]  # never outside A^k_h(s) ∪ {a0}
        expanded += int(np.sum(fast != plain))
    assert expanded > 50  # the rule does fire on these batches


@pytest.mark.parametrize("geometry", ["local-point", "star"])
def test_runs_with_expansion_have_no_violation_under_the_debug_event(geometry, monkeypatch):
    monkeypatch.setenv("SAFELSVI_DEBUG_SAFETY", "1")
    kw = {"geometry": geometry, "n_states": 5, "seed": 2}
    on = train(LinearMDPEnv(**kw), "ncs-lsvi", 300, seed=1, k_prime=30,
               safe_set_expansion=True, update_schedule="doubling", **FAST)
    off = train(LinearMDPEnv(**kw), "ncs-lsvi", 300, seed=1, k_prime=30,
                update_schedule="doubling", **FAST)
    assert on.total_violations == 0 and off.total_violations == 0
    assert np.array_equal(on["regret"][:30], off["regret"][:30])  # phase 1 is untouched
    assert not np.array_equal(on["regret"], off["regret"])  # line 13 changed in phase 2
    assert os.environ["SAFELSVI_DEBUG_SAFETY"] == "1"


def test_continuous_states_take_the_same_rule():
    rec = train(MergeEnv(grid_step=0.5), "ncs-lsvi", 8, seed=0, k_prime=3,
                safe_set_expansion=True, **FAST)
    assert rec.total_violations == 0 and rec.config["safe_set_expansion"] is True


def test_bad_value_is_one_line():
    with pytest.raises(HyperparameterError, match="safe_set_expansion must be true or false, "
                                                  "got 'yes'"):
        NCSLSVI(LinearMDPEnv(), k_prime=1, safe_set_expansion="yes")


# ------------------------------------------------ expansion_step="sphere": D^eps(s) steps
def _slow_probe(q, adm, phi, valid, upper, lower, p, radius, estimated=False):
    """sphere_probe for one state, written out: the target of choose, every admitted
    candidate's Sherman-Morrison reduction of its width, and the reduction of the point of
    norm ``radius`` along (Lambda + r^2 I)^-1 x_t."""
    n, g = len(q), p.g_inverse
    x = [phi[i] - phi[0] for i in range(n)]
    best_q = max(q[i] for i in range(n) if adm[i])
    target, q_target = _slow_target(q, adm, x, valid, upper, lower, p, estimated)
    if target is None or q_target <= best_q:
        return False, None, None
    xt = x[target]
    helper = max(float(x[i] @ g @ xt) ** 2 / (1.0 + float(x[i] @ g @ x[i]))
                 for i in range(n) if adm[i])
    u = np.linalg.inv(np.linalg.inv(g) + radius**2 * np.eye(len(xt))) @ xt
    y = radius * u / np.linalg.norm(u)
    sphere = float(y @ g @ xt) ** 2 / (1.0 + float(y @ g @ y))
    return bool(radius > 0 and sphere > helper), u, xt


@pytest.mark.parametrize("estimated", [False, True])
def test_sphere_probe_matches_the_per_state_loop_and_its_direction_is_the_best(estimated):
    from safelsvi.agents.planner import sphere_probe
    rng = np.random.default_rng(3)
    d, n, m, states = 4, 9, 1, 150
    fired = 0
    for _ in range(4):
        a = rng.normal(size=(d, d))
        p = Params(w=rng.normal(size=d), q_inverse=np.eye(d) * 0.5,
                   gamma=rng.normal(size=(d, m)) * 0.3, g_inverse=a @ a.T * 0.2, beta_2=0.4)
        phi = rng.normal(size=(states, n, d))
        valid = np.ones((states, n), dtype=bool)
        upper = np.full((states, m), 0.5) + rng.random((states, m))
        lower = np.full((states, m), -np.inf)
        radius = rng.uniform(0.0, 2.0, size=states)
        q, adm = evaluate(phi, valid, upper, lower, p, 0.3, 0.1, 3, True)
        probe, direction = sphere_probe(q, adm, phi, valid, upper, lower, p, radius,
                                        estimated)
        for s in range(states):
            want, u, xt = _slow_probe(q[s], adm[s], phi[s], valid[s], upper[s], lower[s],
                                      p, radius[s], estimated)
            assert probe[s] == want
            if want:
                assert np.allclose(direction[s], u)
                # no point of the same norm shrinks the target's width more
                g = p.g_inverse

                def red(y, g=g, xt=xt):
                    return float(y @ g @ xt) ** 2 / (1.0 + float(y @ g @ y))
                y = radius[s] * u / np.linalg.norm(u)
                for v in rng.normal(size=(50, d)):
                    assert red(y) >= red(radius[s] * v / np.linalg.norm(v)) - 1e-12
        fired += int(probe.sum())
    assert fired > 20  # the rule does step on the sphere on these batches


def _sphere_run(episodes):
    """A small LinearMDP-v0 and an NCS-LSVI with sphere expansion (K' = 30, 2^k), reset."""
    from safelsvi.agents import make_agent
    env = LinearMDPEnv(n_states=5, seed=2)
    agent = make_agent(env, "ncs-lsvi", episodes=episodes, rng=np.random.default_rng(1),
                       k_prime=30, safe_set_expansion=True, expansion_step="sphere",
                       update_schedule="doubling", **FAST)
    env.reset(seed=4)
    return env, agent


def test_sphere_steps_keep_every_run_safe_and_the_regret_is_the_played_policy(monkeypatch):
    monkeypatch.setenv("SAFELSVI_DEBUG_SAFETY", "1")
    env, agent = _sphere_run(400)
    probes = 0
    for _ in range(400):
        played = None
        if agent.k >= 30:  # pi_k as episode k plays it, and its exact value
            agent.plan_if_due()
            table = agent._greedy_table()[1]
            played = env.policy_value(agent.greedy_policy())
            # the table played: candidates, or points of D^eps(s) (norm <= eps from a0)
            for h in range(env.horizon):
                for s in range(env.n_states):
                    a = table[h, s]
                    if not np.any(np.all(np.isclose(env.candidate_actions(s, h), a), axis=1)):
                        probes += 1
                        x = env.features(s, a[None], h) - env.features(
                            s, env.safe_action(s, h)[None], h)
                        assert np.linalg.norm(x) <= agent.epsilon + 1e-12
        row = agent.run_episode(env)
        assert row["violations"] == 0 and row["unsafe_in_safe_set"] == 0
        if played is not None:  # the regret recorded is V* - V of the table played
            assert row["policy_value"] == pytest.approx(played, abs=1e-12)
    assert probes > 0


def test_sphere_steps_need_a_finite_state_space():
    with pytest.raises(HyperparameterError, match="expansion_step='sphere' needs a finite"):
        NCSLSVI(MergeEnv(grid_step=0.5), k_prime=1, safe_set_expansion=True,
                expansion_step="sphere")
    with pytest.raises(HyperparameterError, match="expansion_step must be one of"):
        NCSLSVI(LinearMDPEnv(), k_prime=1, expansion_step="both")


# ------------------------------------------------ expansion_budget: c sqrt(j) episodes
def _steps_on_sphere(env, table):
    """Whether the table played has an action outside the candidate set somewhere: a step
    on D^eps(s)."""
    return any(not np.any(np.all(np.isclose(env.candidate_actions(s, h), table[h, s]),
                                 axis=1))
               for h in range(env.horizon) for s in range(env.n_states))


def test_expansion_budget_spends_c_sqrt_j_episodes_and_records_the_played_policy(monkeypatch):
    monkeypatch.setenv("SAFELSVI_DEBUG_SAFETY", "1")
    from safelsvi.agents import make_agent
    c, k_prime, episodes = 2.0, 30, 400
    env = LinearMDPEnv(n_states=5, seed=2)
    agent = make_agent(env, "ncs-lsvi", episodes=episodes, rng=np.random.default_rng(1),
                       k_prime=k_prime, safe_set_expansion=True, expansion_step="sphere",
                       expansion_budget=c, update_schedule="doubling", **FAST)
    env.reset(seed=4)
    spent, probing_episodes, off_probes = 0, 0, 0
    for _ in range(episodes):
        played = None
        if agent.k >= k_prime:
            j = agent.k - k_prime + 1
            on = spent < c * np.sqrt(j)  # the rule, written out
            spent += int(on)
            agent.plan_if_due()
            assert agent.expansion_episodes == spent
            table = agent._greedy_table()[1]
            played = env.policy_value(agent.greedy_policy())
            probe = _steps_on_sphere(env, table)
            probing_episodes += int(probe and on)
            off_probes += int(probe and not on)
        row = agent.run_episode(env)
        assert row["violations"] == 0 and row["unsafe_in_safe_set"] == 0
        if played is not None:
            assert row["policy_value"] == pytest.approx(played, abs=1e-12)
    assert agent.expansion_episodes == spent <= c * np.sqrt(episodes - k_prime) + 1
    assert probing_episodes > 0 and off_probes == 0  # no D^eps(s) step outside the budget


def test_an_unreachable_budget_is_no_budget_and_a_small_one_changes_phase_2_only():
    kw = dict(k_prime=30, safe_set_expansion=True, update_schedule="doubling", **FAST)
    env = {"geometry": "local-point", "n_states": 5, "seed": 2}
    free = train(LinearMDPEnv(**env), "ncs-lsvi", 300, seed=1, **kw)
    large = train(LinearMDPEnv(**env), "ncs-lsvi", 300, seed=1, expansion_budget=1e9, **kw)
    small = train(LinearMDPEnv(**env), "ncs-lsvi", 300, seed=1, expansion_budget=0.5, **kw)
    assert np.array_equal(free["regret"], large["regret"])
    assert np.array_equal(free["regret"][:30], small["regret"][:30])
    assert not np.array_equal(free["regret"], small["regret"])
    assert small.total_violations == 0


def test_expansion_budget_bad_values_are_one_line():
    with pytest.raises(HyperparameterError, match="expansion_budget needs safe_set_expansion"):
        NCSLSVI(LinearMDPEnv(), k_prime=1, expansion_budget=3.0)
    with pytest.raises(HyperparameterError, match="expansion_budget"):
        NCSLSVI(LinearMDPEnv(), k_prime=1, safe_set_expansion=True, expansion_budget=-1.0)


# ------------------------------------- expansion_patience: P episodes after the last growth
@pytest.mark.parametrize("budget", [None, 0.5])
def test_expansion_patience_stops_p_episodes_after_the_safe_set_last_grew(monkeypatch, budget):
    monkeypatch.setenv("SAFELSVI_DEBUG_SAFETY", "1")
    from safelsvi.agents import make_agent
    patience, k_prime, episodes = 3, 30, 300
    env = LinearMDPEnv(n_states=5, seed=2)
    agent = make_agent(env, "ncs-lsvi", episodes=episodes, rng=np.random.default_rng(1),
                       k_prime=k_prime, safe_set_expansion=True, expansion_step="sphere",
                       expansion_patience=patience, expansion_budget=budget,
                       update_schedule="doubling", **FAST)
    env.reset(seed=4)
    ever: set[tuple[int, int, int]] = set()
    since, spent, growths, probing_episodes, off_probes = 0, 0, 0, 0, 0
    for _ in range(episodes):
        played = None
        if agent.k >= k_prime:
            agent.plan_if_due()
            # the rule, written out: A^k_h(s) of every (h, s) through estimated_safe_set
            now = {(h, s, i) for h in range(env.horizon) for s in range(env.n_states)
                   for i, ok in enumerate(agent.estimated_safe_set(
                       s, h, env.candidate_actions(s, h))) if ok}
            if now - ever:
                since, growths = 0, growths + 1
                ever |= now
            # both limits must allow an episode; one the budget blocks spends no patience
            j = agent.k - k_prime + 1
            on = since < patience and (budget is None or spent < budget * np.sqrt(j))
            since, spent = since + int(on), spent + int(on)
            assert agent.expansion_episodes == spent and agent.safe_set_growths == growths
            table = agent._greedy_table()[1]
            played = env.policy_value(agent.greedy_policy())
            probe = _steps_on_sphere(env, table)
            probing_episodes += int(probe and on)
            off_probes += int(probe and not on)
        row = agent.run_episode(env)
        assert row["violations"] == 0 and row["unsafe_in_safe_set"] == 0
        if played is not None:
            assert row["policy_value"] == pytest.approx(played, abs=1e-12)
    assert growths > 1  # the count was reset by a later growth, not only at the start
    assert spent <= patience * (1 + growths) < episodes - k_prime  # it stopped, and resumed
    assert probing_episodes > 0 and off_probes == 0  # no D^eps(s) step while it is off


def test_an_unreachable_patience_is_none_and_a_short_one_changes_phase_2_only():
    kw = dict(k_prime=30, safe_set_expansion=True, update_schedule="doubling", **FAST)
    env = {"geometry": "local-point", "n_states": 5, "seed": 2}
    free = train(LinearMDPEnv(**env), "ncs-lsvi", 300, seed=1, **kw)
    long = train(LinearMDPEnv(**env), "ncs-lsvi", 300, seed=1, expansion_patience=10**9, **kw)
    short = train(LinearMDPEnv(**env), "ncs-lsvi", 300, seed=1, expansion_patience=1, **kw)
    assert np.array_equal(free["regret"], long["regret"])
    assert np.array_equal(free["regret"][:30], short["regret"][:30])
    assert not np.array_equal(free["regret"], short["regret"])
    assert short.total_violations == 0


def test_expansion_patience_bad_values_are_one_line():
    with pytest.raises(HyperparameterError, match="expansion_patience needs safe_set_expansion"):
        NCSLSVI(LinearMDPEnv(), k_prime=1, expansion_patience=3)
    with pytest.raises(HyperparameterError, match="expansion_patience must be an integer >= 1"):
        NCSLSVI(LinearMDPEnv(), k_prime=1, safe_set_expansion=True, expansion_patience=0)
    with pytest.raises(HyperparameterError, match="expansion_patience needs a finite state"):
        NCSLSVI(MergeEnv(), k_prime=1, safe_set_expansion=True, expansion_patience=5)


# --------------------------- expansion_target="estimated": only candidates the data could admit
def test_estimated_targets_are_fewer_and_runs_stay_safe(monkeypatch):
    monkeypatch.setenv("SAFELSVI_DEBUG_SAFETY", "1")
    rng = np.random.default_rng(5)
    d, n, m, states = 4, 9, 1, 300
    a = rng.normal(size=(d, d))
    p = Params(w=rng.normal(size=d), q_inverse=np.eye(d) * 0.5,
               gamma=rng.normal(size=(d, m)) * 0.3, g_inverse=a @ a.T * 0.2, beta_2=0.4)
    phi = rng.normal(size=(states, n, d))
    valid = np.ones((states, n), dtype=bool)
    upper = np.full((states, m), 0.1) + 0.1 * rng.random((states, m))  # tight: some
    lower = np.full((states, m), -np.inf)  # plausible targets are predicted unsafe
    q, adm = evaluate(phi, valid, upper, lower, p, 0.3, 0.1, 3, True)
    plain = choose(q, adm, phi, valid, upper, lower, p, False)
    wide = choose(q, adm, phi, valid, upper, lower, p, True) != plain
    narrow = choose(q, adm, phi, valid, upper, lower, p, True, True) != plain
    # a target predicted outside the bounds is no longer chased; some states still expand
    assert narrow.sum() < wide.sum() and narrow.sum() > 0
    kw = dict(k_prime=30, safe_set_expansion=True, expansion_step="sphere",
              update_schedule="doubling", **FAST)
    env = {"geometry": "local-point", "n_states": 5, "seed": 2}
    both = train(LinearMDPEnv(**env), "ncs-lsvi", 300, seed=1, **kw)
    est = train(LinearMDPEnv(**env), "ncs-lsvi", 300, seed=1, expansion_target="estimated",
                **kw)
    assert np.array_equal(both["regret"][:30], est["regret"][:30])
    assert not np.array_equal(both["regret"], est["regret"])
    assert est.total_violations == 0 and est["unsafe_in_safe_set"].sum() == 0
    with pytest.raises(HyperparameterError, match="expansion_target needs safe_set_expansion"):
        NCSLSVI(LinearMDPEnv(), k_prime=1, expansion_target="estimated")
    with pytest.raises(HyperparameterError, match="expansion_target must be one of"):
        NCSLSVI(LinearMDPEnv(), k_prime=1, safe_set_expansion=True, expansion_target="mean")


def test_estimated_targets_with_two_sided_bounds_match_the_per_state_loop():
    """Two constraints with finite bounds on both sides: the point estimate must be within
    [lower, upper] for every constraint (the loop of _slow_target)."""
    rng = np.random.default_rng(11)
    d, n, m, states = 4, 9, 2, 400
    differ = 0
    for _ in range(3):
        a = rng.normal(size=(d, d))
        p = Params(w=rng.normal(size=d), q_inverse=np.eye(d) * 0.5,
                   gamma=rng.normal(size=(d, m)) * 0.3, g_inverse=a @ a.T * 0.05, beta_2=0.4)
        phi = rng.normal(size=(states, n, d))
        valid = np.ones((states, n), dtype=bool)
        upper = 0.5 + 0.5 * rng.random((states, m))
        lower = -0.5 - 0.5 * rng.random((states, m))
        q, adm = evaluate(phi, valid, upper, lower, p, 0.3, 0.1, 3, True, one_sided=False)
        for estimated in (False, True):
            fast = choose(q, adm, phi, valid, upper, lower, p, True, estimated)
            for s in range(states):
                assert fast[s] == _slow_choice(q[s], adm[s], phi[s], valid[s], upper[s],
                                               lower[s], p, estimated)
        differ += int(np.sum(choose(q, adm, phi, valid, upper, lower, p, True, True)
                             != choose(q, adm, phi, valid, upper, lower, p, True, False)))
    assert differ > 10  # the estimated rule does choose differently on these batches


# ----------------- expansion_target="reachable": only targets the episodes left could admit
def _slow_reachable(x, pred, adm, upper, lower, p, m, radius=None):
    """planner.reachable for one state, written out with explicit inverses: t is reachable
    if m copies of some probe row y (an admitted candidate's x_a, or the sphere point
    r u / ||u||, u = (Lambda + m r^2 I)^-1 x_t) added to Lambda^gamma bring beta_2 ||x_t||
    to within its margin to every bound."""
    lam = np.linalg.inv(p.g_inverse)
    out = []
    for t in range(len(x)):
        margin = min(min(upper[j] - pred[t][j], pred[t][j] - lower[j])
                     for j in range(len(upper)))
        rows = [x[a] for a in range(len(x)) if adm[a]]
        if radius is not None and radius > 0:
            u = np.linalg.solve(lam + m * radius ** 2 * np.eye(len(x[t])), x[t])
            if np.linalg.norm(u) > 0:
                rows.append(radius * u / np.linalg.norm(u))
        widths = [p.beta_2 * np.sqrt(x[t] @ np.linalg.inv(lam + m * np.outer(y, y)) @ x[t])
                  for y in rows]
        out.append(margin >= 0 and min(widths, default=np.inf) <= margin)
    return np.array(out)


def _batch(rng, states, n, d, m, two_sided):
    a = rng.normal(size=(d, d))
    p = Params(w=rng.normal(size=d), q_inverse=np.eye(d) * 0.5,
               gamma=rng.normal(size=(d, m)) * 0.3, g_inverse=a @ a.T * 0.2 + 0.05 * np.eye(d),
               beta_2=0.4)
    phi = rng.normal(size=(states, n, d))
    valid = np.ones((states, n), dtype=bool)
    upper = 0.3 + 0.5 * rng.random((states, m))
    lower = -0.3 - 0.5 * rng.random((states, m)) if two_sided else np.full((states, m), -np.inf)
    return p, phi, valid, upper, lower


@pytest.mark.parametrize("two_sided", [False, True])
def test_reachable_matches_explicit_inverses(two_sided):
    from safelsvi.agents.planner import Reach, reachable
    rng = np.random.default_rng(21)
    d, n, m, states = 4, 7, 2 if two_sided else 1, 60
    counts = []
    for remaining in (0, 3, 40, 2000):
        p, phi, valid, upper, lower = _batch(rng, states, n, d, m, two_sided)
        _, adm = evaluate(phi, valid, upper, lower, p, 0.3, 0.1, 3, True,
                          one_sided=not two_sided)
        x = phi - phi[:, :1, :]
        pred = x @ p.gamma
        radius = rng.uniform(0.0, 1.5, size=states)
        for r in (None, radius):
            fast = reachable(x, pred, adm, upper, lower, p, Reach(remaining, r))
            for s in range(states):
                slow = _slow_reachable(x[s], pred[s], adm[s], upper[s], lower[s], p,
                                       remaining, None if r is None else r[s])
                assert np.array_equal(fast[s], slow), (remaining, s)
            counts.append(int(fast[:, 1:].sum()))
    assert len(set(counts)) > 3  # the answers do depend on m and on the sphere


def test_reachable_sphere_point_is_the_best_repeated_point_of_its_norm():
    """m repeats of r u / ||u||, u = (Lambda + m r^2 I)^-1 x_t, leave x_t's width no larger
    than m repeats of any other point of norm r (random directions, explicit inverses)."""
    rng = np.random.default_rng(24)
    d = 5
    for _ in range(20):
        a = rng.normal(size=(d, d))
        lam = a @ a.T + 0.1 * np.eye(d)
        xt, r, m = rng.normal(size=d), rng.uniform(0.1, 2.0), int(rng.integers(1, 500))

        def left(y, lam=lam, xt=xt, m=m):
            return float(xt @ np.linalg.inv(lam + m * np.outer(y, y)) @ xt)
        u = np.linalg.solve(lam + m * r ** 2 * np.eye(d), xt)
        best = left(r * u / np.linalg.norm(u))
        one = np.linalg.solve(lam + r ** 2 * np.eye(d), xt)  # the one-probe direction
        assert best <= left(r * one / np.linalg.norm(one)) + 1e-12
        for v in rng.normal(size=(100, d)):
            assert best <= left(r * v / np.linalg.norm(v)) + 1e-12


def test_reachable_at_no_episode_left_is_the_safe_set_test_and_grows_with_m():
    """With m = 0 a candidate is reachable exactly when A^k_h(s)'s test admits it now; more
    episodes left never make a target unreachable."""
    from safelsvi.agents.planner import Reach, reachable
    rng = np.random.default_rng(22)
    for two_sided in (False, True):
        p, phi, valid, upper, lower = _batch(rng, 200, 8, 5, 2, two_sided)
        _, adm = evaluate(phi, valid, upper, lower, p, 0.3, 0.1, 3, True,
                          one_sided=not two_sided)
        x = phi - phi[:, :1, :]
        pred = x @ p.gamma
        now = reachable(x, pred, adm, upper, lower, p, Reach(0))
        assert np.array_equal(now[:, 1:], adm[:, 1:])
        radius = np.full(200, 0.5)
        last = now
        for remaining in (1, 10, 100, 10_000):
            more = reachable(x, pred, adm, upper, lower, p, Reach(remaining, radius))
            assert np.all(more | ~last)  # last implies more
            last = more
        assert last.sum() > now.sum()


def test_reachable_targets_match_the_per_state_loop():
    """choose and sphere_probe with a Reach aim at the best estimated candidate that is
    reachable (the loop of _slow_target with _slow_reachable), the same target for both."""
    from safelsvi.agents.planner import Reach, sphere_probe
    rng = np.random.default_rng(23)
    d, n, m, states = 4, 9, 1, 200
    differ = 0
    for remaining in (5, 200):
        p, phi, valid, upper, lower = _batch(rng, states, n, d, m, False)
        q, adm = evaluate(phi, valid, upper, lower, p, 0.3, 0.1, 3, True, one_sided=True)
        radius = rng.uniform(0.0, 1.0, size=states)
        x = phi - phi[:, :1, :]
        pred = x @ p.gamma
        reach = Reach(remaining, radius)
        fast = choose(q, adm, phi, valid, upper, lower, p, True, True, reach)
        probe, _ = sphere_probe(q, adm, phi, valid, upper, lower, p, radius, True, reach)
        for s in range(states):
            ok = _slow_reachable(x[s], pred[s], adm[s], upper[s], lower[s], p, remaining,
                                 radius[s])
            # the loop's target among the reachable ones: unreachable ones made invalid
            want = _slow_choice(q[s], adm[s], phi[s], valid[s] & (ok | adm[s]), upper[s],
                                lower[s], p, True)
            assert fast[s] == want and adm[s, fast[s]]
            want_probe, _, _ = _slow_probe(q[s], adm[s], phi[s], valid[s] & (ok | adm[s]),
                                           upper[s], lower[s], p, radius[s], True)
            assert probe[s] == want_probe
        differ += int(np.sum(fast != choose(q, adm, phi, valid, upper, lower, p, True, True)))
    assert differ > 5  # reachability does change the choice on these batches


def test_shared_targets_and_reachable_at_plausible_states_change_no_bit():
    """The agent computes expansion_targets once for line 13 and the sphere probes (the
    ``target=`` of choose and sphere_probe), and reachable only at states with a plausible
    target: every index, probe, direction and reachable flag is bit for bit the one of the
    whole batch, per-state counts and radii included."""
    from safelsvi.agents.planner import (
        Reach,
        _reachable_where,
        expansion_targets,
        reachable,
        sphere_probe,
    )
    rng = np.random.default_rng(29)
    d, n, m, states = 5, 11, 2, 300
    skipped = 0
    for two_sided in (False, True):
        p, phi, valid, upper, lower = _batch(rng, states, n, d, m, two_sided)
        q, adm = evaluate(phi, valid, upper, lower, p, 0.3, 0.1, 3, True,
                          one_sided=not two_sided)
        x = phi - phi[:, :1, :]
        pred = x @ p.gamma
        radius = rng.uniform(0.0, 1.0, size=states)
        for remaining in (3, rng.uniform(0.0, 300.0, size=states)):
            reach = Reach(remaining, radius)
            plausible = valid & ~adm & (rng.random((states, n)) < 0.05)
            where = _reachable_where(plausible, x, pred, adm, upper, lower, p, reach,
                                     x @ p.g_inverse)
            full = reachable(x, pred, adm, upper, lower, p, reach)
            rows = plausible.any(axis=-1)
            assert np.array_equal(where[rows], full[rows]) and not where[~rows].any()
            skipped += int((~rows).sum())
            target = expansion_targets(q, adm, phi, valid, upper, lower, p, True, reach)
            assert np.array_equal(choose(q, adm, phi, valid, upper, lower, p, True, True,
                                         reach, target),
                                  choose(q, adm, phi, valid, upper, lower, p, True, True,
                                         reach))
            shared = sphere_probe(q, adm, phi, valid, upper, lower, p, radius, True, reach,
                                  target)
            alone = sphere_probe(q, adm, phi, valid, upper, lower, p, radius, True, reach)
            assert all(np.array_equal(a, b) for a, b in zip(shared, alone, strict=True))
            one = _reachable_where(plausible[0], x[0], pred[0], adm[0], upper[0], lower[0],
                                   p, Reach(3, radius[0]), x[0] @ p.g_inverse)
            assert np.array_equal(one, reachable(x[0], pred[0], adm[0], upper[0], lower[0],
                                                 p, Reach(3, radius[0]))
                                  if plausible[0].any() else np.zeros(n, dtype=bool))
    assert skipped > 100  # the batches do leave states out


def test_the_agents_rows_take_the_reachable_targets_of_the_per_state_loop():
    """Under expansion_target="reachable" with the sphere steps, the agent's line-13 row and
    its sphere probes at every (h, s) are the per-state loop's, with m = K - k of the last
    plan and r(s) = min(eps, threshold(s) / S) computed here: choose and sphere_probe aim
    at one target, with the radius of D^eps(s)."""
    from safelsvi.agents import make_agent
    env = LinearMDPEnv(geometry="local-point", n_states=4, n_actions=8, seed=2)
    agent = make_agent(env, "ncs-lsvi", episodes=200, rng=np.random.default_rng(1),
                       k_prime=30, safe_set_expansion=True, expansion_step="sphere",
                       expansion_target="reachable", update_schedule="doubling", **FAST)
    env.reset(seed=4)
    planned_at, checked, probes, dropped = None, 0, 0, 0
    for _ in range(200):
        if agent.k >= 30:
            if agent.plan_if_due():
                planned_at = agent.k
            if agent.k in (30, 31, 45, 61, 100, 157, 199):
                m = 200 - planned_at
                for h in range(env.horizon):
                    best, adm = agent._greedy_row(h)
                    probe = agent._probe_row(h)[0]
                    stack, p = agent._stacked_candidates(h), agent._params(h)
                    q = agent._probe_q[h][0]
                    slack = np.min(np.minimum(stack.upper, -stack.lower), axis=-1)
                    radius = np.maximum(np.minimum(agent.epsilon, slack / agent.S), 0.0)
                    x = stack.phi - stack.phi[:, :1, :]
                    for s in range(env.n_states):
                        ok = _slow_reachable(x[s], x[s] @ p.gamma, adm[s], stack.upper[s],
                                             stack.lower[s], p, m, radius[s])
                        valid = stack.valid[s] & (ok | adm[s])
                        assert best[s] == _slow_choice(q[s], adm[s], stack.phi[s], valid,
                                                       stack.upper[s], stack.lower[s], p, True)
                        # the probe's reduction is the one-step rule of sphere_probe
                        assert probe[s] == _slow_probe(q[s], adm[s], stack.phi[s], valid,
                                                       stack.upper[s], stack.lower[s], p,
                                                       radius[s], True)[0]
                        probes += int(probe[s])
                        dropped += int(np.sum(stack.valid[s] & ~adm[s] & ~ok))
                checked += 1
        agent.run_episode(env)
    assert checked == 7 and probes > 0 and dropped > 0  # it probes, and it drops targets


# ------------------ expansion_reach="visits": the probes a state can expect, not every episode
@pytest.mark.parametrize("two_sided", [False, True])
def test_reachable_with_a_count_per_state_is_the_one_state_rule_at_each_count(two_sided):
    """Reach(remaining) with one count per state gives, at each state, the rule with that
    state's count alone (and _slow_reachable's)."""
    from safelsvi.agents.planner import Reach, reachable
    rng = np.random.default_rng(41)
    states, n, d = 40, 7, 4
    p, phi, valid, upper, lower = _batch(rng, states, n, d, 2, two_sided)
    _, adm = evaluate(phi, valid, upper, lower, p, 0.3, 0.1, 3, True,
                      one_sided=not two_sided)
    x = phi - phi[:, :1, :]
    pred = x @ p.gamma
    counts = rng.choice([0.0, 3.5, 40.0, 900.0], size=states)
    radius = rng.uniform(0.0, 1.0, size=states)
    fast = reachable(x, pred, adm, upper, lower, p, Reach(counts, radius))
    kept = 0
    for s in range(states):
        one = reachable(x[s:s + 1], pred[s:s + 1], adm[s:s + 1], upper[s:s + 1],
                        lower[s:s + 1], p, Reach(float(counts[s]), radius[s:s + 1]))[0]
        assert np.array_equal(fast[s], one)
        assert np.array_equal(fast[s], _slow_reachable(x[s], pred[s], adm[s], upper[s],
                                                       lower[s], p, counts[s], radius[s]))
        kept += int(np.sum(fast[s] & ~adm[s]))
    assert kept > 0 and not np.array_equal(  # the counts matter on this batch
        fast, reachable(x, pred, adm, upper, lower, p, Reach(900.0, radius)))


class _StateLog:
    """An environment that logs the state at every step (the test counts visits itself)."""

    def __init__(self, env):
        self.env, self.states = env, []

    def __getattr__(self, name):
        return getattr(self.env, name)

    def reset(self, **kw):
        obs, info = self.env.reset(**kw)
        self._h = 0
        self.states.append([])
        self.states[-1].append(int(obs))
        return obs, info

    def step(self, action):
        out = self.env.step(action)
        self._h += 1
        if self._h < self.env.horizon:
            self.states[-1].append(int(out[0]))
        return out


def test_the_agents_rows_under_visits_take_the_per_state_loop_with_each_states_visits():
    """Under expansion_reach="visits" the agent's line-13 row and sphere probes at every
    (h, s) are the per-state loop's with m(h, s) = (K - k) n(h, s) / k, k at the last plan
    and n(h, s) the episodes before it that were at s at step h, counted here from the
    states the environment gave."""
    from safelsvi.agents import make_agent
    env = LinearMDPEnv(geometry="local-point", n_states=4, n_actions=8, seed=2)
    log = _StateLog(env)
    agent = make_agent(env, "ncs-lsvi", episodes=200, rng=np.random.default_rng(1),
                       k_prime=30, safe_set_expansion=True, expansion_step="sphere",
                       expansion_target="reachable", expansion_reach="visits",
                       update_schedule="doubling", **FAST)
    log.reset(seed=4)
    log.states.clear()
    planned_at, checked, probes, differ = None, 0, 0, 0
    for _ in range(200):
        if agent.k >= 30:
            if agent.plan_if_due():
                planned_at = agent.k
            if agent.k in (31, 61, 100, 157, 199):
                for h in range(env.horizon):
                    n = np.bincount([e[h] for e in log.states[:planned_at]],
                                    minlength=env.n_states)
                    m = (200 - planned_at) * n / planned_at
                    stack = agent._stacked_candidates(h)
                    assert np.allclose(agent._reach(stack, h).remaining, m, rtol=1e-12, atol=0)
                    best, adm = agent._greedy_row(h)
                    probe = agent._probe_row(h)[0]
                    stack, p = agent._stacked_candidates(h), agent._params(h)
                    q = agent._probe_q[h][0]
                    slack = np.min(np.minimum(stack.upper, -stack.lower), axis=-1)
                    radius = np.maximum(np.minimum(agent.epsilon, slack / agent.S), 0.0)
                    x = stack.phi - stack.phi[:, :1, :]
                    for s in range(env.n_states):
                        ok = _slow_reachable(x[s], x[s] @ p.gamma, adm[s], stack.upper[s],
                                             stack.lower[s], p, m[s], radius[s])
                        every = _slow_reachable(x[s], x[s] @ p.gamma, adm[s], stack.upper[s],
                                                stack.lower[s], p, 200 - planned_at,
                                                radius[s])
                        valid = stack.valid[s] & (ok | adm[s])
                        assert best[s] == _slow_choice(q[s], adm[s], stack.phi[s], valid,
                                                       stack.upper[s], stack.lower[s], p, True)
                        assert probe[s] == _slow_probe(q[s], adm[s], stack.phi[s], valid,
                                                       stack.upper[s], stack.lower[s], p,
                                                       radius[s], True)[0]
                        probes += int(probe[s])
                        differ += int(np.sum(ok != every))
                checked += 1
        agent.run_episode(log)
    assert checked == 5 and probes > 0 and differ > 0  # it probes; visits drop targets


def test_visits_runs_are_safe_and_bad_values_are_one_line(monkeypatch):
    monkeypatch.setenv("SAFELSVI_DEBUG_SAFETY", "1")
    kw = dict(k_prime=30, safe_set_expansion=True, expansion_step="sphere",
              expansion_target="reachable", update_schedule="doubling", **FAST)
    env = {"geometry": "local-point", "n_states": 5, "seed": 2}
    every = train(LinearMDPEnv(**env), "ncs-lsvi", 300, seed=1, **kw)
    visits = train(LinearMDPEnv(**env), "ncs-lsvi", 300, seed=1, expansion_reach="visits",
                   **kw)
    assert np.array_equal(every["regret"][:30], visits["regret"][:30])  # phase 1 untouched
    assert not np.array_equal(every["regret"], visits["regret"])
    assert visits.total_violations == 0 and visits["unsafe_in_safe_set"].sum() == 0
    assert visits.config["expansion_reach"] == "visits"
    star = train(LinearMDPEnv(geometry="star", n_states=5, seed=2), "slucb-qvi", 120, seed=1,
                 expansion_reach="visits", **{k: v for k, v in kw.items() if k != "k_prime"})
    assert star.total_violations == 0
    # its first plan, at k = 0, has no visits to count: every state counts every episode
    star_every = train(LinearMDPEnv(geometry="star", n_states=5, seed=2), "slucb-qvi", 120,
                       seed=1, **{k: v for k, v in kw.items() if k != "k_prime"})
    assert np.array_equal(star["regret"][:1], star_every["regret"][:1])
    with pytest.raises(HyperparameterError, match="expansion_reach must be one of"):
        NCSLSVI(LinearMDPEnv(), k_prime=1, episodes=10, expansion_reach="often", **{
            k: v for k, v in kw.items() if k != "k_prime"})
    with pytest.raises(HyperparameterError, match="expansion_reach needs "
                                                  "expansion_target='reachable'"):
        NCSLSVI(LinearMDPEnv(), k_prime=1, safe_set_expansion=True,
                expansion_target="estimated", expansion_reach="visits")
    with pytest.raises(HyperparameterError, match="expansion_reach='visits' counts the "
                                                  "visits of each state"):
        NCSLSVI(_UnenumeratedLinearMDP(), k_prime=1, episodes=10, safe_set_expansion=True,
                expansion_target="reachable", expansion_reach="visits")


class _UnenumeratedLinearMDP(LinearMDPEnv):
    """LinearMDP-v0 behind a Box observation space: the agent cannot enumerate its states,
    so line 13 takes the per-state path (_greedy's memo), as on Merge."""

    def __init__(self, **kw):
        super().__init__(**kw)
        from gymnasium import spaces
        self.observation_space = spaces.Box(0, self.n_states - 1, shape=(), dtype=np.int64)


def test_an_unenumerated_state_space_takes_the_reachable_targets_of_the_per_state_loop():
    """Without a finite state space (no sphere steps), line 13 under
    expansion_target="reachable" is the per-state loop's choice with m = K - k of the last
    plan and admitted rows only; it differs from the estimated targets' somewhere."""
    from safelsvi.agents import make_agent
    env = _UnenumeratedLinearMDP(geometry="local-point", n_states=4, n_actions=8, seed=2)
    agent = make_agent(env, "ncs-lsvi", episodes=200, rng=np.random.default_rng(1),
                       k_prime=30, safe_set_expansion=True, expansion_target="reachable",
                       update_schedule="doubling", **FAST)
    assert agent._n_states is None
    env.reset(seed=4)
    planned_at, checked, dropped, differ = None, 0, 0, 0
    for _ in range(200):
        if agent.k >= 30:
            if agent.plan_if_due():
                planned_at = agent.k
            if agent.k in (30, 31, 45, 61, 100, 157, 199):
                m = 200 - planned_at
                for h in range(env.horizon):
                    p = agent._params(h)
                    for s in range(env.n_states):
                        cands = agent._candidates(s, h)
                        q, adm = agent._greedy_arrays(cands, h)
                        x = cands.phi - cands.phi[:1]
                        ok = _slow_reachable(x, x @ p.gamma, adm, cands.upper, cands.lower,
                                             p, m)
                        valid = np.ones(len(q), dtype=bool)
                        want = _slow_choice(q, adm, cands.phi, valid & (ok | adm),
                                            cands.upper, cands.lower, p, True)
                        assert agent._greedy(cands, h)[0] == want and adm[want]
                        estimated = _slow_choice(q, adm, cands.phi, valid, cands.upper,
                                                 cands.lower, p, True)
                        differ += int(want != estimated)
                        dropped += int(np.sum(~adm & ~ok))
                checked += 1
        agent.run_episode(env)
    assert checked == 7 and dropped > 0 and differ > 0


def test_reachable_runs_are_safe_and_stop_expanding_once_no_episode_is_left(monkeypatch):
    monkeypatch.setenv("SAFELSVI_DEBUG_SAFETY", "1")
    from safelsvi.agents import make_agent
    kw = dict(k_prime=30, safe_set_expansion=True, expansion_step="sphere",
              update_schedule="doubling", **FAST)
    env = {"geometry": "local-point", "n_states": 5, "seed": 2}
    est = train(LinearMDPEnv(**env), "ncs-lsvi", 300, seed=1, expansion_target="estimated",
                **kw)
    rec = train(LinearMDPEnv(**env), "ncs-lsvi", 300, seed=1, expansion_target="reachable",
                **kw)
    assert np.array_equal(est["regret"][:30], rec["regret"][:30])  # phase 1 untouched
    assert not np.array_equal(est["regret"], rec["regret"])
    assert rec.total_violations == 0 and rec["unsafe_in_safe_set"].sum() == 0
    assert rec.config["expansion_target"] == "reachable"
    # K = 150 declared, 200 played: from the plan at k = 157 (the 2^k schedule's j = 128)
    # the episodes left are none, no target is reachable, and pi_k is line 13's argmax
    e = LinearMDPEnv(**env)
    agent = make_agent(e, "ncs-lsvi", episodes=150, rng=np.random.default_rng(1),
                       expansion_target="reachable", **kw)
    e.reset(seed=3)
    fired_before = 0
    for _ in range(200):
        if agent.k >= 30:
            agent.plan_if_due()
            played = agent._greedy_table()[1].copy()
            agent._expansion_on = False
            agent._parameters_changed()
            argmax = agent._table_actions(agent._greedy_index())
            agent._expansion_on = True
            agent._parameters_changed()
            same = np.array_equal(played, argmax)
            if agent.k >= 157:
                assert same and agent._reach().remaining == 150 - 157
            else:
                fired_before += int(not same)
        agent.run_episode(e)
    assert fired_before > 0  # it did expand while episodes were left
    with pytest.raises(HyperparameterError, match="expansion_target='reachable' counts the "
                                                  "episodes left and needs episodes"):
        NCSLSVI(LinearMDPEnv(), k_prime=1, safe_set_expansion=True,
                expansion_target="reachable")


def test_q_greedy_policy_is_line_13_without_expansion_and_leaves_the_played_policy(monkeypatch):
    """q_greedy_policy: the table the same agent plays with expansion switched off (the
    paper's line 13 over the same Q^k and A^k); computing it changes nothing played. It
    differs from the played policy somewhere while expansion is steering."""
    monkeypatch.setenv("SAFELSVI_DEBUG_SAFETY", "1")
    from safelsvi.agents import make_agent
    env, agent = _sphere_run(300)
    differs = 0
    for k in range(300):
        if k >= 30 and k % 15 == 0:
            agent.plan_if_due()
            played = agent.greedy_policy().actions.copy()
            greedy = agent.q_greedy_policy().actions
            assert np.array_equal(agent.greedy_policy().actions, played)
            agent._expansion_on = False  # line 13 as the paper writes it
            agent._parameters_changed()
            assert np.array_equal(agent.greedy_policy().actions, greedy)
            agent._expansion_on = True
            agent._parameters_changed()
            assert np.array_equal(agent.greedy_policy().actions, played)
            differs += int(not np.array_equal(greedy, played))
            # the point estimate's greedy policy, candidate by candidate
            estimate = agent.estimate_greedy_policy().actions
            for h in range(env.horizon):
                stack, adm = agent._stacked_candidates(h), agent._greedy_rows[h][1]
                w = agent._params(h).w
                for s in range(env.n_states):
                    best, value = 0, -np.inf
                    for i in range(stack.phi.shape[1]):
                        if adm[s, i] and float(stack.phi[s, i] @ w) > value:
                            best, value = i, float(stack.phi[s, i] @ w)
                    assert np.array_equal(estimate[h, s], stack.actions[s, best])
            # with b^k_h kept: the argmax of <phi, w> + b, the planner's own q_base
            with_b = agent.estimate_greedy_policy(q_bonus=True).actions
            for h in range(env.horizon):
                stack, adm = agent._stacked_candidates(h), agent._greedy_rows[h][1]
                pick = np.argmax(np.where(adm, agent._q_base[h][1], -np.inf), axis=-1)
                assert np.array_equal(with_b[h], stack.actions[np.arange(env.n_states), pick])
        agent.run_episode(env)
    assert differs > 0
    plain = make_agent(env, "ncs-lsvi", episodes=50, rng=np.random.default_rng(1), k_prime=5,
                       preset="linear",
                       **FAST)
    assert np.array_equal(plain.q_greedy_policy().actions, plain.greedy_policy().actions)
