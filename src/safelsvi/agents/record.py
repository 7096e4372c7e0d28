"""The per-episode record every algorithm returns (one entry per episode, both phases)."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np

__all__ = ["ENV_COUNTER_PREFIX", "EPISODE_COLUMNS", "TrainingRecord"]

#: Scalar columns: one value per episode.
EPISODE_COLUMNS = {
    "episode": "0-based episode index k - 1",
    "phase": "1: pure safe exploration (Algorithm 1, lines 1-6); 2: exploitation-exploration",
    "return": "sum of the observed (noisy) rewards",
    "true_return": "sum of the noise-free rewards of the episode",
    "policy_value": "V^{pi_k}(s1): exact for deterministic policies (phase 2, baselines); "
                    "for the random phase-1 policy the episode's noise-free return, an unbiased "
                    "estimate",
    "regret": "V*(s1) - V^{pi_k}(s1) (NaN when the environment has no V*)",
    "cumulative_regret": "running sum of regret",
    "violations": "number of steps whose true constraint value broke a bound",
    "min_true_margin": "smallest distance of a true constraint value to its bound (< 0: violated)",
    "unsafe_in_safe_set": "candidate actions in the estimated safe set A^k_h(s) that are truly "
                          "unsafe, summed over the visited states (the safety event says 0)",
    "wall_time_s": "wall-clock seconds of the episode, planning included",
    "exploration_steps": "steps of the episode whose action was drawn from D^eps(s) (phase 1)",
    "exploration_radius_shrunk": "of those, the steps where the per-state shrink "
                                 "min(eps, threshold(s)/S) bound the radius below eps "
                                 "(Section 4; a radius of 0 plays a0)",
    "min_exploration_radius": "the smallest radius of the episode's draws (inf: no draw)",
}

#: Further scalar columns ``env_<key>``: for each ``info`` key an environment declares in
#: ``episode_counters``, the steps of the episode whose ``info[key]`` is true.
ENV_COUNTER_PREFIX = "env_"

#: Per-step columns: arrays of shape (episodes, H) or (episodes, H, m).
STEP_COLUMNS = {
    "step_constraint_values": "(K, H, m) true constraint values of the actions played",
    "step_margins": "(K, H, m) signed distance of each to its nearest bound",
    "safe_set_size": "(K, H) candidates in the estimated safe set at the visited state "
                     "(a0 not counted unless it is a candidate; all candidates for LSVI-UCB)",
    "step_rewards": "(K, H) noise-free rewards",
    "certificate": "(K, H) after the episode's data: beta_2 max_x ||x||_{(Lambda^gamma_h)^-1} "
                   "bounded over the candidate differences the certificate covers "
                   "(record.config['certificate_scope']: declared, every state, or the "
                   "visited states) with beta_2 at its largest value up to episode K "
                   "(theory.safe_set_certificate); the safe-set lemma holds once <= iota/4 "
                   "(record.config['certificate_threshold']); phase 1 of k_prime='auto', or of a "
                   "fixed K' with record_certificate=True (NaN elsewhere: in phase 2 nothing "
                   "stops on it; and for LSVI-UCB)",
}


class TrainingRecord:
    """Columns of per-episode results, indexable by name: ``record["regret"]``.

    Attributes:
        config: the resolved configuration of the run (algorithm, hyperparameters with the
            defaults filled in, radii, notes on the safety guarantee).
        optimal_value: V*(s1) or NaN.
    """

    def __init__(self, rows: list[dict[str, Any]], config: dict[str, Any],
                 optimal_value: float) -> None:
        self.config = config
        self.optimal_value = optimal_value
        #: episode -> safe-set snapshot at s1 (see safelsvi.agents.safe_set_snapshot)
        self.snapshots: dict[int, dict[str, np.ndarray]] = {}
        self._columns: dict[str, np.ndarray] = {}
        if rows:
            for key in rows[0]:
                self._columns[key] = np.array([row[key] for row in rows])
        if "regret" in self._columns:
            self._columns["cumulative_regret"] = np.cumsum(self._columns["regret"])

    def __getitem__(self, name: str) -> np.ndarray:
        try:
            return self._columns[name]
        except KeyError:
            raise KeyError(
                f"no column {name!r}; columns: {', '.join(self._columns)}"
            ) from None

    def __contains__(self, name: object) -> bool:
        return name in self._columns

    def __len__(self) -> int:
        return len(self._columns.get("episode", ()))

    def __iter__(self) -> Iterator[str]:
        return iter(self._columns)

    @property
    def columns(self) -> list[str]:
        return list(self._columns)

    def scalar_columns(self) -> dict[str, np.ndarray]:
        """The one-value-per-episode columns (for tidy tables)."""
        return {k: v for k, v in self._columns.items() if v.ndim == 1}

    def to_rows(self) -> list[dict[str, Any]]:
        """One dict per episode with the scalar columns."""
        cols = self.scalar_columns()
        return [{k: v[i].item() for k, v in cols.items()} for i in range(len(self))]

    @property
    def total_violations(self) -> int:
        return int(self._columns["violations"].sum()) if len(self) else 0

    def __repr__(self) -> str:
        algo = self.config.get("algorithm", "?")
        return (f"TrainingRecord({algo}, episodes={len(self)}, "
                f"total_violations={self.total_violations}, "
                f"final_cumulative_regret={self['cumulative_regret'][-1] if len(self) else 0:.3f})")
