"""The safe linear-MDP protocol: everything an algorithm of this library needs from a problem.

The paper (Sections 2-4) works with an episodic MDP of horizon H whose reward, cost and
transitions are linear in a known feature map phi(s, a) in R^d (Assumption 2.1), a known
safe action a0(s) (Assumption 2.3) and an instantaneous hard constraint
c_h(s, a) = <phi(s, a), gamma*_h> <= tau at every step.  This module states that contract
as a :class:`typing.Protocol`, so that any object with these attributes and methods (a
``gymnasium.Env`` of this package or a user's own class) can be handed to the algorithms.

Conventions
-----------
* Steps are 0-based in code: ``h = 0, ..., H-1`` is the paper's ``h = 1, ..., H``.
* A *state* is whatever ``env.reset()`` / ``env.step()`` return as observation.
* An *action batch* is a numpy array whose first axis indexes actions; one element of it
  (``actions[i]``) is a valid argument of ``env.step``.  For continuous actions the batch
  has shape ``(n, action_dim)``; for discrete actions it has shape ``(n,)``.
* Constraints are linear in phi and may be two-sided:
  ``lower_j <= <phi(s, a), gamma*_{h,j}> <= upper_j`` for ``j = 0, ..., m-1``; the bounds
  and the norm bound of gamma*_h may depend on the step h, and a constraint may be stated
  relative to the safe action (``c_h(s, a) - c_h(s, a0) <= tau``), see
  :class:`LinearConstraint`.  The learner never sees gamma*; it sees noisy values of
  ``<phi(s, a), gamma*_{h,j}>`` in ``info["constraint_value"]`` (``info["cost"]`` is the
  safety-gymnasium cost, >= 0 and 0 when the step is safe) and the known value of the safe
  action, ``safe_action_constraint_values(s, h)``.  With those it applies the translation
  of Remark 2.4 (:func:`translated_bounds`): in the difference space
  ``x = phi(s, a) - phi(s, a0(s))`` the thresholds become ``upper_j - tau0_j(s)`` and
  ``lower_j - tau0_j(s)`` (the bounds themselves for a relative constraint), which may
  depend on the state and the step.

Exact-evaluation oracles (:class:`ExactEvaluation`) are optional: environments whose
dynamics are known to the simulator offer the true constraint values of any action (to
count violations), V*(s1) of the optimal safe policy over the candidate set, and V^pi(s1)
of any policy (so that regret is exact rather than estimated).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from safelsvi.validation import is_real

__all__ = [
    "NORM_RTOL",
    "PROTOCOL_ATTRIBUTES",
    "PROTOCOL_METHODS",
    "ExactEvaluation",
    "LinearConstraint",
    "Policy",
    "ProblemError",
    "SafeLinearMDP",
    "TabularPolicy",
    "constraint_bounds",
    "constraint_margins",
    "exceeds",
    "is_exact",
    "is_linear_mdp",
    "missing_members",
    "translated_bounds",
    "true_margins",
]

class ProblemError(ValueError, TypeError):
    """A problem that does not meet the protocol or the paper's assumptions.

    Raised before any episode runs (missing members, features of the wrong shape or not
    finite, a safe action that is not safe at s1) or at the step where it shows.
    """


#: A deterministic policy ``pi(state, h) -> action`` (the paper's pi(s, h), Section 2).
Policy = Callable[[Any, int], Any]


class TabularPolicy:
    """A deterministic policy of a finite problem as a table: ``actions[h][s]``.

    It is a :data:`Policy` (``pi(state, h)`` looks the action up), and an environment whose
    ``policy_value`` recognises it may evaluate every state at once instead of calling it
    once per state and step (``LinearMDPEnv`` does).

    Args:
        actions: shape (H, n_states, *action_shape): the action at step h in state s.
    """

    def __init__(self, actions: np.ndarray) -> None:
        self.actions = np.asarray(actions)
        if self.actions.ndim < 2:
            raise ValueError(f"actions must have shape (H, n_states, ...), got "
                             f"{self.actions.shape}")

    def __call__(self, state: Any, h: int) -> np.ndarray:
        return self.actions[h, int(state)].copy()


#: Relative tolerance of norm comparisons (||phi|| <= L, S >= ||gamma*||, eps < tau/sqrt(d)):
#: a value within ``NORM_RTOL`` of its bound (a few ulps of rounding) meets it.
NORM_RTOL = 1e-9


def exceeds(value: Any, bound: Any, rtol: float = NORM_RTOL) -> Any:
    """``value > bound`` beyond a relative tolerance: ``value > bound * (1 + rtol)``.

    Used for every comparison of a norm with its bound, so that a bound computed by a
    different rounding (one ulp off) does not count as broken.
    """
    bound = np.asarray(bound, dtype=float)
    return np.asarray(value, dtype=float) > bound + rtol * np.abs(bound)


Bound = float | tuple[float, ...]


def _per_step(name: str, field: str, value: Any) -> float | tuple[float, ...]:
    """A bound or a norm: one real, or one real per step h (a non-empty tuple)."""
    if isinstance(value, (list, tuple, np.ndarray)):
        values = tuple(float(v) for v in np.asarray(value, dtype=float).reshape(-1))
        if not values:
            raise ValueError(f"LinearConstraint {name!r}: {field} must be a number or one "
                             f"number per step h, got an empty sequence")
        return values
    if not is_real(value):
        raise ValueError(f"LinearConstraint {name!r}: {field} must be a number or one number "
                         f"per step h, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class LinearConstraint:
    """One linear instantaneous constraint ``lower_h <= <phi(s, a), gamma*_h> <= upper_h``.

    The paper's constraint ``c_h(s, a) <= tau`` is ``LinearConstraint("cost", upper=tau)``.
    Lane keeping in the merging experiment (Appendix A.1) is two-sided:
    ``LinearConstraint("lane", lower=-0.3, upper=1/3)``.

    Step-dependent constraints (Section 2 writes c_h and gamma*_h): ``lower``, ``upper`` and
    ``gamma_norm`` may each be one number per step h = 0..H-1 (a tuple of length H) instead
    of one number for every step.  ``bounds(h)`` gives the bounds at step h.

    Relative constraints (Remark 2.4): with ``relative=True`` the bounds apply to the
    difference ``c_h(s, a) - c_h(s, a0(s))`` to the safe action's value, for example
    ``LinearConstraint("speed", upper=0.1, relative=True)`` for "at most 0.1 above what a0
    costs".  The environment still reports (and ``true_constraint_values`` returns) the
    constraint value ``c_h(s, a) = <phi(s, a), gamma*_h>`` itself, so that it stays linear in
    phi (Assumption 2.1); the library does the translation: in the difference space
    ``x = phi(s, a) - phi(s, a0)`` the thresholds of a relative constraint are its bounds,
    those of an absolute one are ``bound - tau0(s)`` (:func:`translated_bounds`).

    Attributes:
        name: short name, used in records and messages.
        lower: lower bound (``-inf`` for a one-sided constraint), or one per step.
        upper: upper bound (``+inf`` for a one-sided constraint), or one per step.
        gamma_norm: if the environment knows it, a bound on the Euclidean norm of the
            smallest parameter that represents the constraint on feature differences
            ``x = phi(s, a) - phi(s, a0)`` (one number, or one per step).  Assumption 2.1
            bounds it by sqrt(d); the confidence radius beta_2 is valid only with a norm
            bound at least this large.
        relative: whether the bounds apply to ``c_h(s, a) - c_h(s, a0(s))``.
    """

    name: str
    lower: Bound = -math.inf
    upper: Bound = math.inf
    gamma_norm: Bound | None = None
    relative: bool = False

    def __post_init__(self) -> None:
        for field in ("lower", "upper"):
            value = _per_step(self.name, field, getattr(self, field))
            object.__setattr__(self, field, value)
            if any(math.isnan(v) for v in _as_tuple(value)):
                raise ValueError(f"LinearConstraint {self.name!r}: {field} is NaN")
        if self.gamma_norm is not None:
            norm = _per_step(self.name, "gamma_norm", self.gamma_norm)
            object.__setattr__(self, "gamma_norm", norm)
            if not all(math.isfinite(v) and v >= 0 for v in _as_tuple(norm)):
                raise ValueError(
                    f"LinearConstraint {self.name!r}: gamma_norm must be a finite number >= 0 "
                    f"(or one per step), got {self.gamma_norm}"
                )
        if not isinstance(self.relative, (bool, np.bool_)):
            raise ValueError(f"LinearConstraint {self.name!r}: relative must be a bool, got "
                             f"{self.relative!r}")
        object.__setattr__(self, "relative", bool(self.relative))
        lengths = {len(v) for v in (self.lower, self.upper, self.gamma_norm)
                   if isinstance(v, tuple)}
        if len(lengths) > 1:
            raise ValueError(f"LinearConstraint {self.name!r}: per-step lower, upper and "
                             f"gamma_norm must have the same length (one per step h), got "
                             f"lengths {sorted(lengths)}")
        n = self.steps or 1
        for h in range(n):
            lo, up = self.bounds(h)
            where = f" at step h={h}" if self.steps else ""
            if not lo < up:
                raise ValueError(
                    f"LinearConstraint {self.name!r}: lower={lo} must be < upper={up}{where}"
                )
            if math.isinf(lo) and math.isinf(up):
                raise ValueError(
                    f"LinearConstraint {self.name!r}: at least one bound must be finite{where}"
                )

    @property
    def steps(self) -> int | None:
        """The number of steps the per-step bounds cover, or None if they hold at every h."""
        for value in (self.lower, self.upper, self.gamma_norm):
            if isinstance(value, tuple):
                return len(value)
        return None

    @property
    def step_dependent(self) -> bool:
        return self.steps is not None

    def bounds(self, h: int | None = None) -> tuple[float, float]:
        """``(lower, upper)`` at the 0-based step h (h may be None for constant bounds)."""
        return _at(self.lower, h, self.name), _at(self.upper, h, self.name)

    def gamma_norm_at(self, h: int | None = None) -> float | None:
        """The declared norm bound at step h (None if not declared)."""
        return None if self.gamma_norm is None else _at(self.gamma_norm, h, self.name)

    @property
    def max_gamma_norm(self) -> float | None:
        """The largest declared norm bound over the steps (None if not declared)."""
        return None if self.gamma_norm is None else max(_as_tuple(self.gamma_norm))

    @property
    def two_sided(self) -> bool:
        return all(math.isfinite(lo) and math.isfinite(up)
                   for lo, up in (self.bounds(h) for h in range(self.steps or 1)))


def _as_tuple(value: Bound) -> tuple[float, ...]:
    return value if isinstance(value, tuple) else (value,)


def _at(value: Bound, h: int | None, name: str) -> float:
    if not isinstance(value, tuple):
        return value
    if h is None:
        raise ValueError(f"LinearConstraint {name!r} depends on the step: give h")
    if not 0 <= int(h) < len(value):
        raise ValueError(f"LinearConstraint {name!r} has bounds for steps 0..{len(value) - 1}, "
                         f"got h={h}")
    return value[int(h)]


@runtime_checkable
class SafeLinearMDP(Protocol):
    """What NCS-LSVI, SLUCB-QVI, LSVI-UCB and the safe baseline need from a problem.

    Attributes:
        horizon: H, the number of steps of an episode.
        feature_dim: d, the dimension of phi.
        feature_bound: L in (0, 1], a bound on ||phi(s, a)|| (Assumption 2.1).
        constraints: the m linear constraints (at least one); bounds may be one per step
            h (then exactly H of them) and may be relative to a0 (:class:`LinearConstraint`).
        exploration_radius: the epsilon of the Local Point Assumption (Assumption 3.2) for
            which the environment asserts that the eps-ball around phi(s, a0) lies in the
            feature set, or ``None`` when it makes no such claim.  The default radius of
            NCS-LSVI's pure-exploration phase (Algorithm 1, lines 1-6).
    """

    horizon: int
    feature_dim: int
    feature_bound: float
    constraints: tuple[LinearConstraint, ...]
    exploration_radius: float | None

    def features(self, state: Any, actions: np.ndarray, h: int) -> np.ndarray:
        """phi(s, a, h) for a batch of actions: float array of shape ``(n, d)``."""
        ...

    def candidate_actions(self, state: Any, h: int) -> np.ndarray:
        """The finite candidate set for the argmax at (s, h), hard masks already applied.

        The safe action is not necessarily included; the algorithms add it.
        """
        ...

    def safe_action(self, state: Any, h: int) -> Any:
        """The known safe action a0(s) at step h (Assumption 2.3), one action."""
        ...

    def safe_action_constraint_values(self, state: Any, h: int) -> np.ndarray:
        """The known values tau0_j(s) = <phi(s, a0), gamma*_j> of the safe action, shape (m,).

        Remark 2.4: the problem is translated so that a0 has value zero and the thresholds
        become ``upper_j - tau0_j(s)`` and ``lower_j - tau0_j(s)``.
        """
        ...

    def sample_exploration_action(
        self, state: Any, h: int, eps: float, rng: np.random.Generator
    ) -> Any | None:
        """An action drawn uniformly from D^eps(s) = {a : ||phi(s,a) - phi(s,a0)|| = eps}.

        The set is the sphere of Eq. (D^eps) in Section 4, intersected with the hard mask.
        Returns ``None`` when the intersection is empty at this state.
        """
        ...

    # optional: ``exploration_action_along(state, h, eps, direction)``, the action whose
    # feature is phi(s, a0) + eps u / ||u|| for a feature direction u (projected onto the
    # features' affine hull), or None outside the feature set; NCS-LSVI's aimed phase 1
    # (phase_one='widest' or 'plausible') needs it
    #
    # optional: ``linear_mdp`` (bool, best a class attribute), whether reward and transition
    # are linear in phi (Assumption 2.1); :func:`is_linear_mdp` reads it, and a problem that
    # sets it True gets the ``linear`` preset by default (``presets.default_preset``)


@runtime_checkable
class ExactEvaluation(Protocol):
    """Optional oracles of environments whose model is known to the simulator."""

    def true_constraint_values(self, state: Any, actions: np.ndarray, h: int) -> np.ndarray:
        """Noise-free ``<phi(s, a), gamma*_j>`` for a batch of actions, shape ``(n, m)``."""
        ...

    def optimal_value(self) -> float:
        """V*(s1) of the optimal safe policy over the candidate sets (plus a0)."""
        ...

    def policy_value(self, policy: Policy) -> float:
        """V^pi(s1) of a deterministic policy ``pi(state, h) -> action``."""
        ...


#: The members of :class:`SafeLinearMDP`, the one list of them (``check_env`` checks all of
#: them, the algorithms those of :func:`missing_members`): its attributes ...
PROTOCOL_ATTRIBUTES = ("horizon", "feature_dim", "feature_bound", "constraints",
                       "exploration_radius")
#: ... and its methods.
PROTOCOL_METHODS = ("features", "candidate_actions", "safe_action",
                    "safe_action_constraint_values", "sample_exploration_action")
#: Members an algorithm reads only to explore (Algorithm 1, lines 1-6): the sampler of
#: D^eps(s), and the default radius (none is needed when the config gives epsilon).
_EXPLORATION_ONLY = ("exploration_radius", "sample_exploration_action")


def missing_members(problem: object, *, exploration: bool = True) -> list[str]:
    """The protocol members an algorithm needs that ``problem`` lacks, in protocol order.

    Every member of :data:`PROTOCOL_ATTRIBUTES` and :data:`PROTOCOL_METHODS` but
    ``exploration_radius`` (read only when no epsilon is configured); the sampler
    ``sample_exploration_action`` only with ``exploration`` (a pure-exploration phase).
    """
    needed = [name for name in PROTOCOL_ATTRIBUTES + PROTOCOL_METHODS
              if name not in _EXPLORATION_ONLY]
    if exploration:
        needed.append("sample_exploration_action")
    return [name for name in needed if not hasattr(problem, name)]


def is_exact(problem: object) -> bool:
    """Whether ``problem`` offers the :class:`ExactEvaluation` oracles."""
    return isinstance(problem, ExactEvaluation)


def is_linear_mdp(problem: object) -> bool | None:
    """Whether ``problem`` says it is a linear MDP for its features (Assumption 2.1: reward
    and transition linear in phi, so the regret theorems apply): True if it sets
    ``linear_mdp = True`` or declares "2.1" in ``declared_assumptions`` without setting
    ``linear_mdp = False``; False if it sets ``linear_mdp = False``; None if it says
    neither.  The attribute is optional, read from the unwrapped environment, or from an
    environment class (a class attribute says it before any instance is built)."""
    base = problem if isinstance(problem, type) else getattr(problem, "unwrapped", problem)
    flag = getattr(base, "linear_mdp", None)
    if isinstance(flag, (bool, np.bool_)):  # a class's property object says nothing yet
        return bool(flag)
    declared = getattr(base, "declared_assumptions", None)
    if isinstance(declared, (tuple, list)) and "2.1" in declared:
        return True
    return None


def constraint_bounds(constraints: tuple[LinearConstraint, ...], h: int | None = None
                      ) -> tuple[np.ndarray, np.ndarray]:
    """The bounds of the m constraints at step h as two arrays of shape (m,)."""
    pairs = [c.bounds(h) for c in constraints]
    return np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])


def translated_bounds(constraints: tuple[LinearConstraint, ...], h: int, tau0: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Remark 2.4: the bounds on ``<x, gamma*_h>``, x = phi(s, a) - phi(s, a0), at (s, h).

    ``tau0`` holds the safe action's values ``c_h(s, a0(s))``, shape (m,).  An absolute
    constraint ``lower <= c <= upper`` becomes ``lower - tau0 <= <x, gamma*> <= upper - tau0``;
    a relative one (``relative=True``) is already stated on ``c - tau0`` and keeps its bounds.

    Returns:
        ``(lower, upper)``, two arrays of shape (m,).
    """
    lower, upper = constraint_bounds(constraints, h)
    absolute = np.array([not c.relative for c in constraints])
    tau0 = np.asarray(tau0, dtype=float).reshape(-1)
    shift = np.where(absolute, tau0, 0.0)
    return lower - shift, upper - shift


def constraint_margins(
    values: np.ndarray, constraints: tuple[LinearConstraint, ...], h: Any = None,
    reference: np.ndarray | None = None,
) -> np.ndarray:
    """Signed distance of constraint values to the nearest bound; negative means violated.

    Args:
        values: array of shape ``(..., m)`` of constraint values c_h(s, a).
        constraints: the m constraints.
        h: the 0-based step of the values: an int, or an array broadcasting against
            ``values.shape[:-1]`` (e.g. ``np.arange(H)`` for one row per step); needed only
            for step-dependent constraints.
        reference: the safe action's values c_h(s, a0(s)), broadcasting against ``values``;
            needed only for relative constraints, whose bounds apply to ``values - reference``.

    Returns:
        Array of shape ``(..., m)``: ``min(upper - v, v - lower)`` per constraint.
    """
    values = np.asarray(values, dtype=float)
    if any(c.step_dependent for c in constraints):
        if h is None:
            raise ValueError("constraint_margins: the constraints depend on the step; give h")
        steps = np.asarray(h, dtype=int)
        lo_hi = [constraint_bounds(constraints, int(k)) for k in steps.reshape(-1)]
        lower = np.array([b[0] for b in lo_hi]).reshape((*steps.shape, len(constraints)))
        upper = np.array([b[1] for b in lo_hi]).reshape((*steps.shape, len(constraints)))
    else:
        lower, upper = constraint_bounds(constraints)
    if any(c.relative for c in constraints):
        if reference is None:
            raise ValueError("constraint_margins: relative constraints need the safe action's "
                             "values (reference)")
        relative = np.array([c.relative for c in constraints])
        values = values - np.where(relative, np.asarray(reference, dtype=float), 0.0)
    return np.minimum(upper - values, values - lower)


def true_margins(problem: Any, state: Any, actions: np.ndarray, h: int) -> np.ndarray:
    """Margins of a batch of actions at (s, h) from the exact oracle, shape (n, m).

    Relative constraints are measured against ``safe_action_constraint_values(s, h)``.
    """
    constraints = problem.constraints
    values = problem.true_constraint_values(state, actions, h)
    reference = (problem.safe_action_constraint_values(state, h)
                 if any(c.relative for c in constraints) else None)
    return constraint_margins(values, constraints, h, reference)
