"""The Markdown report of a results directory: ``OUT/report.md``.

:func:`write_report` writes, from ``summary.json``, ``episodes.parquet`` and the run configs
(:mod:`safelsvi.analysis.schema`, read by :func:`safelsvi.analysis.data.load_results`):

* a key-numbers table, one row per (env, algorithm, setting), from summary.json (the
  statistics of :mod:`safelsvi.analysis.statistics` where it has none);
* the provider's sections (:mod:`safelsvi.analysis.provider`; the default, the paper's
  :mod:`safelsvi.studies.paper_report`: which of its claims hold, each *holds*, *does
  not hold*, *inconclusive* or *not measured* with the numbers that decide it, and its
  reading of K);
* the figures of :mod:`safelsvi.analysis.plots` (relative links) with their captions;
* a tuning study's section, when the directory holds one (``OUT/tune``);
* the run configuration: the confidence radii of each setting and whether (and why) the
  safety guarantee is void;
* consistency of summary.json with the table.

The report is deterministic: the same directory gives the same file, byte for byte.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from safelsvi import version
from safelsvi.analysis import plots, schema, statistics
from safelsvi.analysis.data import Group, ResultsData, finite, load_results
from safelsvi.analysis.plots.common import BAND_DESCRIPTION, INDEX_FILE, FigureInfo
from safelsvi.analysis.provider import Provider, resolve
from safelsvi.analysis.tuning import SELECTION_FILE, TUNING_MD, tuning_section

__all__ = [
    "HOLDS",
    "INCONCLUSIVE",
    "NOT_HOLD",
    "NOT_MEASURED",
    "Claim",
    "Verdict",
    "claims_section",
    "evaluate_claims",
    "key_numbers",
    "table_slope_if_different",
    "write_report",
]

HOLDS = "holds"
NOT_HOLD = "does not hold"
NOT_MEASURED = "not measured"
#: the bootstrap CI of the number that decides the claim straddles the threshold
INCONCLUSIVE = "inconclusive"


@dataclass
class Verdict:
    """One claim's verdict in one scope (an environment, a radii family or a setting)."""

    scope: str
    verdict: str
    evidence: str


@dataclass
class Claim:
    """A claim of a study (a provider's) and its verdict in each scope."""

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
_num = finite  # a finite float, else None (bools and non-numbers included)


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
    row["k_prime"] = g.k_prime
    mean, ci = _num(s.get("final_cumulative_regret_mean")), s.get("final_cumulative_regret_ci95")
    if mean is None and "cumulative_regret" in g.columns:
        finals = g.columns["cumulative_regret"][:, -1]
        m, lo, hi = statistics.bootstrap_mean_ci(finals, *g.bootstrap_params)
        mean, ci = float(m), [float(lo), float(hi)]
    row["final_mean"] = mean
    row["ci"] = (list(ci) if isinstance(ci, (list, tuple)) and len(ci) == 2 else [None, None])
    counts = g.violation_counts()
    total = _num(s.get("total_violations"))
    row["total_violations"] = int(total) if total is not None else (
        counts[0] if counts else None)
    with_v = _num(s.get("seeds_with_violation"))
    row["seeds_with_violation"] = int(with_v) if with_v is not None else (
        counts[1] if counts else None)
    slope = _num(s.get("loglog_slope_phase2"))
    row["slope"] = (slope if slope is not None
                    else statistics.phase2_slope(g.phase2_regret()))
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


def table_slope_if_different(g: Group) -> float | None:
    """The table's phase-2 log-log slope when it differs from summary.json's, else None.

    Both are :func:`safelsvi.analysis.statistics.phase2_slope` of the same regret, so
    they differ only when one file does not come from the other.  Not compared when the
    seeds' phase 2 starts at different episodes (``k_prime="auto"``: the table's common
    phase 2 is not summary.json's per-seed one).
    """
    slope = _num((g.summary or {}).get("loglog_slope_phase2"))
    phase = g.columns.get("phase")
    if slope is None or phase is None or not np.all(phase == phase[:1]):
        return None
    table = statistics.phase2_slope(g.phase2_regret())
    if table is None or math.isclose(table, slope, rel_tol=1e-9, abs_tol=1e-12):
        return None
    return table


def _guarantee_text(row: dict[str, Any]) -> str:
    if row["guarantee_void"] is None:
        return "unknown"
    if not row["guarantee_void"]:
        return "valid"
    return "void: " + "; ".join(row["guarantee_notes"]) if row["guarantee_notes"] else "void"


def evaluate_claims(source: str | Path | ResultsData,
                    provider: Provider | str | None = None) -> list[Claim]:
    """The provider's claims (default: the paper's, :mod:`safelsvi.studies.paper_report`),
    each evaluated from the numbers."""
    data = source if isinstance(source, ResultsData) else load_results(source, provider)
    reader = data.provider if provider is None else resolve(provider)
    return list(reader.claims(data)) if reader.claims is not None else []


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


def _figure_section(infos: Sequence[FigureInfo]) -> list[str]:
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


def claims_section(claims: Sequence[Claim]) -> list[str]:
    """A claims table (claim, overall verdict), then each claim's verdicts by scope."""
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
        counts = g.violation_counts()
        tv = _num(s.get("total_violations"))
        if counts and tv is not None and counts[0] != int(tv):
            problems.append(f"{label}: {counts[0]} violations in the table, {int(tv)} in "
                            f"summary.json")
        table_slope = table_slope_if_different(g)
        if table_slope is not None:
            problems.append(f"{label}: phase-2 log-log slope {table_slope:.6g} in the table, "
                            f"{s['loglog_slope_phase2']:.6g} in summary.json")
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
    return str(version.__version__)


def _read_index(fig_dir: Path) -> list[FigureInfo]:
    path = fig_dir / INDEX_FILE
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
        out.append(FigureInfo(e.get("name", "?"), e.get("title", "?"),
                                    e.get("caption", ""), png, svg,
                                    e.get("skipped") or (None if png else "file missing")))
    return out


def _figures_current(out: Path) -> bool:
    """Whether figures/index.json is newer than the table and the summary it was drawn from."""
    index = out / schema.FIGURES_DIR / INDEX_FILE
    if not index.exists():
        return False
    sources = [out / schema.TABLE_FILE, out / schema.SUMMARY_FILE]
    return all(index.stat().st_mtime_ns >= p.stat().st_mtime_ns for p in sources if p.exists())


def _tuning_section(out: Path) -> list[str]:
    """The section of a tuning study in ``OUT/tune`` (its tuning.md, links rebased)."""
    folder = out / schema.TUNE_DIR
    if not (folder / SELECTION_FILE).is_file():
        return []
    if (folder / TUNING_MD).is_file():  # as written by the study (and its caller)
        text = (folder / TUNING_MD).read_text(encoding="utf-8")
        return [*text.replace("](figures/", f"]({schema.TUNE_DIR}/figures/").splitlines(), ""]
    selection = json.loads((folder / SELECTION_FILE).read_text())
    figures = sorted((folder / "figures").glob("*.png"))
    return tuning_section(selection, figures, out)


def write_report(out_dir: str | Path, *, make_plots: bool | None = None,
                 provider: Provider | str | None = None) -> Path:
    """Write ``out_dir/report.md`` and return its path.

    Args:
        make_plots: True: draw the figures first (:func:`plots.render_figures`); False:
            embed those listed in ``figures/index.json``; None (default): reuse the figures
            when ``figures/index.json`` is newer than episodes.parquet and summary.json
            (e.g. just after ``make_figures``), else draw them.
        provider: what the directory is read against (its claims and sections, its
            figures and radii families): a :class:`~safelsvi.analysis.provider.Provider`,
            an entry point ``"module:NAME"``, ``"none"``, or None for the default (the
            paper's, :mod:`safelsvi.studies.paper_report`).
    """
    out = Path(out_dir)
    data = load_results(out, provider)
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
    if data.provider.sections is not None:
        lines += data.provider.sections(data, claims)
    lines += ["## Figures", "", f"Band of the regret figures: {BAND_DESCRIPTION}.", ""]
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
