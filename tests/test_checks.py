"""check_env: passes on the example and the registered environments, and names what is wrong
in deliberately broken variants of the example."""

from __future__ import annotations

import importlib
import importlib.util
import re
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import safelsvi
from safelsvi import EnvCheckError, LinearConstraint, SixTupleView, check_env
from safelsvi.checks import CheckReport
from safelsvi.envs import ENVIRONMENTS, known_ids
from safelsvi.envs.linear_mdp import LinearMDPEnv

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "custom_env.py"


def _load_example():
    spec = importlib.util.spec_from_file_location("custom_env_example", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


RingRobotEnv = _load_example().RingRobotEnv

#: small constructor arguments that keep the registered environments fast to check
SMALL_KWARGS = {"LinearMDP-v0": {"n_states": 5}}


# ---------------------------------------------------------------------------- passing envs
def test_example_env_passes_every_check():
    report = check_env(RingRobotEnv())
    assert isinstance(report, CheckReport)
    assert report.skipped == []
    text = " | ".join(report.passed)
    for needle in ("Assumption 2.1", "Assumption 2.3", "Assumption 3.1", "Assumption 3.2",
                   "seeding", "D^eps", "termination exactly after horizon H = 4"):
        assert needle in text
    assert str(report).startswith(f"check_env: {len(report.passed)} checks passed, 0 skipped")


def test_public_api_exports_the_checker():
    assert safelsvi.check_env is check_env
    assert issubclass(safelsvi.EnvCheckError, ValueError)
    assert {"check_env", "EnvCheckError"} <= set(safelsvi.__all__)


def test_example_script_prints_the_report(capsys):
    module = _load_example()
    code = compile(EXAMPLE.read_text(), str(EXAMPLE), "exec")
    exec(code, {"__name__": "__main__", "__file__": str(EXAMPLE)})
    out = capsys.readouterr().out
    assert "checks passed" in out and "V*(s1)" in out
    assert "NCS-LSVI, 60 episodes: 0 violations" in out  # relative, step-dependent constraint
    assert module.RingRobotEnv().optimal_value() > module.RingRobotEnv().policy_value(
        lambda s, h: np.array([0.25])
    )


def test_wrapped_env_passes():
    env = gym.wrappers.TimeLimit(gym.wrappers.OrderEnforcing(RingRobotEnv()), 10)
    assert check_env(env).passed


def test_least_squares_linearity_path_and_skips():
    class NoModel(RingRobotEnv):
        mu = None  # no exact model: Assumption 2.1 checked by least squares

    report = check_env(NoModel())
    assert any("least squares" in name for name in report.passed)

    class NoClaims(RingRobotEnv):
        declared_assumptions = None

        def __init__(self):
            super().__init__()
            self.exploration_radius = None

    report = check_env(NoClaims())
    reasons = dict(report.skipped)
    assert "exploration_radius is None" in reasons[
        "exploration sampler: draws on the eps-sphere D^eps(s) (Section 4), accepted, safe"
    ]
    assert reasons["Assumption 3.2 (Local Point)"] == "env has no declared_assumptions attribute"
    # an explicit eps re-enables the sampler check
    assert any("D^eps" in name for name in check_env(NoClaims(), eps=0.05).passed)


def test_noise_free_env_skips_the_different_seed_check():
    class Deterministic(RingRobotEnv):
        def __init__(self):
            super().__init__(rewards=(0.3, 0.0, 0.6))
            self.reward_noise = self.cost_noise = 0.0

        def _next_state(self, state, action, h):
            return (state + 1) % self.n

    reasons = dict(check_env(Deterministic()).skipped)
    assert "no randomness observed" in reasons["seeding: different seeds give different noise"]


@pytest.mark.parametrize("env_id", known_ids())
def test_registered_envs_pass(env_id):
    short = env_id.split("/", 1)[1]
    module = ENVIRONMENTS[short][0].split(":")[0]
    try:
        importlib.import_module(module)
    except ModuleNotFoundError as exc:  # a colleague's module not written yet: say so
        if exc.name != module:
            raise
        pytest.skip(f"{module} is not importable yet ({exc})")
    env = safelsvi.make(env_id, **SMALL_KWARGS.get(short, {}))
    report = check_env(env)
    assert report.passed


# ---------------------------------------------------------------------------- broken variants
class WrongFeatureShape(RingRobotEnv):
    def features(self, state, actions, h):
        return super().features(state, actions, h)[:, :-1]


class NonFiniteFeatures(RingRobotEnv):
    def features(self, state, actions, h):
        phi = super().features(state, actions, h)
        phi[np.asarray(actions, dtype=float).reshape(-1) > 0.55, 0] = np.nan
        return phi


class FeatureNormAboveBound(RingRobotEnv):
    def features(self, state, actions, h):
        return 1.5 * super().features(state, actions, h)


class BatchDiffersFromSingle(RingRobotEnv):
    def features(self, state, actions, h):
        phi = super().features(state, actions, h)
        return phi * (0.99 if len(phi) > 1 else 1.0)


class UnsafeSafeAction(RingRobotEnv):
    SAFE_A = 0.9  # cost 0.9 k_s > tau = 0.5 in every cell

    def __init__(self):
        super().__init__()
        # absolute: a0 of a relative constraint is safe by definition
        self.constraints = (LinearConstraint("speed", upper=0.5),)


class WrongKnownSafeValue(RingRobotEnv):
    def safe_action_constraint_values(self, state, h):
        return np.zeros(1)  # pretends a0 costs 0 (Assumption 2.3) without translating


class SamplerOffSphere(RingRobotEnv):
    def sample_exploration_action(self, state, h, eps, rng):
        return np.array([self.SAFE_A + rng.choice([-1.0, 1.0]) * eps])  # forgets the sqrt(2)


class SamplerUnsafe(RingRobotEnv):
    def __init__(self):
        super().__init__(costs=(1.0, 1.0, 1.0))
        # the draw a0 + 0.0707 costs 0.0707 g_h > 0.05 more than a0
        self.constraints = (LinearConstraint("speed", upper=0.05, relative=True),)


class SamplerMasked(RingRobotEnv):
    def is_masked(self, state, actions, h):
        a = np.asarray(actions, dtype=float).reshape(-1)
        return (a > 0.31) & (a < 0.33)  # no candidate and not a0, but the draw a0 + 0.0707


class NonDeterministicSeeding(RingRobotEnv):
    def __init__(self):
        super().__init__()
        self._global = np.random.default_rng()  # not seeded by reset(seed=...)

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        return obs, reward + self._global.normal(0.0, 0.1), terminated, truncated, info


class IgnoresSeed(RingRobotEnv):
    def reset(self, *, seed=None, options=None):
        return super().reset(seed=123, options=options)


class WrongInfoKeys(RingRobotEnv):
    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        info["costs"] = info.pop("cost")
        return obs, reward, terminated, truncated, info


class InconsistentMargin(RingRobotEnv):
    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        info["margin"] = -info["margin"]
        return obs, reward, terminated, truncated, info


class TerminatesEarly(RingRobotEnv):
    def step(self, action):
        obs, reward, _, truncated, info = super().step(action)
        return obs, reward, info["h"] >= self.horizon - 2, truncated, info


class NeverTerminates(RingRobotEnv):
    def step(self, action):
        obs, reward, _, truncated, info = super().step(action)
        return obs, reward, False, truncated, info


class StepAfterEndDoesNotRaise(RingRobotEnv):
    def step(self, action):
        if self._h >= self.horizon:
            return self._state, 0.0, True, False, {}
        return super().step(action)


class NonlinearCost(RingRobotEnv):
    def true_constraint_values(self, state, actions, h):
        return super().true_constraint_values(state, actions, h) ** 2


class NonlinearCostNoModel(NonlinearCost):
    mu = None  # forces the least-squares check of Assumption 2.1


class NonlinearReward(RingRobotEnv):
    def _mean_reward(self, state, action, h):
        return super()._mean_reward(state, action, h) ** 2


class NonStarConvex(RingRobotEnv):
    """F_s = phi(s, [0, 1/3] ∪ [2/3, 1]): the set of Lemma 5.3, declared star-convex."""

    def candidate_actions(self, state, h):
        a = super().candidate_actions(state, h)
        return a[(a[:, 0] <= 1 / 3) | (a[:, 0] >= 2 / 3)]

    def in_feature_set(self, state, x, h):
        a = x[:, self.n + state]
        return super().in_feature_set(state, x, h) & ((a <= 1 / 3) | (a >= 2 / 3))

    def feature_set_samples(self, state, h, n, rng):
        a = rng.uniform(0.0, 2 / 3, n)
        return self.features(state, np.where(a <= 1 / 3, a, a + 1 / 3), h)


class LocalPointRadiusTooLarge(RingRobotEnv):
    def __init__(self):
        super().__init__()
        self.exploration_radius = 0.2  # the translated tau_0 is 0.4, 0.4 / sqrt(6) = 0.163


class LocalPointHole(RingRobotEnv):
    """A hole of F_s inside the eps-ball around phi(s, a0) (not claimed star-convex)."""

    declared_assumptions = ("2.1", "2.3", "3.2")

    def in_feature_set(self, state, x, h):
        a = x[:, self.n + state]
        return super().in_feature_set(state, x, h) & ~((a > 0.2) & (a < 0.24))


class StepRejectsSafeAction(RingRobotEnv):
    def _validate_action(self, state, action, h):
        if np.allclose(action, self.SAFE_A):
            raise ValueError("a0 is not accepted")
        return super()._validate_action(state, action, h)


class ZeroHorizon(RingRobotEnv):
    def __init__(self):
        super().__init__()
        self.horizon = 0


class ConstraintsAsList(RingRobotEnv):
    def __init__(self):
        super().__init__()
        self.constraints = list(self.constraints)


class UnknownAssumption(RingRobotEnv):
    declared_assumptions = ("2.1", "5.3")


class ObservationOutsideSpace(RingRobotEnv):
    def __init__(self):
        super().__init__()
        self.observation_space = gym.spaces.Discrete(2)  # but there are 3 cells


BROKEN = [
    (WrongFeatureShape, r"features\(\) at state 0 at step h=0 for candidate_actions\(\): "
                        r"expected shape \(11, 6\) .*got \(11, 5\)"),
    (NonFiniteFeatures, r"features\(\) at state 0 at step h=0 .*non-finite feature vector"),
    (FeatureNormAboveBound, r"\|\|phi\|\| = 1\.5 exceeds feature_bound L = 1\.0 "
                            r"\(Assumption 2\.1\)"),
    (BatchDiffersFromSingle, r"features\(\) at state 0 at step h=0: the batch gives .* but the "
                             r"action alone gives"),
    (UnsafeSafeAction, r"safe_action\(\) at state 0 at step h=0: a0 = \[0\.9\] is unsafe "
                       r"\(Assumption 2\.3\): true value of constraint 'speed' is 0\.54, "
                       r"expected in \[-inf, 0\.5\]"),
    (WrongKnownSafeValue, r"safe_action_constraint_values\(\) at state 0 at step h=0: expected "
                          r"the true value of a0 = \[0\.25\], \[0\.15\] .*got \[0\.\]"),
    (SamplerOffSphere, r"sample_exploration_action\(eps=0\.1\) at .*is off the sphere D\^eps: "
                       r"\|\|phi\(s,a\) - phi\(s,a0\)\|\| = 0\.1414213\d*, expected eps = 0\.1"),
    (SamplerUnsafe, r"sample_exploration_action\(eps=0\.1\) at .*draw \[0\.3207\d*\] is unsafe"),
    (SamplerMasked, r"sample_exploration_action\(eps=0\.1\) at .*action \[0\.3207\d*\] is "
                    r"masked by is_masked\(\)"),
    (NonDeterministicSeeding, r"seeding: reset\(seed=0\) twice with the same actions gave "
                              r"different trajectories at trajectory\[1\]\[1\]"),
    (IgnoresSeed, r"seeding: reset\(seed=0\) and reset\(seed=1\) gave identical trajectories"),
    (WrongInfoKeys, r"info is missing keys \['cost'\]; expected keys \['cost', "
                    r"'constraint_value', 'true_constraint_value', 'margin', 'violation', "
                    r"'true_reward', 'h'\]"),
    (InconsistentMargin, r"info\['margin'\] = .*expected min over constraints"),
    (TerminatesEarly, r"terminated=True after 3 steps, expected termination exactly after "
                      r"horizon H = 4 steps"),
    (NeverTerminates, r"terminated=False after 4 steps, expected termination exactly after "
                      r"horizon H = 4"),
    (StepAfterEndDoesNotRaise, r"step\(\) after the episode ended \(H = 4 steps\) returned "
                               r"instead of raising"),
    (NonlinearCost, r"Assumption 2\.1 \(linear MDP\): at state \d at step h=\d, "
                    r"true_constraint_values\(\) = \[.*\] for action \[.*\] but <phi, gamma> ="),
    (NonlinearCostNoModel, r"Assumption 2\.1 \(linear MDP\): true_constraint_values\(\) at step "
                           r"h=0 are not linear in phi: the least-squares fit"),
    (NonlinearReward, r"Assumption 2\.1 \(linear MDP\): at state .*info\['true_reward'\] = .* but "
                      r"<phi, theta> ="),
    (NonStarConvex, r"Assumption 3\.1 \(star-convex feature sets\) fails at state 0 at step h=0: "
                    r"alpha\*x \+ \(1-alpha\)\*phi\(s,a0\) with alpha = .* is not in F_s"),
    (LocalPointRadiusTooLarge, r"Assumption 3\.2 \(Local Point\) fails at state 0 at step h=0: "
                               r"eps = 0\.2 must be < tau / sqrt\(d\) = 0\.4 / sqrt\(6\)"),
    (LocalPointHole, r"Assumption 3\.2 \(Local Point\) fails at state 0 at step h=0: the point "
                     r".* at distance .* <= eps = 0\.1 from phi\(s,a0\) .* is not in F_s"),
    (StepRejectsSafeAction, r"step\(\) raised ValueError: a0 is not accepted for the action "
                            r"\[0\.25\] of safe_action\(\) at state \d at step h=0"),
    (ZeroHorizon, r"horizon: expected an int >= 1, got 0"),
    (ConstraintsAsList, r"constraints: expected a non-empty tuple of LinearConstraint"),
    (UnknownAssumption, r"declared_assumptions: expected a tuple of strings among"),
    (ObservationOutsideSpace, r"observation 2 is not in the observation space Discrete\(2\)"),
]


@pytest.mark.parametrize("variant, message", BROKEN, ids=[cls.__name__ for cls, _ in BROKEN])
def test_broken_variant_fails_with_a_specific_message(variant, message):
    with pytest.raises(EnvCheckError) as info:
        check_env(variant())
    assert re.search(message, str(info.value)), str(info.value)


def test_six_tuple_view_is_refused():
    with pytest.raises(EnvCheckError, match=r"got 6 items \(a 6-tuple view must be unwrapped"):
        check_env(SixTupleView(RingRobotEnv()))


def test_checker_arguments_are_validated():
    for kwargs, match in [({"episodes": 0}, "episodes"), ({"eps": -1.0}, "eps"),
                          ({"tol": 0.0}, "tol"), ({"rng_draws": 0}, "rng_draws"),
                          ({"seeds": 0}, "seeds"), ({"all_states": "yes"}, "all_states")]:
        with pytest.raises(ValueError, match=match):
            check_env(RingRobotEnv(), **kwargs)


# ---------------------------------------------------------------------------- coverage
class HoleAtOneState(LinearMDPEnv):
    """A false Local Point declaration: a hole in the eps-ball at one state only."""

    broken_state: int | None = None

    def in_feature_set(self, state, x, h):
        inside = super().in_feature_set(state, x, h)
        if state == self.broken_state:
            r = np.linalg.norm(np.asarray(x) - self.safe_feature(state), axis=1)
            inside &= ~((r > 0.2 * self.eps) & (r < 0.99 * self.eps))
        return inside


def test_finite_envs_are_checked_at_every_state_whatever_the_seed():
    kwargs = {"n_states": 40, "seed": 2}
    probe = [check_env(LinearMDPEnv(**kwargs), seed=s, all_states=False) for s in (0, 1)]
    visited = {s for report in probe for s, _h in report.checked}
    missed = sorted(set(range(40)) - visited)
    assert missed, "the episodes of both seeds visit every state; enlarge n_states"
    env = HoleAtOneState(**kwargs)
    env.broken_state = missed[0]
    # only the visited states: the false declaration passes, with either seed
    for seed in (0, 1):
        assert check_env(env, seed=seed, all_states=False).passed
    # the default on a finite observation space: every state at every step, so it fails
    for seed in (0, 1):
        with pytest.raises(EnvCheckError, match=rf"Assumption 3\.2 \(Local Point\) fails at "
                                                rf"state {missed[0]} at step h=\d: the point"):
            check_env(env, seed=seed)
    report = check_env(LinearMDPEnv(**kwargs))
    assert report.all_states and report.states_checked == 40 * 3
    assert {(s, h) for s, h in report.checked} == {(s, h) for s in range(40) for h in range(3)}


def test_more_seeds_check_more_states_on_continuous_envs():
    env = safelsvi.make("Merge-v0")
    one = check_env(env, seeds=1, episodes=3)
    three = check_env(env, seeds=3, episodes=3)
    assert not one.all_states and not three.all_states
    assert three.states_checked > one.states_checked
    assert {(tuple(s), h) for s, h in one.checked} <= {(tuple(s), h) for s, h in three.checked}
    with pytest.raises(ValueError, match="all_states=True needs a finite"):
        check_env(env, all_states=True)


# ---------------------------------------------------------------------------- constraints
class DisguisedRelative(RingRobotEnv):
    """The relative constraint disguised as an absolute one on c(s,a) - c(s,a0), the only way
    before constraints could be stated relative to a0: the values are no longer <phi, gamma>."""

    def __init__(self):
        super().__init__()
        (c,) = self.constraints
        self.constraints = (LinearConstraint("wear", upper=c.upper, gamma_norm=c.gamma_norm),)

    def true_constraint_values(self, state, actions, h):
        phi0 = super().features(state, np.array([[self.SAFE_A]]), h)
        return (self.features(state, actions, h) - phi0) @ self.gamma(h)[:, None]

    def safe_action_constraint_values(self, state, h):
        return np.zeros(1)


def test_relative_constraint_stated_directly_passes_assumption_2_1_disguised_fails():
    report = check_env(RingRobotEnv())  # relative and step-dependent, as stated
    assert any(p.startswith("Assumption 2.1") for p in report.passed)
    with pytest.raises(EnvCheckError, match=r"Assumption 2\.1 \(linear MDP\): at state \d at "
                                            r"step h=\d, true_constraint_values\(\) ="):
        check_env(DisguisedRelative())


class NegativeCost(RingRobotEnv):
    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        info["cost"] = float(info["constraint_value"][0])  # the signed value: < 0 when safe
        return obs, reward, terminated, truncated, info


class CostWhenSafe(RingRobotEnv):
    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        info["cost"] = 1.0
        return obs, reward, terminated, truncated, info


class ScalarConstraintValue(RingRobotEnv):
    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        info["constraint_value"] = float(info["constraint_value"][0])
        return obs, reward, terminated, truncated, info


@pytest.mark.parametrize(("variant", "message"), [
    (CostWhenSafe, r"info\['cost'\] = 1\.0 but the step is safe: the safety-gymnasium cost is "
                   r"0 exactly when the step is safe"),
    (NegativeCost, r"info\['cost'\] = 0\.\d+ but the step is safe"),
    (ScalarConstraintValue, r"info\['constraint_value'\] must be a finite array of shape \(1,\)"),
])
def test_cost_semantics_are_checked(variant, message):
    with pytest.raises(EnvCheckError, match=message):
        check_env(variant())


# ---------------------------------------------------------------------------- gamma_norm
def _ring_with_norm(norm):
    env = RingRobotEnv()
    env.constraints = (LinearConstraint("wear", upper=(0.4, 0.35, 0.3, 0.3), gamma_norm=norm,
                                        relative=True),)
    return env


def test_a_declared_gamma_norm_below_the_true_one_fails():
    with pytest.raises(EnvCheckError, match=r"declares gamma_norm = 0\.01 at h=0"):
        check_env(_ring_with_norm(0.01))
    # on the differences x = (a - a0)(e_{n+s} - e_s) gamma*_h acts with norm
    # g_h ||k|| / sqrt(2): the example declares exactly that, and 1% below it at h = 3 fails
    env = RingRobotEnv()
    true = env.constraints[0].gamma_norm
    assert "declared gamma_norm bounds ||gamma*_h|| on the feature differences" in \
        check_env(env).passed
    low = (*true[:3], 0.99 * true[3])
    with pytest.raises(EnvCheckError, match="at h=3"):
        check_env(_ring_with_norm(low))


def test_an_unsafe_a0_of_a_relative_constraint_is_quoted_in_relative_values():
    env = RingRobotEnv()
    env.constraints = (LinearConstraint("wear", lower=0.1, upper=0.4, relative=True),)
    with pytest.raises(EnvCheckError) as info:
        check_env(env)
    text = str(info.value)
    assert "value of constraint 'wear' relative to a0's known value (0.15) is 0," in text
    assert "expected in [0.1, 0.4]" in text and "true value" not in text


# ---------------------------------------------------------------------------- difference_bound
def test_a_declared_difference_bound_is_checked():
    from safelsvi.envs.merge import MergeEnv

    assert "declared difference_bound(h) holds at the checked states" in check_env(
        MergeEnv(grid_step=0.5)).passed

    class Short(MergeEnv):  # a radius below the box's diameter
        def difference_bound(self, h):
            return super().difference_bound(h)[0], 0.2

    class Flat(MergeEnv):  # the subspace misses u^y
        def difference_bound(self, h):
            basis, r = super().difference_bound(h)
            return basis[:, :1], r

    with pytest.raises(EnvCheckError, match=r"declares radius 0\.2, but a difference"):
        check_env(Short(grid_step=0.5))
    with pytest.raises(EnvCheckError, match=r"outside the declared subspace"):
        check_env(Flat(grid_step=0.5))
    assert "declared difference_bound(h) holds at the checked states" in check_env(
        RingRobotEnv()).passed


class DeclaredRowByRow(LinearMDPEnv):
    """Declares ``features_row_by_row`` but computes phi through a matrix product, whose
    batched rows differ from a one-row product in their last bits."""

    features_row_by_row = True

    def features(self, state, actions, h):
        mix = np.random.default_rng(5).uniform(0.1, 1.0, (self.feature_dim,) * 2)
        return super().features(state, actions, h) @ (mix / mix.sum(axis=0))


def test_a_false_row_by_row_declaration_is_caught():
    with pytest.raises(EnvCheckError, match="features_row_by_row = True"):
        check_env(DeclaredRowByRow())
    report = check_env(LinearMDPEnv())
    assert any("bit for bit: features_row_by_row" in name for name in report.passed)


class AimedBackwards(LinearMDPEnv):
    """exploration_action_along that steps against its direction (on the sphere, safe)."""

    def exploration_action_along(self, state, h, eps, direction):
        return super().exploration_action_along(state, h, eps, -np.asarray(direction))


class AimedTooFar(LinearMDPEnv):
    """exploration_action_along that steps 1.2 times the radius."""

    def exploration_action_along(self, state, h, eps, direction):
        u = np.asarray(direction, dtype=float)
        u = u - u.mean()
        x = self.safe_feature(state) + 1.2 * eps * u / np.linalg.norm(u)
        return self._to_actions(state, x[None, :])[0]


class AimedNowhere(LinearMDPEnv):
    """exploration_action_along that never returns a point."""

    def exploration_action_along(self, state, h, eps, direction):
        return None


def test_a_wrong_aimed_exploration_step_is_caught():
    with pytest.raises(EnvCheckError, match="does not point along the direction"):
        check_env(AimedBackwards())
    with pytest.raises(EnvCheckError, match="off the sphere D"):
        check_env(AimedTooFar())
    with pytest.raises(EnvCheckError, match=r"exploration_action_along.*returned None"):
        check_env(AimedNowhere())
    report = check_env(LinearMDPEnv())
    assert any(name.startswith("aimed exploration") for name in report.passed)
