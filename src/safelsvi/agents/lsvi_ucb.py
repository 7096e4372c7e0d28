"""LSVI-UCB (Jin et al. 2020), the unconstrained baseline.

The same least-squares value iteration as NCS-LSVI, but the argmax runs over the whole
candidate set (plus a0) and the bonus is beta ||phi||_{Lambda^-1} alone: it shows what
ignoring the constraint costs, and on Merge-v0 it is expected to leave the lane.
"""

from __future__ import annotations

import math
from typing import Any

from safelsvi import theory
from safelsvi.agents.config import LSVIUCBConfig
from safelsvi.agents.ncs_lsvi import NCSLSVI

__all__ = ["LSVIUCB"]


class LSVIUCB(NCSLSVI):
    """LSVI-UCB: Q = <phi, w> + beta ||phi||_{Lambda^-1}, V = min(max_a Q, H), no safe set."""

    name = "lsvi-ucb"
    Config = LSVIUCBConfig
    safe = False
    _needs_exploration = False

    @property
    def k_prime(self) -> int:
        return 0

    def _resolve(self, s1: Any) -> None:
        cfg = self.config
        self.episodes = int(cfg.episodes) if cfg.episodes is not None else max(self.k + 1, 1000)
        # beta = c d H sqrt(log(2 d K H / delta))   (Jin et al. 2020, Theorem 3.1)
        formula = theory.beta_lsvi_ucb(self.d, self.H, self.episodes, cfg.delta, cfg.c_beta)
        self.beta_1 = (cfg.beta_1 if cfg.beta_1 is not None else formula) * float(
            cfg.beta_1_scale)
        self.nu, self.tau, self.sigma, self.S = 0.0, math.nan, math.nan, math.nan
        self.epsilon = math.nan
        self._beta_2_formula = 0.0
        self._resolved = True

    def _beta_2(self, h: int) -> float:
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
