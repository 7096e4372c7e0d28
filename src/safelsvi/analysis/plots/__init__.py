"""Figures of an experiment's results directory (see :mod:`safelsvi.analysis.schema`).

:func:`make_figures` reads the directory (:func:`safelsvi.analysis.data.load_results`)
and writes into ``OUT/figures/`` (PNG at 200 dpi and SVG each):

1. ``regret_<env>``          cumulative regret against episode, one curve per (algorithm,
                             setting): the mean over seeds with a 95% percentile-bootstrap
                             band over seeds; a dotted vertical line where phase 2 starts
                             (:mod:`~safelsvi.analysis.plots.regret`).
2. ``violations_<env>``      total constraint violations per (algorithm, setting), annotated
                             with the number of seeds that had a violation
                             (:mod:`~safelsvi.analysis.plots.safety`).
3. the provider's figures (:mod:`safelsvi.analysis.provider`; the paper's lane trace,
   ``lane_trace_<env>``, :mod:`safelsvi.studies.paper_report`).
4. ``safe_set_<env>``        the estimated safe set at s1 over the action grid at each
                             snapshot episode (one panel each, one row per setting): masked /
                             truly unsafe / truly safe but not yet estimated safe / estimated
                             safe, and a0 (:mod:`~safelsvi.analysis.plots.safety`).
5. ``regret_vs_bound_<env>`` measured cumulative regret beside Theorem 5.4's bound
                             (Theorem 5.1's for K' = 0) on log-log axes, with reference
                             slopes k^{1/2} and k (:mod:`~safelsvi.analysis.plots.regret`).

When an environment's safe algorithms ran under several *radii families* (settings that
differ in more than K'), the per-group figures are drawn once per family
(``regret_<env>__<family>``), each with the environment's unconstrained and baseline runs
as references, so that each axis holds one curve per K' as in the paper's Figure 3.

Each figure function skips with a logged reason (never an exception) when its data are
absent; the reasons are kept in ``figures/index.json`` with the captions, which
:func:`safelsvi.analysis.report.write_report` reads.

The band: at each episode, the mean over seeds and the 95% percentile-bootstrap interval
of :func:`safelsvi.analysis.statistics.bootstrap_mean_ci`, drawn exactly as
``summary.json``'s ``final_cumulative_regret_ci95`` is, so the band's last point is the
summary's interval.  It is evaluated at up to :data:`BAND_POINTS` episodes spread over the
run (first and last included).

Only numpy, pyarrow and matplotlib are used (no pandas); matplotlib is driven through its
object API with the Agg canvas, so importing this package changes no global backend.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

from safelsvi.analysis import schema
from safelsvi.analysis.data import ResultsData, load_results
from safelsvi.analysis.plots.common import (
    BAND_DESCRIPTION,
    INDEX_FILE,
    FigureFunction,
    FigureInfo,
    band_points,
)
from safelsvi.analysis.plots.regret import plot_cumulative_regret, plot_regret_vs_bound
from safelsvi.analysis.plots.safety import plot_safe_sets, plot_violations
from safelsvi.analysis.provider import Provider, resolve
from safelsvi.analysis.style import rc_params

__all__ = [
    "BAND_DESCRIPTION",
    "FIGURE_FUNCTIONS",
    "INDEX_FILE",
    "FigureInfo",
    "band_points",
    "figure_functions",
    "make_figures",
    "plot_cumulative_regret",
    "plot_regret_vs_bound",
    "plot_safe_sets",
    "plot_violations",
    "render_figures",
]

logger = logging.getLogger(__name__)

#: The generic figures, in the order they are drawn.
FIGURE_FUNCTIONS: tuple[FigureFunction, ...] = (
    plot_cumulative_regret,
    plot_violations,
    plot_safe_sets,
    plot_regret_vs_bound,
)


def figure_functions(provider: Provider) -> list[FigureFunction]:
    """:data:`FIGURE_FUNCTIONS` with the provider's figures each after the one it names."""
    out = list(FIGURE_FUNCTIONS)
    for after, function in provider.figures:
        names = [f.__name__ for f in out]
        out.insert(names.index(after) + 1 if after in names else len(out), function)
    return out


def render_figures(out_dir: str | Path, data: ResultsData | None = None,
                   provider: Provider | str | None = None) -> list[FigureInfo]:
    """Draw every figure; one :class:`FigureInfo` per figure, drawn or skipped.

    ``provider``: what the directory is read against (default: ``data``'s, else the
    default of :func:`safelsvi.analysis.provider.resolve`).  Also writes
    ``figures/index.json`` (file names, captions, skip reasons).
    """
    from matplotlib import rc_context

    out = Path(out_dir)
    data = data if data is not None else load_results(out, provider)
    reader = data.provider if provider is None else resolve(provider)
    fig_dir = out / schema.FIGURES_DIR
    infos: list[FigureInfo] = []
    with rc_context(rc_params()):
        for func in figure_functions(reader):
            try:
                infos.extend(func(data, fig_dir))
            except Exception as exc:  # one figure's failure must not take the others down
                logger.warning("figure %s failed: %s", func.__name__, exc, exc_info=True)
                infos.append(FigureInfo(func.__name__, func.__name__,
                                        skipped=f"failed: {type(exc).__name__}: {exc}"))
    fig_dir.mkdir(parents=True, exist_ok=True)
    (fig_dir / INDEX_FILE).write_text(
        json.dumps([i.to_json() for i in infos], indent=2, ensure_ascii=False) + "\n")
    return infos


def make_figures(out_dir: str | Path, provider: Provider | str | None = None) -> list[Path]:
    """Write the figures of ``out_dir`` into ``out_dir/figures`` (PNG at 200 dpi and SVG).

    Returns the paths written (PNG then SVG of each drawn figure); a figure whose data are
    absent is skipped with a logged reason (see ``figures/index.json``).
    """
    paths: list[Path] = []
    for info in render_figures(out_dir, provider=provider):
        if info.png is not None and info.svg is not None:
            paths += [info.png, info.svg]
    return paths
