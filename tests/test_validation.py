"""The package's one set of input rules (safelsvi/validation.py) and the callers that use it.

Each validator is checked at the edges of its rule (the first accepted and the first refused
value on each side) and for the one-line message it gives; the callers moved onto it
(RidgeRegression, theory, covering, LinearMDPEnv, the swept-column types) are checked to
apply the same rule, so that an argument is accepted or refused alike everywhere.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from safelsvi import theory
from safelsvi.envs.covering import covering_value, greedy_cover, lemma_5_3_family
from safelsvi.envs.linear_mdp import LinearMDPEnv
from safelsvi.estimators import RidgeRegression
from safelsvi.running.results import swept_column_types
from safelsvi.validation import (
    check_int,
    check_positive,
    check_probability,
    check_real,
    is_int,
    is_real,
    suggest,
)


class Custom(Exception):
    pass


@pytest.mark.parametrize("value, integer, real", [
    (3, True, True), (np.int64(3), True, True), (np.uint8(3), True, True),
    (3.0, False, True), (np.float32(3.0), False, True), (float("nan"), False, True),
    (True, False, False), (np.bool_(True), False, False), ("3", False, False),
    (None, False, False), (3 + 0j, False, False),
])
def test_the_integer_and_real_predicates(value, integer, real):
    assert is_int(value) is integer
    assert is_real(value) is real


def test_check_int_edges_and_messages():
    assert check_int("k", 1, 1) == 1 and type(check_int("k", np.int64(4), 1)) is int
    assert check_int("k", None, allow_none=True) is None
    with pytest.raises(ValueError, match=r"^k must be an integer >= 1, got 0$"):
        check_int("k", 0, 1)
    with pytest.raises(ValueError, match=r"^k must be an integer >= 1, got 3\.0$"):
        check_int("k", 3.0, 1)
    with pytest.raises(ValueError, match=r"^k must be an integer >= 1, got True$"):
        check_int("k", True, 1)
    with pytest.raises(ValueError, match="got None"):
        check_int("k", None, 1)
    # an upper bound: both ends are inclusive and said in the message
    assert check_int("s", 0, 0, maximum=4) == 0 and check_int("s", 4, 0, maximum=4) == 4
    for bad in (-1, 5):
        with pytest.raises(ValueError, match=rf"^s must be an integer in \[0, 4\], got {bad}$"):
            check_int("s", bad, 0, maximum=4)
    with pytest.raises(Custom, match="k must be"):
        check_int("k", -1, error=Custom)


def test_check_real_ends_open_and_closed():
    assert check_real("x", 0.0, 0.0, 1.0) == 0.0 and check_real("x", 1, 0.0, 1.0) == 1.0
    with pytest.raises(ValueError, match=r"x must be in \(0\.0, 1\.0\], got 0\.0"):
        check_real("x", 0.0, 0.0, 1.0, low_open=True)
    with pytest.raises(ValueError, match=r"x must be in \[0\.0, 1\.0\), got 1\.0"):
        check_real("x", 1.0, 0.0, 1.0, high_open=True)
    with pytest.raises(ValueError, match="x must be finite"):
        check_real("x", math.inf)
    with pytest.raises(ValueError, match="x must be a real number"):
        check_real("x", False)
    assert type(check_real("x", np.float32(0.5))) is float


def test_check_positive_and_its_reason():
    assert check_positive("lam", 1e-300) == 1e-300
    assert check_positive("kappa", 0, allow_zero=True) == 0.0
    assert check_positive("nu", None, allow_none=True) is None
    for bad in (0.0, -1.0, math.inf, math.nan, True, "1"):
        with pytest.raises(ValueError, match=r"^lam must be a finite number > 0, got "):
            check_positive("lam", bad)
    with pytest.raises(ValueError, match=r"kappa must be a finite number >= 0, got -0\.1"):
        check_positive("kappa", -0.1, allow_zero=True)
    with pytest.raises(ValueError, match=r"^tau must be a finite number > 0 \(a0 = 0 must be "
                                         r"safe\), got 0\.0$"):
        check_positive("tau", 0.0, why="a0 = 0 must be safe")


def test_check_probability_is_the_open_unit_interval():
    assert check_probability("delta", 1e-300) == 1e-300
    assert check_probability("delta", 1 - 1e-16) < 1
    for bad in (0.0, 1.0, -0.1, math.nan, True):
        with pytest.raises(ValueError, match=r"^delta must be in \(0, 1\), got "):
            check_probability("delta", bad)


def test_suggest_names_the_closest_known_word():
    assert suggest("ncs_lsvi", ["ncs-lsvi", "lsvi-ucb"]) == " (did you mean 'ncs-lsvi'?)"
    assert suggest("zzz", ["ncs-lsvi"]) == ""


# ------------------------------------------------------------------ the callers
def test_ridge_regression_applies_the_integer_rule():
    assert RidgeRegression(np.int64(3), 0.5).dim == 3
    for bad in (0, True, 3.0):
        with pytest.raises(ValueError, match="dim must be an integer >= 1"):
            RidgeRegression(bad, 1.0)
    for bad in (0.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="lambda must be a finite number > 0"):
            RidgeRegression(2, bad)
    with pytest.raises(ValueError, match="refactor_every must be an integer >= 1"):
        RidgeRegression(2, 1.0, refactor_every=0)


def test_theory_refuses_what_the_validators_refuse():
    assert theory.nu_paper(0.25) == 8.0
    with pytest.raises(ValueError, match="tau must be a finite number > 0"):
        theory.nu_paper(math.inf)  # not 2/inf = 0
    with pytest.raises(ValueError, match="tau must be a finite number > 0"):
        theory.iota_default(-1.0)
    assert theory.iota_default(0.5) == pytest.approx(0.05)
    with pytest.raises(ValueError, match=r"delta must be in \(0, 1\)"):
        theory.beta_2_paper(0.1, 3, 10, 2, 1.0, math.nan)


def test_covering_applies_the_same_rules():
    with pytest.raises(ValueError, match="tau must be a finite number > 0"):
        covering_value(1.0, 1.0, math.nan)
    with pytest.raises(ValueError, match="kappa must be a finite number >= 0"):
        greedy_cover(math.inf, [1.0], [1.0], 0.5)
    assert list(greedy_cover(0, [1.0, 1.0], [1.0], 0.5)) == [0]  # kappa = 0 is allowed
    with pytest.raises(ValueError, match="n must be an integer >= 1"):
        lemma_5_3_family(2.0)


def test_linear_mdp_state_and_step_bounds():
    env = LinearMDPEnv(n_states=4, horizon=3)
    assert env.safe_feature(3).shape == (env.feature_dim,)
    assert env.theta(2).shape == (env.feature_dim,)
    with pytest.raises(ValueError, match=r"^state must be an integer in \[0, 3\], got 4$"):
        env.safe_feature(4)
    with pytest.raises(ValueError, match=r"state must be an integer in \[0, 3\], got 1\.0"):
        env.safe_feature(1.0)
    with pytest.raises(ValueError, match=r"^h \(the 0-based step\) must be an integer in "
                                         r"\[0, 2\], got 3$"):
        env.theta(3)


def test_swept_column_types_follow_the_number_rules():
    assert swept_column_types([1, np.int64(2), None]) == "int64"
    assert swept_column_types([1, np.float64(0.5)]) == "float64"
    assert swept_column_types([True, 1]) == "string"  # a bool is not a number
    assert swept_column_types([None]) == "string"


def test_check_env_arguments_follow_the_same_rules():
    from safelsvi.checks import check_env
    from safelsvi.envs.merge import MergeEnv

    env = MergeEnv(grid_step=0.5)
    for kwargs, match in (({"episodes": 0}, "check_env: episodes must be an integer >= 1"),
                          ({"seeds": 2.0}, "check_env: seeds must be an integer >= 1"),
                          ({"tol": 0.0}, "check_env: tol must be a finite number > 0"),
                          ({"eps": -1.0}, "check_env: eps must be a finite number > 0")):
        with pytest.raises(ValueError, match=match):
            check_env(env, **kwargs)


def test_the_rules_at_the_edges_the_first_tests_left_open():
    # the default minimum of a count is 0
    assert check_int("k", 0) == 0
    # a closed interval refuses both sides, an open end its own bound (computed values, so
    # that the bound and the value are equal but not the same object)
    for bad in (-1.0, 2.0):
        with pytest.raises(ValueError, match=r"x must be in \[0\.0, 1\.0\]"):
            check_real("x", bad, 0.0, 1.0)
    with pytest.raises(ValueError, match="x must be in"):
        check_real("x", np.float64(0.0), 0.0, 1.0, low_open=True)
    with pytest.raises(ValueError, match="x must be in"):
        check_real("x", np.float64(1.0), 0.0, 1.0, high_open=True)
    assert check_real("x", np.float64(0.5), 0.0, 1.0, low_open=True, high_open=True) == 0.5
    # >= 0 accepts more than 0; None is refused unless allowed
    assert check_positive("kappa", 0.5, allow_zero=True) == 0.5
    with pytest.raises(ValueError, match="got None"):
        check_positive("lam", None)


def test_the_flags_are_keyword_only():
    """``check_positive("x", v, True)`` would read as allow_zero by position: refused."""
    with pytest.raises(TypeError):
        check_int("k", 3, 1, 5)  # maximum by position
    with pytest.raises(TypeError):
        check_positive("x", 1.0, True)
    with pytest.raises(TypeError):
        check_probability("delta", 0.5, ValueError)
