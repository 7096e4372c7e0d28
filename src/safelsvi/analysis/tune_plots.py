"""Sensitivity maps of a tuning study: the objective over (beta_1_scale, nu_scale).

One heatmap per configuration (log axes of the grid's multipliers), each cell the mean
objective over the tuning seeds, written in the cell with the cell's violation count when
it is not 0; the selected point is marked with a star, the theory point (both multipliers
1) with a circle.  Needs matplotlib (the ``plot`` extra).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from safelsvi.analysis.style import new_figure, rc_params, save, slug

__all__ = ["plot_sensitivity"]


def _axes_keys(grid: Mapping[str, Any]) -> tuple[str, str | None]:
    keys = list(grid)
    if "beta_1_scale" in keys and "nu_scale" in keys:
        return "nu_scale", "beta_1_scale"
    return keys[0], (keys[1] if len(keys) > 1 else None)


_MARKS = {"selected": ("#D50000", "-", 3.0), "best": ("white", "--", 2.0),
          "theory": ("black", ":", 2.0)}


def _mark(ax: Any, axes: tuple[list, list, str, str | None, dict[str, Any]],
          point: Mapping[str, Any], kind: str, label: str, inset: float) -> None:
    """Outline the cell of ``point`` (if it is on the drawn slice of the grid)."""
    from matplotlib.patches import Rectangle

    xs, ys, x_key, y_key, fixed = axes
    if any(point.get(k) != v for k, v in fixed.items()):
        return
    if point.get(x_key) not in xs or (y_key and point.get(y_key) not in ys):
        return
    j = xs.index(point[x_key])
    i = ys.index(point[y_key]) if y_key else 0
    colour, style, width = _MARKS[kind]
    ax.add_patch(Rectangle((j - 0.5 + inset, i - 0.5 + inset), 1 - 2 * inset, 1 - 2 * inset,
                           fill=False, edgecolor=colour, linestyle=style, linewidth=width,
                           label=label, zorder=3))


def plot_sensitivity(study: Any, selection: Mapping[str, Any], fig_dir: Path) -> list[Path]:
    """One PNG and SVG heatmap per configuration; returns the paths written."""
    import matplotlib as mpl

    x_key, y_key = _axes_keys(selection["grid"])
    xs = list(selection["grid"][x_key])
    ys = list(selection["grid"][y_key]) if y_key else [None]
    other = [k for k in selection["grid"] if k not in (x_key, y_key)]
    written: list[Path] = []
    selected = selection.get("selected") or {}
    kind = ", ".join(selection["objective_kind"])
    with mpl.rc_context(rc_params()):
        for name, entries in selection["points"].items():
            best = selection["per_configuration"][name]["best"]
            fixed = {k: (selected or best)[k] for k in other}
            grid = np.full((len(ys), len(xs)), np.nan)
            viol = np.zeros((len(ys), len(xs)), dtype=int)
            for e in entries:
                if any(e[k] != fixed[k] for k in other):
                    continue
                i = ys.index(e[y_key]) if y_key else 0
                j = xs.index(e[x_key])
                grid[i, j], viol[i, j] = e["mean"], e["violations"]
            fig = new_figure(max(5.0, 1.6 + 0.9 * len(xs)), max(3.6, 1.8 + 0.6 * len(ys)))
            ax = fig.add_subplot(1, 1, 1)
            image = ax.imshow(grid, origin="lower", aspect="auto", cmap="viridis_r")
            cbar = fig.colorbar(image, ax=ax)
            cbar.set_label(f"objective ({kind}), lower is better")
            finite = grid[np.isfinite(grid)]
            mid = float(np.median(finite)) if finite.size else 0.0
            for i in range(len(ys)):
                for j in range(len(xs)):
                    if not math.isfinite(grid[i, j]):
                        continue
                    text = f"{grid[i, j]:.3g}" + (f"\n{viol[i, j]} viol." if viol[i, j] else "")
                    ax.text(j, i, text, ha="center", va="center", fontsize=7,
                            color="white" if grid[i, j] > mid else "black")

            axes = (xs, ys, x_key, y_key, fixed)
            if selected:
                _mark(ax, axes, selected, "selected", "selected (pooled rule)", 0.04)
            _mark(ax, axes, best, "best", "best for this configuration", 0.12)
            _mark(ax, axes, {"beta_1_scale": 1.0, "nu_scale": 1.0, **fixed}, "theory",
                  "theory (both multipliers 1)", 0.12)
            ax.set_xticks(range(len(xs)), [f"{v:.3g}" for v in xs])
            ax.set_xlabel(f"{x_key} (multiplier of 2/tau)" if x_key == "nu_scale" else x_key)
            if y_key:
                ax.set_yticks(range(len(ys)), [f"{v:.3g}" for v in ys])
                ax.set_ylabel(f"{y_key} (multiplier of Thm 5.4's beta_1)"
                              if y_key == "beta_1_scale" else y_key)
            else:
                ax.set_yticks([])
            seeds = len(selection["tuning_seeds"])
            ax.set_title(f"{name}: mean over {seeds} tuning seeds"
                         + (f" ({', '.join(f'{k}={v:g}' for k, v in fixed.items())})"
                            if fixed else ""), fontsize=9)
            legend = ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=3,
                               fontsize=7, frameon=True, facecolor="#BBBBBB")
            legend.get_frame().set_linewidth(0)
            png, svg = save(fig, fig_dir, f"tune_{slug(name)}")
            written += [png, svg]
    return written
