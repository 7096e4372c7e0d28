"""The regret figures: cumulative regret with its bootstrap band (``regret_<env>``) and the
measured regret beside the theorems' bounds (``regret_vs_bound_<env>``)."""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

import numpy as np

from safelsvi import theory
from safelsvi.analysis.data import Group, ResultsData, finite
from safelsvi.analysis.plots.common import (
    FigureInfo,
    band_points,
    legend_labels,
    per_family,
    phase2_handle,
    phase2_line,
    seed_phrase,
    skip,
)
from safelsvi.analysis.statistics import bootstrap_mean_ci
from safelsvi.analysis.style import (
    COLUMN_WIDTH_IN,
    LINESTYLES,
    legend_below,
    new_figure,
    save,
    slug,
)

__all__ = ["bound_inputs", "plot_cumulative_regret", "plot_regret_vs_bound",
           "regret_bound_curve"]

logger = logging.getLogger(__name__)


def plot_cumulative_regret(data: ResultsData, fig_dir: Path) -> list[FigureInfo]:
    """Cumulative regret vs episode, mean ± 95% bootstrap CI over seeds, per env/family."""
    return per_family(data, fig_dir, ("regret", "Cumulative regret"), "regret",
                      "Cumulative regret", _draw_cumulative_regret)


def _draw_cumulative_regret(data: ResultsData, fig_dir: Path, env: str, where: str, name: str,
                            title: str, members: list[Group]) -> FigureInfo:
    from matplotlib.patches import Patch

    groups = [g for g in members if "cumulative_regret" in g.columns
              and np.isfinite(g.columns["cumulative_regret"]).any()]
    if not groups:
        return skip(name, title, "no cumulative_regret in episodes.parquet"
                    if not data.has_table else f"no finite regret for {env}")
    labels = legend_labels(groups)
    longest = max(len(v) for v in labels.values())
    rows = math.ceil((len(groups) + 2) / (2 if longest <= 17 else 1))
    fig = new_figure(COLUMN_WIDTH_IN, 2.55 + 0.19 * rows)
    ax = fig.add_subplot()
    handles, any_band, any_phase = [], False, False
    for g in groups:
        values = g.columns["cumulative_regret"]
        x = np.arange(1, values.shape[1] + 1)
        (line,) = ax.plot(x, values.mean(axis=0), color=g.color,
                          ls=LINESTYLES.get(g.algorithm, "-"), label=labels[g.key],
                          zorder=3)
        handles.append(line)
        if g.n_seeds >= 2:
            at = band_points(values.shape[1])
            _, low, high = bootstrap_mean_ci(values[:, at], *g.bootstrap_params)
            ax.fill_between(at + 1, low, high, color=g.color, alpha=0.22, lw=0,
                            zorder=2)
            any_band = True
        any_phase |= phase2_line(ax, g)
    ax.set_xlabel("episode k")
    ax.set_ylabel("cumulative regret\n(return units)")
    ax.set_xlim(0, max(g.n_episodes for g in groups) + 1)
    ax.set_ylim(bottom=0)
    if any_band:
        handles.append(Patch(color="0.55", alpha=0.4, lw=0, label="95% bootstrap CI"))
    if any_phase:
        handles.append(phase2_handle())
    band = "mean ± 95% bootstrap CI" if any_band else "mean"
    legend_below(fig, handles, title=f"{band} over {seed_phrase(groups)}")
    png, svg = save(fig, fig_dir, name)
    caption = (f"Cumulative regret against episode on {where}, one curve per "
               f"algorithm and setting: line = mean over seeds; shaded band = 95% "
               f"percentile-bootstrap confidence interval of that mean over "
               f"{seed_phrase(groups)} (seeds resampled with replacement, at each "
               f"episode; its right end is summary.json's interval)."
               + (" Dotted vertical lines: first episode of phase 2 (after the K′ "
                  "pure-exploration episodes), in the colour of its curve."
                  if any_phase else ""))
    return FigureInfo(name, title, caption, png, svg)


def bound_inputs(g: Group) -> tuple[dict[str, Any] | None, str]:
    """Theorem 5.4 / 5.1 arguments from the group's first run config.

    beta_1, tau, lam, delta, beta_2 (``beta_2_paper_formula``: the Section 4 formula for
    the planned K), d (``feature_dim``), H (``horizon``) and the feature bound L
    (``feature_bound``), as the agent recorded them.  Returns (None, reason) when one is
    missing.
    """
    if not g.runs:
        return None, "no run config"
    cfg = g.config
    values = {"d": cfg.get("feature_dim"), "H": cfg.get("horizon"), "lam": cfg.get("lam"),
              "delta": cfg.get("delta"), "tau": cfg.get("tau"), "beta_1": cfg.get("beta_1")}
    missing = [k for k, v in values.items() if finite(v) is None]
    if missing:
        return None, f"the run config lacks {', '.join(missing)}"
    beta_2 = finite(cfg.get("beta_2_paper_formula"))
    feature_bound = finite(cfg.get("feature_bound"))
    if beta_2 is None:
        return None, "the run config lacks beta_2"
    if feature_bound is None:
        return None, "the run config lacks feature_bound"
    return {"d": int(values["d"]), "horizon": int(values["H"]), "lam": float(values["lam"]),
            "delta": float(values["delta"]), "tau": float(values["tau"]),
            "beta_1": float(values["beta_1"]), "beta_2": beta_2, "feature_bound": feature_bound,
            "beta_2_source": "Section 4 formula", "feature_bound_source": "recorded"}, ""


def regret_bound_curve(g: Group, inputs: dict[str, Any], ks: np.ndarray) -> np.ndarray:
    """Theorem 5.4's bound (Theorem 5.1's when K' = 0) at each number of episodes in ``ks``."""
    kp = g.k_prime or 0
    common = {"horizon": inputs["horizon"], "d": inputs["d"], "delta": inputs["delta"],
              "beta_1": inputs["beta_1"], "beta_2": inputs["beta_2"], "tau": inputs["tau"],
              "lam": inputs["lam"], "feature_bound": inputs["feature_bound"]}
    if kp == 0:
        return np.array([theory.regret_bound_star_convex(int(k), **common) for k in ks])
    return np.array([theory.regret_bound_local_point(int(k), kp, **common) for k in ks])


def plot_regret_vs_bound(data: ResultsData, fig_dir: Path) -> list[FigureInfo]:
    """Measured cumulative regret and Theorem 5.4's bound on log-log axes."""
    from matplotlib.lines import Line2D

    out = []
    if not data.groups:
        return [skip("regret_vs_bound", "Regret against the bound", "no results")]
    for env in data.envs():
        sets = data.figure_sets(env)
        if not any(g.is_safe_algorithm for _, _, gs in sets for g in gs):
            out.append(skip(f"regret_vs_bound_{slug(env)}", f"Regret against Theorem 5.4 on "
                             f"{env}", "no NCS-LSVI / SLUCB-QVI runs"))
            continue
        for suffix, title_suffix, members in sets:
            name = f"regret_vs_bound_{slug(env)}{suffix}"
            title = f"Regret against Theorem 5.4 on {env}{title_suffix}"
            cands = [g for g in members if g.is_safe_algorithm
                     and "cumulative_regret" in g.columns
                     and not np.all(np.isnan(g.columns["cumulative_regret"]))]
            if not cands:
                out.append(skip(name, title, "no NCS-LSVI / SLUCB-QVI regret in the table "
                                             "(none without V*)"))
                continue
            drawn, reasons = [], []
            for g in cands:
                inputs, why = bound_inputs(g)
                if inputs is None:
                    reasons.append(f"{g.base_label()}: {why}")
                    logger.info("bound for %s on %s skipped: %s", g.base_label(), env, why)
                else:
                    drawn.append((g, inputs))
            if not drawn:
                out.append(skip(name, title, "; ".join(reasons)))
                continue
            labels = legend_labels([g for g, _ in drawn])
            fig = new_figure(COLUMN_WIDTH_IN, 2.6 + 0.19 * math.ceil((len(drawn) + 4) / 2))
            ax = fig.add_subplot()
            handles = []
            k_end, r_end = 1, 1.0
            for g, inputs in drawn:
                mean = np.nanmean(g.columns["cumulative_regret"], axis=0)
                x = np.arange(1, len(mean) + 1)
                keep = mean > 0
                (line,) = ax.plot(x[keep], mean[keep], color=g.color, label=labels[g.key],
                                  zorder=3)
                handles.append(line)
                ks = np.unique(np.geomspace(1, len(mean), 160).round().astype(int))
                ax.plot(ks, regret_bound_curve(g, inputs, ks), color=g.color, ls="--",
                        lw=1.1, zorder=2)
                if len(mean) >= k_end and mean[-1] > 0:
                    k_end, r_end = len(mean), float(mean[-1])
            ref_x = np.geomspace(1, k_end, 50)
            ax.plot(ref_x, r_end * np.sqrt(ref_x / k_end), color="0.45", ls="-.", lw=0.9)
            ax.plot(ref_x, r_end * (ref_x / k_end), color="0.45", ls=":", lw=0.9)
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_xlabel("episode k")
            ax.set_ylabel("cumulative regret\n(return units)")
            n_star = sum((g.k_prime or 0) == 0 for g, _ in drawn)
            only_star = n_star == len(drawn)
            any_star = 0 < n_star < len(drawn)
            handles += [
                Line2D([], [], color="0.2", lw=1.3, label="measured"),
                Line2D([], [], color="0.2", ls="--", lw=1.1,
                       label=("Thm 5.1 bound" if only_star else "Thm 5.4 bound")
                       + ("*" if any_star else "")),
                Line2D([], [], color="0.45", ls="-.", lw=0.9, label="∝ k$^{1/2}$"),
                Line2D([], [], color="0.45", ls=":", lw=0.9, label="∝ k"),
            ]
            legend_title = f"measured: mean over {seed_phrase(cands)}"
            if any_star:
                legend_title += "\n*Theorem 5.1 for K′ = 0"
            legend_below(fig, handles, title=legend_title)
            png, svg = save(fig, fig_dir, name)
            i0 = drawn[0][1]
            caption = (f"Measured cumulative regret (solid, mean over seeds) beside the regret "
                       f"bound of Theorem 5.4 (dashed; Theorem 5.1 for K′ = 0) against the "
                       f"number of episodes k, log-log axes, on {env}{title_suffix}. The bound "
                       f"is evaluated at each k with the run's K′ and its recorded β₁, β₂ "
                       f"({i0['beta_2_source']}), τ, λ and δ, with d = {i0['d']}, "
                       f"H = {i0['horizon']} and L = {i0['feature_bound']:.3g} "
                       f"({i0['feature_bound_source']}); the radii are those set for the "
                       f"run's planned number of episodes. Grey: reference slopes k^1/2 and k "
                       f"through the last measured point.")
            if n_star and not data.is_star_convex(env):
                caption += (f" Theorem 5.1 assumes star-convex feature sets (Assumption 3.1), "
                            f"which {env} does not declare: its curve is for comparison only.")
            if reasons:
                caption += " Not drawn: " + "; ".join(reasons) + "."
            out.append(FigureInfo(name, title, caption, png, svg))
    return out


