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
  ``lower_j <= <phi(s, a), gamma*_j> <= upper_j`` for ``j = 0, ..., m-1``.  The learner
  never sees gamma*; it sees noisy values of ``<phi(s, a), gamma*_j>`` in ``info["cost"]``
  and the known value of the safe action, ``safe_action_constraint_values(s, h)``.  With
  those it applies the translation of Remark 2.4: in the difference space
  ``x = phi(s, a) - phi(s, a0(s))`` the thresholds become ``upper_j - tau0_j(s)`` and
  ``lower_j - tau0_j(s)``, which may depend on the state.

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

__all__ = [
    "ExactEvaluation",
    "LinearConstraint",
    "Policy",
    "ProblemError",
    "SafeLinearMDP",
    "constraint_margins",
    "is_exact",
]

class ProblemError(ValueError, TypeError):
    """A problem that does not meet the protocol or the paper's assumptions.

    Raised before any episode runs (missing members, features of the wrong shape or not
    finite, a safe action that is not safe at s1) or at the step where it shows.
    """


#: A deterministic policy ``pi(state, h) -> action`` (the paper's pi(s, h), Section 2).
Policy = Callable[[Any, int], Any]


@dataclass(frozen=True)
class LinearConstraint:
    """One linear instantaneous constraint ``lower <= <phi(s, a), gamma*> <= upper``.

    The paper's constraint ``c_h(s, a) <= tau`` is ``LinearConstraint("cost", upper=tau)``.
    Lane keeping in the merging experiment (Appendix A.1) is two-sided:
    ``LinearConstraint("lane", lower=-0.3, upper=1/3)``.

    Attributes:
        name: short name, used in records and messages.
        lower: lower bound (``-inf`` for a one-sided constraint).
        upper: upper bound (``+inf`` for a one-sided constraint).
        gamma_norm: if the environment knows it, a bound on the Euclidean norm of the
            smallest parameter that represents the constraint on feature differences
            ``x = phi(s, a) - phi(s, a0)``.  Assumption 2.1 bounds it by sqrt(d); the
            confidence radius beta_2 is valid only with a norm bound at least this large.
    """

    name: str
    lower: float = -math.inf
    upper: float = math.inf
    gamma_norm: float | None = None

    def __post_init__(self) -> None:
        for field in ("lower", "upper"):
            value = getattr(self, field)
            if math.isnan(value):
                raise ValueError(f"LinearConstraint {self.name!r}: {field} is NaN")
        if not self.lower < self.upper:
            raise ValueError(
                f"LinearConstraint {self.name!r}: lower={self.lower} must be < upper={self.upper}"
            )
        if math.isinf(self.lower) and math.isinf(self.upper):
            raise ValueError(f"LinearConstraint {self.name!r}: at least one bound must be finite")
        if self.gamma_norm is not None and not (
            math.isfinite(self.gamma_norm) and self.gamma_norm >= 0
        ):
            raise ValueError(
                f"LinearConstraint {self.name!r}: gamma_norm must be a finite number >= 0, "
                f"got {self.gamma_norm}"
            )

    @property
    def two_sided(self) -> bool:
        return math.isfinite(self.lower) and math.isfinite(self.upper)


@runtime_checkable
class SafeLinearMDP(Protocol):
    """What NCS-LSVI, SLUCB-QVI, LSVI-UCB and the safe baseline need from a problem.

    Attributes:
        horizon: H, the number of steps of an episode.
        feature_dim: d, the dimension of phi.
        feature_bound: L in (0, 1], a bound on ||phi(s, a)|| (Assumption 2.1).
        constraints: the m linear constraints (at least one).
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


def is_exact(problem: object) -> bool:
    """Whether ``problem`` offers the :class:`ExactEvaluation` oracles."""
    return isinstance(problem, ExactEvaluation)


def constraint_margins(
    values: np.ndarray, constraints: tuple[LinearConstraint, ...]
) -> np.ndarray:
    """Signed distance of constraint values to the nearest bound; negative means violated.

    Args:
        values: array of shape ``(..., m)`` of constraint values.
        constraints: the m constraints.

    Returns:
        Array of shape ``(..., m)``: ``min(upper - v, v - lower)`` per constraint.
    """
    values = np.asarray(values, dtype=float)
    lower = np.array([c.lower for c in constraints])
    upper = np.array([c.upper for c in constraints])
    return np.minimum(upper - values, values - lower)
