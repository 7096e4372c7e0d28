"""NCS-LSVI, SLUCB-QVI, LSVI-UCB and the safe baseline: numbers that could be wrong."""

from __future__ import annotations

import itertools
import math
import warnings

import numpy as np
import pytest
from gymnasium import spaces
from reference import ReferencePlanner, TransitionLog

import safelsvi
from safelsvi import theory
from safelsvi.agents import (
    LSVIUCB,
    NCSLSVI,
    SLUCBQVI,
    GuaranteeWarning,
    HyperparameterError,
    NCSLSVIConfig,
    SafeBaseline,
    SafetyInvariantError,
    make_agent,
    train,
)
from safelsvi.agents.presets import PRESETS
from safelsvi.envs.linear_mdp import LinearMDPEnv
from safelsvi.envs.merge import MergeEnv

FAST = {"beta_2_form": "logdet", "lam": 0.05, "beta_1_scale": 0.02}


def _run(agent, env, episodes):
    return [agent.run_episode(env) for _ in range(episodes)]


# ----------------------------------------------------------------------- reference agreement
@pytest.mark.parametrize(
    ("make_env", "algo", "kw"),
    [
        # the reference is Algorithm 1's line 13: expansion (on under these linear MDPs'
        # default, linear-expansion) has its own per-state loops in test_expansion.py
        (lambda: LinearMDPEnv(n_states=4, d=4, horizon=3, n_actions=5, seed=1), NCSLSVI,
         {"k_prime": 5, "safe_set_expansion": False, **FAST}),
        (lambda: LinearMDPEnv(n_states=4, d=5, horizon=2, n_actions=4, seed=2,
                              geometry="star", safe_action_cost=0.05), SLUCBQVI,
         {"safe_set_expansion": False, **FAST}),
        (lambda: LinearMDPEnv(n_states=3, d=4, horizon=3, n_actions=4, seed=3), LSVIUCB,
         {"beta_1_scale": 0.05}),
        (lambda: MergeEnv(grid_step=0.5), NCSLSVI, {"k_prime": 4, "beta_1_scale": 0.05}),
        (lambda: MergeEnv(grid_step=0.5, collav=False), SLUCBQVI,
         {"beta_2_scale": 1.0, "beta_1_scale": 0.1, "lam": 0.5}),
    ],
)
def test_fast_path_matches_slow_reference(make_env, algo, kw):
    env = TransitionLog(make_env())
    s1, _ = env.reset(seed=7)
    agent = algo(env, rng=np.random.default_rng(3), episodes=40, **kw)
    _run(agent, env, 12)
    agent._plan()
    # the reference's constants come from the theory's formulas applied to the config's
    # inputs (lambda, delta, the form and the scales), not from the agent's resolved values
    p, cfg = env.unwrapped, agent.config
    d, H, K, delta, lam = p.feature_dim, p.horizon, 40, cfg.delta, cfg.lam
    scale_1 = cfg.beta_1_scale
    if agent.safe:
        tau0 = np.asarray(p.safe_action_constraint_values(s1, 0)).reshape(-1)
        tau = min(min(c.upper - t, t - c.lower) for c, t in zip(p.constraints, tau0,
                                                                 strict=True))
        beta_1 = scale_1 * cfg.c_beta * d * H * math.sqrt(math.log(d * K / (tau * delta)))
        nu = getattr(cfg, "nu_scale", 1.0) * 2 / tau
        constants = (p.cost_noise, delta, math.sqrt(d))
        if cfg.beta_2_form == "logdet":
            ref = ReferencePlanner(p, env.log, lam, beta_1, nu, logdet=constants,
                                   beta_2_scale=cfg.beta_2_scale)
        else:
            ref = ReferencePlanner(p, env.log, lam, beta_1, nu,
                                   paper=(p.cost_noise, K, delta, math.sqrt(d)),
                                   beta_2_scale=cfg.beta_2_scale)
        assert agent.nu == pytest.approx(nu, rel=1e-12)
    else:
        beta_1 = scale_1 * cfg.c_beta * d * H * math.sqrt(math.log(2 * d * K * H / delta))
        ref = ReferencePlanner(p, env.log, lam, beta_1, 0.0, safe=False)
    assert agent.beta_1 == pytest.approx(beta_1, rel=1e-12)
    for h in range(agent.H):
        assert np.allclose(agent._w[h], ref.w[h], rtol=0, atol=1e-10)
        assert agent._beta_2(h) == pytest.approx(ref.beta_2[h], abs=1e-10)
        assert np.allclose(agent.steps[h].g_reg.estimate(), ref.gamma[h], atol=1e-10)
    # Q and the safe set at every logged state
    for h, s, *_ in env.log:
        cands = agent._candidates(s, h)
        q_fast, adm_fast = agent._greedy_arrays(cands, h)
        q_ref, adm_ref = ref.q_and_admissible(s, h)
        assert np.array_equal(adm_fast, adm_ref)
        assert np.allclose(q_fast, q_ref, rtol=0, atol=1e-10)
        assert np.array_equal(np.asarray(agent.act(s, h)), np.asarray(ref.act(s, h)))


# ----------------------------------------------------------------------- closed forms
class _Tabular(safelsvi.envs.base.SafeLinearEnv):
    """Deterministic 2-state chain with one-hot features e_(s,a): LSVI is exact VI."""

    horizon, feature_dim, feature_bound = 3, 4, 1.0
    constraints = (safelsvi.LinearConstraint("c", upper=1.0),)
    exploration_radius = None
    reward_noise = cost_noise = 0.0
    R = np.array([[0.2, 0.5], [0.9, 0.1]])  # r(s, a)
    NEXT = np.array([[1, 0], [0, 1]])  # s'(s, a)

    def __init__(self):
        super().__init__()
        from gymnasium import spaces

        self.action_space, self.observation_space = spaces.Discrete(2), spaces.Discrete(2)

    def _initial_state(self):
        return 0

    def _mean_reward(self, s, a, h):
        return float(self.R[s, int(a)])

    def _next_state(self, s, a, h):
        return int(self.NEXT[s, int(a)])

    def _validate_action(self, s, a, h):
        return int(a)

    def features(self, s, actions, h):
        out = np.zeros((len(actions), 4))
        out[np.arange(len(actions)), 2 * int(s) + np.asarray(actions, dtype=int)] = 1.0
        return out

    def candidate_actions(self, s, h):
        return np.array([0, 1])

    def safe_action(self, s, h):
        return 0

    def safe_action_constraint_values(self, s, h):
        return np.zeros(1)

    def sample_exploration_action(self, s, h, eps, rng):
        return None

    def true_constraint_values(self, s, actions, h):
        return np.zeros((len(actions), 1))

    def optimal_value(self):
        return self._vi()[0][0]

    def policy_value(self, policy):
        s, total = 0, 0.0
        for h in range(self.horizon):
            a = int(policy(s, h))
            total += self.R[s, a]
            s = int(self.NEXT[s, a])
        return total

    def _vi(self):
        v = np.zeros(2)
        qs = []
        for _ in range(self.horizon):
            q = self.R + v[self.NEXT]
            qs.append(q)
            v = q.max(axis=1)
        return v, qs[::-1]


def test_lsvi_without_bonus_is_exact_value_iteration():
    env = _Tabular()
    agent = LSVIUCB(env, beta_1=0.0, lam=1e-10, episodes=10)
    agent._resolve(0)
    for h in range(env.horizon):  # every (s, a) once per step, noise-free targets
        for s in (0, 1):
            for a in (0, 1):
                c = agent._candidates(s, h)
                nxt = agent._candidates(int(env.NEXT[s, a]), h + 1) if h + 1 < env.horizon else None
                agent._store(h, c, a, float(env.R[s, a]), 0.0, nxt)
    agent._plan()
    _, q_star = env._vi()
    for h in range(env.horizon):
        for s in (0, 1):
            q, _ = agent._greedy_arrays(agent._candidates(s, h), h)
            # candidates are [a0, 0, 1] with a0 = 0
            assert np.allclose(q[1:], q_star[h][s], atol=1e-8)


def test_one_hot_bonus_equals_beta_over_sqrt_count_plus_lambda():
    env = _Tabular()
    beta, lam = 0.7, 0.5
    agent = LSVIUCB(env, beta_1=beta, lam=lam, episodes=10, preset="theory")
    agent._resolve(0)
    counts = {(0, 0): 3, (0, 1): 1, (1, 0): 0, (1, 1): 5}
    for (s, a), n in counts.items():
        for _ in range(n):
            agent._store(0, agent._candidates(s, 0), a, 0.0, 0.0, agent._candidates(0, 1))
    agent._plan()
    for (s, a), n in counts.items():
        q, _ = agent._greedy_arrays(agent._candidates(s, 0), 0)
        w = agent._w[0]
        bonus = q[1 + a] - w[2 * s + a]
        assert bonus == pytest.approx(beta / math.sqrt(n + lam), rel=1e-12)


def test_exact_gamma_and_zero_radius_give_the_true_safe_set():
    env = MergeEnv(collav=True)
    agent = NCSLSVI(env, k_prime=0, beta_2=0.0, episodes=10)
    obs, _ = env.reset(seed=0)
    with pytest.warns(GuaranteeWarning, match="beta_2=0.0"):  # a zero radius voids it
        agent._resolve(obs)
    gamma_star = np.array([0, 1, 0, 1, 0, 0.5]) / env.feature_scale
    for h in range(env.horizon):
        agent.steps[h].g_reg.estimate = lambda g=gamma_star: g[:, None]
    rng = np.random.default_rng(0)
    for _ in range(10):
        s = np.concatenate([rng.uniform(-0.5, 0.5, 2), rng.uniform(-0.3, 0.3, 2)])
        s[1] = rng.uniform(-0.3, 1 / 3)
        for h in range(env.horizon):
            cands = agent._candidates(s, h)
            _, adm = agent._greedy_arrays(cands, h)
            truly = env.is_safe(s, cands.actions[1:], h)
            assert np.array_equal(adm[1:], truly)


def test_optimism_holds_with_the_theory_radii():
    env = LinearMDPEnv(n_states=4, d=4, horizon=2, n_actions=5, seed=4)
    env.reset(seed=1)
    agent = NCSLSVI(env, k_prime=20, rng=np.random.default_rng(1), episodes=60,
                    preset="theory")
    _run(agent, env, 60)
    agent._plan()
    # V^k_1(s1) >= V*(s1) (Lemma: optimism), and Q^k >= Q* on the safe candidates
    s1 = env.start_state
    q, adm = agent._greedy_arrays(agent._candidates(s1, 0), 0)
    v_k = min(np.max(np.where(adm, q, -np.inf)), env.horizon)
    assert v_k >= env.optimal_value() - 1e-12


def test_optimism_q_dominates_q_star_pointwise_with_nothing_clipped():
    """Q^k_h(s, a) >= Q*_h(s, a) at every (h, s, a), with radii small enough that no value
    reaches H.  Deterministic one-hot problem, noise-free data: the regression error is the
    ridge bias lambda phi^T Lambda^-1 w, at most sqrt(lambda) ||w|| ||phi||_{Lambda^-1}, and
    ||w|| <= 2 H (four entries, each r + V <= H), so beta_1 = 2 H sqrt(lambda) suffices
    (the theory's beta_1 bounds the noise on top of this; here there is none)."""
    env = _Tabular()
    lam = 1e-4
    beta_1 = 2 * env.horizon * math.sqrt(lam)
    agent = SLUCBQVI(env, beta_1=beta_1, beta_1_scale=1.0, lam=lam, beta_2_form="logdet",
                     episodes=10)
    agent._resolve(0)
    assert agent.sigma == 0.0  # noise-free costs: beta_2 = sqrt(lambda) S
    for h in range(env.horizon):  # (s, a) seen 1 to 5 times at step h, noise-free targets
        for s in (0, 1):
            for a in (0, 1):
                c = agent._candidates(s, h)
                s2 = int(env.NEXT[s, a])
                nxt = agent._candidates(s2, h + 1) if h + 1 < env.horizon else None
                for _ in range(1 + (2 * s + a + h) % 5):
                    agent._store(h, c, a, float(env.R[s, a]), 0.0, nxt)
    agent._plan()
    _, q_star = env._vi()
    gaps = []
    for h in range(env.horizon):
        for s in (0, 1):
            q, adm = agent._greedy_arrays(agent._candidates(s, h), h)
            assert np.all(adm)  # zero costs, tiny radius: every action estimated safe
            assert q.max() < env.horizon - 0.5  # nothing near the clip at H
            gaps.extend(q[1:] - q_star[h][s])  # candidates are [a0, 0, 1]
    gaps = np.array(gaps)
    assert np.all(gaps >= 0.0), gaps
    # the optimism is the bonuses' and nothing more: beta_1 / sqrt(n) + the safety bonus per
    # step, summed over at most H steps
    assert gaps.max() < env.horizon * (beta_1 + 2 * agent.nu * agent._beta_2(0) * env.horizon)


def test_estimated_safe_set_is_inside_the_true_safe_set_in_test_runs():
    for env_id, algo, kw in [
        ("Merge-v0", "ncs-lsvi", {"k_prime": 30, **FAST}),
        ("MergeStarConvex-v0", "slucb-qvi", FAST),
    ]:
        rec = train(env_id, algo, episodes=120, seed=0, **kw)
        assert rec["unsafe_in_safe_set"].sum() == 0
        assert rec["violations"].sum() == 0
        assert rec["safe_set_size"][-1].min() >= 1


def test_lsvi_ucb_leaves_the_lane_on_merge():
    rec = train("Merge-v0", "lsvi-ucb", episodes=100, seed=0, beta_1_scale=0.02)
    assert rec["violations"].sum() > 0
    assert rec["min_true_margin"].min() < 0


def test_debug_mode_catches_a_truly_unsafe_action_in_the_safe_set():
    env = MergeEnv(collav=False)
    env.reset(seed=0)
    agent = SLUCBQVI(env, episodes=10, **FAST)
    # a broken estimator: no radius and gamma = 0 admit every candidate
    agent._beta_2 = lambda h: 0.0
    for h in range(agent.H):
        agent.steps[h].g_reg.estimate = lambda: np.zeros((6, 1))
    with pytest.raises(SafetyInvariantError, match="truly unsafe"):
        _run(agent, env, 3)


def test_debug_mode_does_not_assert_for_configurations_that_void_the_guarantee():
    env = MergeEnv(collav=False)
    env.reset(seed=0)
    with pytest.warns(GuaranteeWarning):
        agent = SLUCBQVI(env, episodes=10, beta_2=0.0)
        rows = _run(agent, env, 3)
    assert sum(r["unsafe_in_safe_set"] for r in rows) > 0  # counted, not raised


# ----------------------------------------------------------------------- records and seeding
def test_record_columns_and_regret_definition():
    rec = train("Merge-v0", "ncs-lsvi", episodes=30, seed=2, k_prime=10, **FAST)
    assert len(rec) == 30
    assert list(rec["phase"]) == [1] * 10 + [2] * 20
    v_star = MergeEnv().optimal_value()
    assert rec.optimal_value == pytest.approx(v_star)
    assert np.allclose(rec["regret"], v_star - rec["policy_value"])
    assert np.allclose(rec["cumulative_regret"], np.cumsum(rec["regret"]))
    # deterministic dynamics: the phase-2 policy value is the episode's noise-free return
    phase2 = rec["phase"] == 2
    assert np.allclose(rec["policy_value"][phase2], rec["true_return"][phase2])
    assert rec["step_constraint_values"].shape == (30, 3, 1)
    assert rec["safe_set_size"].shape == (30, 3)
    assert np.all(rec["safe_set_size"][~phase2] == 0)
    assert rec.config["guarantee_void"] is False
    assert rec.config["algorithm"] == "ncs-lsvi"


def test_same_seed_same_record_different_seed_different_record():
    a = train("LinearMDP-v0", "ncs-lsvi", episodes=25, seed=3, k_prime=5, **FAST)
    b = train("LinearMDP-v0", "ncs-lsvi", episodes=25, seed=3, k_prime=5, **FAST)
    c = train("LinearMDP-v0", "ncs-lsvi", episodes=25, seed=4, k_prime=5, **FAST)
    for col in a.columns:
        if col != "wall_time_s":
            assert np.array_equal(a[col], b[col], equal_nan=True), col
    assert not np.array_equal(a["return"], c["return"])


def test_safe_baseline_has_constant_regret_and_no_violation():
    env = MergeEnv()
    rec = train(env, "safe-baseline", episodes=5, seed=0)
    v_a0 = env.policy_value(env.safe_action)
    assert np.allclose(rec["regret"], env.optimal_value() - v_a0)
    assert rec["violations"].sum() == 0
    rec = train(MergeEnv(), "safe-baseline", episodes=20, seed=0, policy="exploration")
    assert rec["violations"].sum() == 0
    assert np.all(rec["phase"] == 1)


@pytest.mark.parametrize(
    ("schedule", "expected"),
    [("every", list(range(1, 17))), ("doubling", [1, 2, 4, 8, 16])],
)
def test_update_schedules(schedule, expected, monkeypatch):
    env = LinearMDPEnv(n_states=3, d=4, horizon=2, n_actions=4, seed=0)
    env.reset(seed=0)
    agent = NCSLSVI(env, k_prime=3, update_schedule=schedule, episodes=30, **FAST)
    planned = []
    original = agent._plan
    monkeypatch.setattr(agent, "_plan", lambda: (planned.append(agent.k - 2), original()))
    _run(agent, env, 19)
    assert planned == expected


def test_det_doubling_plans_rarely_and_after_the_determinant_doubles():
    env = LinearMDPEnv(n_states=3, d=4, horizon=2, n_actions=4, seed=0)
    env.reset(seed=0)
    agent = NCSLSVI(env, k_prime=3, update_schedule="det-doubling", episodes=200, **FAST)
    logdets = []
    original = agent._plan

    def plan():
        logdets.append([s.q_reg.logdet for s in agent.steps])
        original()

    agent._plan = plan
    _run(agent, env, 200)
    assert 2 <= len(logdets) < 60
    for prev, cur in itertools.pairwise(logdets):
        assert max(c - p for c, p in zip(cur, prev, strict=True)) >= math.log(2) - 1e-12


# ----------------------------------------------------------------------- theory defaults
def test_theory_preset_follows_the_theory():
    env = MergeEnv()
    rec = train(env, "ncs-lsvi", episodes=3, seed=0, k_prime=1, preset="theory")
    cfg = rec.config
    d, H, K = 6, 3, 3
    tau = min(1 / 3 - 0.001, 0.3 + 0.001)
    assert cfg["tau"] == pytest.approx(tau)
    assert cfg["nu"] == pytest.approx(2 / tau)
    assert cfg["beta_1"] == pytest.approx(d * H * math.sqrt(math.log(d * K / (tau * 0.05))))
    beta_2 = 0.05 * math.sqrt(d * math.log((2 + 2 * K * H) / 0.05)) + math.sqrt(d)
    assert cfg["beta_2_paper_formula"] == pytest.approx(beta_2)
    assert cfg["epsilon"] == pytest.approx(0.1 / 3)
    assert cfg["lam"] == 1.0
    assert cfg["preset"] == "theory" and cfg["beta_2_form"] == "paper"


def test_practical_preset_scales_the_theory_formulas_and_keeps_beta_2():
    """The default preset multiplies Theorem 5.4's beta_1 and nu = 2/tau by its frozen
    multipliers; beta_2 keeps the guarantee (log-det radius of the data, no scale)."""
    from safelsvi.agents.presets import DEFAULT_PRESET, PRESETS

    assert DEFAULT_PRESET == "practical"
    values = PRESETS["practical"].values
    rec = train(MergeEnv(), "ncs-lsvi", episodes=3, seed=0, k_prime=1)
    cfg = rec.config
    d, H, K = 6, 3, 3
    tau = min(1 / 3 - 0.001, 0.3 + 0.001)
    assert cfg["preset"] == "practical" and not cfg["guarantee_void"]
    assert cfg["nu"] == pytest.approx(values["nu_scale"] * 2 / tau)
    assert cfg["beta_1"] == pytest.approx(
        values["beta_1_scale"] * d * H * math.sqrt(math.log(d * K / (tau * 0.05))))
    assert cfg["lam"] == values["lam"] == 0.05 and cfg["beta_2_scale"] == 1.0
    # log-det radius before data: sqrt(lam) S + sigma sqrt(2 log(1/delta))
    assert cfg["beta_2_initial"] == pytest.approx(
        math.sqrt(0.05) * math.sqrt(d) + 0.05 * math.sqrt(2 * math.log(1 / 0.05)))
    # an explicit field wins over the preset, and replace(preset=...) refills the rest
    config = NCSLSVIConfig(lam=0.5, preset="practical")
    assert config.lam == 0.5 and config.beta_1_scale == values["beta_1_scale"]
    theory = config.replace(preset="theory")
    assert theory.lam == 0.5 and theory.beta_1_scale == 1.0 and theory.nu_scale == 1.0


def test_the_default_preset_follows_what_the_problem_says_it_is():
    """preset=None: 'linear-expansion' on a problem that declares linear_mdp = True and can
    take its sphere expansion, 'linear' on one that declares it and cannot, 'practical' on
    one that says it is not or says nothing; the same safety side throughout."""
    from safelsvi.agents.presets import EXPANSION_FIELDS, PRESETS, default_preset

    config = NCSLSVIConfig(lam=0.5)
    assert config.preset is None and config.beta_1_scale is None  # unbound: nothing filled
    assert config.safe_set_expansion is None
    lmdp, merge = LinearMDPEnv(), MergeEnv()
    assert default_preset(lmdp) == "linear-expansion" and default_preset(merge) == "practical"
    assert default_preset(LinearMDPEnv) == "linear-expansion"  # the class says enough

    class Silent:  # a problem that says nothing about Assumption 2.1
        pass

    assert default_preset(Silent()) == "practical"
    hidden = LinearMDPEnv()
    hidden.observation_space = spaces.Box(0.0, 10.0, shape=(1,))  # no finite state space
    assert default_preset(hidden) == "linear"
    # the agent resolves it against its problem; an explicit field still wins
    agent = NCSLSVI(lmdp, config, rng=np.random.default_rng(0), episodes=50)
    assert agent.config.preset == "linear-expansion" and agent.config.lam == 0.5
    assert agent.config.nu_scale == PRESETS["linear"].values["nu_scale"] == 0.1
    assert (agent.config.safe_set_expansion, agent.config.expansion_step,
            agent.config.expansion_target, agent.config.expansion_reach,
            agent.config.expansion_patience) == (True, "sphere", "reachable", "visits", None)
    assert NCSLSVI(merge, config).config.nu_scale == PRESETS["practical"].values["nu_scale"]
    assert NCSLSVI(merge, config).config.safe_set_expansion is False
    # every default shares the safety side: only nu_scale and expansion tell them apart
    lin, exp, prac = (PRESETS[n].values for n in ("linear", "linear-expansion", "practical"))
    assert {k for k in lin if lin[k] != prac[k]} == {"nu_scale"}
    assert {k for k in exp if exp[k] != lin.get(k)} == {
        "safe_set_expansion", "expansion_step", "expansion_target", "expansion_reach"}
    assert set(exp) - set(lin) <= {"safe_set_expansion", *EXPANSION_FIELDS}
    # an explicit preset wins over the problem's default, and runs record what they used
    assert NCSLSVI(lmdp, preset="practical").config.preset == "practical"
    rec = train("LinearMDP-v0", "ncs-lsvi", episodes=2, seed=0, k_prime=1)
    assert rec.config["preset"] == "linear-expansion" and rec.config["safe_set_expansion"]
    lsvi_ucb = train("LinearMDP-v0", "lsvi-ucb", episodes=2, seed=0).config
    assert lsvi_ucb["preset"] == "linear-expansion" and "safe_set_expansion" not in lsvi_ucb


def test_the_presets_expansion_is_a_group_and_off_where_it_cannot_run():
    """safe_set_expansion=None takes the preset's expansion with all its options, or none;
    an option set without safe_set_expansion is an error; without episodes (the episodes
    left of expansion_target='reachable') or without a finite state space the preset's
    expansion is off, with a warning, and the run is line 13 without expansion."""
    kw = {"k_prime": 3}
    assert NCSLSVI(LinearMDPEnv(), episodes=20, safe_set_expansion=False,
                   **kw).config.expansion_step == "admitted"
    mine = NCSLSVI(LinearMDPEnv(), episodes=20, safe_set_expansion=True, **kw).config
    assert (mine.expansion_step, mine.expansion_target, mine.expansion_patience) == (
        "admitted", "plausible", None)  # the user's expansion: the options' own defaults
    with pytest.raises(HyperparameterError, match="expansion_patience needs "
                                                  "safe_set_expansion=True, got "
                                                  "safe_set_expansion=False"):
        NCSLSVI(LinearMDPEnv(), episodes=20, expansion_patience=5, **kw)
    with pytest.raises(HyperparameterError, match="expansion_reach needs "
                                                  "expansion_target='reachable'"):
        NCSLSVI(LinearMDPEnv(), episodes=20, expansion_reach="visits", **kw)
    with pytest.warns(UserWarning, match="needs episodes"):
        off = NCSLSVI(LinearMDPEnv(), **kw)
    assert off.config.safe_set_expansion is False and off.config.expansion_step == "admitted"
    hidden = LinearMDPEnv()
    hidden.observation_space = spaces.Box(0.0, 10.0, shape=(1,))
    with pytest.warns(UserWarning, match="needs a finite state space"):
        agent = NCSLSVI(hidden, preset="linear-expansion", episodes=20, **kw)
    assert agent.config.safe_set_expansion is False and agent.config.preset == \
        "linear-expansion"
    # replace() fills the preset's fields anew, the expansion group included
    cfg = NCSLSVI(LinearMDPEnv(), episodes=20, **kw).config
    prac = cfg.replace(preset="practical")
    assert (prac.safe_set_expansion, prac.expansion_step, prac.expansion_target,
            prac.expansion_patience, prac.nu_scale) == (False, "admitted", "plausible", None,
                                                        PRESETS["practical"].values["nu_scale"])
    assert prac.replace(preset="linear-expansion").expansion_target == "reachable"
    assert (prac.expansion_reach, prac.replace(preset="linear-expansion").expansion_reach) == (
        "episodes", "visits")
    # under the preset, the runs are those of the same options set by hand
    a = train(LinearMDPEnv(seed=2, n_states=5), "ncs-lsvi", 60, seed=1, k_prime=10,
              update_schedule="doubling")
    b = train(LinearMDPEnv(seed=2, n_states=5), "ncs-lsvi", 60, seed=1, k_prime=10,
              update_schedule="doubling", preset="practical", nu_scale=0.1,
              safe_set_expansion=True, expansion_step="sphere",
              expansion_target="reachable", expansion_reach="visits")
    assert np.array_equal(a["regret"], b["regret"]) and a.total_violations == 0


def test_k_prime_lower_bound_closed_form():
    kp = theory.k_prime_lower_bound(d=6, horizon=3, epsilon=0.1, iota=0.05, beta_2=1.0,
                                    delta=0.05, lam=1.0)
    first = 8 * 6 / 0.01 * math.log(6 * 3 / 0.05)
    second = 2 * 6 / 0.01 * (16 / 0.0025 - 1)
    assert kp == math.ceil(max(first, second))


def test_scaled_radius_warns_and_is_recorded(monkeypatch):
    monkeypatch.setenv("SAFELSVI_DEBUG_SAFETY", "0")  # these radii are allowed to fail
    with pytest.warns(GuaranteeWarning, match="beta_2_scale"):
        rec = train("Merge-v0", "slucb-qvi", episodes=2, seed=0, beta_2_scale=0.3)
    assert rec.config["guarantee_void"] is True
    assert any("beta_2_scale" in n for n in rec.config["guarantee_notes"])
    with pytest.warns(GuaranteeWarning, match="gamma_norm_bound"):
        rec = train("Merge-v0", "slucb-qvi", episodes=2, seed=0, gamma_norm_bound=1.0)
    assert rec.config["guarantee_void"] is True
    with warnings.catch_warnings():
        warnings.simplefilter("error", GuaranteeWarning)
        rec = train("Merge-v0", "slucb-qvi", episodes=2, seed=0, **FAST)
    assert rec.config["guarantee_void"] is False


# ----------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    ("algo", "kw", "match"),
    [
        ("ncs-lsvi", {"k_prime": -1}, "k_prime"),
        ("ncs-lsvi", {"k_prime": 1.5}, "k_prime"),
        ("ncs-lsvi", {"delta": 1.0}, "delta"),
        ("ncs-lsvi", {"delta": 0.0}, "delta"),
        ("ncs-lsvi", {"beta_2_scale": 0.0}, "beta_2_scale"),
        ("ncs-lsvi", {"beta_1_scale": -1.0}, "beta_1_scale"),
        ("ncs-lsvi", {"lam": float("nan")}, "lam"),
        ("ncs-lsvi", {"beta_2_form": "tight"}, "beta_2_form"),
        ("ncs-lsvi", {"update_schedule": "weekly"}, "update_schedule"),
        ("ncs-lsvi", {"kprime": 3}, "did you mean 'k_prime'"),
        ("slucb-qvi", {"k_prime": 5}, "k_prime must be 0"),
        ("lsvi-ucb", {"c_beta": 0}, "c_beta"),
        ("safe-baseline", {"policy": "random"}, "policy"),
    ],
)
def test_invalid_hyperparameters_raise_before_any_episode(algo, kw, match):
    env = MergeEnv()
    with pytest.raises(HyperparameterError, match=match):
        train(env, algo, episodes=5, seed=0, **kw)
    assert env.step_index == 0 and env._state is None


def test_unknown_algorithm_and_bad_train_arguments():
    with pytest.raises(ValueError, match="did you mean 'ncs-lsvi'"):
        train("Merge-v0", "ncs-lsv", episodes=2)
    with pytest.raises(ValueError, match="episodes"):
        train("Merge-v0", "ncs-lsvi", episodes=0)
    with pytest.raises(ValueError, match="seed"):
        train("Merge-v0", "ncs-lsvi", episodes=2, seed=-1)


def test_environment_lacking_protocol_is_refused():
    class NotAProblem:
        horizon = 3

    with pytest.raises(TypeError, match=r"lacks what the algorithm needs.*feature_dim"):
        make_agent(NotAProblem(), "ncs-lsvi")
    with pytest.raises(TypeError, match="sample_exploration_action"):

        class NoSampler:
            horizon, feature_dim, feature_bound = 1, 1, 1.0
            constraints = (safelsvi.LinearConstraint("c", upper=1.0),)

            def features(self, s, a, h): ...
            def candidate_actions(self, s, h): ...
            def safe_action(self, s, h): ...
            def safe_action_constraint_values(self, s, h): ...

        make_agent(NoSampler(), "ncs-lsvi")
    assert isinstance(make_agent(MergeEnv(), "safe-baseline"), SafeBaseline)


def test_near_singular_gram_matrices_give_no_nan_and_no_loss_of_safety():
    env = MergeEnv(collav=True)
    obs, _ = env.reset(seed=0)
    agent = NCSLSVI(env, k_prime=0, episodes=10_000, lam=1e-6, beta_2_form="logdet")
    agent._resolve(obs)
    cands = agent._candidates(obs, 0)
    nxt = agent._candidates(env._transition_batch(obs, cands.actions[0]), 1)
    for _ in range(5000):  # the same transition again and again: x = 0, phi fixed
        agent._store(0, cands, cands.actions[0], 0.0, 0.001, nxt)
    agent._plan()
    q, adm = agent._greedy_arrays(cands, 0)
    assert np.all(np.isfinite(q))
    assert np.all(np.isfinite(agent._w[0]))
    assert not np.any(adm[1:] & ~env.is_safe(obs, cands.actions[1:], 0))


def _selected_on_page(name: str) -> tuple[float, float, float, str]:
    """beta_1_scale, nu_scale and score of the winner a committed study page reports, and
    the page."""
    import re
    from pathlib import Path

    page = (Path(__file__).resolve().parents[2] / "benchmarks/results" / name /
            "study.md").read_text()
    found = re.search(r"\*\*Selected: ucb beta_1_scale=([\d.e-]+) nu_scale=([\d.e-]+)\*\* "
                      r"\(score ([\d.]+)\)", page)
    assert found is not None, name
    return float(found.group(1)), float(found.group(2)), float(found.group(3)), page


def test_expansion_preset_challenges_match_their_committed_pages():
    """EXPANSION_PROVENANCE's challengers: each setting's score is its row of the study's
    committed page, and the page selects the preset's own beta_1_scale."""
    import re
    from pathlib import Path

    from safelsvi.agents.presets import EXPANSION_PROVENANCE, PRESETS

    (thirteenth,) = EXPANSION_PROVENANCE["challenged"]
    page = (Path(__file__).resolve().parents[2] / "benchmarks" / "results"
            / "exploration_tuning_beta_1_expansion" / "study.md").read_text()
    for key, score in thirteenth["scores"].items():
        value = key.split("=")[1]
        row = re.search(rf"\| ucb beta_1_scale={re.escape(value)} nu_scale=0.1 expansion "
                        rf"sphere reachable visits \| ([\d.]+)%", page)
        assert row is not None, key
        assert float(row.group(1)) / 100 == pytest.approx(score, abs=5e-5)
    selected = re.search(r"\*\*Selected: ucb beta_1_scale=([\d.e-]+) ", page)
    assert float(selected.group(1)) == PRESETS["linear-expansion"].values["beta_1_scale"]
    assert min(thirteenth["scores"].values()) == EXPANSION_PROVENANCE["selected_score"]


def test_linear_preset_keeps_the_safety_side_and_matches_its_study():
    """The linear preset differs from the practical one in the optimism multipliers only, and
    its provenance names the winner its committed study pages report (the study that
    selected it and the one on the whole tuning split that confirmed it)."""
    import re

    from safelsvi.agents.presets import LINEAR_PROVENANCE, PRESETS

    linear, practical = PRESETS["linear"].values, PRESETS["practical"].values
    for key in ("beta_2_form", "lam"):
        assert linear[key] == practical[key]
    assert linear["nu_scale"] != practical["nu_scale"]
    chosen = {k: linear[k] for k in ("beta_1_scale", "nu_scale")}
    assert LINEAR_PROVENANCE["selected"] == chosen
    beta_1, nu, score, _ = _selected_on_page("exploration_tuning_nu")
    assert {"beta_1_scale": beta_1, "nu_scale": nu} == chosen
    assert score == pytest.approx(LINEAR_PROVENANCE["selected_score"], abs=5e-4)
    confirmed = LINEAR_PROVENANCE["confirmed"]
    beta_1, nu, score, page = _selected_on_page("exploration_tuning_full_nu")
    assert confirmed["selected"] == {"beta_1_scale": beta_1, "nu_scale": nu} == chosen
    assert score == pytest.approx(confirmed["selected_score"], abs=5e-5)
    practical_row = re.search(r"\| ucb beta_1_scale=0.0001 nu_scale=0.00562 \| ([\d.]+)%", page)
    assert float(practical_row.group(1)) / 100 == pytest.approx(confirmed["practical_score"],
                                                                abs=5e-5)
    rec = train(LinearMDPEnv(n_states=4, seed=0), "ncs-lsvi", episodes=3, seed=0, k_prime=1,
                preset="linear")
    assert rec.config["preset"] == "linear" and not rec.config["guarantee_void"]
    assert rec.config["nu_scale"] == 0.1 and rec.config["beta_2_scale"] == 1.0
