"""What the checks of :func:`safelsvi.checks.check_env` share: the error, the report, the
state of one run (:class:`CheckContext`) and small helpers for messages and states."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, NoReturn

import gymnasium as gym
import numpy as np

from safelsvi.problem import LinearConstraint, constraint_margins, exceeds
from safelsvi.validation import DiffStyle, first_nested_difference

__all__ = ["CheckContext", "CheckReport", "EnvCheckError", "Visit", "batch",
           "first_difference", "fmt", "in_space", "state_key"]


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
    #: how far the problem is from a linear MDP at the checked states (reward fit,
    #: transition fit or rank argument; :mod:`safelsvi.checks.misspecification`)
    misspecification: dict[str, Any] = field(default_factory=dict)

    def __str__(self) -> str:
        from_lines = self.misspecification.get("lines", [])
        cover = "every state at every step" if self.all_states else "visited states"
        lines = [f"check_env: {len(self.passed)} checks passed, {len(self.skipped)} skipped, "
                 f"at {self.states_checked} (state, h) pairs ({cover})"]
        lines += [f"  passed   {name}" for name in self.passed]
        lines += [f"  skipped  {name}: {reason}" for name, reason in self.skipped]
        lines += [f"  measured {line}" for line in from_lines]
        return "\n".join(lines)


def state_key(state: Any) -> Any:
    """A hashable key of a state (arrays by their bytes)."""
    if isinstance(state, np.ndarray):
        return (state.shape, state.tobytes())
    return state


def fmt(x: Any) -> str:
    """Short printable form of a state, action or array for error messages."""
    if isinstance(x, np.ndarray):
        return np.array2string(x, precision=6, threshold=12, max_line_width=120)
    if isinstance(x, float):
        return f"{x:.10g}"
    return repr(x)


def batch(action: Any) -> np.ndarray:
    """A batch of one action, the layout ``features`` expects (as SafeLinearEnv does)."""
    return np.asarray(action)[None, ...]


def in_space(space: gym.Space, x: Any) -> bool:
    """Membership, lenient on float precision of Box spaces (float64 values in float32 boxes)."""
    if isinstance(space, gym.spaces.Box):
        try:
            x = np.asarray(x, dtype=space.dtype)
        except (TypeError, ValueError):
            return False
    return bool(space.contains(x))


def _leaf_difference(path: str, a: Any, b: Any) -> str | None:
    try:
        xa, xb = np.asarray(a), np.asarray(b)
        same = xa.shape == xb.shape and bool(np.array_equal(xa, xb, equal_nan=xa.dtype.kind == "f"))
    except (TypeError, ValueError):
        same = a == b
    return None if same else f"{path}: {fmt(a)} vs {fmt(b)}"


#: check_env's wording: ``path['key']``, ``path[i]``; arrays compared exactly, NaN = NaN
OUTPUT_DIFF = DiffStyle(
    key=lambda path, k: f"{path}[{k!r}]", index=lambda path, i: f"{path}[{i}]",
    keys=lambda path, a, b: f"{path}: keys {sorted(a)} vs {sorted(b)}",
    length=lambda path, n, m: f"{path}: lengths {n} vs {m}", leaf=_leaf_difference)


def first_difference(a: Any, b: Any, path: str) -> str | None:
    """Where two (nested) outputs differ exactly, or None if they are identical."""
    return first_nested_difference(a, b, path, OUTPUT_DIFF)


@dataclass
class Visit:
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


class CheckContext:
    """State of one ``check_env`` run: the env, tolerances, the visited states and the report.

    Shared by the protocol checks (:mod:`~safelsvi.checks.protocol`), which fill it (the
    attributes H, d, L, constraints, m, exact; the visits), and the assumption checks
    (:mod:`~safelsvi.checks.assumptions`), which read it.  ``features`` and ``true_values``
    are the checked calls of the protocol's methods that both use.
    """

    # set by ProtocolChecks.check_attributes, before any other check reads them
    H: int
    d: int
    L: float
    constraints: tuple[LinearConstraint, ...]
    m: int
    exact: bool  # whether the env offers true_constraint_values() (ExactEvaluation)

    def __init__(self, env: Any, tol: float, seed: int, rng_draws: int) -> None:
        self.env = env
        self.base = getattr(env, "unwrapped", env)
        self.tol = tol
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self.rng_draws = rng_draws
        self.report = CheckReport()
        self.visits: list[Visit] = []
        #: steps whose info["oracle_exact"] is False (not compared with the oracle)
        self.oracle_inexact_steps = 0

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
        return f"state {fmt(state)} at step h={h}"

    def current_state(self, obs: Any) -> Any:
        """The protocol state: ``base.state`` for SafeLinearEnv (wrappers may change obs)."""
        if isinstance(getattr(type(self.base), "state", None), property):
            return self.base.state
        return obs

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
                      f"{fmt(phi[i])} for action {fmt(actions[i])}")
        norms = np.linalg.norm(phi, axis=1)
        if np.any(exceeds(norms, self.L, self.tol)):  # relative tolerance
            i = int(np.argmax(norms))
            self.fail(f"features() at {where} for {what}: ||phi|| = {norms[i]:.10g} exceeds "
                      f"feature_bound L = {self.L} (Assumption 2.1) for action {fmt(actions[i])}")
        return phi.astype(float)

    def true_values(self, state: Any, actions: np.ndarray, h: int, what: str) -> np.ndarray:
        vals = np.asarray(self.base.true_constraint_values(state, actions, h), dtype=float)
        n = len(actions)
        if vals.shape != (n, self.m):
            self.fail(f"true_constraint_values() at {self.where(state, h)} for {what}: expected "
                      f"shape ({n}, {self.m}) (n actions, m constraints), got {vals.shape}")
        if not np.all(np.isfinite(vals)):
            self.fail(f"true_constraint_values() at {self.where(state, h)} for {what}: "
                      f"non-finite values {fmt(vals)}")
        return vals
