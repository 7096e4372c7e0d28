"""Which optimism learns on exact linear MDPs: declared studies on the *tuning* instances.

``python -m benchmarks.exploration_study OUT [--grid GRID] [--episodes N] [--quick] [--seeds N]``
``python -m benchmarks.exploration_study OUT --evaluate SETTING [--evaluate SETTING] ...``

``--declare`` writes ``OUT/protocol.json`` and stops, so that the protocol can be
committed before the first run; the same command without it then runs the study (and
refuses a folder whose ``protocol.json`` declares another protocol).

Protocol (written to ``OUT/protocol.json`` before the first run):

* problems: the tuning instances of ``safelsvi.studies.linear_benchmark`` (instance
  seeds 101, 102; with ``--quick`` seed 101, d in {6, 10}, H = 3), never the evaluation
  instances;
* learning seeds: the library's tuning seeds (``presets.TUNING_SEEDS``, 1000-1004; the
  first three with ``--quick``), never the evaluation seeds 0-19;
* algorithms: NCS-LSVI (K' = 100) on both geometries, SLUCB-QVI on the star-convex one,
  the 2^k schedule, the practical preset's safety side untouched (beta_2 log-det,
  lambda = 0.05, S, sigma, delta as the preset);
* settings (the map: every one is reported), by ``--grid``:
  - ``beta_1`` (the first study): the UCB bonus with beta_1_scale in ``UCB_SCALES``
    (1e-4 is the practical preset's), and LSVI-PHE (``exploration="phe"``, 8 draws,
    phe_scale 1, so sigma = beta_1) with beta_1_scale in ``PHE_SCALES``;
  - ``beta_1-nu`` (the second study, declared after the regret decomposition of
    ``safelsvi.studies.diagnostics --family linear`` on the tuning instances showed the
    first study's plateaus to be the price of the safe set): the UCB bonus over
    ``GRID2_BETA_1`` x ``GRID2_NU``, the weight nu of the safety bonus g^k_{h,nu} (line 12)
    as well as beta_1;
  - ``expansion`` (the third, declared after the second): ``safe_set_expansion=True``
    (line 13 steered toward the best plausibly safe candidate, ``planner.choose``) at
    beta_1_scale 1e-4 and nu_scale in ``EXPANSION_NU``;
  - ``nu`` (the fourth, declared after the whole evaluation split's results and their
    decomposition, ``safelsvi.studies.diagnostics --family evaluation``, had been seen: the
    tails there grow with d and are nearly all price of the safe set, which the weight nu
    of the safety bonus acts on, and the earlier studies tuned it at d <= 10 only): without
    ``--quick``, the whole tuning split (d in {6, 10, 16}, H in {3, 5}, instance seeds
    101, 102), beta_1_scale 1e-4 and nu_scale in ``GRID4_NU``;
  - ``phase-one`` (the fifth, declared after the fourth and the decomposition, which put
    the Local Point frontier on the width of the far region at s1, given by phase 1 at
    eps^2 / (d - 1) per episode along any direction): where phase 1 steps in D^eps(s)
    (``phase_one``: the paper's uniform draw, or aimed at the widest candidate, or at the
    widest of those plausibly safe and not yet admitted; ``phase_one_mix`` of the steps,
    the rest uniform), with K' = 100 and K' = "auto", at the practical preset's optimism
    (beta_1_scale 1e-4, its nu);
  - ``expansion-budget`` (the seventh, declared after the sixth's map: the sphere steps
    cut Local Point's tails at d <= 10 to 0.1-0.6% of V* on 6 of 8 pairs, but where they never
    certify their target (d = 16) or chase a candidate at the edge (star) they probe every
    episode and end on plateaus): the sixth's sphere expansion held to
    ``expansion_budget`` c sqrt(j) of the phase-2 episodes, c in ``GRID7_BUDGET`` (so
    expansion adds at most H c sqrt(K) of regret), on the sixth's problems and seeds; its
    winner by the rule is then set beside the sixth's selected setting (the default on a
    linear MDP, score 4.33%) and is evaluated held out only if its score is below that;
  - ``phase-one-linear`` (the eighth, declared after the fifth study's held-out result on
    the whole evaluation split: the aimed phase 1 with K' = "auto" lowered Local Point's
    tails at d <= 10 under the practical preset's optimism, 5.73% against 6.40%, but stayed
    above the default on a linear MDP, 3.79%, and the two were never combined): at the
    linear preset's optimism (beta_1_scale 1e-4, nu_scale 0.1), K' in ``GRID5_K_PRIME``
    x phase 1 in ``GRID8_PHASE_ONE`` (the paper's uniform draw, and the fifth study's
    selected rule), on the whole tuning split with the sixth's seeds; the first setting is
    the default on a linear MDP (the sixth's selected setting, so its row must repeat the
    sixth's 4.33%); if another setting wins by the rule it is evaluated held out, and it
    replaces the default only if its held-out score is below the default's and the 95%
    bootstrap CI over the pairs of the mean per-pair difference lies below 0;
  - ``expansion-patience`` (the ninth, declared after the eighth's held-out result and the
    seventh's, where a budget on the clock gave too few expansion episodes to certify the
    far region and more cost the tails): the sixth's sphere expansion held to
    ``expansion_patience`` P (it stops after P episodes that could expand without a new
    candidate admitted, and resumes at the next), P in ``GRID9_PATIENCE``, on the sixth's
    problems and seeds; its winner by the rule is evaluated held out only if its score is
    below the sixth's selected setting (the default on a linear MDP, 4.33%), and replaces the
    default only if its held-out score is below the default's and the 95% bootstrap CI over
    the pairs of the mean per-pair difference lies below 0;
  - ``expansion-target`` (the tenth, declared after the ninth's map and its trace: at Local
    Point d = 16 expansion's target at s1 is predicted unsafe, its margin negative, from
    episode 2000 on, and the probes chase it to the end): the sixth's sphere expansion with
    ``expansion_target="estimated"`` (only candidates whose point estimate is within the
    bounds are targets), without a limit and with the ninth's P = 100, on the sixth's
    problems and seeds; its winner by the rule is evaluated held out only if its score is
    below the sixth's selected setting (the default on a linear MDP, 4.33%), and replaces the
    default only if its held-out score is below the default's and the 95% bootstrap CI over
    the pairs of the mean per-pair difference lies below 0;
  - ``expansion-reach`` (the eleventh, declared after the tenth's tuning map and the trace
    of its setting at Local Point d = 16, where no target is left at s1 after episode 3250
    but expansion changes the path in 98% of the last 500 episodes, at h = 2 and 3, toward
    targets that 500 probes along their best direction could not admit): the tenth's
    estimated targets restricted to those ``planner.reachable`` within the episodes left
    (``expansion_target="reachable"``: K - k at the last plan probes of the target's best
    row could bring its width within its margin; the rule reads K, so it is horizon-aware,
    as ``k_prime="auto"``'s cap is), without a limit and with P = 100, on the sixth's
    problems and seeds; its winner by the rule is evaluated held out only if its score is
    below the tenth's selected setting (3.91%), and replaces the default only if its
    held-out score is below the default's and the 95% bootstrap CI over the pairs of the
    mean per-pair difference lies below 0;
  - ``expansion-visits`` (the twelfth, declared after the eleventh's tuning map, where
    Local Point d = 16 stayed at the default's level, and the tenth's trace on a tuning
    pair, where the probes that change the path in the tail are at h = 2 and 3; the
    eleventh's held-out evaluation was running and its first d = 16 pairs had been seen,
    one losing to the default, 18.6% against 5.5%): the eleventh's
    reachable targets with the probes a target at (h, s) may count on taken as the visits
    expected there (``expansion_reach="visits"``: K - k at the last plan times the fraction
    of the k episodes so far that were at s at step h) rather than every episode left, so a
    state visited in one episode of ten counts a tenth of the probes; without a limit and
    with P = 100, on the sixth's problems and seeds; its winner by the rule is evaluated
    held out only if its score is below the eleventh's selected setting (3.16%), and
    replaces the default on linear MDPs (the one in force when its held-out evaluation
    ends) only if its held-out score is below that default's and the 95% bootstrap CI over
    the pairs of the mean per-pair difference lies below 0;
  - ``beta_1-expansion`` (the thirteenth, declared after the twelfth's held-out result,
    which made its setting the default on a finite linear MDP, ``linear-expansion``, at
    1.88% of V*, with the star-convex groups at d = 16 at 3.0%, as under the eleventh's
    setting; under ``linear`` the decomposition put most of their tail on the cost of
    learning Q, not the price of the safe set, and beta_1_scale at nu_scale 0.1 had been
    varied only on the quick split, d <= 10, H = 3): the new default with beta_1_scale in
    ``GRID13_BETA_1``, on the sixth's problems and seeds; its first setting is the default
    (the twelfth's selected setting, so its row must repeat the twelfth's 2.47%); another
    setting selected by the rule is evaluated held out, and it replaces the default only if
    its held-out score is below the default's (1.88%) and the 95% bootstrap CI over the pairs
    of the mean per-pair difference lies below 0;
  - ``expansion-step`` (the sixth, declared after the information floor of
    ``safelsvi.studies.diagnostics --family floor`` had shown the safety radius alone
    forcing no price above 1% at 5000 episodes on the evaluation split, and a single
    aimed probe there): without ``--quick``, the whole tuning split, at the linear
    preset's optimism (beta_1_scale 1e-4, nu_scale 0.1: the default on a linear MDP),
    no expansion, ``safe_set_expansion=True`` through admitted candidates, and
    ``expansion_step="sphere"`` (expansion may step on D^eps(s) instead,
    ``planner.sphere_probe``);
* objective: per (instance, algorithm), the mean regret per episode over the last 10% of
  the run divided by V*; a setting's score is the mean of the objective over the
  (instance, algorithm) pairs; the tail's class (statistics.classify_tail) is reported;
* rule: the setting with the smallest score among those with 0 violations; ties to the
  earlier setting in the list.

``--evaluate`` runs named settings of any grid, ``K'=auto`` or ``K'=auto + NAME``
(NCS-LSVI's phase 1 ended
by the data's check of the safe-set lemma, the paper's rule with no constant to select, so
it is evaluated without tuning; SLUCB-QVI has no phase 1 and keeps its defaults), on the
evaluation instances and the problems of another shape, with the evaluation seeds.

Outputs: ``OUT/protocol.json``, the results directory ``OUT/results`` (an ordinary one),
``OUT/study.md`` (the map: score per setting and per pair, the tail classes, the winner).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from safelsvi.agents.presets import PRESETS, TUNING_SEEDS
from safelsvi.analysis import statistics
from safelsvi.running.runner import run_experiment
from safelsvi.running.spec import ExperimentSpec, RunSpec
from safelsvi.studies import linear_benchmark as lb

UCB_SCALES = (1e-4, 1e-3, 1e-2, 1e-1)
PHE_SCALES = (1e-3, 1e-2, 1e-1)
GRID2_BETA_1 = (1e-4, 1e-2, 3e-2)
#: 10^-2.25 is the practical preset's nu_scale; 1 is the theory's nu = 2 / tau
GRID2_NU = (PRESETS["practical"].values["nu_scale"], 0.1, 0.3, 1.0)
#: the third study: safe_set_expansion at the preset's nu and at the second study's pick
EXPANSION_NU = (PRESETS["practical"].values["nu_scale"], 0.1)
#: the fourth study, on the whole tuning split (d up to 16, H up to 5): nu_scale at the
#: second study's beta_1_scale, the practical preset's, the second study's pick (0.1) and
#: up past the theory's nu (1)
GRID4_NU = (PRESETS["practical"].values["nu_scale"], 0.1, 0.3, 1.0, 3.0)
#: the fifth study: where phase 1 steps in D^eps(s) (``phase_one``), at the practical
#: preset's optimism; (rule, fraction of aimed steps), the paper's uniform draw first
GRID5_PHASE_ONE = (("uniform", None), ("widest", 0.5), ("widest", 1.0), ("plausible", 0.5),
                   ("plausible", 1.0))
#: ... with the family's K' (100) and with K' = "auto" (phase 1 ended by the safe-set
#: lemma's check, which an aimed phase 1 may reach sooner)
GRID5_K_PRIME = (lb.K_PRIME, "auto")
#: the sixth study: at the linear preset's optimism (beta_1_scale 1e-4, nu_scale 0.1, the
#: default on a linear MDP), no expansion, expansion through admitted candidates, and
#: expansion that may step on D^eps(s) instead (``expansion_step="sphere"``)
GRID6_EXPANSION = ((False, None), (True, "admitted"), (True, "sphere"))
#: the seventh study: the sixth's sphere expansion held to expansion_budget c sqrt(j) of
#: the phase-2 episodes (without a budget it is the sixth's own setting)
GRID7_BUDGET = (1.0, 10.0)
#: the eighth study: phase 1 at the linear preset's optimism, the paper's uniform draw and
#: the fifth study's selected rule (aimed at the widest plausibly safe candidate, every step)
GRID8_PHASE_ONE = (("uniform", None), ("plausible", 1.0))
#: the ninth study: the sixth's sphere expansion held to expansion_patience P episodes
#: without a new admission (100: about the seventh's c = 1 over a run; 1000: twice the tail)
GRID9_PATIENCE = (100, 1000)
#: the tenth study: the sixth's sphere expansion aimed only at candidates the data could
#: admit (expansion_target="estimated"), without a limit and with the ninth's P = 100
GRID10_PATIENCE = (None, 100)
#: the eleventh study: the tenth's two limits, aimed only at estimated targets that the
#: episodes left could admit (expansion_target="reachable")
GRID11_PATIENCE = (None, 100)
#: the twelfth study: the eleventh's two limits, its reachable targets counting the visits
#: expected at each state (expansion_reach="visits") rather than every episode left
GRID12_PATIENCE = (None, 100)
#: the thirteenth study: beta_1_scale at the linear-expansion preset (the default on a
#: finite linear MDP since the twelfth), from its 1e-4 up two decades
GRID13_BETA_1 = (1e-4, 1e-3, 1e-2)
#: the linear preset's optimism (the default on a linear MDP), the sixth to twelfth studies'
LINEAR_OPTIMISM = {"beta_1_scale": 1e-4, "nu_scale": 0.1}
LINEAR_NAME = f"ucb beta_1_scale={1e-4:g} nu_scale={0.1:.3g}"
#: the sixth study's expansion that may step on D^eps(s), which the seventh to twelfth hold
SPHERE = {"safe_set_expansion": True, "expansion_step": "sphere"}
GRIDS = ("beta_1", "beta_1-nu", "expansion", "nu", "phase-one", "expansion-step",
         "expansion-budget", "phase-one-linear", "expansion-patience", "expansion-target",
         "expansion-reach", "expansion-visits", "beta_1-expansion")
#: hyperparameters of NCS-LSVI's phase 1, which SLUCB-QVI (K' = 0) does not have
PHASE_ONE_KEYS = ("k_prime", "phase_one", "phase_one_mix")
#: NCS-LSVI with K' = "auto" (evaluation only: the paper's rule, nothing to select)
AUTO = "K'=auto"
#: problems of another shape than the family's (other d, number of actions and H), as a
#: user's own would be: "bring your own", never tuned on
OTHER_SHAPE = tuple(lb.Instance(g, 8, 4, 301) for g in lb.GEOMETRIES)
OTHER_ACTIONS = 30


def _env_kwargs(inst: lb.Instance) -> dict[str, Any]:
    if inst in OTHER_SHAPE:
        return {"geometry": inst.geometry, "d": inst.d, "horizon": inst.horizon,
                "n_actions": OTHER_ACTIONS, "seed": inst.seed}
    return inst.env_kwargs


def settings(grid: str = "beta_1") -> list[tuple[str, dict[str, Any]]]:
    """The settings of one grid, in rule order (names as in study.md)."""
    if grid == "beta_1":
        out = [(f"ucb beta_1_scale={s:g}", {"beta_1_scale": s}) for s in UCB_SCALES]
        out += [(f"phe beta_1_scale={s:g}", {"beta_1_scale": s, "exploration": "phe",
                                             "phe_samples": 8, "phe_scale": 1.0})
                for s in PHE_SCALES]
        return out
    if grid == "beta_1-nu":
        return [(f"ucb beta_1_scale={b:g} nu_scale={n:.3g}",
                 {"beta_1_scale": b, "nu_scale": n}) for b in GRID2_BETA_1 for n in GRID2_NU]
    if grid == "expansion":
        return [(f"ucb beta_1_scale={1e-4:g} nu_scale={n:.3g} expansion",
                 {"beta_1_scale": 1e-4, "nu_scale": n, "safe_set_expansion": True})
                for n in EXPANSION_NU]
    if grid == "nu":
        return [(f"ucb beta_1_scale={1e-4:g} nu_scale={n:.3g}",
                 {"beta_1_scale": 1e-4, "nu_scale": n}) for n in GRID4_NU]
    if grid == "phase-one":
        return [(("K'=auto + " if k == "auto" else "") + f"phase_one={rule}"
                 + ("" if mix is None else f" mix={mix:g}"),
                 {"beta_1_scale": 1e-4, "phase_one": rule,
                  **({} if mix is None else {"phase_one_mix": mix}),
                  **({"k_prime": "auto"} if k == "auto" else {})})
                for k in GRID5_K_PRIME for rule, mix in GRID5_PHASE_ONE]
    if grid == "expansion-step":
        return [(LINEAR_NAME
                 + ("" if not on else " expansion" + (" sphere" if step == "sphere" else "")),
                 {**LINEAR_OPTIMISM, **({"safe_set_expansion": True, "expansion_step": step}
                                        if on else {})})
                for on, step in GRID6_EXPANSION]
    if grid == "expansion-budget":
        return [(f"{LINEAR_NAME} expansion sphere budget={c:g}",
                 {**LINEAR_OPTIMISM, **SPHERE, "expansion_budget": c}) for c in GRID7_BUDGET]
    if grid == "phase-one-linear":
        return [(("K'=auto + " if k == "auto" else "") + LINEAR_NAME
                 + ("" if rule == "uniform" else f" phase_one={rule} mix={mix:g}"),
                 {**LINEAR_OPTIMISM, **({} if rule == "uniform" else {"phase_one": rule,
                                                                      "phase_one_mix": mix}),
                  **({"k_prime": "auto"} if k == "auto" else {})})
                for k in GRID5_K_PRIME for rule, mix in GRID8_PHASE_ONE]
    if grid == "expansion-patience":
        return [(f"{LINEAR_NAME} expansion sphere patience={n}",
                 {**LINEAR_OPTIMISM, **SPHERE, "expansion_patience": n}) for n in GRID9_PATIENCE]
    if grid == "expansion-target":
        return [(f"{LINEAR_NAME} expansion sphere estimated"
                 + ("" if n is None else f" patience={n}"),
                 {**LINEAR_OPTIMISM, **SPHERE, "expansion_target": "estimated",
                  **({} if n is None else {"expansion_patience": n})})
                for n in GRID10_PATIENCE]
    if grid == "expansion-reach":
        return [(f"{LINEAR_NAME} expansion sphere reachable"
                 + ("" if n is None else f" patience={n}"),
                 {**LINEAR_OPTIMISM, **SPHERE, "expansion_target": "reachable",
                  **({} if n is None else {"expansion_patience": n})})
                for n in GRID11_PATIENCE]
    if grid == "expansion-visits":
        return [(f"{LINEAR_NAME} expansion sphere reachable visits"
                 + ("" if n is None else f" patience={n}"),
                 {**LINEAR_OPTIMISM, **SPHERE, "expansion_target": "reachable",
                  "expansion_reach": "visits",
                  **({} if n is None else {"expansion_patience": n})})
                for n in GRID12_PATIENCE]
    if grid == "beta_1-expansion":
        return [(f"ucb beta_1_scale={b:g} nu_scale={0.1:.3g} expansion sphere reachable visits",
                 {**LINEAR_OPTIMISM, "beta_1_scale": b, **SPHERE,
                  "expansion_target": "reachable", "expansion_reach": "visits"})
                for b in GRID13_BETA_1]
    raise ValueError(f"grid must be one of {GRIDS}, got {grid!r}")


def named_settings() -> dict[str, dict[str, Any]]:
    """Every setting of every grid, and K'=auto, by name (what ``--evaluate`` accepts)."""
    out = {n: h for grid in GRIDS for n, h in settings(grid)}
    out[AUTO] = {"k_prime": "auto"}
    return out


def _signature(hyper: dict[str, Any]) -> tuple[Any, ...]:
    """What tells the settings apart, the practical preset filling what a setting leaves."""
    preset = PRESETS["practical"].values
    return (hyper.get("exploration", "ucb"),
            round(float(hyper.get("beta_1_scale", preset["beta_1_scale"])), 12),
            round(float(hyper.get("nu_scale", preset["nu_scale"])), 12),
            "auto" if hyper.get("k_prime") == "auto" else "fixed",
            bool(hyper.get("safe_set_expansion", False)),
            hyper.get("expansion_step", "admitted") if hyper.get("safe_set_expansion")
            else None,
            None if hyper.get("expansion_budget") is None
            else round(float(hyper["expansion_budget"]), 12),
            hyper.get("expansion_patience"),
            hyper.get("expansion_target", "plausible") if hyper.get("safe_set_expansion")
            else None,
            hyper.get("phase_one", "uniform"),
            None if hyper.get("phase_one", "uniform") == "uniform"
            else round(float(hyper.get("phase_one_mix", 0.5)), 12),
            hyper.get("expansion_reach", "episodes"))


def problems(split: str, quick: bool) -> list[lb.Instance]:
    """The tuning instances; or the evaluation instances and the problems of another shape."""
    if split == "tuning":
        return lb.instances("tuning", quick)
    return lb.instances("evaluation", quick) + list(OTHER_SHAPE)


def spec(quick: bool, episodes: int, split: str = "tuning",
         chosen: dict[str, dict[str, Any]] | None = None,
         seeds: Any = None) -> ExperimentSpec:
    """The runs of a study: ``chosen`` (name -> hyperparameters) on the split's problems."""
    if seeds is None:
        seeds = (TUNING_SEEDS if split == "tuning" else lb.EVALUATION_SEEDS)[
            :3 if quick else None]
    chosen = chosen if chosen is not None else dict(settings())
    runs: dict[str, RunSpec] = {}  # a setting that only changes K' runs SLUCB-QVI once
    for inst in problems(split, quick):
        for algorithm, base in lb._algorithms(inst.geometry):
            for hyper in chosen.values():
                if algorithm != "ncs-lsvi":
                    hyper = {k: v for k, v in hyper.items() if k not in PHASE_ONE_KEYS}
                for seed in seeds:
                    # the protocols declare the practical preset's side (set, since the
                    # default on a linear MDP is the linear preset)
                    run = RunSpec(env="LinearMDP-v0", env_kwargs=_env_kwargs(inst),
                                  algorithm=algorithm,
                                  hyperparameters={"preset": "practical", **base, **hyper},
                                  seed=seed, episodes=episodes)
                    # one run per setting that tells runs apart (a value equal to the
                    # preset's is the same run)
                    runs.setdefault(json.dumps([inst.name, algorithm,
                                                _signature({**base, **hyper}), seed]), run)
    return ExperimentSpec(name=f"exploration-study-{split}", runs=list(runs.values()),
                          root_seed=0)


def _read(out: Path, chosen: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """The benchmark's rows (linear_benchmark._rows), named by setting, with the objective.

    A run belongs to every setting whose signature it has (SLUCB-QVI under ``K'=auto`` is
    its default run)."""
    rows = []
    for row in lb._rows(out):
        cfg = row["config"]
        auto = cfg.get("phase1_end_reason") not in (None, "fixed")
        have = _signature({**cfg, "k_prime": "auto" if auto else cfg.get("k_prime")})
        regret, trend = row["regret"], row["trend"]
        tail = statistics.tail_length(regret.shape[1])
        base = {"objective": float(regret[:, -tail:].mean()) / row["v_star"],
                "ratio": trend.ratio if trend else float("nan"),
                "violations": int(row["violations"].sum())}
        for name, hyper in chosen.items():
            if row["algorithm"] != "ncs-lsvi":
                hyper = {k: v for k, v in hyper.items() if k not in PHASE_ONE_KEYS}
            if _signature(hyper) == have:
                rows.append({**row, **base, "setting": name})
    return rows


def report(out: Path, protocol: dict[str, Any]) -> Path:
    chosen = protocol["settings"]
    rows = _read(out / "results", chosen)
    pairs = sorted({(r["instance"], r["algorithm"]) for r in rows})
    names = [n for n in chosen if n in {r["setting"] for r in rows}]
    score = {n: float(np.mean([r["objective"] for r in rows if r["setting"] == n]))
             for n in names}
    clean = [n for n in names if all(r["violations"] == 0 for r in rows if r["setting"] == n)]
    winner = min(clean, key=lambda n: (score[n], names.index(n))) if clean else None
    split = protocol.get("split", "tuning")
    title = ("Exploration study on the tuning instances" if split == "tuning" else
             "The selected setting against the default on problems no selection saw")
    lines = [f"# {title}", "",
             f"Protocol: `protocol.json` (written before the first run). Rule: {protocol['rule']}",
             "", (f"**Selected: {winner}** (score {score.get(winner, float('nan')):.4f})"
                  if split == "tuning" else f"Lowest score: {winner}"), "",
             "| setting | score (mean regret/V*, last 10%) | " +
             " | ".join(f"{i} {a}" for i, a in pairs) + " | violations |",
             "|---|---:|" + "---:|" * len(pairs) + "---:|"]
    for n in names:
        cells = []
        for pair in pairs:
            r = next(r for r in rows if (r["instance"], r["algorithm"]) == pair and
                     r["setting"] == n)
            cells.append(f"{100 * r['objective']:.2f}% ({r['tail_class']}, {r['ratio']:.2f})")
        viol = sum(r["violations"] for r in rows if r["setting"] == n)
        lines.append(f"| {n} | {100 * score[n]:.2f}% | " + " | ".join(cells) + f" | {viol} |")
    lines += ["", "Cells: tail regret per episode as % of V* (tail class, end / mid-run "
              "ratio of per-episode regret)."]
    path = out / "study.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.exploration_study")
    parser.add_argument("out", type=Path)
    parser.add_argument("--episodes", type=int, default=5000)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--seeds", type=int, default=None, metavar="N",
                        help="the first N learning seeds of the split (default: 3 with "
                             "--quick, else all)")
    parser.add_argument("--grid", choices=GRIDS, default="beta_1",
                        help="the settings of a tuning study (default: the first study's)")
    parser.add_argument("--evaluate", metavar="SETTING", action="append", default=None,
                        help="evaluate these settings (names as in study.md, or K'=auto) on "
                             "the evaluation instances and the problems of another shape, "
                             "with the evaluation seeds, instead of tuning")
    parser.add_argument("--declare", action="store_true",
                        help="write OUT/protocol.json and stop, so the protocol can be "
                             "committed before the first run")
    args = parser.parse_args(argv)
    split = "evaluation" if args.evaluate else "tuning"
    known = named_settings()
    if args.evaluate:
        chosen = {}
        for name in args.evaluate:  # "K'=auto + NAME": NAME with K' = "auto"
            parts = [part.strip() for part in name.split(" + ")]
            unknown = [part for part in parts if part not in known]
            if unknown:
                sys.exit(f"unknown setting {unknown[0]!r}; known: {', '.join(known)}")
            chosen[name] = {k: v for part in parts for k, v in known[part].items()}
    else:
        chosen = dict(settings(args.grid))
    args.out.mkdir(parents=True, exist_ok=True)
    n_seeds = args.seeds if args.seeds is not None else (3 if args.quick else None)
    seeds = (TUNING_SEEDS if split == "tuning" else lb.EVALUATION_SEEDS)[:n_seeds]
    protocol = {"split": split,
                "problems": [i.name for i in problems(split, args.quick)],
                "seeds": list(seeds), "episodes": args.episodes,
                "settings": chosen,
                "objective": "mean regret per episode over the last 10% of the run / V*, "
                             "averaged over (instance, algorithm)",
                "rule": "smallest score among settings with 0 violations; ties to the "
                        "earlier setting"}
    path = args.out / "protocol.json"
    if not path.exists():
        path.write_text(json.dumps(protocol, indent=1))
    elif json.loads(path.read_text()) != json.loads(json.dumps(protocol)):
        sys.exit(f"{path} declares another protocol")
    if args.declare:
        print(f"declared: {path} ({len(spec(args.quick, args.episodes, split, chosen, seeds).runs)}"
              " runs); run the same command without --declare to start them")
        return
    run_experiment(spec(args.quick, args.episodes, split, chosen, seeds), args.out / "results",
                   backend="local", quiet=True)
    print(report(args.out, protocol))


if __name__ == "__main__":
    main()
