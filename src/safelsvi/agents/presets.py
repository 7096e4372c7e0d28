"""Presets: where the constants a user leaves unset come from.

Three presets, all with the safety radius beta_2 at its guarantee level (the constants that
enter the estimated safe set, beta_2's form and its inputs S, sigma, delta, are never
tuned; lambda is fixed per preset, not tuned):

``theory``     the paper's constants: lambda = 1, beta_2 of Section 4, beta_1 of Theorem
               5.4 (c_beta = 1) and nu = 2/tau (Theorems 5.1 and 5.4).
``linear``     the practical preset's safety side with nu_scale = 0.1: the multipliers a
               declared study selected on exact linear MDPs (``LINEAR_PROVENANCE``); on
               held-out linear MDPs it ends at 1.9% of V* per episode against the practical
               preset's 5.4% (5000 episodes); on the paper's Merge problems the nu_scale
               grid points around it (10^-1.5, 10^-0.75) were worse than the practical one.
``practical``  the log-determinant beta_2 of Abbasi-Yadkori et al. (2011, Thm 2) with
               lambda = 0.05 (the same guarantee, tighter while data are few), and the
               optimism multipliers ``beta_1_scale`` (on Theorem 5.4's beta_1) and
               ``nu_scale`` (on 2/tau) that the tuning protocol of
               :mod:`safelsvi.studies.tune` selected on the paper's environments.

The multipliers are relative to the formulas, so they carry to problems with other d, H,
K and tau: beta_1 = beta_1_scale * c_beta d H sqrt(log(dK/(tau delta))) and
nu = nu_scale * 2/tau.  Neither enters the safe set A^k_h(s) (Section 4: only beta_2
does), so scaling them changes the constants of the regret bound and never the safety
guarantee.  ``PRACTICAL_PROVENANCE`` records how the multipliers were obtained and the
command that re-derives them (``safelsvi reproduce --tune``).

The default depends on what the problem says it is (:func:`default_preset`): ``linear`` on
a problem that declares itself a linear MDP (``linear_mdp = True``: LinearMDP-v0, the
benchmark's instances, a user's problem that sets it), ``practical`` on every other one
(Merge-v0, MergeStarConvex-v0, highway-env, a problem that says nothing).  Each was
selected on its own kind of problem; a run records the preset it used.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from gymnasium import spaces

from safelsvi.problem import is_linear_mdp

__all__ = [
    "DEFAULT_PRESET",
    "EXPANSION_FIELDS",
    "EXPANSION_PROVENANCE",
    "LINEAR_MDP_PRESET",
    "LINEAR_PROVENANCE",
    "PRACTICAL_PROVENANCE",
    "PRESETS",
    "PRESET_FIELDS",
    "TUNING_SEEDS",
    "Preset",
    "default_preset",
    "sphere_steps_possible",
]

#: The config fields a preset fills when they are left unset (None).
PRESET_FIELDS = ("beta_2_form", "lam", "beta_1_scale", "nu_scale")
#: The expansion options a preset sets as a group, with ``safe_set_expansion``, when that
#: is left unset (None); a preset that does not turn expansion on leaves them at their
#: defaults (``Hyperparameters.__post_init__``).
EXPANSION_FIELDS = ("expansion_step", "expansion_target", "expansion_patience",
                    "expansion_reach", "expansion_budget")


@dataclass(frozen=True)
class Preset:
    """A named set of values for :data:`PRESET_FIELDS`, with where they come from."""

    name: str
    values: dict[str, Any]
    provenance: dict[str, Any] = field(default_factory=dict)


#: The tuning seeds: the default of every study (``safelsvi tune``,
#: :class:`~safelsvi.studies.tune.TuningStudy`) and the seeds the practical preset was
#: selected on.  Evaluation seeds are 0, 1, ...: far below, so never the same.
TUNING_SEEDS = (1000, 1001, 1002, 1003, 1004)

#: How the practical multipliers were selected (written by the study that froze them).
PRACTICAL_PROVENANCE: dict[str, Any] = {
    "study": "safelsvi.studies.paper.tuning_study()",
    "command": "safelsvi reproduce --tune --out results/paper",
    "grid": {"beta_1_scale": [1e-4, 1e-3, 1e-2, 1e-1, 1.0],
             "nu_scale": [1e-3, 10 ** -2.25, 10 ** -1.5, 10 ** -0.75, 1.0]},
    "tuning_seeds": list(TUNING_SEEDS),
    "objective": "mean regret per episode over the last half of phase 2, divided by V*(s1), "
                 "averaged over the tuning seeds",
    "rule": "the grid point with the smallest mean objective over the five configurations "
            "of the paper's experiment (NCS-LSVI K' in {1, 300, 2000} on Merge-v0, SLUCB-QVI "
            "on Merge-v0 and MergeStarConvex-v0)",
    "fixed": {"beta_2_form": "logdet", "lam": 0.05, "update_schedule": "doubling"},
    "ties": "the first point in grid order (the smaller multipliers)",
    # what the study found (625 trials, 0 violations; benchmarks/results/tune_paper/)
    "selected": {"beta_1_scale": 1e-4, "nu_scale": float(10 ** -2.25)},
    "selected_pooled_objective": 0.202,
    "best_per_configuration": {
        "ncs-lsvi K'=1 Merge-v0": {"beta_1_scale": 1e-3, "nu_scale": 1e-3},
        "ncs-lsvi K'=300 Merge-v0": {"beta_1_scale": 1e-4, "nu_scale": 1e-3},
        "ncs-lsvi K'=2000 Merge-v0": {"beta_1_scale": 1e-4, "nu_scale": 1e-3},
        "slucb-qvi Merge-v0": {"beta_1_scale": 1e-4, "nu_scale": float(10 ** -2.25)},
        "slucb-qvi MergeStarConvex-v0": {"beta_1_scale": 1e-2, "nu_scale": float(10 ** -0.75)},
    },
    "caveat": "beta_1_scale = 1e-4 is the grid's smallest value: the optimum may lie below "
              "it; the pooled point costs SLUCB-QVI on the star-convex problem (0.34 of V* "
              "per episode against 0.06 at its own best, nu_scale = 0.18)",
}

#: How the linear preset's multipliers were selected: on exact linear MDPs, apart from the
#: problems they were evaluated on (benchmarks/results/exploration_tuning_nu/ and
#: exploration_evaluation_nu/; the study's protocol is benchmarks/exploration_study.py),
#: and selected again on the whole tuning split (exploration_tuning_full_nu/).
LINEAR_PROVENANCE: dict[str, Any] = {
    "study": "benchmarks/exploration_study.py --grid beta_1-nu",
    "command": "python -m benchmarks.exploration_study benchmarks/results/"
               "exploration_tuning_nu --quick --grid beta_1-nu",
    "problems": "the tuning instances of safelsvi.studies.linear_benchmark (instance seed "
                "101, d in {6, 10}, H = 3, both geometries), never its evaluation instances",
    "grid": {"beta_1_scale": [1e-4, 1e-2, 3e-2],
             "nu_scale": [float(10 ** -2.25), 0.1, 0.3, 1.0]},
    "tuning_seeds": list(TUNING_SEEDS[:3]),
    "episodes": 5000,
    "objective": "mean regret per episode over the last 10% of the run, divided by V*(s1), "
                 "averaged over the (instance, algorithm) pairs: NCS-LSVI K' = 100 on both "
                 "geometries, SLUCB-QVI on the star-convex one",
    "rule": "the smallest score among settings with 0 violations; ties to the earlier one",
    "fixed": {"beta_2_form": "logdet", "lam": 0.05, "update_schedule": "doubling"},
    "selected": {"beta_1_scale": 1e-4, "nu_scale": 0.1},
    "selected_score": 0.028,
    "practical_score": 0.078,
    # measured afterwards on problems no selection saw (evaluation instance seed 201,
    # d in {6, 10}, H = 3, and d = 8 / 30 candidates / H = 4; evaluation seeds 0-9)
    "evaluation": {"linear": 0.0194, "practical": 0.0542,
                   "command": "python -m benchmarks.exploration_study benchmarks/results/"
                              "exploration_evaluation_nu --quick --seeds 10 --evaluate ..."},
    # a fourth declared study, on the whole tuning split (instance seeds 101, 102, d in
    # {6, 10, 16}, H in {3, 5}; benchmarks/results/exploration_tuning_full_nu/), selected
    # the same nu_scale among {10^-2.25, 0.1, 0.3, 1, 3} at beta_1_scale 1e-4
    "confirmed": {"study": "benchmarks/exploration_study.py --grid nu",
                  "command": "python -m benchmarks.exploration_study benchmarks/results/"
                             "exploration_tuning_full_nu --grid nu --seeds 3",
                  "selected": {"beta_1_scale": 1e-4, "nu_scale": 0.1},
                  "selected_score": 0.0433, "practical_score": 0.0737},
    # held out on the whole evaluation split (36 problems, evaluation seeds 0-9, 5000
    # episodes, 0 violations): mean tail regret per episode over the last 10% / V*
    "evaluation_full": {
        "linear": {"local-point ncs-lsvi": 0.075, "star ncs-lsvi": 0.020,
                   "star slucb-qvi": 0.023},
        "practical": {"local-point ncs-lsvi": 0.118, "star ncs-lsvi": 0.030,
                      "star slucb-qvi": 0.063},
        "command": "python -m safelsvi.studies.linear_benchmark --out benchmarks/results/"
                   "linear_benchmark_full_linear --split evaluation --episodes 5000 --seeds 10",
    },
    # declared studies that tried to replace it (whole tuning split, tuning seeds
    # 1000-1002, 5000 episodes; scores as above) and did not
    "challenged": [
        {"study": "benchmarks/exploration_study.py --grid expansion-step",
         "command": "python -m benchmarks.exploration_study benchmarks/results/"
                    "exploration_tuning_expansion_step --grid expansion-step --seeds 3",
         "scores": {"linear": 0.0433, "safe_set_expansion": 0.0590,
                    "safe_set_expansion, expansion_step='sphere'": 0.0530},
         "outcome": "the linear preset selected"},
        {"study": "benchmarks/exploration_study.py --grid expansion-budget",
         "command": "python -m benchmarks.exploration_study benchmarks/results/"
                    "exploration_tuning_expansion_budget --grid expansion-budget --seeds 3",
         "scores": {"expansion_step='sphere', expansion_budget=1": 0.0385,
                    "expansion_step='sphere', expansion_budget=10": 0.0411},
         # held out: the whole evaluation split and the problems of another shape (57
         # pairs), evaluation seeds 0-9 (exploration_evaluation_full_budget)
         "held_out": {"expansion_budget=1": 0.0370, "linear": 0.0379,
                      "difference_ci95": [-0.0024, 0.0005], "pairs": 57},
         "outcome": "not adopted: the held-out difference's 95% CI holds 0 (the rule "
                    "declared before it ran, docs/benchmarks.md)"},
        {"study": "benchmarks/exploration_study.py --grid phase-one-linear",
         "command": "python -m benchmarks.exploration_study benchmarks/results/"
                    "exploration_tuning_phase_one_linear --grid phase-one-linear --seeds 3",
         "scores": {"linear": 0.0433, "phase_one='plausible', phase_one_mix=1": 0.0410,
                    "k_prime='auto'": 0.0427,
                    "k_prime='auto', phase_one='plausible', phase_one_mix=1": 0.0459},
         # held out: 57 pairs, evaluation seeds 0-9 (exploration_evaluation_full_phase_one_linear)
         "held_out": {"phase_one='plausible', phase_one_mix=1": 0.0380, "linear": 0.0379,
                      "difference_ci95": [-0.0006, 0.0007], "pairs": 57},
         "outcome": "not adopted: the held-out difference's 95% CI holds 0 (the rule "
                    "declared before it ran, docs/benchmarks.md)"},
        {"study": "benchmarks/exploration_study.py --grid expansion-patience",
         "command": "python -m benchmarks.exploration_study benchmarks/results/"
                    "exploration_tuning_expansion_patience --grid expansion-patience --seeds 3",
         "scores": {"expansion_step='sphere', expansion_patience=100": 0.0441,
                    "expansion_step='sphere', expansion_patience=1000": 0.0493},
         "outcome": "the linear preset selected (4.33%): not evaluated held out, by the rule"},
        {"study": "benchmarks/exploration_study.py --grid expansion-target",
         "command": "python -m benchmarks.exploration_study benchmarks/results/"
                    "exploration_tuning_expansion_target --grid expansion-target --seeds 3",
         "scores": {"expansion_step='sphere', expansion_target='estimated'": 0.0440,
                    "expansion_step='sphere', expansion_target='estimated', "
                    "expansion_patience=100": 0.0391},
         # held out: 57 pairs, evaluation seeds 0-9 (exploration_evaluation_full_expansion_target)
         "held_out": {"expansion_step='sphere', expansion_target='estimated', "
                      "expansion_patience=100": 0.0334, "linear": 0.0379,
                      "difference_ci95": [-0.0165, 0.0076], "pairs": 57},
         "outcome": "not adopted: the held-out difference's 95% CI holds 0 (the rule "
                    "declared before it ran, docs/benchmarks.md); Local Point at d <= 10 "
                    "falls to 0.07-1.96% of V* (12 of 13 pairs at most 1%), d = 16 rises to "
                    "12-21% against the default's 10.6% on average"},
        {"study": "benchmarks/exploration_study.py --grid expansion-reach",
         "command": "python -m benchmarks.exploration_study benchmarks/results/"
                    "exploration_tuning_expansion_reach --grid expansion-reach --seeds 3",
         "scores": {"expansion_step='sphere', expansion_target='reachable'": 0.0317,
                    "expansion_step='sphere', expansion_target='reachable', "
                    "expansion_patience=100": 0.0316},
         # held out: 57 pairs, evaluation seeds 0-9 (exploration_evaluation_full_expansion_reach)
         "held_out": {"expansion_step='sphere', expansion_target='reachable', "
                      "expansion_patience=100": 0.0292, "linear": 0.0379,
                      "difference_ci95": [-0.0196, 0.0017], "pairs": 57},
         "outcome": "not adopted: the held-out difference's 95% CI holds 0 (the rule "
                    "declared before it ran, docs/benchmarks.md); Local Point at d <= 10 "
                    "below 1% of V* on 12 of 13 pairs, d = 16 at 14.9% against 10.6%"},
        {"study": "benchmarks/exploration_study.py --grid expansion-visits",
         "command": "python -m benchmarks.exploration_study benchmarks/results/"
                    "exploration_tuning_expansion_visits --grid expansion-visits --seeds 3",
         "scores": {"expansion_step='sphere', expansion_target='reachable', "
                    "expansion_reach='visits'": 0.0247,
                    "expansion_step='sphere', expansion_target='reachable', "
                    "expansion_reach='visits', expansion_patience=100": 0.0274},
         # held out: 57 pairs, evaluation seeds 0-9 (exploration_evaluation_full_expansion_visits),
         # declared (its protocol.json committed before its first run)
         "held_out": {"expansion_step='sphere', expansion_target='reachable', "
                      "expansion_reach='visits'": 0.0188,
                      "linear": 0.0379,
                      "difference_ci95": [-0.0290, -0.0107],
                      "pairs": 57},
         "outcome": "adopted as the linear-expansion preset, the default on a finite linear "
                    "MDP (EXPANSION_PROVENANCE): the held-out difference's 95% CI lies below "
                    "0; Local Point d = 6 / 10 / 16 at 0.22 / 0.69 / 5.09% of V* against "
                    "5.28 / 6.71 / 10.60%"},
    ],
    # the default of a problem that declares linear_mdp = True (default_preset); elsewhere
    # the practical preset stays, for this reason
    "default_on": "problems that declare themselves linear MDPs (linear_mdp = True)",
    "why_not_the_default_elsewhere": (
        "on the paper's Merge configurations the larger nu costs regret: the 625-trial study "
        "behind the practical preset measured a pooled objective of 0.202 at nu_scale "
        "10^-2.25 against 0.276 at 10^-1.5 and 0.320 at 10^-0.75 (beta_1_scale 1e-4)"),
}

#: How the linear-expansion preset was selected: the twelfth declared study on the whole
#: tuning split, then held out on the whole evaluation split and the problems of another
#: shape, by rules written before either ran (docs/benchmarks.md).
EXPANSION_PROVENANCE: dict[str, Any] = {
    "study": "benchmarks/exploration_study.py --grid expansion-visits",
    "command": "python -m benchmarks.exploration_study benchmarks/results/"
               "exploration_tuning_expansion_visits --grid expansion-visits --seeds 3",
    "problems": "the whole tuning split of safelsvi.studies.linear_benchmark (instance seeds "
                "101, 102, d in {6, 10, 16}, H in {3, 5}, both geometries: 36 (instance, "
                "algorithm) pairs), never its evaluation instances",
    "grid": {"expansion_patience": [None, 100]},
    "fixed": {"beta_2_form": "logdet", "lam": 0.05, "beta_1_scale": 1e-4, "nu_scale": 0.1,
              "safe_set_expansion": True, "expansion_step": "sphere",
              "expansion_target": "reachable", "expansion_reach": "visits",
              "update_schedule": "doubling"},
    "tuning_seeds": list(TUNING_SEEDS[:3]),
    "episodes": 5000,
    "objective": LINEAR_PROVENANCE["objective"],
    "rule": "the smallest score among settings with 0 violations; ties to the earlier one; "
            "evaluated held out only if below 3.16% (the eleventh study's selected score)",
    "selected": {"expansion_patience": None},
    "selected_score": 0.0247,
    "scores": {"expansion_patience=None": 0.0247, "expansion_patience=100": 0.0274,
               "linear": 0.0433},
    "held_out": {
        "command": "python -m benchmarks.exploration_study benchmarks/results/"
                   "exploration_evaluation_full_expansion_visits --seeds 10 --evaluate "
                   "'ucb beta_1_scale=0.0001 nu_scale=0.1 expansion sphere reachable visits'",
        "problems": "the whole evaluation split (instance seeds 201-203, d in {6, 10, 16}, "
                    "H in {3, 5}) and the two problems of another shape (d = 8, H = 4, "
                    "30 actions): 57 (instance, algorithm) pairs",
        "seeds": list(range(10)),
        "linear-expansion": 0.0188,
        "linear": 0.0379,
        "difference_ci95": [-0.0290, -0.0107],
        "pairs": 57,
        "violations": 0,
        "rule": "replace the default in force (linear, 3.79% held out) only if below it and "
                "the 95% bootstrap CI of the mean per-pair difference lies below 0",
        "outcome": "adopted: 1.88% against 3.79%, CI of the difference below 0",
    },
    # declared studies that challenged it since, on the same tuning problems and seeds
    "challenged": [
        {"study": "benchmarks/exploration_study.py --grid beta_1-expansion",
         "command": "python -m benchmarks.exploration_study benchmarks/results/"
                    "exploration_tuning_beta_1_expansion --grid beta_1-expansion --seeds 3",
         "grid": {"beta_1_scale": [1e-4, 1e-3, 1e-2]},
         "scores": {"beta_1_scale=0.0001": 0.0247, "beta_1_scale=0.001": 0.0275,
                    "beta_1_scale=0.01": 0.0578},
         "outcome": "not adopted: the rule selects beta_1_scale = 1e-4, the default itself "
                    "(its row repeats the twelfth study's, cell for cell), so nothing went "
                    "held out; a larger beta_1 raises the star-convex tails at d = 16 "
                    "(3.4-3.5% to 3.7-3.8% at 1e-3, 10.8-11.2% at 1e-2)"},
    ],
}


#: The presets by name: ``theory``, ``practical``, ``linear`` and ``linear-expansion``.
PRESETS: dict[str, Preset] = {
    "theory": Preset("theory", {"beta_2_form": "paper", "lam": 1.0, "beta_1_scale": 1.0,
                                "nu_scale": 1.0},
                     {"source": "Section 4 (beta_2), Theorems 5.1 and 5.4 (beta_1, nu)"}),
    "practical": Preset("practical", {"beta_2_form": "logdet", "lam": 0.05,
                                      "beta_1_scale": 1e-4, "nu_scale": float(10 ** -2.25)},
                        PRACTICAL_PROVENANCE),
    "linear": Preset("linear", {"beta_2_form": "logdet", "lam": 0.05,
                                "beta_1_scale": 1e-4, "nu_scale": 0.1},
                     LINEAR_PROVENANCE),
    "linear-expansion": Preset("linear-expansion",
                               {"beta_2_form": "logdet", "lam": 0.05, "beta_1_scale": 1e-4,
                                "nu_scale": 0.1, "safe_set_expansion": True,
                                "expansion_step": "sphere", "expansion_target": "reachable",
                                "expansion_reach": "visits"},
                               EXPANSION_PROVENANCE),
}

#: The default of a problem that does not say it is a linear MDP: the practical preset
#: learns within 10^3 episodes on the paper's problems with the same safety guarantee as the
#: theory preset (see the README, "Presets").
DEFAULT_PRESET = "practical"
#: The default of a problem that says it is a linear MDP (``linear_mdp = True``, Assumption
#: 2.1): the preset selected on the tuning instances of exact linear MDPs, ahead of the
#: practical one on every group of the held-out ones (``LINEAR_PROVENANCE["evaluation"]``)
LINEAR_MDP_PRESET = "linear-expansion"


def sphere_steps_possible(problem: Any) -> bool | None:
    """Whether ``problem`` can take sphere expansion (``expansion_step="sphere"``): a finite
    state space (``Discrete`` from 0) and ``exploration_action_along``; None where an
    environment class does not say (its observation space is made when it is built)."""
    base = problem if isinstance(problem, type) else getattr(problem, "unwrapped", problem)
    if not callable(getattr(base, "exploration_action_along", None)):
        return False
    space = getattr(base, "observation_space", None)
    if not isinstance(space, spaces.Space):
        return None
    return isinstance(space, spaces.Discrete) and int(space.start) == 0


def default_preset(problem: Any) -> str:
    """The preset a run uses when none is set (``preset=None``): where ``problem`` says it
    is a linear MDP (:func:`safelsvi.problem.is_linear_mdp`), :data:`LINEAR_MDP_PRESET` if
    it can take that preset's sphere expansion (:func:`sphere_steps_possible`; an
    environment class that does not say gets it, and the agent turns expansion off with a
    warning if the instance cannot), else ``linear``; on every other problem
    :data:`DEFAULT_PRESET`.  All three have the same safety side (beta_2 log-det, lambda =
    0.05); they differ in nu_scale and expansion, neither of which enters the safe set."""
    if not is_linear_mdp(problem):
        return DEFAULT_PRESET
    return LINEAR_MDP_PRESET if sphere_steps_possible(problem) is not False else "linear"
