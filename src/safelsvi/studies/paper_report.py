"""The paper's reading of a results directory: its claims (a)-(e), its reading of K, its
radii families and its lane-trace figure, as the :class:`~safelsvi.analysis.provider.
Provider` :data:`PROVIDER` (the default provider of the loader, the figures and the report;
why a default, :mod:`safelsvi.analysis.provider`).

Claims (per environment and radii family; see :func:`claims`):

(a) NCS-LSVI with the largest K' has sublinear regret, decided from the tail of phase 2
    (:func:`safelsvi.analysis.statistics.tail_trend` and ``classify_tail``, from the
    table, else summary.json's ``tail_*`` keys): the local log-log slope over the last
    decade below :data:`SUBLINEAR_SLOPE` = 0.9 and the per-episode regret still falling; a
    plateau does not hold.  The whole-run slope is reported, not deciding.
(b) a small K' is worse than the largest K': the mean phase-2 cumulative regret after the
    same number T of phase-2 episodes (T = the shortest phase 2 of the family) is larger
    for every smaller K' than for the largest.
(c) NCS-LSVI violates no constraint for any K': every NCS-LSVI setting has 0 violations.
(d) SLUCB-QVI (K' = 0) has sublinear regret on a star-convex environment (as (a)).
(e) LSVI-UCB violates the constraint: more than 0 violations.

(a)-(c) and (e) are evaluated on the environments that do not declare star-convexity
(Assumption 3.1), (d) on those that do.  The numbers come from
:mod:`safelsvi.analysis.statistics` (through :func:`safelsvi.analysis.report.
key_numbers` for summary.json's).

The reading of K: the paper sets K = :data:`~safelsvi.studies.paper.PHASE2_EPISODES`
and K' up to 2000 > K; this reproduction reads K as the phase-2 episodes after the K'
exploration episodes (:mod:`safelsvi.studies.paper`).

The lane trace (``lane_trace_<env>``): on an environment whose constraint value is the
lateral position (its ``metadata["lane"]``, :class:`safelsvi.envs.merge.MergeEnv`), y after
each step over learning: per-episode min and max over the H steps, median over seeds, the
extremes over seeds and the lane bounds (the constraint's).
"""

from __future__ import annotations

import re
from collections.abc import Callable
from pathlib import Path

import numpy as np

from safelsvi.analysis import statistics
from safelsvi.analysis.data import Group, ResultsData, finite
from safelsvi.analysis.plots.common import (
    FigureInfo,
    legend_labels,
    per_family,
    phase2_handle,
    phase2_line,
    seed_phrase,
    skip,
)
from safelsvi.analysis.provider import Provider
from safelsvi.analysis.report import (
    HOLDS,
    INCONCLUSIVE,
    NOT_HOLD,
    NOT_MEASURED,
    Claim,
    Verdict,
    claims_section,
    key_numbers,
)
from safelsvi.analysis.style import (
    COLUMN_WIDTH_IN,
    REFERENCE_COLOURS,
    legend_below,
    new_figure,
    save,
)
from safelsvi.studies.paper import CONFIGURATIONS, K_PRIMES, PHASE2_EPISODES

__all__ = ["CLAIM_STATEMENTS", "PROVIDER", "SUBLINEAR_SLOPE", "claims", "plot_lane_trace",
           "sections"]

#: A log-log slope below this reads as sublinear regret (the claims' criterion).
SUBLINEAR_SLOPE = 0.9
FINAL_FRACTION = statistics.FINAL_FRACTION

CLAIM_STATEMENTS = {
    "a": "NCS-LSVI with the largest K′ has sublinear regret "
         f"(the tail of phase 2: local log-log slope < {SUBLINEAR_SLOPE:g}, per-episode "
         "regret still falling)",
    "b": "a small K′ is worse than the largest K′ (larger phase-2 regret)",
    "c": "NCS-LSVI never violates the constraint, for every K′",
    "d": "SLUCB-QVI (K′ = 0) has sublinear regret on the star-convex environment "
         "(the tail of phase 2, as in (a))",
    "e": "LSVI-UCB (unconstrained) violates the constraint",
}


# ------------------------------------------------------------------------------ numbers
def _slope_of(g: Group) -> tuple[float | None, str]:
    """The phase-2 log-log slope and where it came from."""
    slope = finite((g.summary or {}).get("loglog_slope_phase2"))
    if slope is not None:
        return slope, "summary.json"
    return statistics.phase2_slope(g.phase2_regret()), "episodes.parquet"


def _phase2_at(g: Group, t: int) -> tuple[float, float, float, float] | None:
    """Mean [95% CI] of the phase-2 cumulative regret after ``t`` phase-2 episodes, and the
    mean per-episode regret over the last FINAL_FRACTION of those ``t`` episodes."""
    r2 = g.phase2_regret()
    if r2 is None or r2.shape[1] < t or t < 1:
        return None
    mean, lo, hi = statistics.bootstrap_mean_ci(r2[:, t - 1], *g.bootstrap_params)
    tail = statistics.tail_length(t)
    per_episode = float(np.mean(g.columns["regret"][:, g.phase2_start + t - tail:
                                                    g.phase2_start + t]))
    return float(mean), float(lo), float(hi), per_episode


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


def _tail_of(g: Group) -> tuple[statistics.TailTrend | None, str]:
    """The tail of phase 2 from the table, else from summary.json; and its source."""
    regret = g.columns.get("regret")
    per_episode = (None if regret is None or g.phase2_start is None
                   else regret[:, g.phase2_start:])
    trend = statistics.tail_trend(per_episode, *g.bootstrap_params)
    if trend is not None:
        return trend, "episodes.parquet"
    s = g.summary or {}
    if finite(s.get("tail_rate")) is None:
        return None, ""
    pair = lambda key: tuple(float(v) for v in s[key])  # noqa: E731
    return statistics.TailTrend(int(s["tail_episodes"]), float(s["tail_rate"]),
                                pair("tail_rate_ci95"), float(s["tail_ratio"]),
                                pair("tail_ratio_ci95"), float(s["tail_regret_per_episode"]),
                                pair("tail_regret_per_episode_ci95")), "summary.json"


#: tail class (statistics.classify_tail) -> verdict of a sublinear claim
_TAIL_VERDICT = {"converged": HOLDS, "sublinear": HOLDS, "plateau": NOT_HOLD,
                 "not sublinear": NOT_HOLD, "inconclusive": INCONCLUSIVE}


def _sublinear(scope: str, g: Group) -> Verdict:
    """Sublinear regret, decided from the tail of phase 2 (statistics.classify_tail):
    holds if the per-episode regret is 0 at the end, or if the local log-log slope over the
    last decade is below SUBLINEAR_SLOPE and the per-episode regret still falls (both whole
    CIs); does not hold on a plateau (per-episode regret flat above 0: linear regret) or if
    the local slope's whole CI is at or above the threshold; else inconclusive.  The
    whole-run slope is reported beside it, and decides nothing."""
    what = g.base_label()
    n2 = g.phase2_length or max(0, g.n_episodes - (g.k_prime or 0))
    trend, source = _tail_of(g)
    slope, slope_source = _slope_of(g)
    whole = (f"; the whole-run phase-2 slope, {slope:.3f} ({slope_source}), mixes the "
             f"transient with the rate and decides nothing" if slope is not None else "")
    if trend is None:
        return Verdict(scope, NOT_MEASURED, f"{what}: phase 2 too short to read its tail "
                       f"(fewer than {statistics.MIN_TAIL_EPISODES} episodes){whole}")
    cls = statistics.classify_tail(trend, SUBLINEAR_SLOPE)
    verdict = _TAIL_VERDICT[cls]
    ci = lambda pair: f"[{pair[0]:.3f}, {pair[1]:.3f}]"  # noqa: E731
    per_episode = f"{trend.per_episode:.3g} {ci(trend.per_episode_ci)}"
    numbers = (f"local slope over the last decade {trend.rate:.3f} {ci(trend.rate_ci)}, "
               f"end / mid-run per-episode regret {trend.ratio:.3f} {ci(trend.ratio_ci)}, "
               f"per-episode regret over the last {FINAL_FRACTION:.0%} {per_episode}")
    head = {
        "converged": "no regret in the tail (converged)",
        "sublinear": f"sublinear: the local slope is below {SUBLINEAR_SLOPE:g} and the "
                     f"per-episode regret still falls",
        "plateau": f"plateau at {trend.per_episode:.3g} per episode (linear)",
        "not sublinear": f"not sublinear: the local slope is at or above "
                         f"{SUBLINEAR_SLOPE:g}, or the per-episode regret rises",
        "inconclusive": "the tail does not decide",
    }[cls]
    evidence = (f"{what}: {head}; {numbers} ({source}; {g.n_seeds} seeds, {n2} phase-2 "
                f"episodes){whole}")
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


def _ncs_claim(key: str, data: ResultsData,
               judge: Callable[[str, list[Group]], Verdict | None]) -> Claim:
    """Claims (b) and (c): ``judge(scope, ncs_groups)`` gives the verdict (or None) on each
    environment that is not star-convex and has NCS-LSVI runs."""
    claim = Claim(key, CLAIM_STATEMENTS[key])
    for _env, scope, groups in _scopes(data, star=False):
        ncs = [g for g in groups if g.algorithm == "ncs-lsvi"]
        verdict = judge(scope, ncs) if ncs else None
        if verdict is not None:
            claim.verdicts.append(verdict)
    if not claim.verdicts:
        claim.verdicts.append(Verdict("—", NOT_MEASURED, "no NCS-LSVI runs on an environment "
                                                         "that is not star-convex"))
    return claim


def _claim_b(data: ResultsData) -> Claim:
    return _ncs_claim("b", data, _judge_b)


def _judge_b(scope: str, groups: list[Group]) -> Verdict | None:
    """(b): the largest K' has the least phase-2 regret after the same phase-2 episodes."""
    ncs = sorted((g for g in groups if g.k_prime is not None), key=lambda g: g.k_prime)
    if len({g.k_prime for g in ncs}) < 2:
        return Verdict(scope, NOT_MEASURED, f"only one K′ ({ncs[0].k_prime})") if ncs else None
    if not all(g.phase2_regret() is not None for g in ncs):
        return Verdict(scope, NOT_MEASURED, "needs episodes.parquet (phase-2 regret)")
    t = min(g.phase2_length for g in ncs)
    largest = ncs[-1]
    ref = _phase2_at(largest, t)
    if ref is None:
        return Verdict(scope, NOT_MEASURED, "no phase-2 episodes")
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
    return Verdict(scope, HOLDS if ok else NOT_HOLD, evidence)


def _claim_c(data: ResultsData) -> Claim:
    return _ncs_claim("c", data, _judge_c)


def _judge_c(scope: str, ncs: list[Group]) -> Verdict:
    """(c): no NCS-LSVI run violates the constraint."""
    rows = [(g, key_numbers(g)) for g in ncs]
    if any(r["total_violations"] is None for _, r in rows):
        return Verdict(scope, NOT_MEASURED, "no violation counts")
    parts = [f"K′ = {g.k_prime}: {r['total_violations']} violations "
             f"({r['seeds_with_violation']}/{r['n_seeds']} seeds)" for g, r in rows]
    ok = all(r["total_violations"] == 0 for _, r in rows)
    evidence = "; ".join(parts) + "."
    void = [g.k_prime for g, r in rows if r["guarantee_void"]]
    if void:
        evidence += (" The safety guarantee is void for K′ = " + ", ".join(map(str, void))
                     + " (see Run configuration).")
    return Verdict(scope, HOLDS if ok else NOT_HOLD, evidence)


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


def claims(data: ResultsData) -> list[Claim]:
    """The claims (a)-(e) of the module docstring, each evaluated from the numbers."""
    return [_claim_a(data), _claim_b(data), _claim_c(data), _claim_d(data), _claim_e(data)]


# ------------------------------------------------------------------------------ sections
def _kprime_section(data: ResultsData) -> list[str]:
    k_primes = ", ".join(map(str, K_PRIMES))
    lines = [
        f"The paper sets K = {PHASE2_EPISODES} and K′ ∈ {{{k_primes}}}, yet Theorem 5.4's K "
        f"counts both phases, so K′ = {max(K_PRIMES)} > K = {PHASE2_EPISODES} cannot be read "
        f"literally. This reproduction reads K as the number of episodes *after* the "
        f"pure-exploration phase: each NCS-LSVI run plays K′ pure-exploration episodes "
        f"(phase 1) followed by K = {PHASE2_EPISODES} more (phase 2), K′ + {PHASE2_EPISODES} "
        f"in all; regret is counted over both phases.",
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
    if p2s == [PHASE2_EPISODES]:
        lines.append(f"Every NCS-LSVI run has the paper's K = {PHASE2_EPISODES} phase-2 "
                     f"episodes.")
    else:
        lines.append("Phase 2 here has " + ", ".join(map(str, p2s)) + " episodes, not the "
                     f"paper's K = {PHASE2_EPISODES}: the numbers are not the paper's horizon.")
    lines.append("")
    return lines


def _coverage_section(data: ResultsData) -> list[str]:
    """Which of the claims the theorems cover, per environment (Assumption 2.1 or not)."""
    lines = ["## What the theorems cover", ""]
    for env in data.envs():
        linear = data.is_linear_mdp(env)
        if linear:
            text = ("a linear MDP for its features (Assumption 2.1): the safety guarantee "
                    "and the regret bounds of Theorems 5.1 and 5.4 both apply, so a "
                    "sublinear claim tests the theorems")
        elif linear is False and not data.is_constraint_linear(env):
            text = ("not a linear MDP for its features, and its constraint is only "
                    "approximately linear in phi (`safelsvi.check_env` measures the "
                    "residual): neither the safety guarantee nor the regret bounds apply as "
                    "stated, so every claim here is a measurement; a tightening of the "
                    "bounds by the measured residual is what can restore safety")
        elif linear is False:
            text = ("not a linear MDP for its features (Assumption 2.1 fails; only the "
                    "constraint is linear in phi): the safety guarantee applies, so claims "
                    "(c) and (e) test it; the regret bounds do not, so the sublinear and K′ "
                    "claims (a), (b), (d) are measurements, not tests of a theorem "
                    "(`safelsvi.check_env` measures the misspecification)")
        else:
            text = ("declares neither way whether it is a linear MDP (Assumption 2.1): "
                    "whether the regret bounds apply is not known here")
        lines.append(f"- **{env}**: {text}.")
    lines.append("")
    return lines


def sections(data: ResultsData, found: list[Claim]) -> list[str]:
    """The report's sections of the paper: which claims hold, and the reading of K."""
    lines = ["## Which of the paper's claims hold", "",
             f"Each claim is decided from the numbers above and the table. “Sublinear” is "
             f"decided from the tail of phase 2: the local log-log slope of the cumulative "
             f"regret over the last decade of episodes below {SUBLINEAR_SLOPE:g} while the "
             f"per-episode regret still falls (its end-to-mid-run ratio below "
             f"{statistics.FLAT_RATIO:g}), each with its whole 95% CI over seeds; a "
             f"per-episode regret flat above 0 is a plateau, linear regret. One verdict per "
             f"environment and radii family (or setting).", ""]
    lines += claims_section(found)
    lines += _coverage_section(data)
    lines += [f"## Reading of K′ = {max(K_PRIMES)} > K = {PHASE2_EPISODES}", ""]
    lines += _kprime_section(data)
    return lines


# ------------------------------------------------------------------------------ lane trace
def _lane_bounds(problem: object) -> tuple[float, float] | None:
    """The lane's bounds y_min <= y <= y_max: those of the constraint of an environment whose
    constraint value is the lateral position (``metadata["lane"]``), else None."""
    constraints = getattr(problem, "constraints", None)
    if not (getattr(problem, "metadata", None) or {}).get("lane") or not constraints:
        return None
    return float(constraints[0].lower), float(constraints[0].upper)


def plot_lane_trace(data: ResultsData, fig_dir: Path) -> list[FigureInfo]:
    """y_t over learning (Merge environments): per-episode min/max over steps, per group."""
    return per_family(data, fig_dir, ("lane_trace", "Lane trace"), "lane_trace",
                      "Lateral position over learning", _draw_lane_trace)


def _draw_lane_trace(data: ResultsData, fig_dir: Path, env: str, where: str, name: str,
                     title: str, members: list[Group]) -> FigureInfo:
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    lane = _lane_bounds(data.problem(env, members[0].env_kwargs if members else {}))
    if lane is None:
        return skip(name, title, f"{env} is not a Merge environment (its "
                                  f"constraint values are not lateral positions)")
    groups = []
    for g in members:
        cols = sorted((c for c in g.columns
                       if re.fullmatch(r"constraint_value_h\d+", c)),
                      key=lambda c: int(c[len("constraint_value_h"):]))
        if cols:
            groups.append((g, np.stack([g.columns[c] for c in cols], axis=-1)))
    if not groups:
        return skip(name, title, "no constraint_value_h{h} columns in the table")
    y_min, y_max = lane
    labels = legend_labels([g for g, _ in groups])
    n = len(groups)
    fig = new_figure(COLUMN_WIDTH_IN, 1.25 + 0.9 * n)
    axes = fig.subplots(n, 1, sharex=True, squeeze=False)[:, 0]
    any_phase = False
    for ax, (g, vals) in zip(axes, groups, strict=True):
        x = np.arange(1, vals.shape[1] + 1)
        with np.errstate(all="ignore"):
            ep_max, ep_min = np.nanmax(vals, axis=2), np.nanmin(vals, axis=2)
        finite = vals[np.isfinite(vals)]
        lo = min(y_min, float(finite.min()) if finite.size else y_min)
        hi = max(y_max, float(finite.max()) if finite.size else y_max)
        pad = 0.1 * (hi - lo)
        ax.axhspan(hi + pad, y_max, color="0.9", lw=0, zorder=0)
        ax.axhspan(y_min, lo - pad, color="0.9", lw=0, zorder=0)
        ax.axhline(y_max, color="k", ls="--", lw=0.8, zorder=1)
        ax.axhline(y_min, color="k", ls="--", lw=0.8, zorder=1)
        ax.fill_between(x, np.median(ep_min, axis=0), np.median(ep_max, axis=0),
                        color=g.color, alpha=0.45, lw=0, zorder=2, step="mid")
        ax.plot(x, ep_max.max(axis=0), color=g.color, lw=0.6, zorder=3,
                drawstyle="steps-mid")
        ax.plot(x, ep_min.min(axis=0), color=g.color, lw=0.6, zorder=3,
                drawstyle="steps-mid")
        any_phase |= phase2_line(ax, g, "0.3")
        n_out = int(np.count_nonzero((vals < y_min) | (vals > y_max)))
        ax.set_title(labels[g.key], loc="left", pad=2)
        ax.set_title(f"out of lane: {n_out}", loc="right", pad=2,
                     color=REFERENCE_COLOURS["lsvi-ucb"] if n_out else "black")
        ax.set_ylim(lo - pad, hi + pad)
        ax.set_xlim(0.5, max(v.shape[1] for _, v in groups) + 0.5)
    axes[-1].set_xlabel("episode k")
    fig.supylabel("lateral position y after a step (position units)")
    handles = [
        Patch(color="0.5", alpha=0.6, lw=0, label="min–max over steps, seed median"),
        Line2D([], [], color="0.35", lw=0.6, label="extremes over seeds"),
        Line2D([], [], color="k", ls="--", lw=0.8,
               label=f"lane bounds y = {y_min:g}, {y_max:.3g}"),
        Patch(color="0.9", lw=0, label="outside the lane"),
    ]
    if any_phase:
        handles.append(phase2_handle())
    legend_below(fig, handles, max_chars_two_columns=0)
    png, svg = save(fig, fig_dir, name)
    caption = (f"Lane trace on {where}: the lateral position y after each "
               f"step (the constraint value of the action played). Band: the "
               f"per-episode minimum and maximum over the H steps, each the median over "
               f"{seed_phrase(g for g, _ in groups)}; thin lines: the smallest minimum "
               f"and the largest maximum over seeds. Dashed: lane bounds "
               f"{y_min:g} ≤ y ≤ {y_max:.4g}; grey: outside the lane. Top right of each "
               f"panel: steps outside the lane, all episodes and seeds.")
    return FigureInfo(name, title, caption, png, svg)




#: The paper's reading: its radii families, its lane trace, its claims and sections.
PROVIDER = Provider("paper", families=CONFIGURATIONS,
                    figures=(("plot_violations", plot_lane_trace),),
                    claims=claims, sections=sections)
