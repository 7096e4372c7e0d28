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
(Appendix A.1), under three sets of confidence radii:

``theory``       the paper's constants: lambda = 1, beta_2 of Section 4, beta_1 of
                 Theorem 5.4 with c_beta = 1;
``guaranteed``   the safety guarantee kept, radii tightened honestly: beta_2 in the
                 log-determinant form of Abbasi-Yadkori et al. (2011, Thm 2) with
                 lambda = 0.05 and the norm bound S = sqrt(d) (valid: the environment
                 declares ||gamma*|| = 1.5 <= sqrt(6)); beta_1 scaled by 0.01, which
                 changes the regret bound's constant but not safety;
``scaled``       what a scaled-down safety radius costs: the paper's beta_2 times 0.3
                 (voids the guarantee; warned and recorded), beta_1 scaled by 0.01.

The full reproduction also runs the ``guaranteed`` configuration with every-episode
updates (Algorithm 1 exactly) for each K'.  Neither the environment nor the seed set is
tuned to the claims: the seeds are 0..n-1.
"""

from __future__ import annotations

from typing import Any

from safelsvi.experiments.spec import ExperimentSpec, RunSpec

__all__ = ["CONFIGURATIONS", "K_PRIMES", "PHASE2_EPISODES", "reproduce_spec"]

#: K' of Figure 3.
K_PRIMES = (1, 300, 2000)
#: K of the paper: phase-2 episodes after the K' exploration episodes.
PHASE2_EPISODES = 1000
#: Update schedule of the paper's experiment (Appendix A.1).
PAPER_SCHEDULE = "doubling"
#: The radii configurations compared in the report (see the module docstring).
CONFIGURATIONS: dict[str, dict[str, Any]] = {
    "theory": {"beta_2_form": "paper", "lam": 1.0, "beta_1_scale": 1.0, "beta_2_scale": 1.0},
    "guaranteed": {"beta_2_form": "logdet", "lam": 0.05, "beta_1_scale": 0.01,
                   "beta_2_scale": 1.0},
    "scaled": {"beta_2_form": "paper", "lam": 1.0, "beta_1_scale": 0.01, "beta_2_scale": 0.3},
}
#: LSVI-UCB uses the same Q-bonus scale as the ``guaranteed`` configuration.
LSVI_UCB = {"beta_1_scale": 0.01, "lam": 0.05}


def _snapshots(k_prime: int, episodes: int) -> tuple[int, ...]:
    """Safe-set snapshots: start, end of phase 1, early and late phase 2."""
    wanted = {0, k_prime, k_prime + PHASE2_EPISODES // 10, episodes - 1}
    return tuple(sorted(e for e in wanted if 0 <= e < episodes))


def reproduce_spec(quick: bool = False) -> ExperimentSpec:
    """The paper's experiments; ``quick`` is a scaled-down version for a few minutes on 2 cores.

    Quick: 2 seeds, K' in {1, 300, 2000} followed by 1000 episodes, the ``guaranteed`` and
    ``theory`` radii (no ``scaled`` runs, no every-episode runs).
    Full: 10 seeds, every configuration, plus the ``guaranteed`` radii with every-episode
    updates.
    """
    seeds = range(2) if quick else range(10)
    configs = ["guaranteed", "theory"] if quick else ["guaranteed", "theory", "scaled"]
    runs: list[RunSpec] = []

    def add(env: str, algorithm: str, hyper: dict[str, Any], episodes: int,
            snapshots: tuple[int, ...] = ()) -> None:
        for seed in seeds:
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
                episodes, _snapshots(k_prime, episodes))
    add("Merge-v0", "lsvi-ucb", {**LSVI_UCB, "update_schedule": PAPER_SCHEDULE},
        PHASE2_EPISODES)
    add("Merge-v0", "safe-baseline", {}, PHASE2_EPISODES)
    name = "paper-quick" if quick else "paper"
    return ExperimentSpec(name=name, runs=runs, root_seed=0)
