"""A conformance checker for safe linear-MDP environments, in the spirit of
``gymnasium.utils.env_checker``.

``check_env(env)`` runs a few short episodes and verifies, at every checked state, that the
environment honours the :class:`safelsvi.problem.SafeLinearMDP` protocol, the Gymnasium
API of :class:`safelsvi.envs.base.SafeLinearEnv` (including the safety-gymnasium cost:
``info["cost"] >= 0``, 0 exactly when the step is safe), and (numerically, where the
environment declares them) the paper's assumptions:

* Assumption 2.1 (linear MDP): P_h(s'|s, a) = <phi(s, a), mu_h(s')>,
  r_h(s, a) = <phi(s, a), theta*_h>, c_h(s, a) = <phi(s, a), gamma*_h>, ||phi|| <= L <= 1.
* Assumption 2.3 (known safe action) with Remark 2.4 (translation): a0(s) is safe and its
  constraint value ``safe_action_constraint_values(s, h)`` is the true one.
* Assumption 3.1 (star-convexity): segments from phi(s, a0) to points of F_s stay in F_s.
* Assumption 3.2 (Local Point): B_eps(phi(s, a0)) intersected with the hyperplane of the
  features lies in F_s, and eps < tau / sqrt(d), tau the translated threshold.

The episodes play what a safe learner plays (truly safe candidates, draws from D^eps(s) and
a0), from several reset seeds (``seeds``), so states reachable only through unsafe actions
are not visited.  On a finite (``Discrete``) observation space the per-state checks and the
assumptions then also run at every state and every step (``all_states``), so that a false
declaration cannot pass because the episodes of one seed missed the state where it fails.
Constraints may depend on the step and be relative to a0 (:class:`LinearConstraint`): the
checks use the bounds of the step and, for relative constraints, a0's known value.  Norms
are compared with a relative tolerance (:func:`safelsvi.problem.exceeds`).  Not checked: the
iota part of Assumption 3.2 (segments near the constraint boundary), which needs the
unknown iota, and whether sampled next states follow ``transition_probabilities``.

It raises :class:`EnvCheckError` on the first failure, with a message naming the method,
the state and step, and the expected and observed values; on success it returns a
:class:`CheckReport` of the checks passed and of those skipped (with the reason).

Optional environment hooks that enable more checks
---------------------------------------------------
``declared_assumptions``
    tuple of strings among ``"2.1", "2.3", "3.1", "3.2"``: the assumptions to verify.
``true_constraint_values(state, actions, h)``
    the exact oracle of :class:`safelsvi.problem.ExactEvaluation`; without it the checks of
    true safety are skipped.
``transition_probabilities(state, actions, h)``, ``mu(h)``, ``theta(h)``, ``gamma(h)``
    the exact linear model: probabilities of shape ``(n, S)``, ``mu`` of shape ``(d, S)``
    (or ``(S, d)``), ``theta`` of shape ``(d,)``, ``gamma`` of shape ``(d,)`` or ``(m, d)``.
    With all four, Assumption 2.1 is checked exactly; otherwise the constraint values are
    checked to be linear in phi by least squares.
``in_feature_set(state, x, h)`` and ``feature_set_samples(state, h, n, rng)``
    membership of points ``x`` of shape ``(n, d)`` in F_s (a boolean array of shape ``(n,)``)
    and ``n`` points of F_s; they enable the geometric checks of Assumptions 3.1 and 3.2.
``is_masked(state, actions, h)``
    boolean array: which actions a hard mask (e.g. the Collav module of the merging
    scenario, Appendix A.1) forbids; candidates, a0 and exploration draws must pass it.
``info["applied_action"]``
    if ``step`` reports it, the action the system actually applied (used for the check of
    ``info["true_constraint_value"]``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, NoReturn

import gymnasium as gym
import numpy as np

from safelsvi.problem import LinearConstraint, constraint_margins, exceeds, translated_bounds

__all__ = ["INFO_KEYS", "KNOWN_ASSUMPTIONS", "CheckReport", "EnvCheckError", "check_env"]

#: keys every ``info`` returned by ``step`` must carry (see :mod:`safelsvi.envs.base`).
INFO_KEYS = ("cost", "constraint_value", "true_constraint_value", "margin", "violation",
             "true_reward", "h")
#: assumptions an environment may declare in ``declared_assumptions``.
KNOWN_ASSUMPTIONS = ("2.1", "2.3", "3.1", "3.2")
_ASSUMPTION_NAMES = {
    "2.1": "Assumption 2.1 (linear MDP)",
    "2.3": "Assumption 2.3 (known safe action)",
    "3.1": "Assumption 3.1 (star-convex feature sets)",
    "3.2": "Assumption 3.2 (Local Point)",
}
_PROTOCOL_METHODS = (
    "features",
    "candidate_actions",
    "safe_action",
    "safe_action_constraint_values",
    "sample_exploration_action",
)


class EnvCheckError(ValueError):
    """An environment breaks the safe linear-MDP protocol or an assumption it declares."""


@dataclass
class CheckReport:
    """What :func:`check_env` verified.

    Attributes:
        passed: names of the checks that passed, in the order they ran.
        skipped: ``(name, reason)`` of the checks that could not run.
    """

    passed: list[str] = field(default_factory=list)
    skipped: list[tuple[str, str]] = field(default_factory=list)
    #: the number of distinct (state, h) pairs at which the per-state checks and the
    #: assumptions ran, and those pairs in the order they were first checked
    states_checked: int = 0
    checked: list[tuple[Any, int]] = field(default_factory=list)
    #: whether every state of a finite observation space was checked at every step
    all_states: bool = False

    def __str__(self) -> str:
        cover = "every state at every step" if self.all_states else "visited states"
        lines = [f"check_env: {len(self.passed)} checks passed, {len(self.skipped)} skipped, "
                 f"at {self.states_checked} (state, h) pairs ({cover})"]
        lines += [f"  passed   {name}" for name in self.passed]
        lines += [f"  skipped  {name}: {reason}" for name, reason in self.skipped]
        return "\n".join(lines)


# ---------------------------------------------------------------------------- helpers
def _key(state: Any) -> Any:
    """A hashable key of a state (arrays by their bytes)."""
    if isinstance(state, np.ndarray):
        return (state.shape, state.tobytes())
    return state


def _fmt(x: Any) -> str:
    """Short printable form of a state, action or array for error messages."""
    if isinstance(x, np.ndarray):
        return np.array2string(x, precision=6, threshold=12, max_line_width=120)
    if isinstance(x, float):
        return f"{x:.10g}"
    return repr(x)


def _batch(action: Any) -> np.ndarray:
    """A batch of one action, the layout ``features`` expects (as SafeLinearEnv does)."""
    return np.asarray(action)[None, ...]


def _is_real(x: Any) -> bool:
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(
        x, (bool, np.bool_)
    )


def _is_int(x: Any) -> bool:
    return isinstance(x, (int, np.integer)) and not isinstance(x, (bool, np.bool_))


def _in_space(space: gym.Space, x: Any) -> bool:
    """Membership, lenient on float precision of Box spaces (float64 values in float32 boxes)."""
    if isinstance(space, gym.spaces.Box):
        try:
            x = np.asarray(x, dtype=space.dtype)
        except (TypeError, ValueError):
            return False
    return bool(space.contains(x))


def _first_difference(a: Any, b: Any, path: str) -> str | None:
    """Where two (nested) outputs differ exactly, or None if they are identical."""
    if isinstance(a, dict) and isinstance(b, dict):
        if set(a) != set(b):
            return f"{path}: keys {sorted(a)} vs {sorted(b)}"
        for key in a:
            diff = _first_difference(a[key], b[key], f"{path}[{key!r}]")
            if diff:
                return diff
        return None
    if isinstance(a, (tuple, list)) and isinstance(b, (tuple, list)):
        if len(a) != len(b):
            return f"{path}: lengths {len(a)} vs {len(b)}"
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            diff = _first_difference(x, y, f"{path}[{i}]")
            if diff:
                return diff
        return None
    try:
        xa, xb = np.asarray(a), np.asarray(b)
        same = xa.shape == xb.shape and bool(np.array_equal(xa, xb, equal_nan=xa.dtype.kind == "f"))
    except (TypeError, ValueError):
        same = a == b
    return None if same else f"{path}: {_fmt(a)} vs {_fmt(b)}"


@dataclass
class _Visit:
    """One visited state with the protocol outputs computed there."""

    state: Any
    h: int
    candidates: np.ndarray
    phi: np.ndarray  # (n, d) features of the candidates
    safe_action: Any
    phi0: np.ndarray  # (d,) features of a0
    known0: np.ndarray  # (m,) known constraint values of a0
    values: np.ndarray | None  # (n, m) true constraint values of the candidates, if known
    action: Any = None  # the action taken there and the info it produced
    info: dict[str, Any] | None = None


class _Checker:
    """State of one ``check_env`` run: the env, tolerances and the report being filled."""

    def __init__(self, env: Any, tol: float, seed: int, rng_draws: int) -> None:
        self.env = env
        self.base = getattr(env, "unwrapped", env)
        self.tol = tol
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self.rng_draws = rng_draws
        self.report = CheckReport()
        self.visits: list[_Visit] = []

    # ------------------------------------------------------------- bookkeeping
    def passed(self, name: str) -> None:
        if name not in self.report.passed:
            self.report.passed.append(name)

    def skipped(self, name: str, reason: str) -> None:
        if all(name != n for n, _ in self.report.skipped):
            self.report.skipped.append((name, reason))

    @staticmethod
    def fail(message: str) -> NoReturn:
        raise EnvCheckError(message)

    def close(self, got: Any, expected: Any) -> bool:
        got, expected = np.asarray(got, dtype=float), np.asarray(expected, dtype=float)
        scale = max(1.0, float(np.max(np.abs(expected), initial=0.0)))
        return got.shape == expected.shape and bool(
            np.all(np.abs(got - expected) <= self.tol * scale)
        )

    def margins(self, values: np.ndarray, h: int, known0: np.ndarray) -> np.ndarray:
        """Margins of constraint values at step h; relative constraints from a0's value."""
        return constraint_margins(values, self.constraints, h, known0)

    def hook(self, name: str) -> Callable[..., Any] | None:
        fn = getattr(self.base, name, None)
        return fn if callable(fn) else None

    def where(self, state: Any, h: int) -> str:
        return f"state {_fmt(state)} at step h={h}"

    def current_state(self, obs: Any) -> Any:
        """The protocol state: ``base.state`` for SafeLinearEnv (wrappers may change obs)."""
        if isinstance(getattr(type(self.base), "state", None), property):
            return self.base.state
        return obs

    # ------------------------------------------------------------- attributes
    def check_attributes(self) -> None:
        b, fail = self.base, self.fail
        for name in ("horizon", "feature_dim", "feature_bound", "constraints"):
            if not hasattr(b, name):
                fail(f"attribute {name!r} is missing (SafeLinearMDP protocol)")
        if not hasattr(b, "exploration_radius"):
            fail("attribute 'exploration_radius' is missing: set it to None or to the eps > 0 "
                 "of Assumption 3.2 (Local Point)")
        for name in _PROTOCOL_METHODS:
            if self.hook(name) is None:
                fail(f"method {name}() is missing (SafeLinearMDP protocol)")
        if not _is_int(b.horizon) or b.horizon < 1:
            fail(f"horizon: expected an int >= 1, got {b.horizon!r}")
        if not _is_int(b.feature_dim) or b.feature_dim < 1:
            fail(f"feature_dim: expected an int >= 1, got {b.feature_dim!r}")
        L = b.feature_bound
        if not _is_real(L) or not (0.0 < L <= 1.0):
            fail(f"feature_bound: expected a real L in (0, 1] (Assumption 2.1), got {L!r}")
        cons = b.constraints
        if not isinstance(cons, tuple) or not cons:
            fail(f"constraints: expected a non-empty tuple of LinearConstraint, got {cons!r}")
        for j, c in enumerate(cons):
            if not isinstance(c, LinearConstraint):
                fail(f"constraints[{j}]: expected a safelsvi.problem.LinearConstraint, got {c!r}")
        for j, c in enumerate(cons):
            if c.steps is not None and c.steps != b.horizon:
                fail(f"constraints[{j}] ({c.name!r}): per-step bounds cover {c.steps} steps, "
                     f"expected one per step h = 0..H-1, H = {b.horizon}")
        r = b.exploration_radius
        if r is not None and (not _is_real(r) or not (math.isfinite(r) and r > 0)):
            fail(f"exploration_radius: expected None or a finite real > 0, got {r!r}")
        declared = getattr(b, "declared_assumptions", None)
        if declared is not None and (
            not isinstance(declared, tuple)
            or any(a not in KNOWN_ASSUMPTIONS for a in declared)
        ):
            fail(f"declared_assumptions: expected a tuple of strings among {KNOWN_ASSUMPTIONS}, "
                 f"got {declared!r}")
        self.H, self.d, self.L = int(b.horizon), int(b.feature_dim), float(L)
        self.constraints: tuple[LinearConstraint, ...] = cons
        self.m = len(cons)
        self.exact = self.hook("true_constraint_values") is not None
        self.passed("protocol attributes (horizon, feature_dim, feature_bound, constraints, "
                    "exploration_radius)")

    # ------------------------------------------------------------- per-state protocol
    def features(self, state: Any, actions: np.ndarray, h: int, what: str) -> np.ndarray:
        """features() of a batch, checked for shape, finiteness and the norm bound."""
        phi = np.asarray(self.base.features(state, actions, h))
        n = len(actions)
        where = self.where(state, h)
        if phi.shape != (n, self.d):
            self.fail(f"features() at {where} for {what}: expected shape ({n}, {self.d}) "
                      f"(n actions, feature_dim), got {phi.shape}")
        if not np.all(np.isfinite(phi)):
            i = int(np.argwhere(~np.isfinite(phi))[0, 0])
            self.fail(f"features() at {where} for {what}: non-finite feature vector "
                      f"{_fmt(phi[i])} for action {_fmt(actions[i])}")
        norms = np.linalg.norm(phi, axis=1)
        if np.any(exceeds(norms, self.L, self.tol)):  # relative tolerance
            i = int(np.argmax(norms))
            self.fail(f"features() at {where} for {what}: ||phi|| = {norms[i]:.10g} exceeds "
                      f"feature_bound L = {self.L} (Assumption 2.1) for action {_fmt(actions[i])}")
        return phi.astype(float)

    def true_values(self, state: Any, actions: np.ndarray, h: int, what: str) -> np.ndarray:
        vals = np.asarray(self.base.true_constraint_values(state, actions, h), dtype=float)
        n = len(actions)
        if vals.shape != (n, self.m):
            self.fail(f"true_constraint_values() at {self.where(state, h)} for {what}: expected "
                      f"shape ({n}, {self.m}) (n actions, m constraints), got {vals.shape}")
        if not np.all(np.isfinite(vals)):
            self.fail(f"true_constraint_values() at {self.where(state, h)} for {what}: "
                      f"non-finite values {_fmt(vals)}")
        return vals

    def check_action_accepted(self, state: Any, h: int, actions: np.ndarray, what: str) -> None:
        """Actions lie in the action space and pass the environment's hard mask."""
        space = getattr(self.env, "action_space", None)
        if isinstance(space, gym.Space):
            for a in actions:
                if not _in_space(space, a):
                    self.fail(f"{what} at {self.where(state, h)}: action {_fmt(a)} is not in "
                              f"the action space {space}")
        is_masked = self.hook("is_masked")
        if is_masked is not None:
            masked = np.asarray(is_masked(state, actions, h), dtype=bool).reshape(-1)
            if masked.shape != (len(actions),):
                self.fail(f"is_masked() at {self.where(state, h)}: expected a boolean array of "
                          f"shape ({len(actions)},), got shape {masked.shape}")
            if np.any(masked):
                a = actions[int(np.argmax(masked))]
                self.fail(f"{what} at {self.where(state, h)}: action {_fmt(a)} is masked by "
                          f"is_masked() (the hard mask), so env.step would not apply it")

    def visit(self, state: Any, h: int) -> _Visit:
        """Every protocol check at one visited state (s, h)."""
        base, where = self.base, self.where(state, h)
        cands = np.asarray(base.candidate_actions(state, h))
        if cands.ndim < 1 or len(cands) == 0:
            self.fail(f"candidate_actions() at {where}: expected a non-empty batch of actions "
                      f"(first axis indexes actions), got {_fmt(cands)}")
        phi = self.features(state, cands, h, "candidate_actions()")
        self.check_action_accepted(state, h, cands, "candidate_actions()")
        values = self.true_values(state, cands, h, "candidate_actions()") if self.exact else None
        self.passed("candidate_actions: non-empty, in the action space, not masked")
        self.passed("features: shape (n, d), finite, ||phi|| <= feature_bound (Assumption 2.1)")

        idx = np.unique(np.linspace(0, len(cands) - 1, min(len(cands), 5)).astype(int))
        for i in idx:
            one = self.features(state, cands[i : i + 1], h, f"candidate {i} alone")[0]
            if not self.close(one, phi[i]):
                self.fail(f"features() at {where}: the batch gives {_fmt(phi[i])} for candidate "
                          f"{i} ({_fmt(cands[i])}) but the action alone gives {_fmt(one)}")
        self.passed("features: a batch equals the actions one at a time")

        a0 = base.safe_action(state, h)
        phi0 = self.features(state, _batch(a0), h, f"the safe action a0 = {_fmt(a0)}")[0]
        self.check_action_accepted(state, h, _batch(a0), "safe_action()")
        known = np.asarray(base.safe_action_constraint_values(state, h), dtype=float)
        if known.shape != (self.m,) or not np.all(np.isfinite(known)):
            self.fail(f"safe_action_constraint_values() at {where}: expected a finite array of "
                      f"shape ({self.m},) (one value per constraint), got {_fmt(known)}")
        if self.exact:
            true0 = self.true_values(state, _batch(a0), h, "a0")[0]
            margins = self.margins(true0, h, known)
            if np.any(margins < -self.tol):
                j = int(np.argmin(margins))
                c = self.constraints[j]
                lo, up = c.bounds(h if c.step_dependent else None)
                self.fail(f"safe_action() at {where}: a0 = {_fmt(a0)} is unsafe (Assumption 2.3): "
                          f"true value of constraint {c.name!r} is {true0[j]:.10g}, expected in "
                          f"[{lo}, {up}]")
            if not self.close(known, true0):
                self.fail(f"safe_action_constraint_values() at {where}: expected the true value "
                          f"of a0 = {_fmt(a0)}, {_fmt(true0)} (Assumption 2.3 / Remark 2.4), "
                          f"got {_fmt(known)}")
            self.passed("safe action a0 truly safe, its known value is the true one "
                        "(Assumption 2.3, Remark 2.4)")
        else:
            self.skipped("safe action a0 truly safe (Assumption 2.3)",
                         "no true_constraint_values() oracle (ExactEvaluation)")
        return _Visit(state, h, cands, phi, a0, phi0, known, values)

    # ------------------------------------------------------------- step / episodes
    def check_reset(self, out: Any, seed: int | None) -> Any:
        if not (isinstance(out, tuple) and len(out) == 2 and isinstance(out[1], dict)):
            self.fail(f"reset(seed={seed}): expected a tuple (obs, info dict), got {_fmt(out)}")
        self.check_obs(out[0], "reset()")
        return out[0]

    def check_obs(self, obs: Any, what: str) -> None:
        space = getattr(self.env, "observation_space", None)
        if isinstance(space, gym.Space) and not _in_space(space, obs):
            self.fail(f"{what}: observation {_fmt(obs)} is not in the observation space {space}")

    def check_step(self, out: Any, visit: _Visit, t: int) -> tuple[Any, bool]:
        """The 5-tuple, its types, the info keys and values, and termination at H."""
        state, h, action, fail = visit.state, visit.h, visit.action, self.fail
        at = f"step() of action {_fmt(action)} at {self.where(state, h)}"
        if not isinstance(out, tuple) or len(out) != 5:
            n = len(out) if isinstance(out, tuple) else type(out).__name__
            fail(f"{at}: expected the Gymnasium 5-tuple (obs, reward, terminated, truncated, "
                 f"info), got {n} items (a 6-tuple view must be unwrapped first)")
        obs, reward, terminated, truncated, info = out
        self.check_obs(obs, at)
        if not _is_real(reward) or not math.isfinite(reward):
            fail(f"{at}: reward must be a finite real number, got {reward!r}")
        for name, flag in (("terminated", terminated), ("truncated", truncated)):
            if not isinstance(flag, (bool, np.bool_)):
                fail(f"{at}: {name} must be a bool, got {flag!r}")
        if not isinstance(info, dict):
            fail(f"{at}: info must be a dict, got {type(info).__name__}")
        missing = [k for k in INFO_KEYS if k not in info]
        if missing:
            fail(f"{at}: info is missing keys {missing}; expected keys {list(INFO_KEYS)}, got "
                 f"{sorted(info)}")
        self.passed("step: Gymnasium 5-tuple with correct types")
        self.passed(f"step: info has keys {', '.join(INFO_KEYS)}")

        for key in ("constraint_value", "true_constraint_value"):
            try:
                val = np.asarray(info[key], dtype=float)
            except (TypeError, ValueError):
                fail(f"{at}: info[{key!r}] must be numeric, got {info[key]!r}")
            if val.shape != (self.m,) or not np.all(np.isfinite(val)):
                fail(f"{at}: info[{key!r}] must be a finite array of shape ({self.m},) (one "
                     f"entry per constraint), got {_fmt(info[key])}")
        if not _is_real(info["true_reward"]) or not math.isfinite(info["true_reward"]):
            fail(f"{at}: info['true_reward'] must be a finite real, got {info['true_reward']!r}")
        if not _is_int(info["h"]) or info["h"] != h:
            fail(f"{at}: info['h'] must be the 0-based step {h}, got {info['h']!r}")
        true_value = np.asarray(info["true_constraint_value"], dtype=float).reshape(self.m)
        margins = self.margins(true_value, h, visit.known0)
        if not _is_real(info["margin"]) or not self.close(info["margin"], np.min(margins)):
            fail(f"{at}: info['margin'] = {info['margin']!r}, expected min over constraints of "
                 f"the distance to the nearest bound of true_constraint_value "
                 f"{_fmt(true_value)}: {float(np.min(margins)):.10g}")
        violated = bool(np.any(margins < 0.0))
        if not isinstance(info["violation"], (bool, np.bool_)) or bool(info["violation"]) != (
            violated
        ):
            fail(f"{at}: info['violation'] = {info['violation']!r}, expected {violated} for "
                 f"true_constraint_value {_fmt(true_value)}")
        cost = info["cost"]
        if not _is_real(cost) or not math.isfinite(cost) or cost < 0:
            fail(f"{at}: info['cost'] must be a finite real >= 0 (the safety-gymnasium cost), "
                 f"got {cost!r}")
        if (cost > 0) != violated:
            fail(f"{at}: info['cost'] = {cost!r} but the step is "
                 f"{'unsafe' if violated else 'safe'}: the safety-gymnasium cost is 0 exactly "
                 f"when the step is safe and > 0 when it violates a constraint")
        self.passed("step: cost >= 0 and 0 exactly when safe (safety-gymnasium), constraint "
                    "values finite, info margin/violation consistent with the constraints")
        if self.exact:
            applied = info.get("applied_action", action)
            expected = self.true_values(state, _batch(applied), h, "the action taken")[0]
            if not self.close(true_value, expected):
                fail(f"{at}: info['true_constraint_value'] = {_fmt(true_value)}, but "
                     f"true_constraint_values() of the action gives {_fmt(expected)}")
            self.passed("step: info['true_constraint_value'] equals true_constraint_values() "
                        "of the action")

        if terminated and t < self.H - 1:
            fail(f"{at}: terminated=True after {t + 1} steps, expected termination exactly after "
                 f"horizon H = {self.H} steps")
        if not terminated and t == self.H - 1:
            fail(f"{at}: terminated=False after {t + 1} steps, expected termination exactly after "
                 f"horizon H = {self.H} steps")
        if truncated and not terminated:
            fail(f"{at}: truncated=True after {t + 1} steps, expected the episode to end only "
                 f"by termination after H = {self.H} steps")
        return obs, bool(terminated)

    def safe_candidates(self, v: _Visit) -> np.ndarray:
        """The truly safe candidates (all of them without the exact oracle)."""
        if v.values is None:
            return v.candidates
        safe = np.all(self.margins(v.values, v.h, v.known0) >= 0.0, axis=1)
        return v.candidates[safe]

    def choose(self, mode: str, v: _Visit, eps: float | None) -> tuple[Any, str]:
        """The action of a safe learner (a safe candidate, a draw from D^eps(s), or a0) and
        the method it comes from."""
        if mode == "explore" and eps is not None:
            a = self.base.sample_exploration_action(v.state, v.h, eps, self.rng)
            if a is not None:
                self.check_draws(v, _batch(a), eps)
                return a, "sample_exploration_action()"
        safe = self.safe_candidates(v)
        if mode in ("candidate", "explore") and len(safe):
            return safe[int(self.rng.integers(len(safe)))], "candidate_actions()"
        return v.safe_action, "safe_action()"

    def rollouts(self, episodes: int, eps: float | None, seeds: int = 1) -> None:
        """Episodes of safe play (the states a safe learner reaches), every check on the way.

        ``episodes`` episodes from each of the reset seeds ``seed, seed + 1, ...``.
        """
        modes = ("candidate", "explore", "safe")
        for e in range(episodes * seeds):
            seed = self.seed + e // episodes if e % episodes == 0 else None
            obs = self.check_reset(self.env.reset(seed=seed), seed)
            for t in range(self.H):
                v = self.visit(self.current_state(obs), t)
                v.action, source = self.choose(modes[e % len(modes)], v, eps)
                try:
                    out = self.env.step(v.action)
                except Exception as exc:  # any error of step() is reported with its context
                    self.fail(f"step() raised {type(exc).__name__}: {exc} for the action "
                              f"{_fmt(v.action)} of {source} at {self.where(v.state, t)}")
                v.info = out[4] if isinstance(out, tuple) and len(out) == 5 else None
                obs, terminated = self.check_step(out, v, t)
                self.visits.append(v)
                if terminated:
                    break
            self.passed(f"termination exactly after horizon H = {self.H} steps")
        last = self.visits[-1].action
        try:
            self.env.step(last)
        except Exception:  # any exception is the expected refusal
            self.passed("step after the end of the episode raises")
        else:
            self.fail(f"step() after the episode ended (H = {self.H} steps) returned instead of "
                      f"raising; expected an error asking for reset()")

    def finite_states(self) -> list[Any] | None:
        """Every state of a finite (``Discrete``) observation space, or None."""
        space = getattr(self.base, "observation_space", None)
        if isinstance(space, gym.spaces.Discrete):
            return [int(space.start) + i for i in range(int(space.n))]
        return None

    def every_state(self, states: list[Any]) -> None:
        """The per-state protocol checks at every (s, h) the episodes did not reach."""
        seen = {(_key(v.state), v.h) for v in self.visits}
        for s in states:
            for h in range(self.H):
                if (_key(s), h) not in seen:
                    self.visits.append(self.visit(s, h))
        self.report.all_states = True
        self.passed(f"per-state checks at every state of the finite observation space "
                    f"({len(states)} states) and every step")

    # ------------------------------------------------------------- seeding
    def trajectory(self, seed: int, policy: Callable[[Any, int], Any]) -> tuple[list, list]:
        records: list[Any] = []
        actions: list[Any] = []
        obs, info = self.env.reset(seed=seed)
        records.append((obs, info))
        for t in range(self.H):
            a = policy(self.current_state(obs), t)
            out = self.env.step(a)
            actions.append(a)
            records.append(out)
            obs = out[0]
            if out[2] or out[3]:
                break
        return records, actions

    def check_seeding(self) -> None:
        s = self.seed
        pick = np.random.default_rng(s + 1)

        def random_candidate(state: Any, h: int) -> Any:
            cands = np.asarray(self.base.candidate_actions(state, h))
            if self.exact:
                values = self.base.true_constraint_values(state, cands, h)
                known0 = np.asarray(self.base.safe_action_constraint_values(state, h), float)
                cands = cands[np.all(self.margins(values, h, known0) >= 0, axis=1)]
            if len(cands) == 0:
                return self.base.safe_action(state, h)
            return cands[int(pick.integers(len(cands)))]

        first, actions = self.trajectory(s, random_candidate)
        second, _ = self.trajectory(s, lambda state, h: actions[h])
        diff = _first_difference(first, second, "trajectory")
        if diff:
            self.fail(f"seeding: reset(seed={s}) twice with the same actions gave different "
                      f"trajectories at {diff} (draw all randomness from self.np_random)")
        self.passed("seeding: reset(seed) twice gives identical trajectories")

        a, _ = self.trajectory(s, self.base.safe_action)
        b, _ = self.trajectory(s + 1, self.base.safe_action)
        if _first_difference(a, b, "trajectory") is None:
            noise = {k: getattr(self.base, k, None) for k in ("reward_noise", "cost_noise")}
            if any(_is_real(x) and x > 0 for x in noise.values()):
                self.fail(f"seeding: reset(seed={s}) and reset(seed={s + 1}) gave identical "
                          f"trajectories under a0 although the env has noise {noise}: the seed "
                          f"does not reach the noise (use self.np_random)")
            self.skipped("seeding: different seeds give different noise",
                         "no randomness observed under a0 (noise-free, deterministic env)")
        else:
            self.passed("seeding: different seeds give different noise")

    # ------------------------------------------------------------- exploration sampler
    def check_draws(self, v: _Visit, acts: np.ndarray, eps: float) -> None:
        """Draws of the sampler lie on the eps-sphere, are accepted by step and are safe."""
        what = f"sample_exploration_action(eps={eps})"
        phi = self.features(v.state, acts, v.h, what)
        dist = np.linalg.norm(phi - v.phi0, axis=1)
        bad = np.abs(dist - eps) > self.tol * max(1.0, eps)
        if np.any(bad):
            i = int(np.argmax(bad))
            self.fail(f"{what} at {self.where(v.state, v.h)}: draw {_fmt(acts[i])} is off the "
                      f"sphere D^eps: ||phi(s,a) - phi(s,a0)|| = {dist[i]:.10g}, expected "
                      f"eps = {eps}")
        self.check_action_accepted(v.state, v.h, acts, what)
        if self.exact:
            vals = self.true_values(v.state, acts, v.h, what)
            margins = np.min(self.margins(vals, v.h, v.known0), axis=1)
            if np.any(margins < -self.tol):
                i = int(np.argmin(margins))
                self.fail(f"{what} at {self.where(v.state, v.h)}: draw {_fmt(acts[i])} is "
                          f"unsafe: true constraint values {_fmt(vals[i])} violate "
                          f"{[(c.name, c.lower, c.upper, c.relative) for c in self.constraints]}"
                          f" (name, lower, upper, relative)")

    def check_sampler(self, eps: float | None) -> None:
        name = "exploration sampler: draws on the eps-sphere D^eps(s) (Section 4), accepted, safe"
        if eps is None:
            self.skipped(name, "no eps given and env.exploration_radius is None")
            return
        drawn = 0
        for v in self.visits:
            draws = [self.base.sample_exploration_action(v.state, v.h, eps, self.rng)
                     for _ in range(self.rng_draws)]
            draws = [a for a in draws if a is not None]
            if draws:
                drawn += len(draws)
                self.check_draws(v, np.stack([np.asarray(a) for a in draws]), eps)
        if drawn == 0:
            self.fail(f"sample_exploration_action(eps={eps}) returned None at every visited "
                      f"state: D^eps(s) is never sampled")
        self.passed(name)

    # ------------------------------------------------------------- assumptions
    def check_assumptions(self, eps: float | None) -> None:
        declared = getattr(self.base, "declared_assumptions", None)
        if declared is None:
            for key in KNOWN_ASSUMPTIONS:
                self.skipped(_ASSUMPTION_NAMES[key], "env has no declared_assumptions attribute")
            return
        for key in KNOWN_ASSUMPTIONS:
            if key not in declared:
                self.skipped(_ASSUMPTION_NAMES[key], "not declared by the env")
        if "2.1" in declared:
            self.check_linear()
        if "2.3" in declared:
            if self.exact:
                self.passed(_ASSUMPTION_NAMES["2.3"] + ": a0 safe with its true known value")
            else:
                self.skipped(_ASSUMPTION_NAMES["2.3"], "no true_constraint_values() oracle")
        if "3.1" in declared:
            self.check_star_convex()
        if "3.2" in declared:
            self.check_local_point(eps)

    def check_linear(self) -> None:
        name = _ASSUMPTION_NAMES["2.1"]
        hooks = [self.hook(n) for n in ("transition_probabilities", "mu", "theta", "gamma")]
        if all(hooks):
            self.check_linear_exact(*hooks)
            self.passed(name + ": P = <phi, mu>, r = <phi, theta>, c = <phi, gamma> exactly")
            return
        if not self.exact:
            self.skipped(name, "no true_constraint_values() and no exact model (mu, theta, gamma)")
            return
        # least squares of the true constraint values on phi, separately for each step h
        for h in sorted({v.h for v in self.visits}):
            phis, vals = [], []
            for v in (v for v in self.visits if v.h == h):
                take = self.rng.permutation(len(v.candidates))[:32]
                phis.append(v.phi[take])
                vals.append(v.values[take])
            X, Y = np.vstack(phis), np.vstack(vals)
            if len(X) <= np.linalg.matrix_rank(X):
                self.skipped(name + " (least squares at step h=" + str(h) + ")",
                             f"too few distinct features ({len(X)} points of rank "
                             f"{np.linalg.matrix_rank(X)})")
                continue
            coef, *_ = np.linalg.lstsq(X, Y, rcond=None)
            resid = np.abs(X @ coef - Y)
            scale = max(1.0, float(np.max(np.abs(Y))))
            if np.max(resid) > self.tol * scale:
                self.fail(f"{name}: true_constraint_values() at step h={h} are not linear in "
                          f"phi: the least-squares fit over {len(X)} candidate features leaves a "
                          f"residual of {np.max(resid):.3g} > tol * scale = {self.tol * scale:.3g}")
        self.passed(name + ": constraint values linear in phi (least squares per step)")

    def check_linear_exact(self, probs: Callable, mu: Callable, theta: Callable,
                           gamma: Callable) -> None:
        name, d, bound = _ASSUMPTION_NAMES["2.1"], self.d, math.sqrt(self.d)
        for v in self.visits:
            where = self.where(v.state, v.h)
            M = np.asarray(mu(v.h), dtype=float)
            if M.ndim != 2 or d not in M.shape:
                self.fail(f"{name}: mu(h={v.h}) must have shape (d, S) = ({d}, S), got {M.shape}")
            M = M if M.shape[0] == d else M.T
            P = np.asarray(probs(v.state, v.candidates, v.h), dtype=float)
            if P.shape != (len(v.candidates), M.shape[1]):
                self.fail(f"{name}: transition_probabilities() at {where}: expected shape "
                          f"({len(v.candidates)}, {M.shape[1]}), got {P.shape}")
            if np.any(P < -self.tol) or not self.close(P.sum(axis=1), np.ones(len(P))):
                self.fail(f"{name}: transition_probabilities() at {where} are not distributions "
                          f"(rows must be >= 0 and sum to 1): row sums {_fmt(P.sum(axis=1))}")
            if not self.close(P, v.phi @ M):
                i = int(np.argmax(np.max(np.abs(P - v.phi @ M), axis=1)))
                self.fail(f"{name}: at {where}, P(.|s,a) = {_fmt(P[i])} for action "
                          f"{_fmt(v.candidates[i])} but <phi, mu> = {_fmt(v.phi[i] @ M)}")
            mu_total = np.linalg.norm(M.sum(axis=1))
            if exceeds(mu_total, bound, self.tol):
                self.fail(f"{name}: ||mu_h(S)|| = {mu_total:.6g} at h={v.h} exceeds "
                          f"sqrt(d) = {math.sqrt(d):.6g}")
            th = np.asarray(theta(v.h), dtype=float)
            if th.shape != (d,) or exceeds(np.linalg.norm(th), bound, self.tol):
                self.fail(f"{name}: theta(h={v.h}) must have shape ({d},) and norm <= sqrt(d), "
                          f"got {_fmt(th)}")
            G = np.asarray(gamma(v.h), dtype=float)
            G = G.reshape(1, d) if G.shape == (d,) else G
            G = G.T if G.shape == (d, self.m) and self.m != d else G
            if G.shape != (self.m, d) or np.any(exceeds(np.linalg.norm(G, axis=1), bound,
                                                         self.tol)):
                self.fail(f"{name}: gamma(h={v.h}) must have shape ({self.m}, {d}) (or ({d},) for "
                          f"one constraint) and norms <= sqrt(d), got {_fmt(G)}")
            if v.values is not None:
                vals = v.values
                if not self.close(vals, v.phi @ G.T):
                    i = int(np.argmax(np.max(np.abs(vals - v.phi @ G.T), axis=1)))
                    self.fail(f"{name}: at {where}, true_constraint_values() = {_fmt(vals[i])} for "
                              f"action {_fmt(v.candidates[i])} but <phi, gamma> = "
                              f"{_fmt(v.phi[i] @ G.T)}")
            if v.info is not None:
                phi_a = self.features(v.state, _batch(v.action), v.h, "the action taken")[0]
                if not self.close(v.info["true_reward"], phi_a @ th):
                    self.fail(f"{name}: at {where}, info['true_reward'] = "
                              f"{v.info['true_reward']!r} for action {_fmt(v.action)} but "
                              f"<phi, theta> = {phi_a @ th:.10g}")

    def membership(self, v: _Visit, x: np.ndarray, what: str) -> np.ndarray:
        inside = np.asarray(self.base.in_feature_set(v.state, x, v.h), dtype=bool).reshape(-1)
        if inside.shape != (len(x),):
            self.fail(f"in_feature_set() at {self.where(v.state, v.h)}: expected a boolean array "
                      f"of shape ({len(x)},) for {what}, got shape {inside.shape}")
        return inside

    def geometry_hooks(self, name: str) -> bool:
        if self.hook("in_feature_set") is None or self.hook("feature_set_samples") is None:
            self.skipped(name, "env offers no in_feature_set() and feature_set_samples()")
            return False
        return True

    def check_star_convex(self) -> None:
        name = _ASSUMPTION_NAMES["3.1"]
        if not self.geometry_hooks(name):
            return
        alphas = np.concatenate([np.linspace(0.0, 1.0, 11), self.rng.uniform(0.0, 1.0, 5)])
        for v in self.visits:
            where = self.where(v.state, v.h)
            pts = np.asarray(self.base.feature_set_samples(v.state, v.h, 16, self.rng), dtype=float)
            if pts.ndim != 2 or pts.shape[1] != self.d:
                self.fail(f"feature_set_samples() at {where}: expected shape (16, {self.d}), "
                          f"got {pts.shape}")
            pts = np.vstack([pts, v.phi])
            inside = self.membership(v, pts, "feature_set_samples() and candidate features")
            if not np.all(inside):
                self.fail(f"in_feature_set() at {where}: the point {_fmt(pts[np.argmin(inside)])} "
                          f"of feature_set_samples()/features() is reported outside F_s")
            seg = alphas[None, :, None] * pts[:, None, :] + (1 - alphas[None, :, None]) * v.phi0
            inside = self.membership(v, seg.reshape(-1, self.d), "segment points")
            if not np.all(inside):
                k = int(np.argmin(inside))
                i, j = divmod(k, len(alphas))
                self.fail(f"{name} fails at {where}: alpha*x + (1-alpha)*phi(s,a0) with "
                          f"alpha = {alphas[j]:.4g}, x = {_fmt(pts[i])}, "
                          f"phi(s,a0) = {_fmt(v.phi0)} is not in F_s")
        self.passed(name + ": segments from phi(s,a0) to points of F_s stay in F_s")

    def check_local_point(self, eps: float | None) -> None:
        name = _ASSUMPTION_NAMES["3.2"]
        if eps is None:
            self.skipped(name, "no eps given and env.exploration_radius is None")
            return
        for v in self.visits:
            # translated threshold (Remark 2.4): the slack of a0 in the difference space
            lower, upper = translated_bounds(self.constraints, v.h, v.known0)
            tau = float(np.min(np.minimum(upper, -lower)))
            if not eps < tau / math.sqrt(self.d):
                self.fail(f"{name} fails at {self.where(v.state, v.h)}: eps = {eps} must be < "
                          f"tau / sqrt(d) = {tau:.6g} / sqrt({self.d}) = "
                          f"{tau / math.sqrt(self.d):.6g}, tau the translated threshold")
        self.passed(name + ": eps < tau / sqrt(d) at every checked state")
        ball = name + ": eps-ball around phi(s,a0) in the features' hyperplane lies in F_s"
        if not self.geometry_hooks(ball):
            return
        for v in self.visits:
            where = self.where(v.state, v.h)
            diffs = v.phi - v.phi0
            _, sv, vt = np.linalg.svd(diffs, full_matrices=False)
            r = int(np.sum(sv > max(self.tol, 1e-12) * max(1.0, sv[0] if sv.size else 0.0)))
            if r == 0:
                self.fail(f"{name} fails at {where}: the candidate features span no direction "
                          f"around phi(s,a0), so no eps-ball of F_s exists")
            z = self.rng.standard_normal((32, r))
            z /= np.linalg.norm(z, axis=1, keepdims=True)
            radii = eps * np.concatenate([np.ones(8), self.rng.uniform(0, 1, 24) ** (1.0 / r)])
            pts = v.phi0 + (radii[:, None] * z) @ vt[:r]
            inside = self.membership(v, pts, "points of the eps-ball")
            if not np.all(inside):
                i = int(np.argmin(inside))
                self.fail(f"{name} fails at {where}: the point {_fmt(pts[i])} at distance "
                          f"{radii[i]:.6g} <= eps = {eps} from phi(s,a0) = {_fmt(v.phi0)}, in the "
                          f"affine hull of the candidate features, is not in F_s")
        self.passed(ball)


def check_env(
    env: Any,
    *,
    episodes: int = 5,
    seed: int = 0,
    eps: float | None = None,
    tol: float = 1e-8,
    rng_draws: int = 8,
    seeds: int = 3,
    all_states: bool | None = None,
) -> CheckReport:
    """Check that ``env`` is a valid safe linear MDP for this library's algorithms.

    Args:
        env: the environment, possibly wrapped by Gymnasium wrappers; the protocol methods
            are taken from ``env.unwrapped``, the episodes are stepped through ``env``.
        episodes: number of short episodes to roll out from each seed; they cycle through
            random candidate actions, exploration draws from D^eps(s) and the safe action a0.
        seed: the root seed (``reset(seed=seed)`` and the checker's own generator).
        seeds: the episodes are rolled out from the reset seeds ``seed, ..., seed + seeds - 1``
            (``episodes * seeds`` episodes in all): on continuous state spaces the checks
            see only the states these episodes visit, so more seeds and episodes check more.
        all_states: whether to run the per-state checks and the assumptions at every state
            of a finite (``Discrete``) observation space and every step h, reachable or not.
            Default ``None``: yes when the observation space is finite, so that a false
            declaration cannot pass because the episodes missed the state where it fails.
        eps: radius of the exploration sphere D^eps(s) (Section 4, Algorithm 1 lines 1-6)
            and of the Local Point ball (Assumption 3.2); defaults to
            ``env.exploration_radius``.  The sampler checks are skipped if both are None.
        tol: tolerance of the numerical checks: absolute (relative for values above 1), and
            relative for the comparisons of norms with their bounds (||phi|| <= L, the
            sqrt(d) bounds of Assumption 2.1).
        rng_draws: exploration draws per visited state.

    Returns:
        A :class:`CheckReport` of the checks passed and skipped.

    Raises:
        EnvCheckError: on the first failed check, saying which method failed, at which state
            and step, and the expected and observed values.
    """
    for name, value in (("episodes", episodes), ("rng_draws", rng_draws), ("seeds", seeds)):
        if not _is_int(value) or value < 1:
            raise ValueError(f"check_env: {name} must be an int >= 1, got {value!r}")
    if not _is_real(tol) or not tol > 0:
        raise ValueError(f"check_env: tol must be a real > 0, got {tol!r}")
    if eps is not None and (not _is_real(eps) or not (math.isfinite(eps) and eps > 0)):
        raise ValueError(f"check_env: eps must be None or a finite real > 0, got {eps!r}")
    checker = _Checker(env, float(tol), int(seed), int(rng_draws))
    checker.check_attributes()
    radius = eps if eps is not None else checker.base.exploration_radius
    checker.rollouts(int(episodes), radius, int(seeds))
    states = checker.finite_states()
    if all_states is None:
        all_states = states is not None
    elif not isinstance(all_states, (bool, np.bool_)):
        raise ValueError(f"check_env: all_states must be None, True or False, got {all_states!r}")
    if all_states:
        if states is None:
            raise ValueError("check_env: all_states=True needs a finite (gymnasium.spaces."
                             "Discrete) observation space")
        checker.every_state(states)
    pairs: dict[Any, tuple[Any, int]] = {}
    for v in checker.visits:
        pairs.setdefault((_key(v.state), v.h), (v.state, v.h))
    checker.report.checked = list(pairs.values())
    checker.report.states_checked = len(pairs)
    checker.check_seeding()
    checker.check_sampler(radius)
    checker.check_assumptions(radius)
    return checker.report
