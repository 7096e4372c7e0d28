"""Common Gymnasium plumbing of this package's safe linear-MDP environments.

Every environment is a ``gymnasium.Env`` that also satisfies
:class:`safelsvi.problem.SafeLinearMDP`; those that know their model (Merge-v0,
LinearMDP-v0) also offer the oracles of :class:`safelsvi.problem.ExactEvaluation`
(``optimal_value`` and ``policy_value``: exact regret), a simulator (HighwayMerge-v0) does
not.
``step`` returns the Gymnasium 5-tuple; ``info["cost"]`` is the cost as safety-gymnasium
means it, and the observed (noisy) constraint value the learner regresses on has its own
key, ``info["constraint_value"]``:

==========================  =================================================================
``info`` key                meaning
==========================  =================================================================
``cost``                    safety-gymnasium cost: a float >= 0, 0.0 when the step is safe.
                            An *indicator*, not an amount: the number of constraints the
                            action truly violates (1.0 or 0.0 for one constraint), like
                            safety-gymnasium's ``cost_sum`` of indicator costs.  Summed over
                            an episode (as OmniSafe does) it counts the violating steps.
``constraint_value``        observed constraint values c_h(s, a) + zeta, float array (m,)
``true_constraint_value``   noise-free <phi(s, a), gamma*_h>, float array (m,)
``margin``                  min over constraints of the distance to the nearest bound (< 0:
                            violated); relative constraints measured from a0's value
``violation``               whether any true constraint value is outside its bounds
``true_reward``             noise-free reward r_h(s, a)
``h``                       0-based step index of the action just taken
==========================  =================================================================

The reward returned by ``step`` is the observed (noisy) one, r + eta (Section 2).
"""

from __future__ import annotations

from abc import abstractmethod
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

from safelsvi.problem import (
    LinearConstraint,
    constraint_bounds,
    true_margins,
)

__all__ = ["SafeLinearEnv", "SixTupleView"]


class SafeLinearEnv(gym.Env):
    """Base class: a finite-horizon safe linear MDP with a fixed start state s1.

    Subclasses set ``horizon``, ``feature_dim``, ``feature_bound``, ``constraints``,
    ``exploration_radius``, ``reward_noise`` and ``cost_noise`` and implement the
    protocol methods plus the model hooks ``_initial_state``, ``_mean_reward``,
    ``_next_state`` and ``_validate_action``; ``optimal_value`` and ``policy_value``
    (:class:`~safelsvi.problem.ExactEvaluation`) where the model allows exact regret.  A
    simulator, whose reward and constraint values are known only once it has stepped,
    overrides :meth:`_outcome` instead of ``_mean_reward``.
    """

    #: Gymnasium's ``metadata``, plus the words the figures use for this environment
    #: (:mod:`safelsvi.analysis.plots`): ``action_axes``, the names of a 2-D action's
    #: two coordinates (axis labels, then the caption's symbols); ``mask``, the legend
    #: name and the caption's description of the actions masked before the safe set is
    #: estimated; ``constraint``, what a constraint value that breaks a bound breaks.
    metadata: ClassVar[dict[str, Any]] = {
        "render_modes": [],
        "action_axes": ("first coordinate $a_1$", "second coordinate $a_2$", "(a_1, a_2)"),
        "mask": ("masked", "masked by the environment"),
        "constraint": "the constraint",
    }

    horizon: int
    feature_dim: int
    feature_bound: float
    constraints: tuple[LinearConstraint, ...]
    exploration_radius: float | None
    reward_noise: float
    cost_noise: float

    def __init__(self) -> None:
        super().__init__()
        self._state: Any = None
        self._h: int = 0

    # ------------------------------------------------------------------ model hooks
    @abstractmethod
    def _initial_state(self) -> Any:
        """The fixed start state s1 (a fresh copy)."""

    @abstractmethod
    def _mean_reward(self, state: Any, action: Any, h: int) -> float:
        """Noise-free reward r_h(s, a) in [0, 1]."""

    @abstractmethod
    def _next_state(self, state: Any, action: Any, h: int) -> Any:
        """Sample s' ~ P_h(. | s, a) using ``self.np_random`` (deterministic envs ignore it)."""

    @abstractmethod
    def _validate_action(self, state: Any, action: Any, h: int) -> Any:
        """Return the action as the environment stores it, or raise ValueError."""

    def _applied_action(self, state: Any, action: Any, h: int) -> tuple[Any, dict[str, Any]]:
        """The action the system actually applies (a hook for supervisory masks).

        ``step`` reports it in ``info["applied_action"]``: a learner takes phi(s, a) and
        x = phi(s, a) - phi(s, a0) from the action that produced the observed reward and
        constraint value, not from the one it requested (a Collav override, say).
        """
        return action, {}

    # ------------------------------------------------------------------ protocol
    @abstractmethod
    def features(self, state: Any, actions: np.ndarray, h: int) -> np.ndarray: ...

    @abstractmethod
    def candidate_actions(self, state: Any, h: int) -> np.ndarray: ...

    @abstractmethod
    def safe_action(self, state: Any, h: int) -> Any: ...

    @abstractmethod
    def safe_action_constraint_values(self, state: Any, h: int) -> np.ndarray: ...

    @abstractmethod
    def sample_exploration_action(
        self, state: Any, h: int, eps: float, rng: np.random.Generator
    ) -> Any | None: ...

    @abstractmethod
    def true_constraint_values(self, state: Any, actions: np.ndarray, h: int) -> np.ndarray: ...

    # ------------------------------------------------------------------ helpers
    @property
    def state(self) -> Any:
        """The current state (a copy for array states)."""
        return self._copy_state(self._state)

    @property
    def step_index(self) -> int:
        """The 0-based step h of the next action."""
        return self._h

    @staticmethod
    def _copy_state(state: Any) -> Any:
        return state.copy() if isinstance(state, np.ndarray) else state

    def is_safe(self, state: Any, actions: np.ndarray, h: int) -> np.ndarray:
        """Boolean mask: which actions satisfy every true constraint at (s, h)."""
        return np.all(true_margins(self, state, actions, h) >= 0.0, axis=-1)

    # ------------------------------------------------------------------ gymnasium API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        super().reset(seed=seed)
        self._state = self._initial_state()
        self._h = 0
        return self._copy_state(self._state), {"h": 0}

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        if self._h >= self.horizon:
            raise RuntimeError(
                f"the episode ended after H={self.horizon} steps; call reset() to start another"
            )
        h, state = self._h, self._state
        action = self._validate_action(state, action, h)
        applied, extra, true_reward, true_values = self._outcome(state, action, h)
        rng = self.np_random
        reward = true_reward + (rng.normal(0.0, self.reward_noise) if self.reward_noise else 0.0)
        noise = (rng.normal(0.0, self.cost_noise, size=true_values.shape) if self.cost_noise
                 else 0.0)
        observed = true_values + noise
        margins = self._step_margins(state, true_values, h)
        self._state = self._next_state(state, applied, h)
        self._h = h + 1
        terminated = self._h >= self.horizon
        per_constraint = margins.tolist()  # m numbers: Python's min and sum are the cheapest
        violated = sum(1 for v in per_constraint if v < 0.0)
        info = {
            # safety-gymnasium: one indicator cost per violated constraint, 0.0 when safe
            "cost": float(violated),
            "constraint_value": observed,
            "true_constraint_value": true_values,
            "margin": float(min(per_constraint)),
            "violation": violated > 0,
            "true_reward": true_reward,
            "h": h,
            **extra,
        }
        return self._copy_state(self._state), float(reward), terminated, False, info

    def _outcome(self, state: Any, action: Any, h: int
                 ) -> tuple[Any, dict[str, Any], float, np.ndarray]:
        """The action applied, the extra ``info`` keys, the noise-free reward and constraint
        values (m,) of the validated ``action`` at (s, h); ``_next_state`` follows.

        A hook: by default ``_applied_action``, ``_mean_reward`` and ``_true_values``."""
        applied, extra = self._applied_action(state, action, h)
        extra = {"applied_action": self._copy_state(np.asarray(applied)), **extra}
        return (applied, extra, float(self._mean_reward(state, applied, h)),
                self._true_values(state, applied, h))

    def _true_values(self, state: Any, applied: Any, h: int) -> np.ndarray:
        """Noise-free constraint values of the validated action ``applied``, shape (m,).

        A hook: by default the public :meth:`true_constraint_values` on a batch of one."""
        batch = self._as_batch(applied)
        return np.asarray(self.true_constraint_values(state, batch, h), dtype=float)[0]

    def _step_margins(self, state: Any, values: np.ndarray, h: int) -> np.ndarray:
        """:func:`~safelsvi.problem.constraint_margins` of one step's values, with the
        bounds of step h kept from the first step that needed them."""
        constraints = self.constraints
        cache = self.__dict__.get("_bounds_cache")
        if cache is None or cache[0] is not constraints:
            cache = self.__dict__["_bounds_cache"] = (constraints, {})
        bounds = cache[1].get(h)
        if bounds is None:
            relative = any(c.relative for c in constraints)
            if any(c.step_dependent for c in constraints):
                lower, upper = constraint_bounds(constraints, h)
            else:
                lower, upper = constraint_bounds(constraints)
            mask = np.array([c.relative for c in constraints])
            bounds = cache[1][h] = (relative, mask, lower, upper)
        relative, mask, lower, upper = bounds
        if relative:  # bounds on c - c(a0) (Remark 2.4)
            reference = np.asarray(self.safe_action_constraint_values(state, h), dtype=float)
            values = values - np.where(mask, reference, 0.0)
        return np.minimum(upper - values, values - lower)

    def _as_batch(self, action: Any) -> np.ndarray:
        """A batch of one action, in the layout ``features`` expects."""
        arr = np.asarray(action)
        return arr[None, ...]


class SixTupleView(gym.Wrapper):
    """The safety-gymnasium view: ``step`` returns (obs, reward, cost, terminated, truncated, info).

    ``cost`` is ``info["cost"]``: a float >= 0, 0.0 when the step is safe, the number of
    constraints the action violates (safety-gymnasium's convention, see the module
    docstring).  The learner's noisy constraint values stay in ``info["constraint_value"]``.
    The protocol methods of the wrapped environment are reachable through
    ``view.unwrapped``.
    """

    def step(self, action: Any) -> tuple[Any, float, float, bool, bool, dict[str, Any]]:  # type: ignore[override]
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, float(info["cost"]), terminated, truncated, info
