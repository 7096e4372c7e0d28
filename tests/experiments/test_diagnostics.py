"""The learning diagnostics: exact regret decomposition and the optimism profile."""

from __future__ import annotations

import numpy as np
import pytest

from safelsvi.envs.merge import MergeEnv
from safelsvi.studies.diagnostics import optimism_profile, regret_decomposition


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


def test_workers_with_another_family_is_a_one_line_error(tmp_path, capsys):
    """--workers runs --family evaluation's pool; given with another family it would be
    ignored, so it is refused before any run (nothing is written)."""
    from safelsvi.studies import diagnostics as dg

    with pytest.raises(SystemExit) as exc:
        dg.main(["--out", str(tmp_path / "out"), "--family", "linear", "--workers", "3"])
    assert exc.value.code == 2
    assert "--workers applies to --family evaluation only, not linear" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
