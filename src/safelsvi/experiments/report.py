"""The Markdown report of a results directory: ``OUT/report.md``.

:func:`write_report` writes, from ``summary.json``, ``episodes.parquet`` and the run configs
(:mod:`safelsvi.experiments.schema`):

* a key-numbers table, one row per (env, algorithm, setting), from summary.json;
* the figures of :mod:`safelsvi.experiments.plots` (relative links) with their captions;
* "Which of the paper's claims hold": each claim evaluated from the numbers
  (:func:`evaluate_claims`), as *holds*, *does not hold* or *not measured*, with the
  numbers that decide it;
* the reading of the paper's K' = 2000 > K = 1000;
* the run configuration: the confidence radii of each setting and whether (and why) the
  safety guarantee is void;
* consistency of summary.json with the table.

Claims (per environment and radii family; see :func:`evaluate_claims`):

(a) NCS-LSVI with the largest K' has sublinear regret: the phase-2 log-log slope of
    summary.json (``loglog_slope_phase2``; from the table if absent) is below
    :data:`~safelsvi.experiments.plots.SUBLINEAR_SLOPE` = 0.9.
(b) a small K' is worse than the largest K': the mean phase-2 cumulative regret after the
    same number T of phase-2 episodes (T = the shortest phase 2 of the family) is larger
    for every smaller K' than for the largest.
(c) NCS-LSVI violates no constraint for any K': every NCS-LSVI setting has 0 violations.
(d) SLUCB-QVI (K' = 0) has sublinear regret on a star-convex environment (slope < 0.9).
(e) LSVI-UCB violates the constraint: more than 0 violations.

(a)-(c) and (e) are evaluated on the environments that do not declare star-convexity
(Assumption 3.1), (d) on those that do.  The report is deterministic: the same directory
gives the same file, byte for byte.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from safelsvi.experiments import plots, results, schema
from safelsvi.experiments.plots import SUBLINEAR_SLOPE, Group, ResultsData

__all__ = [
    "HOLDS",
    "INCONCLUSIVE",
    "NOT_HOLD",
    "NOT_MEASURED",
    "Claim",
    "Verdict",
    "evaluate_claims",
    "key_numbers",
    "write_report",
]

HOLDS = "holds"
NOT_HOLD = "does not hold"
NOT_MEASURED = "not measured"
#: the bootstrap CI of the number that decides the claim straddles the threshold
INCONCLUSIVE = "inconclusive"

#: Fraction of phase 2 (at the end) over which the final per-episode regret is averaged.
FINAL_FRACTION = 0.1

CLAIM_STATEMENTS = {
    "a": "NCS-LSVI with the largest K′ has sublinear regret "
         f"(phase-2 log-log slope < {SUBLINEAR_SLOPE:g})",
    "b": "a small K′ is worse than the largest K′ (larger phase-2 regret)",
    "c": "NCS-LSVI never violates the constraint, for every K′",
    "d": "SLUCB-QVI (K′ = 0) has sublinear regret on the star-convex environment "
         f"(log-log slope < {SUBLINEAR_SLOPE:g})",
    "e": "LSVI-UCB (unconstrained) violates the constraint",
}


@dataclass
class Verdict:
    """One claim's verdict in one scope (an environment, a radii family or a setting)."""

    scope: str
    verdict: str
    evidence: str


@dataclass
class Claim:
    id: str
    statement: str
    verdicts: list[Verdict] = field(default_factory=list)

    @property
    def overall(self) -> str:
        """The common verdict of the scopes, or e.g. "holds in 2 of 3, does not hold in 1"."""
        kinds = [v.verdict for v in self.verdicts]
        if not kinds:
            return NOT_MEASURED
        if len(set(kinds)) == 1:
            return kinds[0]
        parts = [f"{k} in {kinds.count(k)} of {len(kinds)}"
                 for k in (HOLDS, NOT_HOLD, INCONCLUSIVE, NOT_MEASURED) if k in kinds]
        return ", ".join(parts)


# ------------------------------------------------------------------------------ numbers
_num = plots._finite  # a finite float, else None (bools and non-numbers included)


def _fmt(x: Any, digits: int = 2) -> str:
    v = _num(x)
    return "—" if v is None else f"{v:.{digits}f}"


def _md(text: Any) -> str:
    """A table cell: pipes escaped, newlines flattened."""
    return str(text).replace("|", "\\|").replace("\n", " ")


def key_numbers(g: Group) -> dict[str, Any]:
    """The table row of a group: summary.json's numbers (the table's where it has none)."""
    s = g.summary or {}
    row: dict[str, Any] = {"source": "summary.json" if s else "episodes.parquet"}
    row["n_seeds"] = int(s["n_seeds"]) if _num(s.get("n_seeds")) is not None else g.n_seeds
    row["episodes"] = (int(s["episodes"]) if _num(s.get("episodes")) is not None
                       else g.n_episodes)
    row["k_prime"] = int(s["k_prime"]) if _num(s.get("k_prime")) is not None else g.k_prime
    if not g.is_safe_algorithm and _num(s.get("k_prime")) is None:
        row["k_prime"] = None
    mean, ci = _num(s.get("final_cumulative_regret_mean")), s.get("final_cumulative_regret_ci95")
    if mean is None and "cumulative_regret" in g.columns:
        finals = g.columns["cumulative_regret"][:, -1]
        m, lo, hi = plots.bootstrap_mean_ci(finals, *plots._bootstrap_params(g))
        mean, ci = float(m), [float(lo), float(hi)]
    row["final_mean"] = mean
    row["ci"] = (list(ci) if isinstance(ci, (list, tuple)) and len(ci) == 2 else [None, None])
    counts = plots.violation_counts(g)
    total = _num(s.get("total_violations"))
    row["total_violations"] = int(total) if total is not None else (
        counts[0] if counts else None)
    with_v = _num(s.get("seeds_with_violation"))
    row["seeds_with_violation"] = int(with_v) if with_v is not None else (
        counts[1] if counts else None)
    slope = _num(s.get("loglog_slope_phase2"))
    row["slope"] = slope if slope is not None else plots.phase2_loglog_slope(g)
    void = s.get("guarantee_void")
    if void is None and g.runs:
        void = any(bool(r.config.get("guarantee_void")) for r in g.runs)
    notes = s.get("guarantee_notes")
    if notes is None:
        notes = list(dict.fromkeys(n for r in g.runs for n in r.config.get("guarantee_notes", [])
                                   or []))
    row["guarantee_void"] = None if void is None else bool(void)
    row["guarantee_notes"] = list(notes or [])
    return row


def _guarantee_text(row: dict[str, Any]) -> str:
    if row["guarantee_void"] is None:
        return "unknown"
    if not row["guarantee_void"]:
        return "valid"
    return "void: " + "; ".join(row["guarantee_notes"]) if row["guarantee_notes"] else "void"


def _slope_of(g: Group) -> tuple[float | None, str]:
    """The phase-2 log-log slope and where it came from."""
    slope = _num((g.summary or {}).get("loglog_slope_phase2"))
    if slope is not None:
        return slope, "summary.json"
    slope = plots.phase2_loglog_slope(g)
    return slope, "episodes.parquet"


def _phase2_at(g: Group, t: int) -> tuple[float, float, float, float] | None:
    """Mean [95% CI] of the phase-2 cumulative regret after ``t`` phase-2 episodes, and the
    mean per-episode regret over the last FINAL_FRACTION of those ``t`` episodes."""
    r2 = plots.phase2_regret(g)
    if r2 is None or r2.shape[1] < t or t < 1:
        return None
    mean, lo, hi = plots.bootstrap_mean_ci(r2[:, t - 1], *plots._bootstrap_params(g))
    tail = max(1, round(FINAL_FRACTION * t))
    per_episode = float(np.mean(g.columns["regret"][:, g.phase2_start + t - tail:
                                                    g.phase2_start + t]))
    return float(mean), float(lo), float(hi), per_episode


def _phase2_length(g: Group) -> int:
    start = g.phase2_start
    return 0 if start is None else g.n_episodes - start


# ------------------------------------------------------------------------------ claims
def _scopes(data: ResultsData, star: bool) -> list[tuple[str, str, list[Group]]]:
    """(env, scope label, safe groups of one radii family) over the (non-)star-convex envs."""
    out = []
    for env in data.envs():
        if data.is_star_convex(env) != star:
            continue
        families = data.families(env)
        for _fam, label, groups in families:
            scope = env + (f", {label}" if len(families) > 1 and label else "")
            out.append((env, scope, groups))
    return out


def slope_ci(g: Group) -> tuple[float, float] | None:
    """95% percentile-bootstrap CI over seeds of the phase-2 log-log slope.

    Each resample of the seeds (drawn as summary.json's CIs are) gives a mean phase-2
    cumulative-regret curve and its slope (:func:`results.loglog_slope`).  None without
    the table or with fewer than two seeds.
    """
    r2 = plots.phase2_regret(g)
    if r2 is None or r2.shape[0] < 2 or r2.shape[1] < 2:
        return None
    resamples, seed = plots._bootstrap_params(g)
    n = r2.shape[0]
    idx = np.random.default_rng(seed).integers(0, n, size=(resamples, n))
    slopes = np.array([results.loglog_slope(r2[i].mean(axis=0)) for i in idx])
    slopes = slopes[np.isfinite(slopes)]
    if not slopes.size:
        return None
    lo, hi = np.percentile(slopes, [2.5, 97.5])
    return float(lo), float(hi)


def tail_regret(g: Group) -> tuple[float, float, float] | None:
    """Mean [95% CI over seeds] of the per-episode regret over the last FINAL_FRACTION of
    phase 2: a plateau above 0 means linear regret in the long run, whatever the slope."""
    start = g.phase2_start
    if "regret" not in g.columns or start is None:
        return None
    r = g.columns["regret"][:, start:]
    tail = max(1, round(FINAL_FRACTION * r.shape[1]))
    per_seed = r[:, -tail:].mean(axis=1)
    mean, lo, hi = plots.bootstrap_mean_ci(per_seed, *plots._bootstrap_params(g))
    return float(mean), float(lo), float(hi)


def _sublinear(scope: str, g: Group) -> Verdict:
    """Slope < threshold, decided with the slope's bootstrap CI where the table has it:
    holds if the whole CI is below, does not hold if it is all at or above, else
    inconclusive (without the table: the point estimate decides)."""
    slope, source = _slope_of(g)
    what = g.base_label()
    n2 = _phase2_length(g) or max(0, g.n_episodes - (g.k_prime or 0))
    if slope is None:
        return Verdict(scope, NOT_MEASURED, f"{what}: no phase-2 log-log slope (phase 2 too "
                                            f"short or no data)")
    ci = slope_ci(g)
    if ci is not None and not ci[0] <= slope <= ci[1]:  # summary.json and the table disagree
        ci_text = (f" (outside the table's 95% CI [{ci[0]:.3f}, {ci[1]:.3f}]: the files "
                   f"disagree, see Consistency)")
        ci = None
    else:
        ci_text = ""
    if ci is None:
        verdict = HOLDS if slope < SUBLINEAR_SLOPE else NOT_HOLD
    else:
        verdict = (HOLDS if ci[1] < SUBLINEAR_SLOPE else NOT_HOLD if ci[0] >= SUBLINEAR_SLOPE
                   else INCONCLUSIVE)
        ci_text = f" [95% CI {ci[0]:.3f}, {ci[1]:.3f}]"
    sign = {HOLDS: "<", NOT_HOLD: "≥"}.get(verdict, "vs")
    evidence = (f"{what}: phase-2 log-log slope {slope:.3f}{ci_text} {sign} "
                f"{SUBLINEAR_SLOPE:g} ({source}; {g.n_seeds} seeds, {n2} phase-2 episodes)")
    tail = tail_regret(g)
    if tail is not None:
        evidence += (f"; per-episode regret over the last {FINAL_FRACTION:.0%} of phase 2 "
                     f"{tail[0]:.3f} [{tail[1]:.3f}, {tail[2]:.3f}]"
                     + (" (a plateau above 0: linear in the long run; the slope over "
                        f"{n2} episodes is not the asymptotic rate)" if tail[1] > 0 else ""))
    return Verdict(scope, verdict, evidence)


def _claim_a(data: ResultsData) -> Claim:
    claim = Claim("a", CLAIM_STATEMENTS["a"])
    for _env, scope, groups in _scopes(data, star=False):
        ncs = [g for g in groups if g.algorithm == "ncs-lsvi" and g.k_prime is not None]
        if ncs:
            claim.verdicts.append(_sublinear(scope, max(ncs, key=lambda g: g.k_prime)))
    if not claim.verdicts:
        claim.verdicts.append(Verdict("—", NOT_MEASURED, "no NCS-LSVI runs on an environment "
                                                         "that is not star-convex"))
    return claim


def _claim_b(data: ResultsData) -> Claim:
    claim = Claim("b", CLAIM_STATEMENTS["b"])
    for _env, scope, groups in _scopes(data, star=False):
        ncs = sorted((g for g in groups if g.algorithm == "ncs-lsvi" and g.k_prime is not None),
                     key=lambda g: g.k_prime)
        if len({g.k_prime for g in ncs}) < 2:
            if ncs:
                claim.verdicts.append(Verdict(scope, NOT_MEASURED,
                                              f"only one K′ ({ncs[0].k_prime})"))
            continue
        if not all(plots.phase2_regret(g) is not None for g in ncs):
            claim.verdicts.append(Verdict(scope, NOT_MEASURED, "needs episodes.parquet "
                                                               "(phase-2 regret)"))
            continue
        t = min(_phase2_length(g) for g in ncs)
        largest = ncs[-1]
        ref = _phase2_at(largest, t)
        if ref is None:
            claim.verdicts.append(Verdict(scope, NOT_MEASURED, "no phase-2 episodes"))
            continue
        parts, ok = [], True
        for g in ncs:
            m, lo, hi, per = _phase2_at(g, t)  # type: ignore[misc]
            parts.append(f"K′ = {g.k_prime}: {m:.2f} [{lo:.2f}, {hi:.2f}], per-episode regret "
                         f"over the last {FINAL_FRACTION:.0%} {per:.3f}")
            if g is not largest and not m > ref[0]:
                ok = False
        smaller = [g for g in ncs if g.k_prime < largest.k_prime]
        overlap = [g.k_prime for g in smaller  # intervals [lo, hi] that meet ref's
                   if _phase2_at(g, t)[1] <= ref[2] and ref[1] <= _phase2_at(g, t)[2]]  # type: ignore[index]
        evidence = (f"phase-2 cumulative regret after T = {t} phase-2 episodes, mean [95% "
                    f"bootstrap CI] over seeds: " + "; ".join(parts) + ". "
                    + (f"Every smaller K′ has more phase-2 regret than K′ = {largest.k_prime}."
                       if ok else f"Not every smaller K′ has more phase-2 regret than "
                                  f"K′ = {largest.k_prime}."))
        apart = [g.k_prime for g in smaller if g.k_prime not in overlap]
        if overlap:
            evidence += (" The intervals of K′ = " + ", ".join(map(str, overlap))
                         + f" overlap that of K′ = {largest.k_prime}.")
        if apart:
            evidence += (" The intervals of K′ = " + ", ".join(map(str, apart))
                         + f" do not overlap that of K′ = {largest.k_prime}.")
        claim.verdicts.append(Verdict(scope, HOLDS if ok else NOT_HOLD, evidence))
    if not claim.verdicts:
        claim.verdicts.append(Verdict("—", NOT_MEASURED, "no NCS-LSVI runs on an environment "
                                                         "that is not star-convex"))
    return claim


def _claim_c(data: ResultsData) -> Claim:
    claim = Claim("c", CLAIM_STATEMENTS["c"])
    for _env, scope, groups in _scopes(data, star=False):
        ncs = [g for g in groups if g.algorithm == "ncs-lsvi"]
        if not ncs:
            continue
        rows = [(g, key_numbers(g)) for g in ncs]
        if any(r["total_violations"] is None for _, r in rows):
            claim.verdicts.append(Verdict(scope, NOT_MEASURED, "no violation counts"))
            continue
        parts = [f"K′ = {g.k_prime}: {r['total_violations']} violations "
                 f"({r['seeds_with_violation']}/{r['n_seeds']} seeds)" for g, r in rows]
        ok = all(r["total_violations"] == 0 for _, r in rows)
        evidence = "; ".join(parts) + "."
        void = [g.k_prime for g, r in rows if r["guarantee_void"]]
        if void:
            evidence += (" The safety guarantee is void for K′ = " + ", ".join(map(str, void))
                         + " (see Run configuration).")
        claim.verdicts.append(Verdict(scope, HOLDS if ok else NOT_HOLD, evidence))
    if not claim.verdicts:
        claim.verdicts.append(Verdict("—", NOT_MEASURED, "no NCS-LSVI runs on an environment "
                                                         "that is not star-convex"))
    return claim


def _claim_d(data: ResultsData) -> Claim:
    claim = Claim("d", CLAIM_STATEMENTS["d"])
    for _env, scope, groups in _scopes(data, star=True):
        for g in groups:
            if g.algorithm == "slucb-qvi" or (g.algorithm == "ncs-lsvi" and g.k_prime == 0):
                claim.verdicts.append(_sublinear(scope, g))
    if not claim.verdicts:
        claim.verdicts.append(Verdict("—", NOT_MEASURED, "no SLUCB-QVI (K′ = 0) runs on a "
                                                         "star-convex environment"))
    return claim


def _claim_e(data: ResultsData) -> Claim:
    claim = Claim("e", CLAIM_STATEMENTS["e"])
    for env in data.envs():
        if data.is_star_convex(env):
            continue
        for g in data.groups_of(env):
            if g.algorithm != "lsvi-ucb":
                continue
            r = key_numbers(g)
            scope = env + ("" if g.setting == "default" else f", {g.setting}")
            if r["total_violations"] is None:
                claim.verdicts.append(Verdict(scope, NOT_MEASURED, "no violation counts"))
                continue
            ok = r["total_violations"] > 0
            claim.verdicts.append(Verdict(
                scope, HOLDS if ok else NOT_HOLD,
                f"{r['total_violations']} violations, {r['seeds_with_violation']}/"
                f"{r['n_seeds']} seeds with a violation"))
    if not claim.verdicts:
        claim.verdicts.append(Verdict("—", NOT_MEASURED, "no LSVI-UCB runs on an environment "
                                                         "that is not star-convex"))
    return claim


def evaluate_claims(source: str | Path | ResultsData) -> list[Claim]:
    """The claims (a)-(e) of the module docstring, each evaluated from the numbers."""
    data = source if isinstance(source, ResultsData) else plots.load_results(source)
    return [_claim_a(data), _claim_b(data), _claim_c(data), _claim_d(data), _claim_e(data)]


# ------------------------------------------------------------------------------ sections
TABLE_HEADER = ("env", "algorithm", "setting", "seeds", "episodes", "K′",
                "final cumulative regret, mean [95% CI]", "total violations",
                "seeds with a violation", "log-log slope, phase 2", "guarantee")


def _table(data: ResultsData) -> list[str]:
    lines = ["| " + " | ".join(TABLE_HEADER) + " |",
             "|" + "|".join("---" if i < 3 or i == len(TABLE_HEADER) - 1 else "---:"
                            for i in range(len(TABLE_HEADER))) + "|"]
    for g in data.groups:
        r = key_numbers(g)
        lo, hi = r["ci"]
        cells = [g.env, g.algorithm, g.setting, r["n_seeds"], r["episodes"],
                 "—" if r["k_prime"] is None else r["k_prime"],
                 f"{_fmt(r['final_mean'])} [{_fmt(lo)}, {_fmt(hi)}]",
                 "—" if r["total_violations"] is None else r["total_violations"],
                 "—" if r["seeds_with_violation"] is None else r["seeds_with_violation"],
                 _fmt(r["slope"], 3), _guarantee_text(r)]
        lines.append("| " + " | ".join(_md(c) for c in cells) + " |")
    return lines


def _figure_section(infos: Sequence[plots.FigureInfo]) -> list[str]:
    lines: list[str] = []
    drawn = [i for i in infos if i.png is not None]
    skipped = [i for i in infos if i.png is None]
    for i, info in enumerate(drawn, 1):
        png = f"{schema.FIGURES_DIR}/{info.png.name}"  # type: ignore[union-attr]
        svg = f"{schema.FIGURES_DIR}/{info.svg.name}" if info.svg else None
        lines += [f"### Figure {i}: {info.title}", "", f"![{info.title}]({png})", "",
                  f"*{info.caption}*" + (f" ([SVG]({svg}))" if svg else ""), ""]
    if not drawn:
        lines += ["No figures were drawn.", ""]
    if skipped:
        lines += ["Not drawn:", ""]
        lines += [f"- `{i.name}`: {i.skipped}" for i in skipped]
        lines.append("")
    return lines


def _claims_section(claims: Sequence[Claim]) -> list[str]:
    lines = ["| claim | verdict |", "|---|---|"]
    for c in claims:
        lines.append(f"| ({c.id}) {_md(c.statement)} | {_md(c.overall)} |")
    lines.append("")
    for c in claims:
        lines += [f"### ({c.id}) {c.statement}", ""]
        for v in c.verdicts:
            lines.append(f"- **({c.id})** {v.scope}: **{v.verdict}**. {v.evidence}")
        lines.append("")
    return lines


def _kprime_section(data: ResultsData) -> list[str]:
    lines = [
        "The paper sets K = 1000 and K′ ∈ {1, 300, 2000}, yet Theorem 5.4's K counts both "
        "phases, so K′ = 2000 > K = 1000 cannot be read literally. This reproduction reads "
        "K as the number of episodes *after* the pure-exploration phase: each NCS-LSVI run "
        "plays K′ pure-exploration episodes (phase 1) followed by K = 1000 more (phase 2), "
        "K′ + 1000 in all; regret is counted over both phases.",
        "",
    ]
    rows = []
    for g in data.groups:
        if g.algorithm != "ncs-lsvi":
            continue
        n = g.n_episodes
        if "phase" in g.columns:
            p1 = int(np.count_nonzero(g.columns["phase"][0] == 1))
            p2 = int(np.count_nonzero(g.columns["phase"][0] == 2))
            src = "episodes.parquet"
        elif g.k_prime is not None and n:
            p1, p2, src = g.k_prime, n - g.k_prime, "summary.json"
        else:
            continue
        rows.append((g, p1, p2, n, src))
    if not rows:
        return [*lines, "No NCS-LSVI runs in this directory.", ""]
    lines.append("In this directory:")
    lines.append("")
    for g, p1, p2, n, src in rows:
        lines.append(f"- {g.env}, {g.long_label()}: {p1} phase-1 + {p2} phase-2 = {n} "
                     f"episodes ({src})")
    lines.append("")
    p2s = sorted({p2 for _, _, p2, _, _ in rows})
    if p2s == [1000]:
        lines.append("Every NCS-LSVI run has the paper's K = 1000 phase-2 episodes.")
    else:
        lines.append("Phase 2 here has " + ", ".join(map(str, p2s)) + " episodes, not the "
                     "paper's K = 1000: the numbers are not the paper's horizon.")
    lines.append("")
    return lines


_RADII = (("epsilon", "ε"), ("tau", "τ"), ("nu", "ν"), ("beta_1", "β₁"),
          ("beta_1_scale", "β₁ scale"), ("beta_2_form", "β₂ form"),
          ("beta_2_paper_formula", "β₂ (Sec. 4)"), ("beta_2_initial", "β₂ at k = 1"),
          ("beta_2_scale", "β₂ scale"), ("lam", "λ"), ("delta", "δ"), ("sigma", "σ"),
          ("gamma_norm_bound", "S"), ("update_schedule", "update"))


def _value(v: Any) -> str:
    if v is None:
        return "—"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _config_section(data: ResultsData) -> list[str]:
    lines: list[str] = []
    if data.config:
        scalars = {k: v for k, v in sorted(data.config.items())
                   if isinstance(v, (str, int, float, bool)) or v is None}
        if scalars:
            lines += ["Experiment: " + ", ".join(f"{k} = `{_value(v)}`"
                                                 for k, v in scalars.items()), ""]
    groups = [g for g in data.groups if g.runs]
    if not groups:
        return [*lines, "No run configurations (runs/*.json) found.", ""]
    present = [(k, label) for k, label in _RADII if any(k in g.config for g in groups)]
    header = ["env", "algorithm", "setting", *[label for _, label in present]]
    lines += ["Confidence radii and hyperparameters as the runs resolved them (first seed; "
              "“varies” where the seeds differ). β₂ (Sec. 4) is the paper's formula for the "
              "planned K; “β₂ at k = 1” is the radius in force before any data (`beta_2_initial`; "
              "with the log-determinant form it grows with the data, and the run config "
              "also records its end-of-run values, `beta_2_final`).",
              "",
              "| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    for g in groups:
        cells = [g.env, g.algorithm, g.setting]
        for k, _ in present:
            values = {json.dumps(r.config.get(k), sort_keys=True, default=str) for r in g.runs}
            cells.append("varies" if len(values) > 1 else _value(g.config.get(k)))
        lines.append("| " + " | ".join(_md(c) for c in cells) + " |")
    lines.append("")
    lines += ["Safety guarantee:", ""]
    for g in data.groups:
        r = key_numbers(g)
        if r["guarantee_void"] is None:
            status = "unknown (no config)"
        elif r["guarantee_void"]:
            why = "; ".join(r["guarantee_notes"]) or "no reason recorded"
            status = f"**void** — {why}"
        else:
            status = "valid (no run voided it)"
        lines.append(f"- {g.env}, {g.algorithm}, {g.setting}: {status}")
    lines.append("")
    return lines


def _consistency_section(data: ResultsData) -> list[str]:
    problems = []
    for g in data.groups:
        s = g.summary
        if not s or not g.columns:
            continue
        finals = g.columns["cumulative_regret"][:, -1] if "cumulative_regret" in g.columns else None
        mean = _num(s.get("final_cumulative_regret_mean"))
        label = f"{g.env}/{g.algorithm}/{g.setting}"
        if finals is not None and mean is not None and not math.isclose(
                float(np.mean(finals)), mean, rel_tol=1e-9, abs_tol=1e-9):
            problems.append(f"{label}: final cumulative regret {np.mean(finals):.6g} in the "
                            f"table, {mean:.6g} in summary.json")
        counts = plots.violation_counts(g)
        tv = _num(s.get("total_violations"))
        if counts and tv is not None and counts[0] != int(tv):
            problems.append(f"{label}: {counts[0]} violations in the table, {int(tv)} in "
                            f"summary.json")
        if _num(s.get("n_seeds")) is not None and int(s["n_seeds"]) != g.n_seeds:
            problems.append(f"{label}: {g.n_seeds} seeds in the table, {s['n_seeds']} in "
                            f"summary.json")
    lines = [f"- {n}" for n in data.notes]
    if problems:
        lines += [f"- mismatch: {p}" for p in problems]
    elif data.has_table and data.has_summary:
        lines.append("- summary.json agrees with episodes.parquet (final cumulative regret, "
                     "violations, seeds).")
    return [*lines, ""]


def _version() -> str:
    try:
        import safelsvi

        return str(safelsvi.__version__)
    except Exception:  # pragma: no cover
        return "unknown"


def _read_index(fig_dir: Path) -> list[plots.FigureInfo]:
    path = fig_dir / plots.INDEX_FILE
    if not path.exists():
        return []
    try:
        entries = json.loads(path.read_text())
    except ValueError:
        return []
    out = []
    for e in entries:
        png = fig_dir / e["png"] if e.get("png") else None
        svg = fig_dir / e["svg"] if e.get("svg") else None
        if png is not None and not png.exists():
            png = svg = None
        out.append(plots.FigureInfo(e.get("name", "?"), e.get("title", "?"),
                                    e.get("caption", ""), png, svg,
                                    e.get("skipped") or (None if png else "file missing")))
    return out


def _figures_current(out: Path) -> bool:
    """Whether figures/index.json is newer than the table and the summary it was drawn from."""
    index = out / schema.FIGURES_DIR / plots.INDEX_FILE
    if not index.exists():
        return False
    sources = [out / schema.TABLE_FILE, out / schema.SUMMARY_FILE]
    return all(index.stat().st_mtime_ns >= p.stat().st_mtime_ns for p in sources if p.exists())


def _tuning_section(out: Path) -> list[str]:
    """The section of a tuning study in ``OUT/tune`` (its tuning.md, links rebased)."""
    from safelsvi.experiments.tune import SELECTION_FILE, TUNING_MD, tuning_section

    folder = out / schema.TUNE_DIR
    if not (folder / SELECTION_FILE).is_file():
        return []
    if (folder / TUNING_MD).is_file():  # as written by the study (and its caller)
        text = (folder / TUNING_MD).read_text(encoding="utf-8")
        return [*text.replace("](figures/", f"]({schema.TUNE_DIR}/figures/").splitlines(), ""]
    selection = json.loads((folder / SELECTION_FILE).read_text())
    figures = sorted((folder / "figures").glob("*.png"))
    return tuning_section(selection, figures, out)


def write_report(out_dir: str | Path, *, make_plots: bool | None = None) -> Path:
    """Write ``out_dir/report.md`` and return its path.

    Args:
        make_plots: True: draw the figures first (:func:`plots.render_figures`); False:
            embed those listed in ``figures/index.json``; None (default): reuse the figures
            when ``figures/index.json`` is newer than episodes.parquet and summary.json
            (e.g. just after ``make_figures``), else draw them.
    """
    out = Path(out_dir)
    data = plots.load_results(out)
    fig_dir = out / schema.FIGURES_DIR
    if make_plots is None:
        make_plots = not _figures_current(out)
    infos = plots.render_figures(out, data) if make_plots else _read_index(fig_dir)
    claims = evaluate_claims(data)
    title = "Experiment report"
    if data.config and isinstance(data.config.get("name"), str):
        title += f": {data.config['name']}"
    lines = [f"# {title}", "", f"Generated by safelsvi {_version()} from `{schema.TABLE_FILE}`, "
             f"`{schema.SUMMARY_FILE}` and `{schema.RUNS_DIR}/`.", ""]
    lines += ["## Key numbers", "",
              "From summary.json, one row per (env, algorithm, setting). Final cumulative "
              "regret: mean over seeds of each seed's regret summed over all episodes (both "
              "phases) [95% percentile-bootstrap CI of the mean over seeds]. Violations: "
              "steps whose true constraint value broke a bound, all episodes and seeds. "
              "Log-log slope: least-squares slope of log R(t) against log t over phase 2, "
              "R(t) the phase-2 cumulative regret after t phase-2 episodes (mean over seeds); "
              "0.5 is the √K rate of the theory, 1 linear regret.", ""]
    lines += _table(data)
    lines.append("")
    lines += ["## Which of the paper's claims hold", "",
              f"Each claim is decided from the numbers above and the table; “sublinear” "
              f"means a phase-2 log-log slope below {SUBLINEAR_SLOPE:g}. One verdict per "
              f"environment and radii family (or setting).", ""]
    lines += _claims_section(claims)
    lines += ["## Reading of K′ = 2000 > K = 1000", ""]
    lines += _kprime_section(data)
    lines += ["## Figures", "", f"Band of the regret figures: {plots.BAND_DESCRIPTION}.", ""]
    lines += _figure_section(infos)
    lines += _tuning_section(out)
    lines += ["## Run configuration", ""]
    lines += _config_section(data)
    lines += ["## Consistency", ""]
    lines += _consistency_section(data)
    text = "\n".join(lines).rstrip("\n") + "\n"
    path = out / schema.REPORT_FILE
    path.write_text(text, encoding="utf-8")
    return path
