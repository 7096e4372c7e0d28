"""The look of every figure of the package: palette, sizes, rc parameters and the helpers
that make, save and name a figure (the results figures, the tuning maps, the diagnostics).

matplotlib is driven through its object API with the Agg canvas (:func:`new_figure`), so
no global backend is changed; matplotlib (the ``plot`` extra) is imported only inside the
helpers that need it.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

__all__ = [
    "COLUMN_WIDTH_IN",
    "DPI",
    "FULL_WIDTH_IN",
    "LINESTYLES",
    "REFERENCE_COLOURS",
    "SAFE_COLOURS",
    "STYLE",
    "legend_below",
    "new_figure",
    "rc_params",
    "save",
    "slug",
    "text_colour_on",
]

#: Okabe & Ito (2008) colour-blind-safe palette: the colours of the safe algorithms' K'
#: values, in increasing K'.
SAFE_COLOURS = ("#0072B2", "#009E73", "#CC79A7", "#E69F00", "#56B4E9", "#882255")
#: Colours of the reference algorithms (vermillion: the unconstrained one).
REFERENCE_COLOURS = {"lsvi-ucb": "#D55E00", "safe-baseline": "#000000"}
LINESTYLES: dict[str, Any] = {"ncs-lsvi": "-", "slucb-qvi": (0, (6, 1.5)), "lsvi-ucb": "--",
                              "safe-baseline": (0, (5, 2, 1, 2))}

COLUMN_WIDTH_IN = 3.3
FULL_WIDTH_IN = 6.9
DPI = 200

STYLE: dict[str, Any] = {
    "font.size": 9,
    "axes.labelsize": 9,
    "axes.titlesize": 9,
    "figure.titlesize": 9,
    "figure.labelsize": 9,
    "xtick.labelsize": 9,
    "ytick.labelsize": 9,
    "legend.fontsize": 9,
    "legend.title_fontsize": 9,
    "legend.frameon": False,
    "legend.handlelength": 1.8,
    "legend.borderaxespad": 0.3,
    "legend.columnspacing": 1.0,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "axes.linewidth": 0.8,
    "xtick.major.width": 0.8,
    "ytick.major.width": 0.8,
    "lines.linewidth": 1.3,
    "mathtext.fontset": "dejavusans",
    "savefig.dpi": DPI,
    "svg.hashsalt": "safelsvi",  # deterministic ids in the SVG files
}


def rc_params() -> dict[str, Any]:
    """:data:`STYLE` with the safe colours as the colour cycle (for ``rc_context``)."""
    from cycler import cycler

    return {**STYLE, "axes.prop_cycle": cycler(color=list(SAFE_COLOURS))}


def new_figure(width: float, height: float) -> Any:
    """A constrained-layout Figure on its own Agg canvas (no pyplot state)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def save(fig: Any, fig_dir: Path, name: str) -> tuple[Path, Path]:
    """Write ``fig_dir/name.png`` (at :data:`DPI`) and ``.svg``, without dates or versions."""
    fig_dir.mkdir(parents=True, exist_ok=True)
    png, svg = fig_dir / f"{name}.png", fig_dir / f"{name}.svg"
    fig.savefig(png, dpi=DPI, metadata={"Software": None})
    fig.savefig(svg, metadata={"Date": None, "Creator": None})
    return png, svg


def slug(text: str) -> str:
    """``text`` as a file-name part (runs of other characters become ``_``)."""
    return re.sub(r"[^A-Za-z0-9._=-]+", "_", text).strip("_") or "x"


def legend_below(fig: Any, handles: list[Any], title: str | None = None,
                 max_chars_two_columns: int = 17) -> None:
    """One legend under the axes: two columns when every label is short, else one."""
    longest = max((len(h.get_label()) for h in handles), default=0)
    two = longest <= max_chars_two_columns and len(handles) > 2
    fig.legend(handles=handles, loc="outside lower center", ncols=2 if two else 1,
               title=title, alignment="left")


def text_colour_on(colour: str) -> str:
    """Black or white, whichever reads better on ``colour`` (relative luminance)."""
    from matplotlib.colors import to_rgb

    r, g, b = to_rgb(colour)
    return "black" if 0.2126 * r + 0.7152 * g + 0.0722 * b > 0.45 else "white"
