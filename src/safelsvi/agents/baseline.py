"""The safe baseline: a0 always (or the phase-1 exploration policy forever)."""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from safelsvi.agents.common import (
    RadiusShrinks,
    as_problem,
    configure,
    count_info,
    env_counters,
    episode_row,
    explore_action,
    translated_thresholds,
)
from safelsvi.agents.config import SafeBaselineConfig
from safelsvi.problem import is_exact

__all__ = ["SafeBaseline"]


class SafeBaseline:
    """The safe but suboptimal reference policy.

    ``policy="safe-action"`` plays the known safe action a0(s) (Assumption 2.3) at every
    step: zero violations, regret V*(s1) - V^{a0}(s1) per episode.  ``policy="exploration"``
    keeps NCS-LSVI's phase-1 policy (uniform on D^eps(s), Algorithm 1 lines 3-5) forever.
    """

    name = "safe-baseline"
    #: what the readers show and how they group it (no reader names an algorithm)
    label, has_safe_set, has_phase_one = "safe baseline", False, False
    Config = SafeBaselineConfig
    safe = True

    def __init__(self, env: Any, config: SafeBaselineConfig | None = None, *,
                 rng: np.random.Generator | None = None, **overrides: Any) -> None:
        self.config = configure(type(self), config, overrides)
        explore = self.config.policy == "exploration"
        self.problem = as_problem(env, need_exploration=explore)
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.k = 0
        p = self.problem
        self.S = (float(self.config.gamma_norm_bound) if self.config.gamma_norm_bound
                  is not None else math.sqrt(p.feature_dim))
        eps = self.config.epsilon if self.config.epsilon is not None else p.exploration_radius
        if explore and eps is None:
            raise ValueError("epsilon is not set and the environment declares no "
                             "exploration_radius")
        self.epsilon = float(eps) if eps is not None else math.nan
        self.guarantee_notes: list[str] = []
        self._v_star: float | None = None
        self._v_a0: float | None = None

    @property
    def optimal_value(self) -> float:
        if self._v_star is None:
            self._v_star = float(self.problem.optimal_value()) if is_exact(
                self.problem) else math.nan
        return self._v_star

    def act(self, state: Any, h: int) -> Any:
        p = self.problem
        if self.config.policy == "safe-action":
            return p.safe_action(state, h)
        _, upper, lower = translated_thresholds(p, state, h)
        return explore_action(p, state, h, self.epsilon, self.S, upper, lower,
                              p.safe_action(state, h), self.rng, self._shrinks())

    def _shrinks(self) -> RadiusShrinks:
        if not hasattr(self, "_radius_shrinks"):
            self._radius_shrinks = RadiusShrinks()
        return self._radius_shrinks

    def resolved_config(self) -> dict[str, Any]:
        out = {"algorithm": self.name, **self.config.to_dict(), "epsilon": self.epsilon,
               "gamma_norm_bound": self.S, "guarantee_void": False, "guarantee_notes": []}
        if self.config.policy == "exploration":
            out.update(self._shrinks().summary(self.epsilon))
        return out

    def run_episode(self, env: Any) -> dict[str, Any]:
        self._shrinks().new_episode()
        start = time.perf_counter()
        obs, _ = env.reset()
        values, rewards, obs_return, refs = [], [], 0.0, []
        counters = env_counters(self.problem)
        for h in range(self.problem.horizon):
            refs.append(np.atleast_1d(np.asarray(
                self.problem.safe_action_constraint_values(obs, h), dtype=float)))
            obs, reward, _, _, info = env.step(self.act(obs, h))
            obs_return += float(reward)
            if counters:
                count_info(counters, info)
            values.append(np.atleast_1d(np.asarray(info["true_constraint_value"],
                                                    dtype=float)))
            rewards.append(float(info["true_reward"]))
        if self.config.policy == "safe-action" and is_exact(self.problem):
            if self._v_a0 is None:
                self._v_a0 = float(self.problem.policy_value(self.problem.safe_action))
            value = self._v_a0
        else:
            value = float(np.sum(rewards))
        self.k += 1
        self._env_counts = counters
        sizes = [0] * self.problem.horizon
        return episode_row(self, 1 if self.config.policy == "exploration" else 2, obs_return,
                            rewards, np.array(values), sizes, value, 0,
                            time.perf_counter() - start, np.array(refs))
