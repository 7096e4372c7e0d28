"""LSVI-UCB (Jin et al. 2020), the unconstrained baseline.

The same least-squares value iteration as NCS-LSVI -- the same planner, given no safe set
(:mod:`safelsvi.agents.planner`) -- so the argmax runs over the whole candidate set (plus
a0) and the bonus is beta ||phi||_{Lambda^-1} alone: it shows what ignoring the constraint
costs, and on Merge-v0 it is expected to leave the lane.  Every episode is a phase-2
episode (no pure exploration).
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from safelsvi import theory
from safelsvi.agents.common import episode_row
from safelsvi.agents.config import LSVIUCBConfig
from safelsvi.agents.lsvi import OptimisticLSVI

__all__ = ["LSVIUCB"]


class LSVIUCB(OptimisticLSVI):
    """LSVI-UCB: Q = <phi, w> + beta ||phi||_{Lambda^-1}, V = min(max_a Q, H), no safe set."""

    name = "lsvi-ucb"
    #: what the readers show and how they group it (no reader names an algorithm)
    label, has_safe_set, has_phase_one = "LSVI-UCB", False, False
    Config = LSVIUCBConfig

    def __init__(self, env: Any, config: LSVIUCBConfig | None = None, *,
                 rng: np.random.Generator | None = None, **overrides: Any) -> None:
        super().__init__(env, config, rng, overrides, need_exploration=False, safe_set=None)

    @property
    def k_prime(self) -> int:
        return 0

    def run_episode(self, env: Any) -> dict[str, Any]:
        """Plan on the update schedule, play the greedy policy, learn from it, record it."""
        start, obs = self._begin_episode(env)
        if not self._resolved:
            self._resolve(obs)
        if self._should_plan():
            self._plan()
        _, row_args, references = self._play(env, obs, 2)
        row = episode_row(self, 2, *row_args, time.perf_counter() - start, references)
        row["certificate"] = np.full(self.H, np.nan)  # no safe set, nothing to certify
        return row

    def _resolve(self, s1: Any) -> None:
        cfg = self.config
        self.episodes = int(cfg.episodes) if cfg.episodes is not None else max(self.k + 1, 1000)
        # beta = c d H sqrt(log(2 d K H / delta))   (Jin et al. 2020, Theorem 3.1)
        formula = theory.beta_lsvi_ucb(self.d, self.H, self.episodes, cfg.delta, cfg.c_beta)
        self.beta_1 = (cfg.beta_1 if cfg.beta_1 is not None else formula) * float(
            cfg.beta_1_scale)
        self.nu, self.tau, self.sigma, self.S = 0.0, math.nan, math.nan, math.nan
        self.epsilon = math.nan
        self._resolved = True

    def _beta_2(self, h: int) -> float:
        """No safety radius (the planner has no safe set)."""
        return 0.0

    def resolved_config(self) -> dict[str, Any]:
        out: dict[str, Any] = {"algorithm": self.name, **self.config.to_dict()}
        if self._resolved:
            out.update(episodes=self.episodes, beta_1=self.beta_1)
        out.update(feature_dim=self.d, horizon=self.H,
                   feature_bound=float(self.problem.feature_bound))
        out["guarantee_void"] = True
        out["guarantee_notes"] = ["unconstrained: LSVI-UCB has no safety guarantee"]
        return out
