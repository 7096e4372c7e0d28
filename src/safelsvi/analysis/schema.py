"""The layout of an experiment's results directory and the columns of its tidy table.

One directory per experiment::

    OUT/
      config.json             the resolved experiment config (+ "fingerprint", the hash that
                              identifies it; a directory with another fingerprint is refused)
      runs/<run_id>.parquet   one file per finished run (written to a temporary name, then
                              renamed: a killed run leaves no partial file under this name)
      runs/<run_id>.json      that run's resolved agent config (TrainingRecord.config)
      runs/<run_id>.npz       that run's safe-set snapshots (if any were requested)
      episodes.parquet        all runs merged, in the order of the config's run list
      summary.json            one entry per (env, algorithm, setting): see SUMMARY_KEYS
      figures/                PNG and SVG figures (``safelsvi plot``)
      report.md               Markdown report embedding the figures

A run is one (env, algorithm, hyperparameter setting, seed).  ``setting`` is a canonical
string of the swept hyperparameters, e.g. ``"k_prime=300"`` (``"default"`` when none).
"""

from __future__ import annotations

CONFIG_FILE = "config.json"
RUNS_DIR = "runs"
TABLE_FILE = "episodes.parquet"
SUMMARY_FILE = "summary.json"
FIGURES_DIR = "figures"
REPORT_FILE = "report.md"
#: folder of a tuning study run beside an experiment (``reproduce --tune``)
TUNE_DIR = "tune"

#: Columns every table has, in this order (then the per-step columns, then one column per
#: swept hyperparameter, named after it).
BASE_COLUMNS = (
    "env",  # str: environment id without the "safelsvi/" prefix
    "algorithm",  # str: ncs-lsvi | slucb-qvi | lsvi-ucb | safe-baseline
    "setting",  # str: canonical label of the swept hyperparameters
    "seed",  # int64: the run's seed index
    "episode",  # int64: 0-based
    "phase",  # int64: 1 or 2
    "return",  # float64: observed return
    "true_return",  # float64
    "policy_value",  # float64: V^{pi_k}(s1)
    "regret",  # float64: V*(s1) - V^{pi_k}(s1)
    "cumulative_regret",  # float64
    "violations",  # int64: steps whose true constraint value broke a bound
    "min_true_margin",  # float64
    "unsafe_in_safe_set",  # int64
    "safe_set_size",  # int64: estimated safe set size at the first step's state
    "wall_time_s",  # float64 (the only column that differs between identical runs)
)

#: Per-step columns, for h = 0..H-1 (and constraint j when the problem has m > 1):
#: ``safe_set_size_h{h}``, ``constraint_value_h{h}`` (m = 1) or ``constraint_value_h{h}_c{j}``,
#: ``margin_h{h}`` (min over constraints).  For Merge-v0 ``constraint_value_h{h}`` is the
#: lateral position y after step h: the lane trace.
STEP_COLUMN_PATTERNS = ("safe_set_size_h{h}", "constraint_value_h{h}", "margin_h{h}")

#: Columns of the environment's per-episode counts, after the per-step ones: ``env_<key>``
#: (int64) for each ``info`` key the environment declares in ``episode_counters``, the
#: number of steps of the episode whose ``info[key]`` is true (HighwayMerge-v0:
#: ``env_collision``, ``env_lane_violation``); the prefix is ``agents.record``'s.

#: Columns that are excluded when tables are compared for bit-identity.
NONDETERMINISTIC_COLUMNS = ("wall_time_s",)

#: Keys of each summary.json entry.
SUMMARY_KEYS = (
    "env", "algorithm", "setting", "n_seeds", "episodes", "k_prime",
    "final_cumulative_regret_mean", "final_cumulative_regret_ci95",  # [low, high]
    "bootstrap_seed", "bootstrap_resamples",
    "total_violations", "seeds_with_violation",
    "loglog_slope_phase2",  # slope of log cumulative regret vs log episode over phase 2
    # the tail of phase 2 (statistics.tail_trend), where the rate is decided
    "tail_episodes", "tail_rate", "tail_rate_ci95", "tail_ratio", "tail_ratio_ci95",
    "tail_regret_per_episode", "tail_regret_per_episode_ci95", "tail_class",
    "optimal_value", "guarantee_void", "guarantee_notes",
)
