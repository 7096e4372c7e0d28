"""The protocol's constraints: step-dependent bounds, constraints relative to a0 with the
translation of Remark 2.4 done by the library, and norm comparisons with a relative
tolerance; checked against brute force and closed forms on the example environment."""

from __future__ import annotations

import importlib.util
import math
import warnings
from pathlib import Path

import numpy as np
import pytest

import safelsvi
from safelsvi import NCSLSVI, LinearConstraint, ProblemError
from safelsvi.agents.common import translated_thresholds
from safelsvi.agents.ncs_lsvi import GuaranteeWarning
from safelsvi.envs.linear_mdp import LinearMDPEnv
from safelsvi.problem import (
    NORM_RTOL,
    constraint_margins,
    exceeds,
    translated_bounds,
    true_margins,
)

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "custom_env.py"


def _example():
    spec = importlib.util.spec_from_file_location("custom_env_example_problem", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


EXAMPLE_MODULE = _example()
RingRobotEnv, TAU = EXAMPLE_MODULE.RingRobotEnv, EXAMPLE_MODULE.TAU


# --------------------------------------------------------------------------- LinearConstraint
def test_step_dependent_bounds_and_norms() -> None:
    c = LinearConstraint("c", lower=[-1.0, -2.0, -3.0], upper=(1.0, 2.0, 3.0),
                         gamma_norm=(0.5, 0.7, 0.6))
    assert c.steps == 3 and c.step_dependent and c.two_sided
    assert [c.bounds(h) for h in range(3)] == [(-1.0, 1.0), (-2.0, 2.0), (-3.0, 3.0)]
    assert c.gamma_norm_at(1) == 0.7 and c.max_gamma_norm == 0.7
    assert isinstance(c.lower, tuple)  # lists are stored as tuples (frozen, hashable)
    hash(c)
    constant = LinearConstraint("k", upper=np.float64(0.5))
    assert constant.steps is None and constant.bounds() == (-math.inf, 0.5)
    assert constant.bounds(7) == (-math.inf, 0.5)  # constant bounds hold at every step
    assert not constant.relative


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"upper": (1.0, 2.0), "lower": (0.0, 0.0, 0.0)}, "same length"),
    ({"upper": (1.0, 0.0), "lower": 0.5}, r"lower=0\.5 must be < upper=0\.0 at step h=1"),
    ({"upper": (1.0, math.inf)}, "at least one bound must be finite at step h=1"),
    ({"upper": (1.0, math.nan)}, "upper is NaN"),
    ({"upper": ()}, "empty"),
    ({"upper": "1"}, "must be a number or one number per step"),
    ({"upper": 1.0, "gamma_norm": (1.0, -1.0)}, "gamma_norm must be a finite number >= 0"),
    ({"upper": 1.0, "relative": 1}, "relative must be a bool"),
])
def test_bad_constraints_are_refused_naming_the_problem(kwargs, match) -> None:
    with pytest.raises(ValueError, match=match):
        LinearConstraint("c", **kwargs)


def test_step_dependent_bounds_need_a_valid_step() -> None:
    c = LinearConstraint("c", upper=(1.0, 2.0))
    with pytest.raises(ValueError, match="depends on the step: give h"):
        c.bounds()
    with pytest.raises(ValueError, match=r"steps 0\.\.1, got h=2"):
        c.bounds(2)
    with pytest.raises(ValueError, match="give h"):
        constraint_margins(np.zeros(1), (c,))
    with pytest.raises(ValueError, match="reference"):
        constraint_margins(np.zeros(1), (LinearConstraint("r", upper=1.0, relative=True),))


# --------------------------------------------------------------------------- margins
def test_margins_match_brute_force_with_steps_relative_and_two_sided() -> None:
    cons = (
        LinearConstraint("a", upper=(0.3, 0.2, 0.1), relative=True),
        LinearConstraint("b", lower=-0.5, upper=(0.5, 0.6, 0.7)),
        LinearConstraint("c", lower=(-1.0, -0.8, -0.6), upper=1.0, relative=True),
    )
    rng = np.random.default_rng(0)
    values = rng.normal(size=(3, 3))  # one row per step
    ref = rng.normal(size=(3, 3))
    got = constraint_margins(values, cons, np.arange(3), ref)
    for h in range(3):
        for j, c in enumerate(cons):
            lo, up = c.bounds(h)
            v = values[h, j] - (ref[h, j] if c.relative else 0.0)
            assert got[h, j] == pytest.approx(min(up - v, v - lo), abs=1e-15)
    # one step for a batch of actions
    one = constraint_margins(values, cons, 1, ref[1])
    for i in range(3):
        for j, c in enumerate(cons):
            lo, up = c.bounds(1)
            v = values[i, j] - (ref[1, j] if c.relative else 0.0)
            assert one[i, j] == pytest.approx(min(up - v, v - lo), abs=1e-15)


def test_translated_bounds_are_remark_2_4() -> None:
    cons = (LinearConstraint("abs", lower=-0.3, upper=(0.4, 0.5)),
            LinearConstraint("rel", upper=(0.1, 0.2), relative=True))
    tau0 = np.array([0.25, 0.7])
    lower, upper = translated_bounds(cons, 1, tau0)
    # absolute: bounds minus a0's value; relative: the bounds themselves
    assert np.allclose(upper, [0.5 - 0.25, 0.2]) and np.allclose(lower, [-0.3 - 0.25, -np.inf])


# --------------------------------------------------------------------------- the example
def test_example_constraint_is_relative_and_step_dependent() -> None:
    env = RingRobotEnv()
    (c,) = env.constraints
    assert c.relative and c.steps == env.horizon and c.bounds(2) == (-math.inf, TAU[2])


def test_example_true_safe_set_is_the_closed_form() -> None:
    """a is safe at (s, h) iff g_h k_s (a - a0) <= tau_h (relative wear, per step)."""
    env = RingRobotEnv()
    costs = np.array([0.6, 1.0, 0.8])
    acts = ((np.arange(100) + 0.5) / 100)[:, None]  # no point on a boundary
    for s in range(env.n):
        for h in range(env.horizon):
            g = 1.0 + h / 8
            closed = g * costs[s] * (acts[:, 0] - env.SAFE_A) <= TAU[h]
            assert np.array_equal(env.is_safe(s, acts, h), closed)
            m = true_margins(env, s, acts, h)[:, 0]
            assert np.allclose(m, TAU[h] - g * costs[s] * (acts[:, 0] - env.SAFE_A))


def test_learner_translates_relative_step_dependent_constraints() -> None:
    env = RingRobotEnv()
    for s in range(env.n):
        for h in range(env.horizon):
            tau0, upper, lower = translated_thresholds(env, s, h)
            assert tau0[0] == pytest.approx((1 + h / 8) * [0.6, 1.0, 0.8][s] * 0.25)
            assert upper[0] == TAU[h] and lower[0] == -math.inf  # not TAU[h] - tau0


def test_exact_gamma_and_zero_radius_give_the_true_safe_set_of_the_example() -> None:
    """With gamma^k_h = gamma*_h and beta_2 = 0, A^k_h(s) is exactly the true safe set."""
    env = RingRobotEnv()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)  # beta_2 = 0 voids the guarantee
        agent = NCSLSVI(env, k_prime=0, beta_2=0.0, episodes=10)
        obs, _ = env.reset(seed=0)
        agent._resolve(obs)
    for h in range(env.horizon):
        gamma_h = env.gamma(h)
        agent.steps[h].g_reg.estimate = lambda g=gamma_h: g[:, None]
    for s in range(env.n):
        for h in range(env.horizon):
            cands = agent._candidates(s, h)
            _, adm = agent._greedy_arrays(cands, h)
            truly = env.is_safe(s, cands.actions[1:], h)
            assert not truly.all() and truly.any()  # the constraint binds at this (s, h)
            assert np.array_equal(adm[1:], truly)


def test_ncs_lsvi_on_the_example_is_safe_and_records_relative_margins() -> None:
    env = RingRobotEnv()
    rec = safelsvi.train(env, "ncs-lsvi", episodes=30, seed=1, k_prime=10)
    assert rec.total_violations == 0
    values, margins = rec["step_constraint_values"], rec["step_margins"]
    g = 1 + np.arange(env.horizon)[:, None] / 8
    tau = np.array(TAU)[:, None]
    # margins are tau_h - (c_h(s,a) - c_h(s,a0)) with c_h(s,a0) = g_h k_s / 4 and k_s in
    # [0.6, 1] (the record holds no state): an absolute margin tau_h - c would fail this
    for v, m in zip(values, margins, strict=True):
        assert np.all(m >= tau - v + g * 0.6 / 4 - 1e-12)
        assert np.all(m <= tau - v + g * 1.0 / 4 + 1e-12)


def test_constraints_must_cover_every_step() -> None:
    env = RingRobotEnv()
    env.constraints = (LinearConstraint("wear", upper=(0.4, 0.3), relative=True),)
    with pytest.raises(ProblemError, match=r"bounds for 2 steps, expected one per step"):
        NCSLSVI(env)
    with pytest.raises(safelsvi.EnvCheckError, match=r"per-step bounds cover 2 steps"):
        safelsvi.check_env(env)


# --------------------------------------------------------------------------- norm tolerance
def test_exceeds_uses_a_relative_tolerance() -> None:
    S = math.sqrt(6)
    assert not exceeds(np.nextafter(S, math.inf), S)  # one ulp above: within rounding
    assert not exceeds(S * (1 + NORM_RTOL / 2), S)
    assert exceeds(S * (1 + 2 * NORM_RTOL), S)
    assert exceeds(1e-3 * (1 + 1e-6), 1e-3)  # relative, not absolute: small norms too
    assert not exceeds(0.0, 0.0)


@pytest.mark.parametrize(("declared_factor", "void"), [(None, False), (1e-6, True)])
def test_declared_norm_one_ulp_above_s_keeps_the_guarantee(declared_factor, void) -> None:
    env = LinearMDPEnv(n_states=3, d=4, horizon=2, n_actions=4)
    S = 0.8
    declared = np.nextafter(S, math.inf) if declared_factor is None else S * (1 + declared_factor)
    env.constraints = (LinearConstraint("cost", upper=env.tau, gamma_norm=declared),)
    with warnings.catch_warnings():
        warnings.simplefilter("error" if not void else "ignore", GuaranteeWarning)
        rec = safelsvi.train(env, "ncs-lsvi", episodes=2, seed=0, k_prime=1,
                             gamma_norm_bound=S)
    assert rec.config["guarantee_void"] is void
    assert any("gamma_norm_bound" in n for n in rec.config["guarantee_notes"]) is void
