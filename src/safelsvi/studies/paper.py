"""The paper's experiments as one :class:`ExperimentSpec` (``safelsvi reproduce``).

Section 6 and Appendix A of the paper:

* Figure 3: NCS-LSVI on the merging scenario (``Merge-v0``) with K' in {1, 300, 2000}.  The
  paper states K = 1000 and K' = 2000 > K; the only consistent reading is K' episodes of
  pure safe exploration *followed by* K = 1000 episodes of phase 2, so every run has
  K' + 1000 episodes (the record's ``phase`` column tells them apart).
* the lane-keeping trace y_t within [-0.3, 1/3] through learning (the ``constraint_value_h*``
  columns: for Merge-v0 the lateral position after each step);
* Figure 6: SLUCB-QVI (NCS-LSVI with K' = 0) on ``MergeStarConvex-v0`` (no Collav);
* beside them: LSVI-UCB (unconstrained) and the safe baseline (a0 always), and SLUCB-QVI
  on ``Merge-v0`` (K' = 0 where the feature set is not star-convex).

Every configuration runs with the paper's own speed-up, "update w every 2^k episodes"
(Appendix A.1), in three families of constants, each keeping the safety guarantee:

``practical``    the headline: the ``practical`` preset (:mod:`safelsvi.agents.presets`),
                 log-determinant beta_2 with lambda = 0.05 and the optimism multipliers
                 (beta_1_scale, nu_scale) frozen from the tuning study
                 :func:`tuning_study`, which ran on the tuning seeds 1000-1004, disjoint
                 from the evaluation seeds 0..n-1 used here;
``guaranteed``   the radii tightened honestly but nu = 2/tau kept: log-determinant beta_2
                 with lambda = 0.05 and S = sqrt(d) (valid: the environment declares
                 ||gamma*|| = 1.5 <= sqrt(6)); beta_1 scaled by 0.01;
``theory``       the paper's constants: lambda = 1, beta_2 of Section 4, beta_1 of
                 Theorem 5.4 with c_beta = 1, nu = 2/tau.

The full reproduction adds ``scaled``, what a scaled-down safety radius costs (the
paper's beta_2 times 0.3: voids the guarantee; warned and recorded), and the
``guaranteed`` family with every-episode updates (Algorithm 1 exactly) for each K'.
Neither the environment nor the evaluation seeds are tuned to the claims.
"""

from __future__ import annotations

import math
from typing import Any

from safelsvi.agents.presets import PRACTICAL_PROVENANCE, PRESETS
from safelsvi.running.spec import ExperimentSpec, RunSpec
from safelsvi.studies.tune import TuningConfiguration, TuningStudy

__all__ = [
    "CONFIGURATIONS",
    "HEADLINE",
    "K_PRIMES",
    "PHASE2_EPISODES",
    "TUNING_GRID",
    "TUNING_SEEDS",
    "compare_with_preset",
    "reproduce_spec",
    "tuning_configurations",
    "tuning_study",
]

#: K' of Figure 3.
K_PRIMES = (1, 300, 2000)
#: K of the paper: phase-2 episodes after the K' exploration episodes.
PHASE2_EPISODES = 1000
#: Update schedule of the paper's experiment (Appendix A.1).
PAPER_SCHEDULE = "doubling"
#: The families of constants compared in the report (see the module docstring).  Each
#: names its preset and every value it fixes, so that a run's resolved config tells its
#: family.
CONFIGURATIONS: dict[str, dict[str, Any]] = {
    "practical": {"preset": "practical", **PRESETS["practical"].values, "beta_2_scale": 1.0},
    "guaranteed": {"preset": "theory", "beta_2_form": "logdet", "lam": 0.05,
                   "beta_1_scale": 0.01, "nu_scale": 1.0, "beta_2_scale": 1.0},
    "theory": {"preset": "theory", **PRESETS["theory"].values, "beta_2_scale": 1.0},
    "scaled": {"preset": "theory", "beta_2_form": "paper", "lam": 1.0, "beta_1_scale": 0.01,
               "nu_scale": 1.0, "beta_2_scale": 0.3},
}
#: The headline family of the figures and the README.
HEADLINE = "practical"
#: Evaluation seeds: 0..n-1, disjoint from the tuning seeds.
FULL_SEEDS, QUICK_SEEDS = 20, 3
#: Seeds of the every-episode family (Algorithm 1 exactly; about 5x the cost of a 2^k run):
#: the first 10 evaluation seeds, so that the full pipeline fits 30 minutes on 2 cores.
EVERY_EPISODE_SEEDS = 10
# The protocol of the tuning study behind the ``practical`` preset is the one its frozen
# provenance declares (safelsvi/agents/presets.py, its one home), read from there:
#: the grid: log grids of the two optimism multipliers, both including the theory's value 1;
TUNING_GRID = {name: [float(v) for v in values]
               for name, values in PRACTICAL_PROVENANCE["grid"].items()}
#: the tuning seeds; the reproduction evaluates on 0..n-1, disjoint from these;
TUNING_SEEDS = tuple(PRACTICAL_PROVENANCE["tuning_seeds"])
#: the radii fixed in the study (guarantee level, not tuned) and the paper's update schedule.
TUNING_FIXED = dict(PRACTICAL_PROVENANCE["fixed"])


def tuning_configurations() -> list[Any]:
    """The five configurations of the paper's experiment that the practical preset serves."""
    out = [TuningConfiguration(f"ncs-lsvi K'={k} Merge-v0", "Merge-v0", "ncs-lsvi",
                               {**TUNING_FIXED, "k_prime": k}, k + PHASE2_EPISODES)
           for k in K_PRIMES]
    for env in ("Merge-v0", "MergeStarConvex-v0"):
        out.append(TuningConfiguration(f"slucb-qvi {env}", env, "slucb-qvi", dict(TUNING_FIXED),
                                       PHASE2_EPISODES))
    return out


def tuning_study(evaluation_seeds: Any = range(20)) -> Any:
    """The study whose pooled selection is frozen as the ``practical`` preset."""
    return TuningStudy("paper", tuning_configurations(), TUNING_GRID, TUNING_SEEDS,
                       tuple(evaluation_seeds), objective="regret", window=0.5,
                       rule="pooled")


def compare_with_preset(selection: dict[str, Any]) -> str:
    """Whether a rerun of the study selected the point frozen in the practical preset."""
    frozen = {k: PRESETS["practical"].values[k] for k in selection["grid"]}
    chosen = selection.get("selected") or {}
    same = all(math.isclose(float(chosen.get(k, math.nan)), float(v), rel_tol=1e-9)
               for k, v in frozen.items())
    text = ", ".join(f"{k}={v:g}" for k, v in chosen.items())
    if same:
        return f"tuning study: selected {text}, the point frozen in the practical preset"
    return (f"tuning study: selected {text}, NOT the point frozen in the practical preset "
            f"({', '.join(f'{k}={v:g}' for k, v in frozen.items())})")


#: LSVI-UCB (unconstrained) with the practical preset's Q-bonus multiplier and lambda.
LSVI_UCB = {"preset": "practical"}


def _snapshots(k_prime: int, episodes: int) -> tuple[int, ...]:
    """Safe-set snapshots: start, end of phase 1, early and late phase 2."""
    wanted = {0, k_prime, k_prime + PHASE2_EPISODES // 10, episodes - 1}
    return tuple(sorted(e for e in wanted if 0 <= e < episodes))


def reproduce_spec(quick: bool = False) -> ExperimentSpec:
    """The paper's experiments; ``quick`` is a scaled-down version for a few minutes on 2 cores.

    Quick: 3 evaluation seeds, K' in {1, 300, 2000} followed by 1000 episodes, the
    ``practical``, ``guaranteed`` and ``theory`` families (no ``scaled`` runs, no
    every-episode runs).  Full: 20 evaluation seeds, every family, plus the ``guaranteed``
    family with every-episode updates on the first 10 of them.
    """
    seeds = list(range(QUICK_SEEDS if quick else FULL_SEEDS))
    configs = ["practical", "guaranteed", "theory"] + ([] if quick else ["scaled"])
    runs: list[RunSpec] = []

    def add(env: str, algorithm: str, hyper: dict[str, Any], episodes: int,
            snapshots: tuple[int, ...] = (), n_seeds: int | None = None) -> None:
        for seed in seeds[:n_seeds]:
            runs.append(RunSpec(env=env, env_kwargs={}, algorithm=algorithm,
                                hyperparameters=dict(hyper), seed=seed, episodes=episodes,
                                snapshot_episodes=snapshots))

    for name in configs:
        radii = CONFIGURATIONS[name]
        for k_prime in K_PRIMES:
            episodes = k_prime + PHASE2_EPISODES
            add("Merge-v0", "ncs-lsvi",
                {**radii, "k_prime": k_prime, "update_schedule": PAPER_SCHEDULE},
                episodes, _snapshots(k_prime, episodes))
        for env in ("MergeStarConvex-v0", "Merge-v0"):
            add(env, "slucb-qvi", {**radii, "update_schedule": PAPER_SCHEDULE},
                PHASE2_EPISODES, _snapshots(0, PHASE2_EPISODES))
    if not quick:
        for k_prime in K_PRIMES:
            episodes = k_prime + PHASE2_EPISODES
            add("Merge-v0", "ncs-lsvi",
                {**CONFIGURATIONS["guaranteed"], "k_prime": k_prime, "update_schedule": "every"},
                episodes, _snapshots(k_prime, episodes), n_seeds=EVERY_EPISODE_SEEDS)
    add("Merge-v0", "lsvi-ucb", {**LSVI_UCB, "update_schedule": PAPER_SCHEDULE},
        PHASE2_EPISODES)
    add("Merge-v0", "safe-baseline", {}, PHASE2_EPISODES)
    name = "paper-quick" if quick else "paper"
    return ExperimentSpec(name=name, runs=runs, root_seed=0)
