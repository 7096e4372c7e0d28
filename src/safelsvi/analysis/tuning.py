"""The tuning study's section of a report, read from its ``selection.json``.

:mod:`safelsvi.studies.tune` runs a study and writes ``selection.json`` and ``tuning.md``
with :func:`tuning_section`; :mod:`safelsvi.analysis.report` reads them back.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

__all__ = ["SELECTION_FILE", "TUNING_MD", "tuning_section"]

SELECTION_FILE, TUNING_MD = "selection.json", "tuning.md"


def _g(x: Any) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    return f"{x:.3g}" if isinstance(x, float) else str(x)


def tuning_section(selection: Mapping[str, Any], figures: Sequence[Path] = (),
                   base: Path | None = None) -> list[str]:
    """The study as a Markdown section (the protocol, the selection, the sensitivity)."""
    keys = list(selection["grid"])
    lines = [f"## Tuning study `{selection['study']}`", "",
             "Declared before the trials ran (`study.json`): only the optimism multipliers "
             "are searched, never the safety side (beta_2, its scale or form, S, sigma, "
             "delta).", "",
             "* search space: " + "; ".join(
                 f"{k} in {{{', '.join(_g(v) for v in selection['grid'][k])}}}" for k in keys),
             f"* objective: {', '.join(selection['objective_kind'])} "
             f"(declared `{selection['objective']}`), last {selection['window']:.0%} of "
             f"phase 2, mean over the tuning seeds (regret is per episode and divided by "
             f"V*(s1); return enters with a minus sign), smaller is better",
             f"* rule: `{selection['rule']}`"
             + (" (the point with the smallest objective averaged over the configurations)"
                if selection["rule"] == "pooled" else ""),
             f"* tuning seeds {selection['tuning_seeds']}; evaluation seeds "
             f"{selection['evaluation_seeds'] or 'not declared'} (disjoint)",
             f"* {selection['trials']} trials, **{selection['total_violations']} violations** "
             f"in total ({selection['trials_with_void_guarantee']} trials with a void "
             f"guarantee)", ""]
    if selection.get("selected"):
        sel = ", ".join(f"{k} = {_g(v)}" for k, v in selection["selected"].items())
        lines += [f"Selected: **{sel}** (pooled objective "
                  f"{_g(selection['selected_pooled_objective'])}).", ""]
    lines += ["| configuration | best point | best | at the selected point | at the theory "
              "point |", "|---|---|---|---|---|"]
    for name, entry in selection["per_configuration"].items():
        best = ", ".join(f"{k}={_g(v)}" for k, v in entry["best"].items())
        lines.append(f"| {name} | {best} | {_g(entry['best_objective'])} | "
                     f"{_g(entry['selected_objective'])} | {_g(entry['theory_objective'])} |")
    lines.append("")
    for path in figures:
        if str(path).endswith(".png"):
            rel = path.relative_to(base) if base is not None else path
            lines += [f"![sensitivity]({rel.as_posix()})", ""]
    lines += ["Every grid point's mean objective and standard error per configuration is in "
              "`selection.json` (`points`), every trial in `trials.parquet`.", ""]
    return lines
