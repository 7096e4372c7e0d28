"""A benchmark where the theorems apply: a family of exact linear MDPs, split into tuning
and evaluation instances before any number was seen.

``python -m safelsvi.studies.linear_benchmark --out DIR [--quick] [--split evaluation]
[--geometry local-point|star]``

Every instance is a ``LinearMDP-v0`` (:class:`safelsvi.envs.linear_mdp.LinearMDPEnv`): a
linear MDP for its features exactly (Assumption 2.1), with a hard linear constraint and a
known safe action, of one of the two geometries of Section 3 -- ``local-point``
(Assumption 3.2, not star-convex: NCS-LSVI's setting, Theorem 5.4) and ``star``
(Assumption 3.1: SLUCB-QVI's, Theorem 5.1).  The family crosses

* the geometry, ``GEOMETRIES``;
* the feature dimension d in ``DIMENSIONS`` = (6, 10, 16), with ``N_ACTIONS`` candidate
  actions per state (20, 50, 100);
* the horizon H in ``HORIZONS`` = (3, 5);
* the instance seed: ``TUNING_INSTANCE_SEEDS`` for instances that a tuning study may see,
  ``EVALUATION_INSTANCE_SEEDS`` for instances that no selection ever sees (a new instance
  seed is a new problem: its features, rewards, transitions and constraint are drawn
  anew).  Both are disjoint from the seed 0 of ``LinearMDP-v0``'s default instance, on
  which the ``practical`` preset's multipliers were checked.

The algorithms run with the library's defaults, nothing set but K' and the update schedule
(the paper's 2^k schedule), so with the ``linear-expansion`` preset, the default of a
problem that declares itself a linear MDP with finite states and sphere steps
(:func:`safelsvi.agents.presets.default_preset`; ``--preset linear`` or ``--preset
practical`` gives another one): NCS-LSVI with
K' = ``K_PRIME`` on both geometries and SLUCB-QVI (K' = 0) on the star-convex one.  The
learning seeds are ``EVALUATION_SEEDS`` (0..9), the evaluation seeds of the library,
disjoint from the tuning seeds.

The output is an ordinary results directory (``safelsvi plot DIR`` redraws it), plus
``benchmark.md`` (per instance and algorithm: V*, the tail regret per episode as a
fraction of V*, the tail's verdict of :func:`safelsvi.analysis.statistics.classify_tail`
and the violations) and ``figures/benchmark_regret.png`` (per-episode and cumulative
regret on log-log axes beside the theorems' sqrt(K) rate, and the cumulative violations).
"""

from __future__ import annotations

import itertools
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from safelsvi.agents.presets import LINEAR_MDP_PRESET
from safelsvi.analysis import statistics
from safelsvi.analysis.style import FULL_WIDTH_IN, new_figure, save
from safelsvi.running.runner import run_experiment
from safelsvi.running.spec import ExperimentSpec, RunSpec
from safelsvi.studies.common import study_parser, write_page

__all__ = [
    "DIMENSIONS",
    "EVALUATION_INSTANCE_SEEDS",
    "EVALUATION_SEEDS",
    "GEOMETRIES",
    "HORIZONS",
    "K_PRIME",
    "N_ACTIONS",
    "TUNING_INSTANCE_SEEDS",
    "Instance",
    "benchmark_spec",
    "instances",
    "main",
    "write_benchmark",
]

GEOMETRIES = ("local-point", "star")
DIMENSIONS = (6, 10, 16)
#: candidate actions per state for each d
N_ACTIONS = {6: 20, 10: 50, 16: 100}
HORIZONS = (3, 5)
#: instances a tuning study may see, and instances no selection ever sees
TUNING_INSTANCE_SEEDS = (101, 102)
EVALUATION_INSTANCE_SEEDS = (201, 202, 203)
#: learning seeds of the evaluation (disjoint from presets.TUNING_SEEDS)
EVALUATION_SEEDS = tuple(range(10))
#: K' of NCS-LSVI on this family
K_PRIME = 100
EPISODES, QUICK_EPISODES = 10_000, 2_000
SCHEDULE = "doubling"


@dataclass(frozen=True)
class Instance:
    """One problem of the family."""

    geometry: str
    d: int
    horizon: int
    seed: int

    @property
    def env_kwargs(self) -> dict[str, Any]:
        return {"geometry": self.geometry, "d": self.d, "horizon": self.horizon,
                "n_actions": N_ACTIONS[self.d], "seed": self.seed}

    @property
    def name(self) -> str:
        return f"{self.geometry} d={self.d} H={self.horizon} seed={self.seed}"


def instances(split: str = "evaluation", quick: bool = False,
              geometries: tuple[str, ...] = GEOMETRIES) -> list[Instance]:
    """The instances of a split (``"tuning"`` or ``"evaluation"``) of the given
    ``geometries``; ``quick``: d = 6 and d = 10 with H = 3, the first instance seed of the
    split."""
    if split not in ("tuning", "evaluation"):
        raise ValueError(f"split must be 'tuning' or 'evaluation', got {split!r}")
    unknown = [g for g in geometries if g not in GEOMETRIES]
    if unknown or not geometries:
        raise ValueError(f"geometries must be among {GEOMETRIES}, got {tuple(geometries)!r}")
    seeds = TUNING_INSTANCE_SEEDS if split == "tuning" else EVALUATION_INSTANCE_SEEDS
    dims, horizons = ((6, 10), (3,)) if quick else (DIMENSIONS, HORIZONS)
    return [Instance(g, d, h, s) for g in GEOMETRIES if g in geometries for d in dims
            for h in horizons for s in (seeds[:1] if quick else seeds)]


def _algorithms(geometry: str) -> list[tuple[str, dict[str, Any]]]:
    ncs = ("ncs-lsvi", {"k_prime": K_PRIME, "update_schedule": SCHEDULE})
    if geometry == "star":
        return [ncs, ("slucb-qvi", {"update_schedule": SCHEDULE})]
    return [ncs]


def benchmark_spec(split: str = "evaluation", quick: bool = False,
                   episodes: int | None = None, seeds: Any = None,
                   preset: str | None = None,
                   geometries: tuple[str, ...] = GEOMETRIES) -> ExperimentSpec:
    """The runs of the benchmark on one split: every instance (of ``geometries``),
    algorithm and seed; with ``preset``, that preset instead of the default (nothing else
    is set but K' and the schedule)."""
    episodes = episodes or (QUICK_EPISODES if quick else EPISODES)
    seeds = tuple(seeds) if seeds is not None else (EVALUATION_SEEDS[:3] if quick
                                                    else EVALUATION_SEEDS)
    chosen = {} if preset is None else {"preset": preset}
    runs = [RunSpec(env="LinearMDP-v0", env_kwargs=inst.env_kwargs, algorithm=algorithm,
                    hyperparameters={**hyper, **chosen}, seed=seed, episodes=episodes)
            for inst in instances(split, quick, geometries)
            for algorithm, hyper in _algorithms(inst.geometry) for seed in seeds]
    part = "" if tuple(geometries) == GEOMETRIES else "-" + "-".join(geometries)
    return ExperimentSpec(name=f"linear-benchmark-{split}{part}" + ("-quick" if quick else ""),
                          runs=runs, root_seed=0)


# ------------------------------------------------------------------------------ reading
def _rows(out: Path) -> list[dict[str, Any]]:
    """Per (instance, algorithm, setting): V*, the per-seed regret and violations, the tail
    of the regret, and the first run's config."""
    import pyarrow.parquet as pq

    # the columns read, as arrays (the whole table as Python objects is gigabytes)
    table = pq.read_table(out / "episodes.parquet", columns=[
        "algorithm", "setting", "seed", "episode", "phase", "regret", "violations"])
    cols = {name: table.column(name).to_numpy(zero_copy_only=False)
            for name in table.column_names}
    configs = {}
    for path in sorted((out / "runs").glob("*.json")):
        cfg = json.loads(path.read_text())
        configs[cfg["run_id"]] = cfg
    groups: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    for cfg in configs.values():
        inst = Instance(cfg["env_kwargs"].get("geometry", "local-point"),
                        int(cfg["env_kwargs"].get("d", 6)),
                        int(cfg["env_kwargs"].get("horizon", 3)),
                        int(cfg["env_kwargs"].get("seed", 0)))
        groups.setdefault((inst.name, cfg["algorithm"], cfg["setting"]), []).append(cfg)
    rows = []
    for (name, algorithm, setting), cfgs in groups.items():
        sel = (cols["algorithm"] == algorithm) & (cols["setting"] == setting)
        seeds = sorted(set(cols["seed"][sel].tolist()))
        regret, violations, phase = [], [], []
        for seed in seeds:
            one = sel & (cols["seed"] == seed)
            order = np.argsort(cols["episode"][one], kind="stable")
            regret.append(cols["regret"][one][order])
            violations.append(cols["violations"][one][order])
            phase.append(cols["phase"][one][order])
        regret, violations, phase = map(np.array, (regret, violations, phase))
        start = int(np.argmax(np.all(phase == 2, axis=0)))
        v_star = float(cfgs[0]["optimal_value"])
        trend = statistics.tail_trend(regret[:, start:])
        rows.append({"instance": name, "algorithm": algorithm, "setting_label": setting,
                     "config": cfgs[0], "v_star": v_star,
                     "seeds": len(seeds), "episodes": regret.shape[1],
                     "regret": regret, "violations": violations, "phase2_start": start,
                     "trend": trend, "tail_class": (statistics.classify_tail(trend)
                                                    if trend is not None else None)})
    return sorted(rows, key=lambda r: (r["instance"], r["algorithm"]))


def _table(rows: list[dict[str, Any]]) -> list[str]:
    lines = ["| instance | algorithm | V* | regret per episode, last 10% (% of V*) [95% CI] "
             "| end / mid-run | local slope, last decade | tail | violations |",
             "|---|---|---:|---:|---:|---:|---|---:|"]
    for r in rows:
        t = r["trend"]
        if t is None:
            lines.append(f"| {r['instance']} | {r['algorithm']} | {r['v_star']:.3f} | — | — "
                         f"| — | — | {int(r['violations'].sum())} |")
            continue
        pct = [100 * x / r["v_star"] for x in (t.per_episode, *t.per_episode_ci)]
        lines.append(f"| {r['instance']} | {r['algorithm']} | {r['v_star']:.3f} | "
                     f"{pct[0]:.2f} [{pct[1]:.2f}, {pct[2]:.2f}] | {t.ratio:.3f} | "
                     f"{t.rate:.3f} | {r['tail_class']} | {int(r['violations'].sum())} |")
    return lines


def _figure(rows: list[dict[str, Any]], fig_dir: Path) -> Path:
    fig = new_figure(FULL_WIDTH_IN, 2.6)
    axes = fig.subplots(1, 3)
    colours = {"local-point": "tab:blue", "star": "tab:orange"}
    styles = {"ncs-lsvi": "-", "slucb-qvi": "--"}
    for r in rows:
        start, v_star = r["phase2_start"], r["v_star"]
        per_episode = r["regret"][:, start:].mean(axis=0) / v_star
        t = np.arange(1, per_episode.size + 1)
        # per-episode regret, smoothed over windows of ~5% on a log grid
        edges = np.unique(np.geomspace(1, per_episode.size, 40).astype(int))
        centres = [0.5 * (a + b) for a, b in itertools.pairwise(edges)]
        means = [per_episode[a - 1:b].mean() for a, b in itertools.pairwise(edges)]
        geometry = r["instance"].split()[0]
        kw = {"color": colours[geometry], "ls": styles.get(r["algorithm"], ":"), "lw": 0.8,
              "alpha": 0.8}
        axes[0].loglog(centres, np.maximum(means, 1e-6), **kw)
        axes[1].loglog(t, np.maximum(np.cumsum(per_episode), 1e-6), **kw)
        axes[2].plot(np.arange(1, r["regret"].shape[1] + 1),
                     np.cumsum(r["violations"].sum(axis=0)), **kw)
    # the theorems' rate, anchored at the median curve at k = 10
    k = np.geomspace(10, max(r["regret"].shape[1] - r["phase2_start"] for r in rows), 20)
    at10 = np.median([r["regret"][:, r["phase2_start"]:][:, :10].mean() / r["v_star"]
                      for r in rows])
    axes[0].loglog(k, at10 * np.sqrt(10 / k), color="k", lw=1.2, ls=":",
                   label=r"$\propto k^{-1/2}$")
    axes[1].loglog(k, 10 * at10 * np.sqrt(k / 10), color="k", lw=1.2, ls=":",
                   label=r"$\propto \sqrt{K}$")
    total = max(int(r["violations"].sum()) for r in rows)
    axes[2].set_ylim(0, max(1, 1.1 * total))
    axes[0].set(xlabel="phase-2 episode k", ylabel="regret per episode / V*")
    axes[1].set(xlabel="phase-2 episodes K", ylabel="cumulative regret / V*")
    axes[2].set(xlabel="episode", ylabel="cumulative violations")
    for ax in axes[:2]:
        ax.legend(loc="lower left", fontsize=7)
    from matplotlib.lines import Line2D

    # the geometries and algorithms drawn, only
    drawn_geometries = {r["instance"].split()[0] for r in rows}
    drawn_algorithms = {r["algorithm"] for r in rows}
    handles = [Line2D([], [], color=c, label=g) for g, c in colours.items()
               if g in drawn_geometries]
    handles += [Line2D([], [], color="grey", ls=s, label=a) for a, s in styles.items()
                if a in drawn_algorithms]
    axes[2].legend(handles=handles, fontsize=7, loc="upper left")
    png, _ = save(fig, fig_dir, "benchmark_regret")
    return png


def write_benchmark(out: str | Path) -> Path:
    """``benchmark.md`` and the figure from a finished results directory."""
    out = Path(out)
    rows = _rows(out)
    png = _figure(rows, out / "figures")
    n_inst = len({r["instance"] for r in rows})
    worst = max((r["trend"].per_episode / r["v_star"] for r in rows if r["trend"]),
                default=math.nan)
    presets = sorted({str(r["config"].get("preset")) for r in rows})
    # LinearMDP-v0 declares linear_mdp = True: its default is the linear preset
    which = (f"the library's defaults, here the `{LINEAR_MDP_PRESET}` preset"
             if presets == [LINEAR_MDP_PRESET] else
             f"the {', '.join(f'`{p}`' for p in presets)} preset")
    lines = ["# The exact linear-MDP benchmark", "",
             f"{n_inst} instances, {rows[0]['seeds']} seeds, {rows[0]['episodes']} episodes "
             f"each, {which} (nothing else set but K' and the 2^k schedule). "
             f"Tail: statistics.classify_tail over the last decade of phase 2. Largest tail "
             f"regret per episode: {100 * worst:.2f}% of V*. Violations in all: "
             f"{sum(int(r['violations'].sum()) for r in rows)}.", "",
             *_table(rows), "", f"![regret]({png.relative_to(out)})", ""]
    return write_page(out / "benchmark.md", lines)


def main(argv: list[str] | None = None) -> None:
    parser = study_parser("python -m safelsvi.studies.linear_benchmark", __doc__,
                          f"a few instances, 3 seeds, {QUICK_EPISODES} episodes",
                          "the first N evaluation seeds (default: 3 with --quick, else 10)")
    parser.add_argument("--split", default="evaluation", choices=("tuning", "evaluation"))
    parser.add_argument("--preset", default=None, help="a preset instead of the default")
    parser.add_argument("--geometry", action="append", choices=GEOMETRIES, default=None,
                        dest="geometries",
                        help="only the instances of this geometry, repeatable (default: both)")
    args = parser.parse_args(argv)
    seeds = None if args.seeds is None else EVALUATION_SEEDS[:args.seeds]
    geometries = tuple(dict.fromkeys(args.geometries or GEOMETRIES))
    spec = benchmark_spec(args.split, args.quick, args.episodes, seeds, args.preset,
                          geometries)
    run_experiment(spec, args.out, backend=args.backend, workers=args.workers)
    print(write_benchmark(args.out))


if __name__ == "__main__":
    main()
