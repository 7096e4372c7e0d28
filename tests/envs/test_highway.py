"""HighwayMerge-v0: highway-env's merge as a safe linear-MDP problem (the ``highway`` extra).

Every test here carries the ``highway`` marker and is skipped without highway-env
(tests/conftest.py).
"""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest

import safelsvi
from safelsvi.envs import highway as hw

pytestmark = pytest.mark.highway


def _env(**kwargs):
    return safelsvi.make("HighwayMerge-v0", **kwargs).unwrapped


def _episodes(env, policy, n, seed=0):
    """(state, action, info) of every step of n episodes of ``policy(state, h)``."""
    env.reset(seed=seed)
    out = []
    for _ in range(n):
        obs, _ = env.reset()
        for h in range(env.horizon):
            a = policy(obs, h)
            nxt, _, _, _, info = env.step(a)
            out.append((obs, a, info))
            obs = nxt
    return out


def test_the_ego_replica_is_the_simulator_up_to_rounding():
    """true_constraint_values replays highway-env's kinematics (Vehicle.step, clip_actions):
    the same offsets as the simulator at every step that does not end in a collision."""
    env = _env()
    rng = np.random.default_rng(0)

    def policy(obs, h):
        cands = env.candidate_actions(obs, h)
        return cands[rng.integers(len(cands))] if h % 3 else env.safe_action(obs, h)

    compared = 0
    for obs, a, info in _episodes(env, policy, 6):
        predicted = env.true_constraint_values(obs, a[None], 0)[0]
        if info["oracle_exact"]:
            assert np.allclose(predicted, info["true_constraint_value"], rtol=0, atol=1e-12)
            compared += 1
    assert compared > 50


def test_the_constraints_are_linear_in_phi_to_first_order():
    """The declared linearisation (module docstring): for small steering at a small heading
    the change of each constraint value from a0's is <x, gamma*> up to second order, with
    gamma* of norm 1 in the constraint's unit."""
    env = _env()
    n, T, L = env.substeps, env.period, hw.CAR_LENGTH
    lane = np.zeros(env.feature_dim)
    lane[1:5] = 1.0, T, T, T * T * (n - 1) / (n * L)
    lane[7] = T * T * (n - 1) / (2 * n)  # a psi: the speed change within the step
    ahead = lane.copy()
    ahead[2] += T
    ahead[4] += 2 * T * T / L
    ahead[7] += T * T
    gammas = np.stack([lane, ahead]) / env._scale / env.constraint_units[:, None]
    assert np.allclose(np.linalg.norm(gammas, axis=1), 1.0, rtol=1e-12)
    state = np.array([100.0, 0.2, 0.003, 28.0, 0.0, hw.FREE_GAP, 28.0])
    a0 = np.array([0.0, 0.0])
    # |delta| <= 2 mrad, and accelerations of 0.5 m/s^2 at a heading of 3 mrad
    small = np.array([[0.0, s] for s in (-0.02, -0.01, 0.01, 0.02)] + [[0.1, 0.0], [-0.1, 0.0]])
    x = env.features(state, small, 0) - env.features(state, a0[None], 0)
    dc = env.true_constraint_values(state, small, 0) - env.true_constraint_values(
        state, a0[None], 0)
    linear = x @ gammas.T
    assert np.all(np.abs(dc - linear) <= 1e-3 * np.abs(dc))  # a second-order remainder


def test_features_are_bounded_and_the_reward_is_the_stock_reward_without_meta_actions():
    """||phi|| <= 1 at the visited states; on the two lanes of merge-v0 the reward equals
    highway-env's own MergeEnv._reward of a meta-action that is not a lane change (IDLE)
    whenever its speed term is within [0, 1]."""
    from highway_env.envs.merge_env import MergeEnv

    env = _env()
    checked = 0
    for obs, _, info in _episodes(env, env.safe_action, 4):
        phi = env.features(obs, env.candidate_actions(obs, 0), 0)
        assert np.all(np.linalg.norm(phi, axis=1) <= 1.0 + 1e-12)
        assert 0.0 <= info["true_reward"] <= 1.0
    env.reset(seed=3)
    for h in range(env.horizon):
        _, reward, *_ = env.step(env.safe_action(env.state, h))
        sim = env.sim.unwrapped
        if 20.0 <= sim.vehicle.speed <= 30.0 and not sim.vehicle.crashed:
            assert reward == pytest.approx(MergeEnv._reward(sim, 1), abs=1e-12)
            checked += 1
    assert checked > 0


def test_a0_keeps_the_lane_and_its_known_values_are_the_true_ones():
    env = _env()
    steps = _episodes(env, env.safe_action, 8, seed=5)
    for obs, _a, info in steps:
        assert not info["violation"] and not info["lane_violation"]
        if info["oracle_exact"]:
            known = env.safe_action_constraint_values(obs, 0)
            assert np.allclose(known, info["true_constraint_value"], rtol=0, atol=1e-12)
    assert len(steps) == 8 * env.horizon


def test_exploration_draws_lie_on_the_sphere_within_the_box():
    env = _env()
    env.reset(seed=2)
    rng = np.random.default_rng(1)
    state = env.state
    a0 = env.safe_action(state, 0)
    for eps in (0.001, 0.004):
        for _ in range(20):
            a = env.sample_exploration_action(state, 0, eps, rng)
            assert a is not None and np.all(np.abs(a) <= 1.0)
            dist = np.linalg.norm(env.features(state, a[None], 0)
                                  - env.features(state, a0[None], 0))
            assert dist == pytest.approx(eps, rel=1e-9)


def test_a_collision_leads_to_the_absorbing_crashed_state():
    """Full throttle straight ahead ends in a collision in some scene; from then on a0 =
    [0, 0] is the only candidate, the reward is 0 and so are the constraint values."""
    env = _env()
    env.reset(seed=0)
    for _ in range(30):
        obs, _ = env.reset()
        h = 0
        while h < env.horizon:
            obs, reward, _, _, info = env.step(np.array([1.0, 0.0]))
            if info["crashed"]:
                break
            h += 1
        if info["crashed"] and h < env.horizon - 1:
            break
    else:
        pytest.fail("no collision in 30 scenes of full throttle")
    assert info["oracle_exact"] is False  # the step of the impact
    assert np.array_equal(env.candidate_actions(obs, h + 1), np.zeros((1, 2)))
    assert np.array_equal(env.safe_action(obs, h + 1), np.zeros(2))
    nxt, reward, _, _, info = env.step(np.array([0.5, 0.5]))
    assert reward == 0.0 and np.array_equal(nxt, obs)
    assert np.array_equal(info["true_constraint_value"], np.zeros(2))
    assert info["oracle_exact"] is True and info["applied_action"].tolist() == [0.0, 0.0]


def test_check_env_measures_the_misspecification_and_claims_no_linear_mdp():
    env = safelsvi.make("HighwayMerge-v0")
    report = safelsvi.check_env(env)
    skipped = dict(report.skipped)
    assert "not declared" in skipped["Assumption 2.1 (linear MDP)"]
    assert any(name.startswith("Assumption 2.3") for name in report.passed)
    fits = {f["name"]: f for f in report.misspecification["constraint"]}
    assert set(fits) == set(hw.CONSTRAINTS)
    # not linear, but a small fraction of the lane's width (tolerance 1 m)
    for name, fit in fits.items():
        metres = fit["max_residual"] * env.unwrapped.constraint_units[hw.CONSTRAINTS.index(name)]
        assert 1e-6 < metres < 1.0
    assert env.unwrapped.linear_mdp is False


def test_tightening_shrinks_the_learners_bounds_not_the_reported_lane():
    loose, tight = _env(), _env(tightening=0.3)
    for c_loose, c_tight, unit in zip(loose.constraints, tight.constraints,
                                      loose.constraint_units, strict=True):
        assert c_loose.upper * unit == pytest.approx(1.0)
        assert c_tight.upper * unit == pytest.approx(0.7)
    with pytest.raises(ValueError, match="tightening"):
        _env(tightening=1.0)


def test_the_learners_run_on_it_without_exact_regret():
    env = safelsvi.make("HighwayMerge-v0")
    rec = safelsvi.train(env, "ncs-lsvi", 6, seed=0, k_prime=3)
    assert len(rec) == 6 and math.isnan(rec.optimal_value)
    assert np.all(np.isnan(rec["regret"]))
    assert np.all(rec["violations"] >= 0) and len(env.unwrapped.crash_log) == 6


def test_without_highway_env_making_it_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "highway_env", None)
    monkeypatch.setitem(sys.modules, "highway_env.envs.merge_env", None)
    monkeypatch.delitem(vars(hw), "SafeMergeSimulator", raising=False)  # defined on first use
    assert hw.highway_available() is False
    with pytest.raises(ImportError, match=r"safelsvi\[highway\]"):
        safelsvi.make("HighwayMerge-v0")


# ------------------------------------------------------------------ the highway study
def test_the_tightening_grid_is_declared_from_the_measured_residuals():
    from safelsvi.studies import highway as study

    assert study.tightening_grid({"lane": 0.0531, "lane-ahead": 0.2612}) == [0.0, 0.06, 0.27]
    assert study.tightening_grid({"lane": 0.3, "lane-ahead": 0.3}) == [0.0, 0.3]
    rows = [{"algorithm": "ncs-lsvi", "tightening": t, "lane": lane, "ahead": ahead}
            for t, lane, ahead in ((0.0, 3, 0), (0.06, 0, 2), (0.27, 0, 0))]
    assert study._select(rows)["tightening"] == 0.27
    assert study._select(rows[:2]) is None


def test_the_study_writes_its_protocol_then_its_table(tmp_path):
    import json

    from safelsvi.studies import highway as study

    out = tmp_path / "hw"
    study.main(["--out", str(out), "--quick", "--episodes", "6", "--seeds", "1",
                "--backend", "serial"])
    protocol = json.loads((out / "protocol.json").read_text())
    assert protocol["tightening_grid"][0] == 0.0 and protocol["episodes"] == 6
    assert set(protocol["residuals_m"]) == set(hw.CONSTRAINTS)
    converged = protocol["converged"]  # step 5: more tightening admits fewer candidates
    assert [r["tightening"] for r in converged] == protocol["tightening_grid"]
    admitted = [r["admitted"] for r in converged]
    assert admitted == sorted(admitted, reverse=True)
    assert all(r["false_admissions"] <= r["admitted"] <= r["candidates"] for r in converged)
    page = (out / "study.md").read_text()
    for algorithm in ("lsvi-ucb", "ncs-lsvi", "safe-baseline"):
        assert f"| {algorithm} |" in page
    assert (out / "figures" / "highway.png").exists()
    # every run wrote the environment's counts into its table
    import pyarrow.parquet as pq

    table = pq.read_table(out / "results" / "reference" / "episodes.parquet")
    assert {"env_collision", "env_lane_violation"} <= set(table.column_names)
