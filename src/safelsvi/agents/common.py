"""What the agents share: their config, the problem behind the environment, the thresholds
and the candidate set at a state, the phase-1 draw, the debug switch of the safety event
and one row of the record.

* :func:`translated_thresholds` -- tau0(s) = the known constraint values of a0 and the
  bounds translated by them (Assumption 2.3, Remark 2.4), which the safe set compares
  with <x, gamma> for x = phi(s, a) - phi(s, a0).
* :func:`explore_action` -- Algorithm 1, lines 3-5: a draw from D^eps(s) with its radius
  capped by Cauchy-Schwarz, so that phase 1 is safe; :class:`RadiusShrinks` counts the
  cap (NCS-LSVI's phase 1 and the safe baseline's exploration policy).
"""

from __future__ import annotations

import copy
import math
import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from safelsvi.agents.record import ENV_COUNTER_PREFIX
from safelsvi.problem import (
    ProblemError,
    SafeLinearMDP,
    constraint_bounds,
    constraint_margins,
    missing_members,
    true_margins,
)

__all__ = ["DEBUG_ENV_VAR", "Candidates", "RadiusShrinks", "SafetyInvariantError", "action_key",
           "as_problem",
           "candidate_set", "configure", "count_info", "debug_safety_enabled",
           "env_counters", "episode_row",
           "explore_action", "translated_thresholds", "true_safe"]

#: Environment variable that turns on the debug assertion of the safety event at every step.
DEBUG_ENV_VAR = "SAFELSVI_DEBUG_SAFETY"


class SafetyInvariantError(AssertionError):
    """Debug mode: the estimated safe set holds a truly unsafe candidate action."""


def debug_safety_enabled() -> bool:
    return os.environ.get(DEBUG_ENV_VAR, "").strip() not in ("", "0", "false", "False")


def configure(cls: Any, config: Any, overrides: dict[str, Any]) -> Any:
    """The validated config of an agent class from a config instance and keyword overrides.

    A config is validated where it is built (``Hyperparameters.__post_init__``): a given
    one without overrides is copied, not checked again (the agent passes the problem's
    default preset as an override where the config's preset is None).
    """
    base = config if config is not None else cls.Config()
    if not isinstance(base, cls.Config):
        raise TypeError(f"config must be a {cls.Config.__name__}, got {type(base).__name__}")
    return base.replace(**overrides) if overrides else copy.copy(base)


def as_problem(env: Any, need_exploration: bool) -> SafeLinearMDP:
    """The protocol object behind ``env`` (unwrapping Gymnasium wrappers), checked."""
    problem = getattr(env, "unwrapped", env)
    missing = missing_members(problem, exploration=need_exploration)
    if missing:
        raise ProblemError(
            f"{type(problem).__name__} lacks what the algorithm needs from a SafeLinearMDP: "
            f"{', '.join(missing)} (see safelsvi.problem.SafeLinearMDP)")
    if not problem.constraints:
        raise ProblemError(f"{type(problem).__name__}.constraints is empty")
    for c in problem.constraints:  # step-dependent bounds: one per step h (Section 2's c_h)
        steps = getattr(c, "steps", None)
        if steps is not None and steps != int(problem.horizon):
            raise ProblemError(f"constraint {c.name!r} has bounds for {steps} steps, expected "
                               f"one per step h = 0..H-1 (H = {problem.horizon})")
    return problem


def translated_thresholds(problem: Any, state: Any, h: int
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """tau0(s) and the translated bounds ``upper - tau0``, ``lower - tau0`` (Remark 2.4)."""
    m = len(problem.constraints)
    tau0 = np.asarray(problem.safe_action_constraint_values(state, h), dtype=float).reshape(-1)
    if tau0.shape != (m,) or not np.all(np.isfinite(tau0)):
        raise ProblemError(f"safe_action_constraint_values(state, h={h}) must be {m} "
                           f"finite numbers, got {tau0.tolist()}")
    lower, upper = _translate(problem.constraints, h, tau0)
    return tau0, upper, lower


_BOUNDS: dict[tuple[int, int], tuple[Any, np.ndarray, np.ndarray, np.ndarray]] = {}


def _translate(constraints: Any, h: int, tau0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`~safelsvi.problem.translated_bounds`, its per-step arrays built once per
    constraints tuple (a frozen description of the problem)."""
    key = (id(constraints), h)
    hit = _BOUNDS.get(key)
    if hit is None or hit[0] is not constraints:
        lower, upper = constraint_bounds(constraints, h)
        absolute = np.array([not c.relative for c in constraints])
        if len(_BOUNDS) > 4096:
            _BOUNDS.clear()
        hit = _BOUNDS[key] = (constraints, absolute, lower, upper)
    _, absolute, lower, upper = hit
    shift = np.where(absolute, tau0, 0.0)
    return lower - shift, upper - shift


@dataclass
class Candidates:
    """The candidate set at a state: a0 first, then ``candidate_actions(s, h)``."""

    state: Any
    actions: np.ndarray  # (n + 1, ...) actions
    phi: np.ndarray  # (n + 1, d) features
    tau0: np.ndarray  # (m,) known constraint values of a0 (Assumption 2.3, Remark 2.4)
    upper: np.ndarray  # (m,) thresholds translated by a0's value: upper - tau0
    lower: np.ndarray  # (m,) lower - tau0
    #: which candidates (a0 excluded) are truly safe, once an exact problem was asked
    truly_safe: np.ndarray | None = None
    #: per candidate index, the bits of an action the environment applied for it (not the
    #: candidate itself, e.g. its projection) and that action's phi
    applied_phi: dict[int, tuple[bytes, np.ndarray]] = field(default_factory=dict)
    #: per candidate index, the candidate's dtype, shape and bytes (see :meth:`key_of`)
    keys: dict[int, bytes | None] = field(default_factory=dict)

    @property
    def n_candidates(self) -> int:
        return self.phi.shape[0] - 1

    def key_of(self, i: int) -> bytes | None:
        """:func:`action_key` of candidate ``i``, kept with the candidate set."""
        key = self.keys.get(i)
        if key is None:
            key = self.keys[i] = action_key(self.actions[i])
        return key


def action_key(action: Any) -> bytes | None:
    """The dtype, shape and bytes of an array action (None for anything else): two actions
    have the same key exactly when they are the same array bit for bit."""
    if not isinstance(action, np.ndarray):
        return None
    return f"{action.dtype.str}{action.shape}".encode() + action.tobytes()


def candidate_set(problem: Any, state: Any, h: int, d: int) -> Candidates:
    """a0(s), the candidates at (s, h), their features (checked) and the thresholds."""
    a0 = problem.safe_action(state, h)
    cands = np.asarray(problem.candidate_actions(state, h))
    actions = np.concatenate([np.asarray(a0)[None, ...], cands], axis=0)
    # a copy the candidate set owns (an environment may reuse its output buffer)
    phi = np.array(problem.features(state, actions, h), dtype=float)
    if phi.shape != (actions.shape[0], d):
        raise ProblemError(f"features(state, actions, h={h}) returned shape {phi.shape}, "
                           f"expected {(actions.shape[0], d)}")
    if not np.all(np.isfinite(phi)):
        raise ProblemError(f"features(state, actions, h={h}) returned non-finite values "
                           f"at state {state!r}")
    tau0, upper, lower = translated_thresholds(problem, state, h)  # Remark 2.4
    return Candidates(state, actions, phi, tau0, upper, lower)


class RadiusShrinks:
    """How often the per-state shrink min(eps, threshold(s)/S) of the phase-1 radius binds.

    Counted per episode (the record's columns) and over the agent's life (its config).
    """

    def __init__(self) -> None:
        self.steps = self.shrunk = 0  # this episode: exploration draws, shrunk radii
        self.smallest = math.inf  # this episode's smallest radius
        self.total_steps = self.total_shrunk = 0
        self.total_smallest = math.inf

    def new_episode(self) -> None:
        self.steps = self.shrunk = 0
        self.smallest = math.inf

    def add(self, radius: float, eps: float) -> None:
        radius = max(radius, 0.0)  # no slack at all: radius 0, a0 is played
        shrunk = int(radius < eps)
        self.steps, self.shrunk = self.steps + 1, self.shrunk + shrunk
        self.total_steps, self.total_shrunk = self.total_steps + 1, self.total_shrunk + shrunk
        self.smallest = min(self.smallest, radius)
        self.total_smallest = min(self.total_smallest, radius)

    def row(self) -> dict[str, Any]:
        return {"exploration_steps": self.steps, "exploration_radius_shrunk": self.shrunk,
                "min_exploration_radius": self.smallest}  # inf: no draw (min over none)

    def summary(self, eps: float) -> dict[str, Any]:
        """The run config's entries: totals and a one-line note."""
        smallest = self.total_smallest if self.total_steps else None
        if not self.total_steps:
            note = "no phase-1 exploration step"
        elif not self.total_shrunk:
            note = f"the phase-1 radius was eps = {eps:.4g} at all {self.total_steps} steps"
        else:
            note = (f"the per-state shrink min(eps, threshold(s)/S) bound the phase-1 radius "
                    f"at {self.total_shrunk} of {self.total_steps} steps (eps = {eps:.4g}, "
                    f"smallest radius {smallest:.4g})")
        return {"exploration_steps": self.total_steps,
                "exploration_radius_shrunk": self.total_shrunk,
                "min_exploration_radius": smallest, "exploration_radius_note": note}


def explore_action(problem: Any, state: Any, h: int, eps: float, norm_bound: float,
                   upper: np.ndarray, lower: np.ndarray, a0: Any,
                   rng: np.random.Generator, shrinks: RadiusShrinks | None = None,
                   direction: np.ndarray | None = None) -> Any:
    """Lines 3-5 of Algorithm 1: an action drawn uniformly from D^eps(s), else a0.

    The radius is min(eps, threshold(s) / S): by Cauchy-Schwarz |<x, gamma*>| <= eps S,
    so D^eps(s) is safe when eps S <= tau - tau0(s) (Section 4, below Eq. D^eps; the
    paper's eps < tau / sqrt(d) with a state-dependent threshold).  ``shrinks`` counts
    how often the second term binds.  With a feature-space ``direction`` the step is the
    problem's ``exploration_action_along`` it, at the same radius (so the same argument
    makes it safe), and the uniform draw where that point is outside the feature set.
    """
    slack = float(np.min(np.minimum(upper, -lower)))
    radius = min(eps, slack / norm_bound) if norm_bound > 0 else eps
    if shrinks is not None:
        shrinks.add(radius, eps)
    if not radius > 0:
        return a0
    if direction is not None:
        action = problem.exploration_action_along(state, h, radius, direction)
        if action is not None:
            return action
    action = problem.sample_exploration_action(state, h, radius, rng)
    return a0 if action is None else action


def true_safe(problem: Any, state: Any, actions: np.ndarray, h: int) -> np.ndarray:
    """Which actions satisfy every true constraint at (s, h) (for the safety event)."""
    return np.all(true_margins(problem, state, actions, h) >= 0.0, axis=-1)


def env_counters(problem: Any) -> dict[str, int]:
    """Zeroed counts of the ``info`` keys the environment declares in ``episode_counters``
    (steps whose ``info[key]`` is true; the record's ``env_<key>`` columns)."""
    return {key: 0 for key in getattr(problem, "episode_counters", ())}


def count_info(counters: dict[str, int], info: dict[str, Any]) -> None:
    """Count one step into :func:`env_counters`' counts."""
    for key in counters:
        if info.get(key):
            counters[key] += 1


def episode_row(agent: Any, phase: int, obs_return: float, step_rewards: list[float],
                values: np.ndarray, sizes: list[int], policy_value: float,
                unsafe_in_set: int, wall: float,
                references: np.ndarray | None = None) -> dict[str, Any]:
    """One row of the per-episode record (see safelsvi.agents.record).

    ``values`` and ``references`` (a0's values, for relative constraints) have one row per
    step h.
    """
    margins = constraint_margins(values, agent.problem.constraints,
                                 np.arange(len(values)), references)
    v_star = agent.optimal_value
    return {
        "episode": agent.k - 1,
        "phase": phase,
        "return": obs_return,
        "true_return": float(np.sum(step_rewards)),
        "policy_value": policy_value,
        "regret": v_star - policy_value if math.isfinite(v_star) else float("nan"),
        "violations": int(np.sum(np.any(margins < 0.0, axis=-1))),
        "min_true_margin": float(np.min(margins)),
        "unsafe_in_safe_set": unsafe_in_set,
        "wall_time_s": wall,
        "step_constraint_values": values,
        "step_margins": margins,
        "safe_set_size": np.array(sizes),
        "step_rewards": np.array(step_rewards),
        # phase-1 draws of this episode and how often threshold(s)/S shrank their radius
        **(agent._shrinks().row() if hasattr(agent, "_shrinks") else {}),
        # the environment's own per-episode counts (episode_counters)
        **{ENV_COUNTER_PREFIX + k: v
           for k, v in (getattr(agent, "_env_counts", None) or {}).items()},
    }
