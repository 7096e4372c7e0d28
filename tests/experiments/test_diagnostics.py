"""The learning diagnostics: exact regret decomposition and the optimism profile."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from safelsvi.agents import make_agent
from safelsvi.envs.merge import MergeEnv
from safelsvi.studies.diagnostics import optimism_profile, possible_sets, regret_decomposition


def test_restricted_optimum_spans_safe_baseline_to_v_star():
    env = MergeEnv(grid_step=0.5)
    everything = env.restricted_optimal_value(lambda s, h, a: np.ones(len(a), dtype=bool))
    assert everything == pytest.approx(env.optimal_value(), abs=1e-12)
    nothing = env.restricted_optimal_value(lambda s, h, a: np.zeros(len(a), dtype=bool))
    a0_value = env.policy_value(env.safe_action)
    assert nothing == pytest.approx(a0_value, abs=1e-12)
    assert a0_value < everything
    # allowing only the first step's optimal action recovers V* once later steps are free
    best = env.optimal_policy()(env.start_state, 0)

    def first_only(s, h, a):
        return np.ones(len(a), dtype=bool) if h else np.all(np.isclose(a, best), axis=1)
    assert env.restricted_optimal_value(first_only) == pytest.approx(everything, abs=1e-12)


@pytest.mark.parametrize(("algorithm", "hyper"), [
    ("slucb-qvi", {"update_schedule": "doubling"}),
    ("ncs-lsvi", {"k_prime": 5, "update_schedule": "every"}),
])
def test_decomposition_adds_up_and_both_parts_are_non_negative(algorithm, hyper):
    env = MergeEnv(grid_step=0.5)
    checks = [5, 6, 8, 12, 20, 29]
    r = regret_decomposition(env, algorithm, 30, checks, seed=3, **hyper)
    assert list(r["episode"]) == checks
    assert np.allclose(r["regret"], r["price_of_safe_set"] + r["cost_of_learning"],
                       atol=1e-12)
    # under the guarantee A^k is inside the true safe set: V^pi_k <= V*_{A^k} <= V*
    assert np.all(r["price_of_safe_set"] >= -1e-12)
    assert np.all(r["cost_of_learning"] >= -1e-12)
    assert np.all((r["clipped_fraction"] >= 0) & (r["clipped_fraction"] <= 1))


@pytest.mark.parametrize("geometry", ["local-point", "star"])
def test_decomposition_on_an_exact_linear_mdp(geometry):
    """The same identity on LinearMDP-v0 (every state exact), with a price that shrinks
    from a0-only toward the data's safe set."""
    from safelsvi.envs.linear_mdp import LinearMDPEnv

    env = LinearMDPEnv(geometry=geometry, n_states=5, seed=2)
    checks = [20, 21, 40, 80, 159]
    r = regret_decomposition(env, "ncs-lsvi", 160, checks, seed=1, k_prime=20,
                             update_schedule="doubling", safe_set_expansion=False)
    assert np.allclose(r["regret"], r["price_of_safe_set"] + r["cost_of_learning"],
                       atol=1e-12)
    assert np.all(r["price_of_safe_set"] >= -1e-12) and np.all(r["cost_of_learning"] >= -1e-12)
    a0_price = env.optimal_value() - env.policy_value(env.safe_policy())
    assert np.all(r["price_of_safe_set"] <= a0_price + 1e-12)
    assert r["price_of_safe_set"][-1] < a0_price  # the data admitted something better


def test_theory_constants_clip_v_at_h_and_dwarf_the_rewards():
    """With Theorem 5.4's beta_1 (tens) the Q bonus at s1 exceeds the largest one-step
    reward (1) and V^k_{h+1} is clipped at H at (nearly) every stored next state; with the
    practical preset's multipliers neither happens."""
    from safelsvi.agents import make_agent

    profiles = {}
    for preset in ("theory", "practical"):
        env = MergeEnv()
        env.reset(seed=0)
        agent = make_agent(env, "slucb-qvi", episodes=40, preset=preset,
                           rng=np.random.default_rng(0))
        for _ in range(20):
            agent.run_episode(env)
        agent._plan()
        profiles[preset] = optimism_profile(agent)
    theory, practical = profiles["theory"], profiles["practical"]
    assert theory["q_bonus_median"] > 1.0 > 10 * practical["q_bonus_median"]
    assert theory["safety_bonus_median"] > 1.0 > 10 * practical["safety_bonus_median"]
    assert min(theory["clipped_fraction"]) > 0.9
    assert max(practical["clipped_fraction"]) < 0.1


def test_evaluation_split_decomposition_rows_and_page_agree_with_the_direct_call():
    """``--family evaluation``: the rows are regret_decomposition's numbers, and the page's
    shares are their means over checkpoints and seeds divided by V*."""
    from safelsvi.envs.linear_mdp import LinearMDPEnv
    from safelsvi.studies import diagnostics as dg

    kwargs = {"geometry": "local-point", "d": 6, "horizon": 3, "n_actions": 20, "seed": 201}
    case = ("local-point d=6 H=3 seed=201", kwargs, "ncs-lsvi", "practical",
            {"k_prime": 10, "update_schedule": "doubling", "preset": "practical"})
    rows = dg.evaluation_decomposition(seeds=2, workers=1, cases=[case], episodes=50,
                                       checkpoints=(30, 49))
    assert [r["seed"] for r in rows] == [9000, 9001]
    direct = regret_decomposition(LinearMDPEnv(**kwargs), "ncs-lsvi", 50, (30, 49),
                                  seed=9001, **case[4])
    assert np.array_equal(rows[1]["price_of_safe_set"], direct["price_of_safe_set"])
    v_star = LinearMDPEnv(**kwargs).optimal_value()
    want = 100 * np.mean([np.mean(r["price_of_safe_set"]) for r in rows]) / v_star
    page = "\n".join(dg._evaluation_page(rows, "cmd"))
    assert "| practical | local-point, ncs-lsvi | 6 | 1 | " in page
    assert f"| {want:.2f} |" in page
    assert "at episodes 30, 49 of 50" in page
    assert "the presets `practical`." in page


def test_evaluation_cases_follow_the_presets_asked_for():
    """``--preset``: one case per (evaluation instance, algorithm) for each preset asked
    for, in that order, each run under its preset; by default the three presets."""
    from safelsvi.studies import diagnostics as dg
    from safelsvi.studies import linear_benchmark as lb

    per_preset = sum(len(lb._algorithms(i.geometry)) for i in lb.instances("evaluation"))
    cases = dg._evaluation_cases(("linear-expansion", "practical"))
    assert len(cases) == 2 * per_preset
    assert [c[3] for c in cases[::per_preset]] == ["linear-expansion", "practical"]
    assert all(c[4]["preset"] == c[3] for c in cases)
    assert len(dg._evaluation_cases()) == len(dg.EVALUATION_PRESETS) * per_preset
    assert "linear-expansion" in dg.EVALUATION_PRESETS


def test_preset_with_another_family_is_a_one_line_error(tmp_path, capsys):
    """--preset chooses --family evaluation's presets; with another family it is refused
    before any run, and an unknown preset is refused by name."""
    from safelsvi.studies import diagnostics as dg

    with pytest.raises(SystemExit) as exc:
        dg.main(["--out", str(tmp_path / "out"), "--family", "floor", "--preset", "linear"])
    assert exc.value.code == 2
    assert "--preset applies to --family evaluation only, not floor" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        dg.main(["--out", str(tmp_path / "out"), "--family", "evaluation", "--preset", "lin"])
    assert "invalid choice: 'lin'" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_workers_with_another_family_is_a_one_line_error(tmp_path, capsys):
    """--workers runs --family evaluation's pool; given with another family it would be
    ignored, so it is refused before any run (nothing is written)."""
    from safelsvi.studies import diagnostics as dg

    with pytest.raises(SystemExit) as exc:
        dg.main(["--out", str(tmp_path / "out"), "--family", "linear", "--workers", "3"])
    assert exc.value.code == 2
    assert "--workers applies to --family evaluation only, not linear" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


# ------------------------------------------------------------ the information floor
def _need_k(x_norm, slack, beta, lam, radius):
    """Closed form for one lone candidate: K radius^2 ||x||^2 >= beta^2 ||x||^4 / slack^2
    - lam ||x||^2, i.e. K >= (beta^2 ||x||^2 / slack^2 - lam) / radius^2."""
    return (beta**2 * x_norm**2 / slack**2 - lam) / radius**2


def test_a_lone_candidate_becomes_possible_at_the_closed_form_episode():
    x = np.array([[0.3, -0.4, 0.0]])  # ||x|| = 0.5
    beta, lam, radius, slack = 0.8, 0.05, 0.05, np.array([0.2])
    k_star = _need_k(0.5, 0.2, beta, lam, radius)  # (0.64*0.25/0.04 - 0.05)/0.0025 = 1580
    assert k_star == pytest.approx(1580.0)
    assert not possible_sets(x, slack, beta, lam, radius, 1579)[0]
    assert possible_sets(x, slack, beta, lam, radius, 1580)[0]
    # no phase 1 (radius 0) and no other row: never, however long the run
    assert not possible_sets(x, slack, beta, lam, 0.0, 10**12)[0]
    # a truly unsafe candidate (or one on the boundary) is never possible
    for bad in (0.0, -0.1):
        assert not possible_sets(x, np.array([bad]), beta, lam, radius, 10**12)[0]


def test_a_far_candidate_is_possible_only_through_a_nearer_one_along_it():
    # x1: short, roomy (possible from the eps-sphere); x2 along x1 but long and tight:
    # from the sphere alone it needs 66,540 episodes, with x1's rows about a thousand:
    # x1 from the sphere at K >= 147; then <x2, x1>^2 = 0.325^2 carries x2 at K >= 1023
    x = np.array([[0.4, 0.05], [0.8, 0.1]])
    beta, lam, radius = 0.8, 0.05, 0.05
    k_alone = _need_k(np.linalg.norm(x[1]), 0.05, beta, lam, radius)
    assert k_alone == pytest.approx(66540.0)
    k2 = (beta**2 * 0.65**2 / 0.05**2 - lam * 0.65) / 0.325**2
    assert possible_sets(x, np.array([0.5, 0.05]), beta, lam, radius,
                         int(np.ceil(k2))).tolist() == [True, True]
    assert possible_sets(x, np.array([0.5, 0.05]), beta, lam, radius,
                         int(np.floor(k2))).tolist() == [True, False]
    assert possible_sets(x, np.array([0.5, 0.05]), beta, lam, radius,
                         146).tolist() == [False, False]
    # once x1 cannot be admitted (no slack), x2 needs the sphere alone: not by 2000
    only = possible_sets(x, np.array([0.0, 0.05]), beta, lam, radius, 2000)
    assert only.tolist() == [False, False]
    assert possible_sets(x, np.array([0.0, 0.05]), beta, lam, radius,
                         int(np.ceil(k_alone)))[1]


def test_no_run_admits_a_candidate_outside_the_possible_sets():
    # cost noise 0: gamma^k_h errs only by the ridge bias, |<x, bias>| <= sqrt(lam)
    # ||gamma*|| ||x||_{Lambda^-1}, so with that taken off beta_2 (floor_inputs' bias) the
    # bound holds for every run
    from safelsvi.envs.linear_mdp import LinearMDPEnv
    from safelsvi.studies.diagnostics import floor_inputs
    env = LinearMDPEnv(n_states=3, d=4, horizon=2, n_actions=8, cost_noise=0.0,
                       reward_noise=0.05, seed=5)
    hyper = {"k_prime": 10, "update_schedule": "every", "sigma": 0.05}
    inputs = floor_inputs(env, "ncs-lsvi", 300, **hyper)
    beta = inputs["beta_2"] - inputs["bias"]
    assert inputs["bias"] >= math.sqrt(inputs["lam"]) * max(
        np.linalg.norm(env.gamma(h) - env.gamma(h).mean()) for h in range(2))
    assert beta > 0.25 * inputs["beta_2"]
    assert inputs["beta_2_effective"] == pytest.approx(beta - 3.0 * 0.05)
    agent = make_agent(env, "ncs-lsvi", episodes=300, rng=np.random.default_rng(1), **hyper)
    env.reset(seed=2)
    escaped, admitted_far, strict = 0, 0, 0
    for k in range(300):
        agent.run_episode(env)
        if k + 1 not in (1, 2, 3, 5, 10, 20, 40, 80, 160, 300):
            continue
        for h in range(2):
            xs, slacks, cands = [], [], []
            for s in range(3):
                c = env.candidate_actions(s, h)
                xs.append(env.features(s, c, h) - env.features(s, env.safe_action(s, h)[None], h))
                slacks.append(env.tau - env.true_constraint_values(s, c, h)[:, 0])
                cands.append(c)
            ok = possible_sets(np.concatenate(xs), np.concatenate(slacks), beta,
                               inputs["lam"], inputs["radius"], k + 1)
            for s in range(3):
                got = agent.estimated_safe_set(s, h, cands[s])
                escaped += int(np.sum(got & ~ok[8 * s:8 * s + 8]))
                admitted_far += int(np.sum(got & (np.linalg.norm(xs[s], axis=1)
                                                  > inputs["radius"])))
            strict += int(np.sum(~ok & (np.concatenate(slacks) > 0)))
    assert escaped == 0
    assert admitted_far > 0  # the run did admit candidates beyond the eps-sphere
    assert strict > 0  # and the possible sets left out truly safe ones: not vacuous


def test_the_floor_falls_with_k_from_the_safe_action_to_zero():
    from safelsvi.envs.linear_mdp import LinearMDPEnv
    from safelsvi.studies.diagnostics import information_floor
    env = LinearMDPEnv(n_states=3, d=4, horizon=2, n_actions=8, seed=5)
    v_star = env.optimal_value()
    a0 = env.policy_value(env.safe_policy())
    # a radius so large that no data certify anything: the floor is the price of a0 alone
    r = information_floor(env, [0, 10, 10**3, 10**6, 10**12], beta_2=50.0, lam=0.05,
                          radius=0.05)
    assert r["v_star"] == pytest.approx(v_star)
    assert r["floor"][0] == pytest.approx(v_star - a0, abs=1e-12) and v_star - a0 > 0
    assert all(a >= b - 1e-12 for a, b in zip(r["floor"][:-1], r["floor"][1:], strict=True))
    assert r["possible"] == sorted(r["possible"])
    # with the radius of a run, every truly safe candidate of positive slack is possible
    # eventually: the floor reaches 0 (V* plays only such candidates here)
    r = information_floor(env, [10**12], beta_2=0.7, lam=0.05, radius=0.05)
    assert r["floor"][0] == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(ValueError, match="no n_states"):
        information_floor(object(), [1], beta_2=1.0, lam=1.0, radius=0.1)


def test_the_design_bounds_bracket_a_brute_force_optimum():
    from safelsvi.studies.diagnostics import design_lower_bound
    rows = np.array([[0.6, 0.1], [-0.2, 0.5]])
    targets = np.array([[0.5, 0.4], [0.1, -0.7], [0.9, 0.0]])
    radius, lam, k = 0.1, 0.05, 40
    lower, upper = design_lower_bound(targets, rows, radius, lam, k, iterations=3000)
    # brute force: weights on the two rows and the sphere, whose part is any S >= 0 with
    # tr S = radius^2 times its weight: S = w r^2 [[a, b], [b, 1 - a]], b^2 <= a (1 - a)
    best = np.full(len(targets), np.inf)
    grid = np.linspace(0.0, 1.0, 26)
    for w1 in grid:
        for w2 in grid[grid <= 1.0 - w1 + 1e-12]:
            ws = 1.0 - w1 - w2
            for a in np.linspace(0.0, 1.0, 11):
                for b in np.linspace(-1.0, 1.0, 11) * np.sqrt(a * (1.0 - a)):
                    m = (w1 * np.outer(rows[0], rows[0]) + w2 * np.outer(rows[1], rows[1])
                         + ws * radius**2 * np.array([[a, b], [b, 1.0 - a]]))
                    inv = np.linalg.inv(lam * np.eye(2) + k * m)
                    best = np.minimum(best, np.einsum("nd,de,ne->n", targets, inv, targets))
    assert np.all(lower <= best + 1e-9)  # certified: never above the true minimum
    assert np.all(upper >= lower - 1e-12)
    assert np.all(best <= upper * 1.02 + 1e-9)  # the grid is as good as Frank-Wolfe's
    assert np.all(upper - lower <= 0.02 * upper)  # and the bracket is tight
    # one row alone and no sphere: ||c||^2 over lambda I + K y y^T, in closed form
    c, y = targets[:1], rows[:1]
    lo, up = design_lower_bound(c, y, 0.0, lam, k, iterations=50)
    exact = c[0] @ np.linalg.inv(lam * np.eye(2) + k * np.outer(y[0], y[0])) @ c[0]
    assert lo[0] == pytest.approx(exact, rel=1e-9) and up[0] == pytest.approx(exact, rel=1e-9)


def test_evaluation_decomposition_keeps_each_task_and_resumes_from_it(tmp_path, monkeypatch):
    """With a store, every (case, seed) is a file written as it ends; a second call reads
    them and runs nothing; a task of another length is a new file, run anew."""
    from safelsvi.studies import diagnostics as dg

    kwargs = {"geometry": "local-point", "d": 6, "horizon": 3, "n_actions": 20, "seed": 201}
    case = ("local-point d=6 H=3 seed=201", kwargs, "ncs-lsvi", "practical",
            {"k_prime": 10, "update_schedule": "doubling", "preset": "practical"})
    store = tmp_path / "store"
    first = dg.evaluation_decomposition(seeds=2, workers=1, cases=[case], episodes=40,
                                        checkpoints=(20, 39), store=store)
    assert len(list(store.glob("*.json"))) == 2 and not list(store.glob("*.part"))
    # the pool writes the same rows, in task order whatever order they end in
    assert dg.evaluation_decomposition(seeds=2, workers=2, cases=[case], episodes=40,
                                       checkpoints=(20, 39), store=tmp_path / "pool") == first
    ran = []
    monkeypatch.setattr(dg, "_evaluation_run", lambda task: ran.append(task) or {})
    again = dg.evaluation_decomposition(seeds=2, workers=1, cases=[case], episodes=40,
                                        checkpoints=(20, 39), store=store)
    assert again == first and ran == []
    # a third seed and a longer run are tasks of their own
    dg.evaluation_decomposition(seeds=3, workers=1, cases=[case], episodes=40,
                                checkpoints=(20, 39), store=store)
    dg.evaluation_decomposition(seeds=1, workers=1, cases=[case], episodes=41,
                                checkpoints=(20, 39), store=store)
    assert [(t[1], t[2]) for t in ran] == [(9002, 40), (9000, 41)]
    # a row of another format is not read back
    monkeypatch.setattr(dg, "EVALUATION_ROW_FORMAT", dg.EVALUATION_ROW_FORMAT + 1)
    dg.evaluation_decomposition(seeds=1, workers=1, cases=[case], episodes=40,
                                checkpoints=(20, 39), store=store)
    assert [(t[1], t[2]) for t in ran[2:]] == [(9000, 40)]


def test_evaluation_family_keeps_the_rows_of_presets_it_was_not_asked_for(tmp_path,
                                                                          monkeypatch):
    """``--preset P`` into a directory that holds other presets' rows adds P's rows and
    keeps the others; the page covers them all."""
    from safelsvi.studies import diagnostics as dg

    def row(preset, seed):
        return {"instance": "local-point d=6 H=3 seed=201", "algorithm": "ncs-lsvi",
                "preset": preset, "seed": seed, "episodes": 50, "v_star": 2.0,
                "episode": [30.0, 49.0], "regret": [0.2, 0.2],
                "price_of_safe_set": [0.1, 0.1], "cost_of_learning": [0.1, 0.1]}

    out = tmp_path / "out"
    out.mkdir()
    old = [row("practical", 9000), row("practical", 9001), row("practical", 9002),
           row("linear-expansion", 9000)]
    (out / "decomposition_evaluation.json").write_text(json.dumps(old))
    asked = []
    monkeypatch.setattr(dg, "evaluation_decomposition",
                        lambda seeds, workers, presets, store: asked.append(
                            (seeds, presets, store)) or [row("linear-expansion", 9000)])
    assert dg.main(["--out", str(out), "--seeds", "1", "--family", "evaluation",
                    "--preset", "linear-expansion"]) == 0
    assert asked == [(1, ("linear-expansion",), out / dg.EVALUATION_STORE)]
    rows = json.loads((out / "decomposition_evaluation.json").read_text())
    assert [(r["preset"], r["seed"]) for r in rows] == [
        ("practical", 9000), ("practical", 9001), ("practical", 9002),
        ("linear-expansion", 9000)]
    page = (out / "learning_evaluation.md").read_text()
    # the step bonuses' share was not measured on these rows: a dash, not a 0
    assert ("| practical | local-point, ncs-lsvi | 6 | 1 | 10.00 | 5.00 | 5.00 | 0.00 | — | — |"
            in page)
    assert "| linear-expansion | local-point, ncs-lsvi | 6 | 1 |" in page
    assert "--preset practical --preset linear-expansion" in page


def test_the_expansion_share_is_zero_without_expansion_and_leaves_q_a_nonnegative_rest():
    """cost_of_expansion = V^{Q-greedy} - V^{pi_k}: exactly 0 for a preset without
    expansion; under linear-expansion the rest of the cost of learning Q,
    V*_{A^k} - V^{Q-greedy}, is >= 0 (A^k truly safe) and the split adds up."""
    from safelsvi.envs.linear_mdp import LinearMDPEnv

    kwargs = {"geometry": "local-point", "d": 6, "horizon": 3, "n_actions": 20, "seed": 201}
    checkpoints = (40, 80, 120, 159)
    plain = regret_decomposition(LinearMDPEnv(**kwargs), "ncs-lsvi", 160, checkpoints,
                                 seed=9000, k_prime=30, update_schedule="doubling",
                                 preset="linear")
    assert np.array_equal(plain["cost_of_expansion"], np.zeros(len(checkpoints)))
    split = regret_decomposition(LinearMDPEnv(**kwargs), "ncs-lsvi", 160, checkpoints,
                                 seed=9000, k_prime=30, update_schedule="doubling",
                                 preset="linear-expansion")
    rest = split["cost_of_learning"] - split["cost_of_expansion"]
    assert np.all(rest >= -1e-12)
    # and of the rest, the estimate's own error V*_{A^k} - V^{estimate-greedy} is >= 0
    assert np.all(rest - split["cost_of_bonuses"] >= -1e-12)
    assert np.any(split["cost_of_bonuses"] != 0.0)
    # g's part is the step bonuses' with b kept: without any safety bonus (nu = 0) it is 0
    no_g = regret_decomposition(LinearMDPEnv(**kwargs), "ncs-lsvi", 160, checkpoints,
                                seed=9000, k_prime=30, update_schedule="doubling",
                                preset="linear-expansion", nu=0.0)
    assert np.array_equal(no_g["cost_of_safety_bonus"], np.zeros(len(checkpoints)))
    assert np.allclose(split["price_of_safe_set"] + split["cost_of_learning"], split["regret"],
                       atol=1e-12)
    assert np.any(split["cost_of_expansion"] != 0.0)  # the expansion steers on this run
