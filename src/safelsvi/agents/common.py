"""What every agent shares: its config, the problem behind the environment, the candidate
set at a state, the debug switch of the safety event and one row of the record."""

from __future__ import annotations

import copy
import math
import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from safelsvi.agents.safe_set import translated_thresholds
from safelsvi.problem import ProblemError, SafeLinearMDP, constraint_margins, true_margins

__all__ = ["DEBUG_ENV_VAR", "Candidates", "SafetyInvariantError", "as_problem",
           "candidate_set", "configure", "debug_safety_enabled", "episode_row", "true_safe"]

#: Environment variable that turns on the debug assertion of the safety event at every step.
DEBUG_ENV_VAR = "SAFELSVI_DEBUG_SAFETY"


class SafetyInvariantError(AssertionError):
    """Debug mode: the estimated safe set holds a truly unsafe candidate action."""


def debug_safety_enabled() -> bool:
    return os.environ.get(DEBUG_ENV_VAR, "").strip() not in ("", "0", "false", "False")


def configure(cls: Any, config: Any, overrides: dict[str, Any]) -> Any:
    """The validated config of an agent class from a config instance and keyword overrides.

    A config is validated where it is built (``Hyperparameters.__post_init__``): a given
    one without overrides is copied, not checked again.
    """
    base = config if config is not None else cls.Config()
    if not isinstance(base, cls.Config):
        raise TypeError(f"config must be a {cls.Config.__name__}, got {type(base).__name__}")
    return base.replace(**overrides) if overrides else copy.copy(base)


def as_problem(env: Any, need_exploration: bool) -> SafeLinearMDP:
    """The protocol object behind ``env`` (unwrapping Gymnasium wrappers), checked."""
    problem = getattr(env, "unwrapped", env)
    required = ["horizon", "feature_dim", "feature_bound", "constraints", "features",
                "candidate_actions", "safe_action", "safe_action_constraint_values"]
    if need_exploration:
        required.append("sample_exploration_action")
    missing = [name for name in required if not hasattr(problem, name)]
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


@dataclass
class Candidates:
    """The candidate set at a state: a0 first, then ``candidate_actions(s, h)``."""

    state: Any
    actions: np.ndarray  # (n + 1, ...) actions
    phi: np.ndarray  # (n + 1, d) features
    tau0: np.ndarray  # (m,) known constraint values of a0 (Assumption 2.3, Remark 2.4)
    upper: np.ndarray  # (m,) thresholds translated by a0's value: upper - tau0
    lower: np.ndarray  # (m,) lower - tau0

    @property
    def n_candidates(self) -> int:
        return self.phi.shape[0] - 1


def candidate_set(problem: Any, state: Any, h: int, d: int) -> Candidates:
    """a0(s), the candidates at (s, h), their features (checked) and the thresholds."""
    a0 = problem.safe_action(state, h)
    cands = np.asarray(problem.candidate_actions(state, h))
    actions = np.concatenate([np.asarray(a0)[None, ...], cands], axis=0)
    phi = np.asarray(problem.features(state, actions, h), dtype=float)
    if phi.shape != (actions.shape[0], d):
        raise ProblemError(f"features(state, actions, h={h}) returned shape {phi.shape}, "
                           f"expected {(actions.shape[0], d)}")
    if not np.all(np.isfinite(phi)):
        raise ProblemError(f"features(state, actions, h={h}) returned non-finite values "
                           f"at state {state!r}")
    tau0, upper, lower = translated_thresholds(problem, state, h)  # Remark 2.4
    return Candidates(state, actions, phi, tau0, upper, lower)


def true_safe(problem: Any, state: Any, actions: np.ndarray, h: int) -> np.ndarray:
    """Which actions satisfy every true constraint at (s, h) (for the safety event)."""
    return np.all(true_margins(problem, state, actions, h) >= 0.0, axis=-1)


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
    }
