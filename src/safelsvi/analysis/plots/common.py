"""What every figure function shares: the drawn-or-skipped record, the legend labels, the
seed phrase and the phase-2 marker (the look itself is :mod:`safelsvi.analysis.style`)."""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from safelsvi.analysis.data import Group, ResultsData
from safelsvi.analysis.style import slug

__all__ = [
    "BAND_DESCRIPTION",
    "BAND_POINTS",
    "INDEX_FILE",
    "FigureFunction",
    "FigureInfo",
    "band_points",
    "legend_labels",
    "phase2_handle",
    "phase2_line",
    "seed_phrase",
    "skip",
]

logger = logging.getLogger(__name__)

#: How the bands of the regret figure are computed (also the report's wording).
BAND_DESCRIPTION = ("mean over seeds ± 95% percentile-bootstrap confidence interval of the "
                    "mean (seeds resampled with replacement)")
#: Episodes at which the bootstrap band is evaluated (at most).
BAND_POINTS = 400
#: The list of the figures drawn, with their captions and skip reasons, in figures/.
INDEX_FILE = "index.json"


@dataclass
class FigureInfo:
    """A drawn figure (``png``/``svg`` paths) or a skipped one (``skipped`` is the reason)."""

    name: str
    title: str
    caption: str = ""
    png: Path | None = None
    svg: Path | None = None
    skipped: str | None = None

    def to_json(self) -> dict[str, Any]:
        return {"name": self.name, "title": self.title, "caption": self.caption,
                "png": self.png.name if self.png else None,
                "svg": self.svg.name if self.svg else None, "skipped": self.skipped}


#: A figure function: draws its figures of a results directory into ``fig_dir``.
FigureFunction = Callable[[ResultsData, Path], list[FigureInfo]]


def band_points(n_episodes: int, points: int = BAND_POINTS) -> np.ndarray:
    """0-based episodes where the band is evaluated: all, or ``points`` spread evenly."""
    if n_episodes <= points:
        return np.arange(n_episodes)
    return np.unique(np.linspace(0, n_episodes - 1, points).round().astype(int))


def figure_sets(data: ResultsData, prefix: str, title: str
                ) -> Iterator[tuple[str, str, str, str, list[Group]]]:
    """The per-family figures of a kind: ``(env, where, name, title, groups)`` for each
    figure set of each environment (:meth:`ResultsData.figure_sets`), ``where`` the
    environment and the set ("Merge-v0, practical radii"), ``name`` the file stem
    ``prefix_<env>_<set>`` and ``title`` "``title`` on ``where``"."""
    for env in data.envs():
        for suffix, title_suffix, members in data.figure_sets(env):
            where = f"{env}{title_suffix}"
            yield env, where, f"{prefix}_{slug(env)}{suffix}", f"{title} on {where}", members


def per_family(data: ResultsData, fig_dir: Path, empty: tuple[str, str], prefix: str,
               title: str, draw: Callable[..., FigureInfo]) -> list[FigureInfo]:
    """The skeleton of every per-family figure: one figure per figure set of each
    environment (:func:`figure_sets`), drawn by ``draw(data, fig_dir, env, where, name,
    title, groups)`` (which returns the figure or a :func:`skip`); a directory without
    results gives the one skip ``empty`` = (name, title)."""
    if not data.groups:
        return [skip(*empty, "no results")]
    return [draw(data, fig_dir, env, where, name, full_title, members)
            for env, where, name, full_title, members in figure_sets(data, prefix, title)]


def skip(name: str, title: str, reason: str) -> FigureInfo:
    """A skipped figure, its reason logged."""
    logger.info("figure %s skipped: %s", name, reason)
    return FigureInfo(name, title, skipped=reason)


def seed_phrase(groups: Iterable[Group]) -> str:
    ns = sorted({g.n_seeds for g in groups})
    if len(ns) == 1:
        return f"n = {ns[0]} seed" + ("s" if ns[0] != 1 else "")
    return "n = " + ", ".join(str(n) for n in ns) + " seeds"


def legend_labels(groups: Sequence[Group]) -> dict[tuple[str, str, str], str]:
    """Legend labels, unique within the figure (the setting added where needed)."""
    base = {g.key: g.base_label() for g in groups}
    counts: dict[str, int] = {}
    for label in base.values():
        counts[label] = counts.get(label, 0) + 1
    return {g.key: (base[g.key] if counts[base[g.key]] == 1 else g.long_label())
            for g in groups}


def phase2_handle() -> Any:
    """The legend entry of :func:`phase2_line`'s dotted lines."""
    from matplotlib.lines import Line2D  # the plot extra, imported where figures are drawn

    return Line2D([], [], color="0.3", ls=":", lw=1.1, label="phase 2 starts")


def phase2_line(ax: Any, g: Group, colour: str | None = None) -> bool:
    """A dotted vertical line where the group's phase 2 starts (if it has a phase 1)."""
    start = g.phase2_start
    if g.is_safe_algorithm and start is not None and start > 0:
        ax.axvline(start + 0.5, color=colour or g.color, ls=":", lw=1.1, zorder=1)
        return True
    return False

