"""k_prime="auto": the safe-set lemma's hypothesis certified on the data (numbers that could
be wrong: closed-form Gram matrices, brute-force maxima, the lemma's conclusion)."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

import safelsvi
from safelsvi import theory
from safelsvi.agents import NCSLSVI, HyperparameterError, train
from safelsvi.envs.linear_mdp import LinearMDPEnv
from safelsvi.envs.merge import MergeEnv

FAST = {"beta_2_form": "logdet", "lam": 0.05, "beta_1_scale": 0.02}


class _Disc(safelsvi.envs.base.SafeLinearEnv):
    """Two states, phi(s, a) = [c_s, a_1, a_2], a on a 5 x 5 grid around a0 = (0, 0).

    Only the action part of phi moves, as on Merge-v0.  The constraint is
    <phi, gamma*> = a_1 + 0.5 a_2 <= 0.3 (a0's value 0, so tau = 0.3); the largest candidate
    value is 0.45, so the grid holds unsafe, barely safe and very safe candidates.  The
    exploration sampler is deterministic (alternating axes per step, ``axis="alternate"``)
    so that the Gram matrix has a closed form, or uniform on the circle (``"uniform"``).
    """

    horizon, feature_dim, feature_bound = 2, 3, 1.0
    constraints = (safelsvi.LinearConstraint("c", upper=0.3, gamma_norm=math.sqrt(1.25)),)
    reward_noise, cost_noise = 0.01, 0.01
    GAMMA = np.array([0.0, 1.0, 0.5])
    C = (0.2, 0.4)
    GRID = np.array([(u, v) for u in np.linspace(-0.3, 0.3, 5) for v in np.linspace(-0.3, 0.3, 5)
                     if (u, v) != (0.0, 0.0)])

    def __init__(self, eps: float = 0.2, axis: str = "alternate"):
        super().__init__()
        from gymnasium import spaces

        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,))
        self.observation_space = spaces.Discrete(2)
        self.exploration_radius, self.axis = eps, axis
        self.calls = [0] * self.horizon

    def _initial_state(self):
        return 0

    def _mean_reward(self, s, a, h):
        return float(0.5 + 0.5 * a[0])

    def _next_state(self, s, a, h):
        return 1 - int(s)

    def _validate_action(self, s, a, h):
        return np.asarray(a, dtype=float).reshape(2)

    def features(self, s, actions, h):
        actions = np.asarray(actions, dtype=float).reshape(-1, 2)
        return np.column_stack([np.full(len(actions), self.C[int(s)]), actions])

    def candidate_actions(self, s, h):
        return self.GRID.copy()

    def safe_action(self, s, h):
        return np.zeros(2)

    def safe_action_constraint_values(self, s, h):
        return np.zeros(1)

    def sample_exploration_action(self, s, h, eps, rng):
        if self.axis == "alternate":
            self.calls[h] += 1
            return eps * np.eye(2)[self.calls[h] % 2]
        theta = rng.uniform(0.0, 2 * math.pi)
        return eps * np.array([math.cos(theta), math.sin(theta)])

    def true_constraint_values(self, s, actions, h):
        return (self.features(s, actions, h) @ self.GAMMA)[:, None]

    def _policy_values(self, choose):
        return sum(0.5 + 0.5 * float(np.asarray(choose(h))[0]) for h in range(self.horizon))

    def optimal_value(self):
        safe = self.GRID[self.GRID @ self.GAMMA[1:] <= 0.3]
        return self.horizon * (0.5 + 0.5 * float(safe[:, 0].max()))

    def policy_value(self, policy):
        s, total = 0, 0.0
        for h in range(self.horizon):
            a = np.asarray(policy(s, h), dtype=float)
            total += 0.5 + 0.5 * a[0]
            s = 1 - s
        return total


def _beta_2_at_cap(agent, h, row_norm):
    """The log-det beta_2 with det(Lambda_K) bounded by hand: tr(Lambda_k) plus (K - k) later
    rows of norm ``row_norm``, det <= (tr / d)^d (slow twin of _beta_2_cap)."""
    g = agent.steps[h].g_reg
    d, lam = agent.d, agent._lam
    trace = float(np.sum(np.diag(g.gram))) + (agent.episodes - agent.k) * row_norm**2
    log_det_ratio = d * math.log(trace / (d * lam))
    cfg = agent.config
    return cfg.beta_2_scale * (agent.sigma * math.sqrt(2 * (0.5 * log_det_ratio + math.log(
        1 / cfg.delta))) + math.sqrt(lam) * agent.S)


def _brute_force_certificate(agent, differences):
    """beta_2 at the cap times max ||x||_{(Lambda^gamma_h)^-1} over ``differences[h]``, with
    the row-norm bound max(max ||x||, eps) (slow twin)."""
    out = []
    for h, x in enumerate(differences):
        inv = np.linalg.inv(agent.steps[h].g_reg.gram)
        best = float(np.max(np.sqrt(np.einsum("ij,jk,ik->i", x, inv, x))))
        row = max(float(np.max(np.linalg.norm(x, axis=1))), agent.epsilon)
        out.append(_beta_2_at_cap(agent, h, row) * best)
    return np.array(out)


def _every_difference(env, agent):
    """Every candidate difference of every (s, h): the states of a finite problem, or, on
    Merge-v0, 3600 points on the circle of the declared radius in the action plane."""
    p = env.unwrapped
    if hasattr(p, "difference_bound"):
        basis, r = p.difference_bound(0)
        t = np.linspace(0.0, 2 * math.pi, 3600, endpoint=False)
        disc = r * np.column_stack([np.cos(t), np.sin(t)]) @ basis.T
        return [disc] * agent.H
    return [np.vstack([agent._candidates(s, h).phi[1:] - agent._candidates(s, h).phi[0]
                       for s in range(p.observation_space.n)]) for h in range(agent.H)]


# ----------------------------------------------------------------------- closed forms
def test_certificate_equals_the_hand_computed_value_on_a_closed_form_gram_matrix():
    # eps below threshold / S = 0.3 / sqrt(3), so D^eps(s) keeps its radius (explore_action)
    env = _Disc(eps=0.15, axis="alternate")
    env.reset(seed=0)
    lam, delta, sigma, eps = 0.05, 0.05, 0.01, 0.15
    agent = NCSLSVI(env, k_prime=50, episodes=60, sigma=sigma, delta=delta,
                    record_certificate=True, **FAST)
    rows = [agent.run_episode(env) for _ in range(7)]
    # after k episodes each step explored axis 2 ceil(k/2) times and axis 1 floor(k/2) times;
    # S = sqrt(d) = sqrt(3), the default norm bound
    r = math.hypot(0.3, 0.3)  # the farthest candidate from a0
    assert agent.resolved_config()["certificate_scope"] == "every state"
    for k, row in enumerate(rows, start=1):
        n1, n2 = k // 2, k - k // 2
        # Lambda^gamma_h = diag(lam, lam + n1 eps^2, lam + n2 eps^2): x has no state part.
        # beta_2 at the cap K = 60: the determinant-trace bound with the 60 - k later rows
        # of norm at most r (every candidate difference; eps < r), tr = 3 lam + k eps^2
        log_det_ratio = 3 * math.log((3 * lam + k * eps**2 + (60 - k) * r**2) / (3 * lam))
        beta_2 = sigma * math.sqrt(2 * (0.5 * log_det_ratio + math.log(1 / delta))) + (
            math.sqrt(lam) * math.sqrt(3))
        # lambda_max of Lambda^-1 on the action plane: 1 / (lam + min(n1, n2) eps^2)
        expected = beta_2 * r / math.sqrt(lam + min(n1, n2) * eps**2)
        assert row["certificate"] == pytest.approx([expected] * 2, rel=1e-9)
    # full-space lambda_min stays lam: the state direction never moves
    assert np.linalg.eigvalsh(agent.steps[0].g_reg.gram)[0] == pytest.approx(lam)


def test_theory_certificate_closed_form_and_full_space_fallback():
    gram = np.diag([0.5, 2.0, 8.0])
    inv = np.linalg.inv(gram)
    # differences in the plane of axes 1 and 2: lambda_max of Lambda^-1 there is 1/2
    xs = np.array([[0.0, 0.3, 0.0], [0.0, 0.0, 0.4], [0.0, 0.1, 0.1]])
    moment = xs.T @ xs
    value = theory.safe_set_certificate(2.0, inv, moment, 0.4, lam=0.5)
    assert value == pytest.approx(2.0 * 0.4 / math.sqrt(2.0), rel=1e-12)
    # a difference along axis 0 brings the whole space: lambda_max of Lambda^-1 is 1/0.5
    xs = np.vstack([xs, [0.2, 0.0, 0.0]])
    value = theory.safe_set_certificate(2.0, inv, xs.T @ xs, 0.4, lam=0.5)
    assert value == pytest.approx(2.0 * 0.4 / math.sqrt(0.5), rel=1e-12)
    assert theory.safe_set_certificate(2.0, inv, np.zeros((3, 3)), 0.0, lam=0.5) == 0.0
    assert theory.iota_default(0.3) == pytest.approx(0.03)


@pytest.mark.parametrize(
    ("make_env", "k_prime"),
    [
        (lambda: MergeEnv(grid_step=0.25), 8),
        (lambda: LinearMDPEnv(n_states=4, d=5, horizon=3, n_actions=6, seed=1), 8),
        (lambda: _Disc(axis="uniform"), 8),
    ],
)
def test_certificate_bounds_the_exact_maximum_over_every_state(make_env, k_prime):
    """At every state, visited or not, and under the radius at the cap (not the current one)."""
    env = make_env()
    env.reset(seed=3)
    agent = NCSLSVI(env, k_prime=k_prime, episodes=20, rng=np.random.default_rng(1),
                    record_certificate=True, **FAST)
    visited: list[list] = [[] for _ in range(agent.H)]
    ratios = []
    for _ in range(k_prime):  # the certificate is computed in phase 1
        row = _play_logging(agent, env, visited)
        assert agent.resolved_config()["certificate_scope"] in ("declared", "every state")
        exact = _brute_force_certificate(agent, _every_difference(env, agent))
        assert np.all(row["certificate"] >= exact * (1 - 1e-9))
        ratios.append(row["certificate"] / exact)
        # the radius at the cap is never below the radius now
        assert all(_beta_2_at_cap(agent, h, 0.0) >= agent._beta_2(h) - 1e-12
                   for h in range(agent.H))
    # close to the exact maximum (measured <= 1.12), far below the full-space bound
    assert np.max(ratios) <= 1.5


def _play_logging(agent, env, visited):
    """Run one episode of ``agent`` on ``env``, appending each step's state to ``visited``."""
    step = env.step
    h = [0]

    def logged(action):
        visited[h[0]].append(env.unwrapped.state if hasattr(env.unwrapped, "state")
                             else None)
        h[0] += 1
        return step(action)

    env.step = logged
    try:
        return agent.run_episode(env)
    finally:
        del env.step


# ----------------------------------------------------------------------- the stopping rule
def _auto(seed, **kw):
    env = _Disc(axis="uniform")
    record = train(env, "ncs-lsvi", episodes=kw.pop("episodes", 400), seed=seed,
                   k_prime="auto", iota=0.25, gamma_norm_bound=math.sqrt(1.25),
                   update_schedule="doubling", **FAST, **kw)
    return env, record


def test_auto_never_stops_before_the_data_certify_it():
    ends = []
    for seed in range(4):
        _, rec = _auto(seed)
        end, cfg = rec.config["phase1_end"], rec.config
        ends.append(end)
        assert cfg["phase1_end_reason"] == "certified", cfg["phase1_end_reason"]
        threshold = cfg["certificate_threshold"]
        assert threshold == pytest.approx(0.25 / 4)
        cert = rec["certificate"]
        # every episode before the end fails at some step; the last phase-1 episode passes
        assert np.all(np.any(cert[: end - 1] > threshold, axis=1))
        assert np.all(cert[end - 1] <= threshold)
        assert np.all(rec["phase"][:end] == 1) and np.all(rec["phase"][end:] == 2)
        assert rec.total_violations == 0
    assert len(set(ends)) > 1  # a data-dependent K'


def test_lemma_conclusion_once_certified_every_iota_half_safe_candidate_is_admitted():
    """A^{iota/2}_h(s) ⊂ A^k_h(s) at every visited state once the certificate holds."""
    iota, checked, failures_before = 0.25, 0, 0
    for seed in range(30):
        env = _Disc(axis="uniform")
        env.reset(seed=seed)
        agent = NCSLSVI(env, k_prime="auto", iota=iota, episodes=300,
                        gamma_norm_bound=math.sqrt(1.25), rng=np.random.default_rng(seed),
                        **FAST)
        while agent.phase1_end is None:
            agent.run_episode(env)
            if agent.k == 1:  # one episode of data: the inclusion must not hold yet
                failures_before += _missing(env, agent, iota) > 0
        assert agent.phase1_end_reason == "certified"
        for _ in range(3):  # and it keeps holding in phase 2 (more data, same event)
            checked += 1
            assert _missing(env, agent, iota) == 0
            agent.run_episode(env)
    assert checked == 90 and failures_before == 30


def _missing(env, agent, iota):
    """iota/2-safe candidates outside the estimated safe set, over both states and steps."""
    missing = 0
    for s in (0, 1):
        for h in range(env.horizon):
            grid = env.candidate_actions(s, h)
            margin = 0.3 - env.true_constraint_values(s, grid, h)[:, 0]
            missing += int(np.sum((margin >= iota / 2) & ~agent.estimated_safe_set(s, h, grid)))
    return missing


def test_cap_is_respected_reported_and_equals_the_fixed_run():
    _, rec = _auto(0, k_prime_cap=40, episodes=60)
    assert rec.config["phase1_end"] == 40 and rec.config["phase1_end_reason"] == "cap"
    assert np.all(rec["phase"][:40] == 1) and np.all(rec["phase"][40:] == 2)
    assert np.all(np.any(rec["certificate"][:40] > rec.config["certificate_threshold"], axis=1))
    fixed = train(_Disc(axis="uniform"), "ncs-lsvi", episodes=60, seed=0, k_prime=40,
                  iota=0.25, gamma_norm_bound=math.sqrt(1.25), update_schedule="doubling",
                  record_certificate=True, **FAST)
    assert fixed.config["phase1_end"] == 40 and fixed.config["phase1_end_reason"] == "fixed"
    assert np.array_equal(fixed["regret"], rec["regret"])
    assert np.array_equal(fixed["certificate"], rec["certificate"], equal_nan=True)


def test_fixed_k_prime_records_the_certificate_for_diagnosis():
    rec = train(MergeEnv(grid_step=0.5), "ncs-lsvi", episodes=6, seed=0, k_prime=3,
                record_certificate=True, **FAST)
    assert rec["certificate"].shape == (6, 3) and np.all(np.isfinite(rec["certificate"][:3]))
    assert np.all(np.isnan(rec["certificate"][3:]))  # phase 2: nothing stops on it
    # off (the default), the diagnosis is skipped and nothing the agent learns changes
    quiet = train(MergeEnv(grid_step=0.5), "ncs-lsvi", episodes=6, seed=0, k_prime=3, **FAST)
    assert np.all(np.isnan(quiet["certificate"]))
    for column in ("regret", "return", "safe_set_size"):
        assert np.array_equal(quiet[column], rec[column])
    assert rec.config["phase1_end"] == 3 and rec.config["phase1_end_reason"] == "fixed"
    assert rec.config["iota"] == pytest.approx(rec.config["tau"] / 10)
    slucb = train(MergeEnv(grid_step=0.5, collav=False), "slucb-qvi", episodes=2, seed=0, **FAST)
    assert slucb.config["phase1_end"] == 0 and slucb.config["phase1_end_reason"] == "fixed"
    # unfinished auto run: phase 1 has not ended
    short = train(MergeEnv(grid_step=0.5), "ncs-lsvi", episodes=3, seed=0, k_prime="auto",
                  **FAST)
    assert short.config["phase1_end"] is None and np.all(short["phase"] == 1)


# ----------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"k_prime": "auto", "iota": 0.0}, r"iota must be a number in \(0, tau\), got 0.0"),
        ({"k_prime": "auto", "iota": -1.0}, r"iota must be a number in \(0, tau\)"),
        ({"k_prime": "auto", "iota": float("nan")}, r"iota must be a number in \(0, tau\)"),
        ({"k_prime": "auto", "iota": 0.2, "tau": 0.2},
         r"iota must be a number in \(0, tau = 0.2\)"),
        ({"k_prime": "auto", "iota": 0.5}, r"iota must be a number in \(0, tau = 0.301\)"),
        ({"k_prime": "auto", "k_prime_cap": 0}, "k_prime_cap must be an integer >= 1, got 0"),
        ({"k_prime": "auto", "k_prime_cap": 2.5}, "k_prime_cap must be an integer >= 1"),
        ({"k_prime": "often"}, "k_prime must be an integer >= 0 or 'auto', got 'often'"),
        ({"k_prime": "auto", "iota": 0.1, "tau": -1.0}, "tau must be a finite number > 0"),
    ],
)
def test_bad_auto_input_is_one_line_naming_the_argument_and_range(kw, match):
    env = MergeEnv()
    with pytest.raises(HyperparameterError, match=match) as info:
        train(env, "ncs-lsvi", episodes=5, seed=0, **kw)
    assert "\n" not in str(info.value)
    assert env.step_index == 0 and env._state is None


def test_slucb_qvi_refuses_auto():
    with pytest.raises(HyperparameterError, match="k_prime must be 0"):
        train("MergeStarConvex-v0", "slucb-qvi", episodes=2, k_prime="auto")


def test_cli_accepts_auto_and_refuses_bad_values(tmp_path):
    def cli(*args):
        return subprocess.run([sys.executable, "-m", "safelsvi", "run", "Merge-v0", "ncs-lsvi",
                               "--episodes", "4", "--backend", "serial", "--quiet", *args],
                              capture_output=True, text=True)

    ok = cli("--k-prime", "auto", "--set", "k_prime_cap=2", "--env-set", "grid_step=0.5",
             "--out", str(tmp_path / "ok"))
    assert ok.returncode == 0, ok.stderr
    import json

    config = json.loads((tmp_path / "ok" / "config.json").read_text())
    assert "auto" in json.dumps(config)
    for args, word in ((("--k-prime", "soon"), "k_prime"), (("--k-prime", "auto", "--set",
                                                                "iota=0.5"), "iota"),
                       (("--k-prime", "auto", "--set", "k_prime_cap=0"), "k_prime_cap")):
        bad = cli(*args, "--out", str(tmp_path / "bad"))
        assert bad.returncode == 2 and word in bad.stderr
        assert len(bad.stderr.strip().splitlines()) == 1
        assert not (tmp_path / "bad").exists()


def test_sweep_with_phase2_episodes_gives_auto_its_cap_plus_phase_2(tmp_path):
    from safelsvi.running.sweep import load_sweep

    path = tmp_path / "s.toml"
    path.write_text('name = "a"\nphase2_episodes = 4\nseeds = "0"\n[[grid]]\n'
                    'env = ["Merge-v0"]\nalgorithm = ["ncs-lsvi"]\n[grid.hyperparameters]\n'
                    'k_prime = [2, "auto"]\nk_prime_cap = [3]\n')
    spec = load_sweep(path)
    assert sorted(run.episodes for run in spec.runs) == [6, 7]


# ----------------------------------------------------------------------- every state, every k
class _Unvisited(_Disc):
    """_Disc with a third state that no episode reaches, whose candidates are twice as far
    from a0 (the grid scaled by 2): a bound over the visited states misses them."""

    def __init__(self, **kw):
        super().__init__(**kw)
        from gymnasium import spaces

        self.observation_space = spaces.Discrete(3)

    C = (0.2, 0.4, 0.6)

    def candidate_actions(self, s, h):
        return self.GRID * (2.0 if int(s) == 2 else 1.0)


def test_an_unvisited_state_breaks_the_visited_bound_and_not_the_certificate():
    env = _Unvisited(axis="uniform")
    env.reset(seed=0)
    agent = NCSLSVI(env, k_prime=20, episodes=40, rng=np.random.default_rng(0),
                    record_certificate=True, **FAST)
    visited_only = safelsvi.agents.certificate.SafeSetCertificate(agent.H, agent.d)
    for _ in range(20):
        row = agent.run_episode(env)
        for h, s in enumerate((0, 1)):  # the states the episode visited (it alternates 0, 1)
            visited_only.observe(h, agent._candidates(s, h).phi)
    assert agent.resolved_config()["certificate_scope"] == "every state"
    for h in range(agent.H):
        inv = agent.steps[h].g_reg.inverse
        far = agent._candidates(2, h)
        x = far.phi[1:] - far.phi[0]
        exact_far = agent._beta_2(h) * float(np.max(np.sqrt(np.einsum("ij,jk,ik->i", x, inv, x))))
        # the visited-states bound (the radius of now) is below a difference at state 2 ...
        assert visited_only.value(h, agent._beta_2(h), inv, agent._lam) < exact_far
        # ... the certificate (every state, the radius at the cap) is not
        assert row["certificate"][h] >= exact_far


def test_once_certified_the_bound_holds_at_every_later_episode_up_to_k():
    """The log-det radius grows with the data; the certificate uses its value at the cap, so
    beta_2(k) max_x ||x||_{Lambda_k^-1} over every state stays below it for every k <= K."""
    env = _Disc(axis="uniform")
    env.reset(seed=3)
    K = 400
    agent = NCSLSVI(env, k_prime="auto", iota=0.25, episodes=K,
                    gamma_norm_bound=math.sqrt(1.25), rng=np.random.default_rng(3), **FAST)
    while agent.phase1_end is None:
        cert = agent.run_episode(env)["certificate"]
    assert agent.phase1_end_reason == "certified" and np.all(cert <= 0.25 / 4)
    # the same bound under the radius of episode K' (what the certificate used to be)
    at_k_prime = [agent.certificate.value(h, agent._beta_2(h), agent.steps[h].g_reg.inverse,
                                          agent._lam) for h in range(agent.H)]
    x = np.vstack([agent._candidates(s, 0).phi[1:] - agent._candidates(s, 0).phi[0]
                   for s in (0, 1)])
    worst_at_k_prime = 0.0
    while agent.k < K:
        agent.run_episode(env)
        for h in range(agent.H):
            inv = agent.steps[h].g_reg.inverse
            now = agent._beta_2(h) * float(np.max(np.sqrt(np.einsum("ij,jk,ik->i", x, inv, x))))
            assert now <= cert[h] * (1 + 1e-9)
            worst_at_k_prime = max(worst_at_k_prime, now / at_k_prime[h])
    # with the radius of episode K' the bound breaks later (measured 1.007): the cap is needed
    assert worst_at_k_prime > 1.0


def test_log_det_ratio_bound_closed_form_and_upper_bound():
    # Lambda = c I: the determinant-trace inequality is an equality
    d, lam = 3, 0.5
    assert theory.log_det_ratio_bound(d * 2.0, 0, 1.0, lam, d) == pytest.approx(
        d * math.log(2.0 / lam), rel=1e-12)
    # after more rows of norm <= 0.4 the true log-det ratio stays below the bound
    rng = np.random.default_rng(0)
    rows = rng.normal(size=(50, d))
    rows *= (0.4 * rng.random(50) / np.linalg.norm(rows, axis=1))[:, None]
    gram = lam * np.eye(d) + rows[:10].T @ rows[:10]
    bound = theory.log_det_ratio_bound(np.trace(gram), 40, 0.4, lam, d)
    final = lam * np.eye(d) + rows.T @ rows
    assert np.linalg.slogdet(final)[1] - d * math.log(lam) <= bound
    with pytest.raises(ValueError, match="remaining must be an integer >= 0"):
        theory.log_det_ratio_bound(1.0, -1, 0.4, lam, d)


def test_record_certificate_takes_a_boolean():
    with pytest.raises(HyperparameterError, match="record_certificate must be true or false, "
                                                  "got 'yes'"):
        NCSLSVI(LinearMDPEnv(), k_prime=1, record_certificate="yes")
