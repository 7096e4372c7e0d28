"""The safety figures: constraint violations per group (``violations_<env>``) and the
estimated safe set at s1 over the action grid (``safe_set_<env>``).

The words for an environment's actions, its action mask and its constraint come from the
environment's ``metadata`` (:class:`safelsvi.envs.SafeLinearEnv`)."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from safelsvi.analysis.data import Group, ResultsData
from safelsvi.analysis.plots.common import FigureInfo, legend_labels, per_family, skip
from safelsvi.analysis.style import (
    COLUMN_WIDTH_IN,
    FULL_WIDTH_IN,
    legend_below,
    new_figure,
    save,
    slug,
    text_colour_on,
)
from safelsvi.envs import SafeLinearEnv

__all__ = ["SAFE_SET_CATEGORIES", "plot_safe_sets", "plot_violations", "safe_set_categories"]

logger = logging.getLogger(__name__)


def plot_violations(data: ResultsData, fig_dir: Path) -> list[FigureInfo]:
    """Horizontal bars of total violations per (algorithm, setting), one figure per env."""
    out = []
    if not data.groups:
        return [skip("violations", "Constraint violations", "no results")]
    for env in data.envs():
        name, title = f"violations_{slug(env)}", f"Constraint violations on {env}"
        rows = [(g, c) for g in data.groups_of(env) if (c := g.violation_counts()) is not None]
        if not rows:
            out.append(skip(name, title, "no violation counts (no table, no summary)"))
            continue
        by_key = legend_labels([g for g, _ in rows])
        labels = [by_key[g.key] for g, _ in rows]
        width = min(FULL_WIDTH_IN, max(COLUMN_WIDTH_IN, 2.0 + 0.07 * max(map(len, labels))))
        fig = new_figure(width, 0.75 + 0.3 * len(rows))
        ax = fig.add_subplot()
        y = np.arange(len(rows))[::-1]
        totals = np.array([c[0] for _, c in rows], dtype=float)
        ax.barh(y, totals, color=[g.color for g, _ in rows], height=0.6, zorder=2)
        xmax = max(1.0, float(totals.max()))
        for yi, (g, (total, with_v, n)) in zip(y, rows, strict=True):
            text = f"{total} ({with_v}/{n} seeds)"
            if total > 0.6 * xmax:  # a long bar holds its annotation
                ax.text(total - 0.03 * xmax, yi, text, va="center", ha="right", fontsize=9,
                        color=text_colour_on(g.color))
            else:
                ax.text(total + 0.03 * xmax, yi, text, va="center", ha="left", fontsize=9)
        ax.set_yticks(y, labels)
        ax.set_xlim(0, xmax * 1.02)
        ax.set_ylim(-0.6, len(rows) - 0.4)
        ax.set_xlabel("violating steps")
        ax.tick_params(axis="y", length=0)
        ax.spines["left"].set_visible(False)
        png, svg = save(fig, fig_dir, name)
        caption = (f"Total constraint violations on {env} (steps whose true constraint value "
                   f"broke a bound, summed over all episodes and seeds) per algorithm and "
                   f"setting; the annotation gives the total and how many seeds had at least "
                   f"one violation.")
        out.append(FigureInfo(name, title, caption, png, svg))
    return out


SAFE_SET_CATEGORIES = (
    # key, legend label (the mask's: the environment's metadata), colour, marker
    ("masked", "", "#BBBBBB", "s"),
    ("unsafe", "truly unsafe", "#D55E00", "s"),
    ("safe_unknown", "truly safe, not yet estimated safe", "#56B4E9", "s"),
    ("estimated", "estimated safe", "#009E73", "s"),
    ("estimated_unsafe", "estimated safe but truly unsafe", "#000000", "X"),
)


def safe_set_categories(snap: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Disjoint categories of the grid points of one snapshot."""
    masked = np.asarray(snap["masked"], dtype=bool)
    truly = np.asarray(snap["truly_safe"], dtype=bool)
    est = np.asarray(snap["estimated"], dtype=bool) & ~masked
    return {"masked": masked, "unsafe": ~masked & ~truly & ~est,
            "safe_unknown": ~masked & truly & ~est, "estimated": est & truly,
            "estimated_unsafe": est & ~truly}


def _words(problem: Any) -> dict[str, Any]:
    """The environment's figure words (its ``metadata``; the base class's by default)."""
    return {**SafeLinearEnv.metadata, **(getattr(problem, "metadata", None) or {})}


def _a0(data: ResultsData, env: str, g: Group) -> np.ndarray | None:
    problem = data.problem(env, g.env_kwargs)
    if problem is None or not hasattr(problem, "safe_action"):
        return None
    try:
        start = getattr(problem, "start_state", None)
        if start is None:
            start = problem.reset(seed=0)[0]
        a0 = np.asarray(problem.safe_action(start, 0), dtype=float).reshape(-1)
    except Exception as exc:
        logger.info("a0 of %s unavailable: %s", env, exc)
        return None
    return a0 if a0.shape == (2,) else None


def plot_safe_sets(data: ResultsData, fig_dir: Path) -> list[FigureInfo]:
    """Estimated safe set at s1 over the action grid, one panel per snapshot episode."""
    return per_family(data, fig_dir, ("safe_set", "Estimated safe sets"), "safe_set",
                      "Estimated safe set at s1", _draw_safe_sets)


def _draw_safe_sets(data: ResultsData, fig_dir: Path, env: str, where: str, name: str,
                    title: str, members: list[Group]) -> FigureInfo:
    from matplotlib.lines import Line2D

    rows = []
    for g in members:
        if not g.is_safe_algorithm:
            continue
        for run in g.runs:  # the lowest seed with 2-D snapshots
            snaps = run.snapshots()
            if snaps and all(np.asarray(s["actions"]).ndim == 2
                             and np.asarray(s["actions"]).shape[1] == 2
                             for s in snaps.values()):
                rows.append((g, run, snaps))
                break
    if not rows:
        return skip(name, title, "no safe-set snapshots (runs/*.npz) of NCS-LSVI "
                                  "or SLUCB-QVI over a 2-D action grid")
    a0 = _a0(data, env, rows[0][0])
    words = _words(data.problem(env, rows[0][0].env_kwargs))
    x_axis, y_axis, symbols = words["action_axes"]
    mask_label, mask_text = words["mask"]
    labels = legend_labels([g for g, _, _ in rows])
    ncols = max(len(s) for _, _, s in rows)
    nrows = len(rows)
    width = min(FULL_WIDTH_IN, (1.2 if ncols > 1 else 2.0) * ncols + 0.95)
    panel = (width - 0.95) / ncols  # square panels; 0.95 in for the row labels
    legend_rows = len(SAFE_SET_CATEGORIES) + 1 if width <= 5 else 3
    fig = new_figure(width, nrows * (panel + 0.42) + 0.55 + 0.2 * legend_rows)
    axes = fig.subplots(nrows, ncols, squeeze=False, sharex=True, sharey=True)
    present: set[str] = set()
    for r, (g, _run, snaps) in enumerate(rows):
        items = list(snaps.items())
        for c in range(ncols):
            ax = axes[r, c]
            if c >= len(items):
                ax.set_visible(False)
                continue
            ep, snap = items[c]
            acts = np.asarray(snap["actions"], dtype=float)
            cats = safe_set_categories(snap)
            nx = max(2, len(np.unique(np.round(acts[:, 0], 9))))
            size = (0.78 * 72 * panel / nx) ** 2 * 0.75
            for key, _label, colour, marker in SAFE_SET_CATEGORIES:
                sel = cats[key]
                if sel.any():
                    present.add(key)
                    ax.scatter(acts[sel, 0], acts[sel, 1], c=colour, marker=marker,
                               s=size * (1.3 if marker == "X" else 1.0), lw=0,
                               zorder=3 if marker == "X" else 2)
            if a0 is not None:
                ax.scatter([a0[0]], [a0[1]], marker="*", s=70, c="k", zorder=4,
                           edgecolors="white", linewidths=0.5)
            n_est = int(cats["estimated"].sum() + cats["estimated_unsafe"].sum())
            ax.set_title(f"after {ep} episodes\n{n_est} estimated safe", pad=2)
            ax.set_box_aspect(1)
            lim = float(np.abs(acts).max()) * 1.08 or 1.0
            ax.set_xlim(-lim, lim)
            ax.set_ylim(-lim, lim)
            ax.spines[["top", "right"]].set_visible(True)
            if c == 0:
                ax.set_ylabel(f"{labels[g.key]}\n{y_axis}")
    for c in range(ncols):  # x label and tick labels under the lowest panel of each column
        visible = [r for r in range(nrows) if axes[r, c].get_visible()]
        if visible:
            axes[visible[-1], c].tick_params(labelbottom=True)
            axes[visible[-1], c].set_xlabel(x_axis)
    handles = [Line2D([], [], ls="", marker=m, color=col, markersize=7,
                      label=label or mask_label)
               for key, label, col, m in SAFE_SET_CATEGORIES if key in present]
    if a0 is not None:
        handles.append(Line2D([], [], ls="", marker="*", color="k", markersize=9,
                              label="safe action a₀(s₁)"))
    legend_below(fig, handles, max_chars_two_columns=40 if width > 5 else 0)
    png, svg = save(fig, fig_dir, name)
    which = "; ".join(f"{labels[g.key]}: run {run.run_id}" for g, run, _ in rows)
    caption = (f"Estimated safe set at the start state s₁ over the action grid "
               f"{symbols} on {where}, captured before the episode in "
               f"each panel's title (after that many episodes of data); one run per row "
               f"({which}). Grey: {mask_text}; vermillion: truly "
               f"unsafe ({words['constraint']} would break); light blue: truly safe, not "
               f"yet estimated safe; green: in the estimated safe set; black ×: "
               f"estimated safe but truly unsafe (the safety event says none); star: "
               f"the safe action a₀(s₁).")
    return FigureInfo(name, title, caption, png, svg)


