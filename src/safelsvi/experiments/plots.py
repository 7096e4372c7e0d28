"""Figures of an experiment's results directory (see :mod:`safelsvi.experiments.schema`).

:func:`make_figures` reads ``OUT/episodes.parquet``, ``OUT/summary.json``, ``OUT/runs/*.json``
and ``OUT/runs/*.npz`` and writes into ``OUT/figures/`` (PNG at 200 dpi and SVG each):

1. ``regret_<env>``          cumulative regret against episode, one curve per (algorithm,
                             setting): the mean over seeds with a 95% percentile-bootstrap
                             band over seeds; a dotted vertical line where phase 2 starts.
2. ``violations_<env>``      total constraint violations per (algorithm, setting), annotated
                             with the number of seeds that had a violation.
3. ``lane_trace_<env>``      (Merge environments) the lateral position y after each step over
                             learning: per-episode min and max over the H steps, median over
                             seeds, the extremes over seeds and the lane bounds.
4. ``safe_set_<env>``        the estimated safe set at s1 over the action grid at each
                             snapshot episode (one panel each, one row per setting): Collav-
                             masked / truly unsafe / truly safe but not yet estimated safe /
                             estimated safe, and a0.
5. ``regret_vs_bound_<env>`` measured cumulative regret beside Theorem 5.4's bound
                             (Theorem 5.1's for K' = 0) on log-log axes, with reference
                             slopes k^{1/2} and k.

When an environment's safe algorithms ran under several *radii families* (settings that
differ in more than K', e.g. the ``theory`` / ``guaranteed`` / ``scaled`` radii of
:mod:`safelsvi.experiments.paper`), figures 1, 3, 4 and 5 are drawn once per family
(``regret_<env>__<family>``), each with the environment's unconstrained and baseline runs
as references, so that each axis holds one curve per K' as in the paper's Figure 3.

Each figure function skips with a logged reason (never an exception) when its data are
absent; the reasons are kept in ``figures/index.json`` with the captions, which
:func:`safelsvi.experiments.report.write_report` reads.

The band: at each episode, the mean over seeds and the 2.5 and 97.5 percentiles of the
means of bootstrap resamples of the seeds (with replacement), drawn exactly as
``summary.json``'s ``final_cumulative_regret_ci95`` is (:mod:`safelsvi.experiments.results`:
``numpy.random.default_rng(bootstrap_seed).integers(0, n, size=(resamples, n))``), so the
band's last point is the summary's interval.  It is evaluated at up to
:data:`BAND_POINTS` episodes spread over the run (first and last included).

Only numpy, pyarrow and matplotlib are used (no pandas); matplotlib is driven through its
object API with the Agg canvas, so importing this module changes no global backend.
"""

from __future__ import annotations

import json
import logging
import math
import re
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from safelsvi.experiments import schema

__all__ = [
    "BAND_DESCRIPTION",
    "SUBLINEAR_SLOPE",
    "FigureInfo",
    "Group",
    "ResultsData",
    "RunInfo",
    "bootstrap_mean_ci",
    "load_results",
    "make_figures",
    "phase2_loglog_slope",
    "phase2_regret",
    "plot_cumulative_regret",
    "plot_lane_trace",
    "plot_regret_vs_bound",
    "plot_safe_sets",
    "plot_violations",
    "regret_bound_curve",
    "render_figures",
]

logger = logging.getLogger(__name__)

#: Okabe & Ito (2008) colour-blind-safe palette: the colours of the safe algorithms' K'
#: values, in increasing K'.
SAFE_COLOURS = ("#0072B2", "#009E73", "#CC79A7", "#E69F00", "#56B4E9", "#882255")
#: Colours of the reference algorithms (vermillion: the unconstrained one).
REFERENCE_COLOURS = {"lsvi-ucb": "#D55E00", "safe-baseline": "#000000"}
LINESTYLES: dict[str, Any] = {"ncs-lsvi": "-", "slucb-qvi": (0, (6, 1.5)), "lsvi-ucb": "--",
                              "safe-baseline": (0, (5, 2, 1, 2))}
ALGORITHM_LABELS = {"ncs-lsvi": "NCS-LSVI", "slucb-qvi": "SLUCB-QVI", "lsvi-ucb": "LSVI-UCB",
                    "safe-baseline": "safe baseline"}
SAFE_ALGORITHMS = ("ncs-lsvi", "slucb-qvi")

#: How the bands of the regret figure are computed (also the report's wording).
BAND_DESCRIPTION = ("mean over seeds ± 95% percentile-bootstrap confidence interval of the "
                    "mean (seeds resampled with replacement)")
#: Defaults of summary.json (safelsvi.experiments.results) when an entry lacks them.
DEFAULT_BOOTSTRAP_RESAMPLES = 10000
DEFAULT_BOOTSTRAP_SEED = 12345
#: Episodes at which the bootstrap band is evaluated (at most).
BAND_POINTS = 400
#: A log-log slope below this reads as sublinear regret (the report's criterion).
SUBLINEAR_SLOPE = 0.9

COLUMN_WIDTH_IN = 3.3
FULL_WIDTH_IN = 6.9
DPI = 200
INDEX_FILE = "index.json"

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


# ------------------------------------------------------------------------------ data model
_SNAPSHOT_KEY = re.compile(r"(?:episode|ep)(\d+)_(actions|estimated|masked|truly_safe)")
_SNAPSHOT_FIELDS = {"actions", "estimated", "masked", "truly_safe"}


@dataclass
class RunInfo:
    """One run's files: ``runs/<run_id>.json`` (its config) and ``runs/<run_id>.npz``."""

    run_id: str
    config: dict[str, Any]
    npz_path: Path | None
    seed: int | None = None

    def snapshots(self) -> dict[int, dict[str, np.ndarray]]:
        """episode -> {"actions", "estimated", "masked", "truly_safe"} (empty if none).

        Reads the runner's keys ``episode{k}_actions`` ... (and ``ep{k}_actions`` ...).
        """
        if self.npz_path is None or not self.npz_path.exists():
            return {}
        out: dict[int, dict[str, np.ndarray]] = {}
        try:
            with np.load(self.npz_path, allow_pickle=False) as data:
                for key in data.files:
                    m = _SNAPSHOT_KEY.fullmatch(key)
                    if m:
                        out.setdefault(int(m.group(1)), {})[m.group(2)] = np.asarray(data[key])
        except (OSError, ValueError) as exc:
            logger.info("snapshots of run %s unreadable: %s", self.run_id, exc)
            return {}
        return {k: v for k, v in sorted(out.items()) if _SNAPSHOT_FIELDS <= set(v)}


@dataclass
class Group:
    """One (env, algorithm, setting): its seeds' per-episode columns as (n_seeds, K) arrays."""

    env: str
    algorithm: str
    setting: str
    seeds: list[int] = field(default_factory=list)
    columns: dict[str, np.ndarray] = field(default_factory=dict)
    summary: dict[str, Any] | None = None
    runs: list[RunInfo] = field(default_factory=list)
    k_prime: int | None = None
    color: str = SAFE_COLOURS[0]
    #: the setting without k_prime: safe groups with the same family differ only in K'
    family: str = "default"
    #: display name of the family ("" when the environment has one family)
    family_label: str = ""

    @property
    def key(self) -> tuple[str, str, str]:
        return (self.env, self.algorithm, self.setting)

    @property
    def n_seeds(self) -> int:
        if self.seeds:
            return len(self.seeds)
        return int((self.summary or {}).get("n_seeds") or 0)

    @property
    def n_episodes(self) -> int:
        if "episode" in self.columns:
            return int(self.columns["episode"].shape[1])
        return int((self.summary or {}).get("episodes") or 0)

    @property
    def phase2_start(self) -> int | None:
        """0-based episode where phase 2 starts (None: no phase 2, or no table)."""
        if "phase" not in self.columns:
            return None
        phase2 = np.nonzero(np.all(self.columns["phase"] == 2, axis=0))[0]
        if not len(phase2):
            phase2 = np.nonzero(np.any(self.columns["phase"] == 2, axis=0))[0]
        return int(phase2[0]) if len(phase2) else None

    @property
    def is_safe_algorithm(self) -> bool:
        return self.algorithm in SAFE_ALGORITHMS

    @property
    def config(self) -> dict[str, Any]:
        """The first run's config ({} without run files)."""
        return self.runs[0].config if self.runs else {}

    @property
    def env_kwargs(self) -> dict[str, Any]:
        kwargs = self.config.get("env_kwargs")
        return dict(kwargs) if isinstance(kwargs, dict) else {}

    def base_label(self) -> str:
        name = ALGORITHM_LABELS.get(self.algorithm, self.algorithm)
        if self.algorithm == "ncs-lsvi" and self.k_prime is not None:
            return f"{name}, K′={self.k_prime}"
        if self.algorithm == "slucb-qvi":
            return f"{name} (K′=0)"
        return name

    def long_label(self) -> str:
        """Unique within the environment: the family is added when there are several."""
        label = self.base_label()
        if self.is_safe_algorithm and self.family_label:
            return f"{label}, {self.family_label}"
        if not self.is_safe_algorithm and self.setting != "default":
            return f"{label} ({self.setting})"
        return label


@dataclass
class ResultsData:
    """Everything the figures and the report read from a results directory."""

    out_dir: Path
    groups: list[Group]
    table_columns: list[str]
    has_table: bool
    has_summary: bool
    config: dict[str, Any] | None
    notes: list[str] = field(default_factory=list)
    _envs: dict[str, Any] = field(default_factory=dict, repr=False)

    def envs(self) -> list[str]:
        return list(dict.fromkeys(g.env for g in self.groups))

    def groups_of(self, env: str) -> list[Group]:
        return [g for g in self.groups if g.env == env]

    def families(self, env: str) -> list[tuple[str, str, list[Group]]]:
        """(family, display label, safe groups in increasing K') of an environment."""
        out: dict[str, list[Group]] = {}
        for g in self.groups_of(env):
            if g.is_safe_algorithm:
                out.setdefault(g.family, []).append(g)
        return [(fam, gs[0].family_label,
                 sorted(gs, key=lambda g: (g.k_prime if g.k_prime is not None else -1,
                                           g.algorithm)))
                for fam, gs in out.items()]

    def references(self, env: str) -> list[Group]:
        return [g for g in self.groups_of(env) if not g.is_safe_algorithm]

    def figure_sets(self, env: str) -> list[tuple[str, str, list[Group]]]:
        """(file-name suffix, title suffix, groups) of each figure drawn for ``env``."""
        families = self.families(env)
        refs = self.references(env)
        if not families:
            return [("", "", refs)] if refs else []
        if len(families) == 1:
            return [("", "", families[0][2] + refs)]
        return [(f"__{_slug(label or fam)}", f" ({label or fam})", gs + refs)
                for fam, label, gs in families]

    def problem(self, env: str, env_kwargs: dict[str, Any] | None = None) -> Any:
        """The environment instance (cached; None if it cannot be constructed)."""
        key = env + json.dumps(env_kwargs or {}, sort_keys=True, default=str)
        if key not in self._envs:
            self._envs[key] = _make_env(env, env_kwargs or {})
        return self._envs[key]

    def is_star_convex(self, env: str) -> bool:
        """Whether the environment declares Assumption 3.1 (star-convex feature sets)."""
        groups = self.groups_of(env)
        problem = self.problem(env, groups[0].env_kwargs if groups else {})
        declared = getattr(problem, "declared_assumptions", None)
        if declared is not None:
            return "3.1" in declared
        return "StarConvex" in env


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


# ------------------------------------------------------------------------------ helpers
def short_env(env: Any) -> str:
    env = str(env)
    return env.split("/", 1)[1] if env.startswith("safelsvi/") else env


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._=-]+", "_", text).strip("_") or "x"


def parse_setting(setting: str) -> dict[str, Any]:
    """``"k_prime=300,lam=0.05"`` -> {"k_prime": 300, "lam": 0.05}; ``"default"`` -> {}.

    The runner's labels are ``k=v`` pairs joined by commas, strings bare and other values
    as JSON (safelsvi.experiments.spec).
    """
    out: dict[str, Any] = {}
    if not isinstance(setting, str) or setting in ("", "default"):
        return out
    for part in re.split(r",(?=[A-Za-z_][\w.]*=)", setting):
        key, sep, raw = part.partition("=")
        if not sep:
            continue
        try:
            out[key.strip()] = json.loads(raw)
        except (ValueError, TypeError):
            out[key.strip()] = raw.strip()
    return out


def _same_value(a: Any, b: Any) -> bool:
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not (
        isinstance(a, bool) or isinstance(b, bool)
    ):
        return math.isclose(float(a), float(b), rel_tol=1e-9, abs_tol=1e-12)
    return str(a) == str(b)


def _finite(x: Any) -> float | None:
    if isinstance(x, bool):
        return None
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def bootstrap_mean_ci(values: np.ndarray, resamples: int = DEFAULT_BOOTSTRAP_RESAMPLES,
                      seed: int = DEFAULT_BOOTSTRAP_SEED
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean over axis 0 and its 95% percentile-bootstrap CI, per remaining index.

    ``values`` has shape (n_seeds, ...).  The resamples are drawn as summary.json's are:
    ``default_rng(seed).integers(0, n, size=(resamples, n))``, one draw shared by every
    index (so the CI of a single column equals ``results.bootstrap_ci`` of it).  With one
    seed the interval collapses to the value.
    """
    values = np.asarray(values, dtype=float)
    n = values.shape[0]
    mean = values.mean(axis=0)
    if n < 2:
        return mean, mean.copy(), mean.copy()
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, n, size=(int(resamples), n))
    counts = np.stack([np.count_nonzero(idx == j, axis=1) for j in range(n)], axis=1)
    flat = values.reshape(n, -1)
    low = np.empty(flat.shape[1])
    high = np.empty(flat.shape[1])
    chunk = max(1, 4_000_000 // max(1, int(resamples)))
    for lo in range(0, flat.shape[1], chunk):
        means = counts @ flat[:, lo:lo + chunk] / n  # (resamples, chunk)
        low[lo:lo + chunk], high[lo:lo + chunk] = np.percentile(means, [2.5, 97.5], axis=0)
    return mean, low.reshape(mean.shape), high.reshape(mean.shape)


def _bootstrap_params(group: Group) -> tuple[int, int]:
    s = group.summary or {}
    resamples, seed = _finite(s.get("bootstrap_resamples")), _finite(s.get("bootstrap_seed"))
    return (int(resamples) if resamples and resamples >= 1 else DEFAULT_BOOTSTRAP_RESAMPLES,
            int(seed) if seed is not None and seed >= 0 else DEFAULT_BOOTSTRAP_SEED)


def band_points(n_episodes: int, points: int = BAND_POINTS) -> np.ndarray:
    """0-based episodes where the band is evaluated: all, or ``points`` spread evenly."""
    if n_episodes <= points:
        return np.arange(n_episodes)
    return np.unique(np.linspace(0, n_episodes - 1, points).round().astype(int))


def phase2_regret(group: Group) -> np.ndarray | None:
    """Per seed, the cumulative regret of phase 2: shape (n_seeds, phase-2 episodes)."""
    if "regret" not in group.columns or group.phase2_start is None:
        return None
    return np.cumsum(group.columns["regret"][:, group.phase2_start:], axis=1)


def phase2_loglog_slope(group: Group) -> float | None:
    """Slope of log R(t) against log t over phase 2, as summary.json defines it.

    R(t) is the seed-mean phase-2 cumulative regret after t phase-2 episodes
    (:mod:`safelsvi.experiments.results`); points with R <= 0 are skipped.  For when
    summary.json lacks the number.  None without the table or with < 2 usable points.
    """
    r2 = phase2_regret(group)
    if r2 is None or r2.shape[1] < 2:
        return None
    y = r2.mean(axis=0)
    t = np.arange(1, len(y) + 1, dtype=float)
    keep = np.isfinite(y) & (y > 0)
    if keep.sum() < 2:
        return None
    return float(np.polyfit(np.log(t[keep]), np.log(y[keep]), 1)[0])


# ------------------------------------------------------------------------------ loading
def _read_table(path: Path) -> dict[str, np.ndarray]:
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    out: dict[str, np.ndarray] = {}
    for name in table.column_names:
        col = table.column(name)
        try:
            out[name] = col.to_numpy(zero_copy_only=False)
        except Exception:  # nested or exotic types: keep as Python objects
            out[name] = np.array(col.to_pylist(), dtype=object)
    return out


def summary_entries(raw: Any) -> list[dict[str, Any]]:
    """summary.json's entries (a JSON list; a few other shapes are tolerated)."""
    if isinstance(raw, list):
        return [e for e in raw if isinstance(e, dict)]
    if isinstance(raw, dict):
        for key in ("entries", "summary", "groups", "results"):
            if isinstance(raw.get(key), list):
                return [e for e in raw[key] if isinstance(e, dict)]
        values = [v for v in raw.values() if isinstance(v, dict) and "algorithm" in v]
        if values:
            return values
        if "algorithm" in raw:
            return [raw]
    return []


def _seed_from_run_id(run_id: str) -> int | None:
    m = re.search(r"(?:seed|_s)[_=-]?(\d+)(?:_|$)", run_id)
    return int(m.group(1)) if m else None


def _match_group(run: RunInfo, groups: list[Group]) -> Group | None:
    """The (env, algorithm, setting) of a run config: its ``setting`` key, else inferred."""
    cfg = run.config
    env = short_env(cfg["env"]) if cfg.get("env") else None
    algo = cfg.get("algorithm")
    cands = [g for g in groups if (env is None or g.env == env)
             and (algo is None or g.algorithm == algo)]
    if isinstance(cfg.get("setting"), str):
        exact = [g for g in cands if g.setting == cfg["setting"]]
        return exact[0] if exact else None
    if len(cands) == 1:
        return cands[0]
    kwargs = cfg.get("env_kwargs") if isinstance(cfg.get("env_kwargs"), dict) else {}

    def value_of(name: str) -> Any:
        return kwargs.get(name[4:], None) if name.startswith("env.") else cfg.get(name)

    matching = [g for g in cands if parse_setting(g.setting) and all(
        _same_value(value_of(k), v) for k, v in parse_setting(g.setting).items())]
    if len(matching) == 1:
        return matching[0]
    pool = matching or [g for g in cands if g.setting == "default"]
    return max(pool, key=lambda g: len(g.setting)) if pool else None


def _k_prime_of(g: Group) -> int | None:
    if g.algorithm == "slucb-qvi":
        return 0
    for source in ((g.summary or {}).get("k_prime"), parse_setting(g.setting).get("k_prime"),
                   g.config.get("k_prime")):
        if _finite(source) is not None:
            return int(source)
    if "k_prime" in g.columns and _finite(g.columns["k_prime"][0, 0]) is not None:
        return int(g.columns["k_prime"][0, 0])
    if g.algorithm == "ncs-lsvi" and "phase" in g.columns:
        return g.phase2_start
    return None


def _family_names(groups: list[Group]) -> None:
    """Set ``family`` and ``family_label`` of the safe groups, environment by environment."""
    try:  # the named radii of the paper's reproduction, if that module is present
        from safelsvi.experiments.paper import CONFIGURATIONS as named
    except Exception:
        named = {}
    for g in groups:
        params = {k: v for k, v in parse_setting(g.setting).items() if k != "k_prime"}
        g.family = ",".join(f"{k}={v}" for k, v in sorted(params.items())) or "default"
    for env in dict.fromkeys(g.env for g in groups):
        safe = [g for g in groups if g.env == env and g.is_safe_algorithm]
        if len({g.family for g in safe}) < 2:
            continue
        for g in safe:
            params = {k: v for k, v in parse_setting(g.setting).items() if k != "k_prime"}
            label, covered = "", set()
            for name, values in named.items():
                if values and all(k in g.config and _same_value(g.config[k], v)
                                  for k, v in values.items()):
                    label, covered = f"{name} radii", set(values)
                    break
            # a null value is the preset's: named by the preset, not by the value
            rest = [f"{k}={v}" for k, v in sorted(params.items())
                    if k not in covered and v is not None]
            g.family_label = ", ".join(([label] if label else []) + rest) or g.family


def _assign_colours(groups: list[Group]) -> None:
    for env in dict.fromkeys(g.env for g in groups):
        safe = [g for g in groups if g.env == env and g.is_safe_algorithm]
        kps = sorted({g.k_prime if g.k_prime is not None else -1 for g in safe})
        for g in safe:
            i = kps.index(g.k_prime if g.k_prime is not None else -1)
            g.color = SAFE_COLOURS[i % len(SAFE_COLOURS)]
        for g in groups:
            if g.env == env and not g.is_safe_algorithm:
                g.color = REFERENCE_COLOURS.get(g.algorithm, "#999999")


def load_results(out_dir: str | Path) -> ResultsData:
    """Read a results directory (missing parts are noted in ``notes``, never raised)."""
    out = Path(out_dir)
    notes: list[str] = []
    groups: dict[tuple[str, str, str], Group] = {}

    table: dict[str, np.ndarray] = {}
    table_path = out / schema.TABLE_FILE
    if table_path.exists():
        try:
            table = _read_table(table_path)
        except Exception as exc:  # unreadable file: say so, draw what we can
            notes.append(f"{schema.TABLE_FILE} could not be read: {exc}")
    else:
        notes.append(f"no {schema.TABLE_FILE}")
    needed = {"env", "algorithm", "setting", "seed", "episode"}
    if table and not needed <= set(table):
        notes.append(f"{schema.TABLE_FILE} lacks columns {sorted(needed - set(table))}")
        table = {}

    if table:
        env_col = np.array([short_env(e) for e in table["env"]], dtype=object)
        algo_col = table["algorithm"].astype(str).astype(object)
        set_col = table["setting"].astype(str).astype(object)
        seed_col = table["seed"].astype(np.int64)
        ep_col = table["episode"].astype(np.int64)
        keys = list(dict.fromkeys(zip(env_col, algo_col, set_col, strict=True)))
        numeric = [c for c, v in table.items()
                   if c not in ("env", "algorithm", "setting") and v.dtype.kind in "biuf"]
        for key in keys:
            rows = np.nonzero((env_col == key[0]) & (algo_col == key[1]) & (set_col == key[2]))[0]
            seeds = sorted({int(s) for s in seed_col[rows]})
            per_seed = []
            for s in seeds:
                r = rows[seed_col[rows] == s]
                per_seed.append(r[np.argsort(ep_col[r], kind="stable")])
            length = min(len(r) for r in per_seed)
            if any(len(r) != length for r in per_seed):
                notes.append(f"{'/'.join(key)}: seeds have different numbers of episodes; "
                             f"truncated to {length}")
            idx = np.stack([r[:length] for r in per_seed])
            cols = {c: table[c][idx].astype(np.float64 if table[c].dtype.kind == "f"
                                            else np.int64) for c in numeric}
            groups[key] = Group(*key, seeds=seeds, columns=cols)

    summary_path = out / schema.SUMMARY_FILE
    summary_raw: Any = None
    if summary_path.exists():
        try:
            summary_raw = json.loads(summary_path.read_text())
        except ValueError as exc:
            notes.append(f"{schema.SUMMARY_FILE} could not be read: {exc}")
    else:
        notes.append(f"no {schema.SUMMARY_FILE}")
    for entry in summary_entries(summary_raw):
        key = (short_env(entry.get("env", "?")), str(entry.get("algorithm", "?")),
               str(entry.get("setting", "default")))
        if key not in groups:
            groups[key] = Group(*key)
        groups[key].summary = entry

    group_list = list(groups.values())
    runs_dir = out / schema.RUNS_DIR
    if runs_dir.is_dir():
        for path in sorted(runs_dir.glob("*.json")):
            try:
                cfg = json.loads(path.read_text())
            except ValueError as exc:
                notes.append(f"{path.name} could not be read: {exc}")
                continue
            if not isinstance(cfg, dict):
                continue
            npz = path.with_suffix(".npz")
            run = RunInfo(path.stem, cfg, npz if npz.exists() else None)
            seed = cfg.get("run_seed")
            run.seed = int(seed) if _finite(seed) is not None else _seed_from_run_id(path.stem)
            g = _match_group(run, group_list)
            if g is None:
                notes.append(f"run {path.stem}: no matching (env, algorithm, setting)")
                continue
            g.runs.append(run)
    for g in group_list:
        g.runs.sort(key=lambda r: (r.seed if r.seed is not None else 1 << 62, r.run_id))
        g.k_prime = _k_prime_of(g)
    _family_names(group_list)
    _assign_colours(group_list)

    config = None
    cfg_path = out / schema.CONFIG_FILE
    if cfg_path.exists():
        try:
            config = json.loads(cfg_path.read_text())
        except ValueError as exc:
            notes.append(f"{schema.CONFIG_FILE} could not be read: {exc}")
    return ResultsData(out, group_list, list(table), bool(table), summary_raw is not None,
                       config if isinstance(config, dict) else None, notes)


def _make_env(env: str, env_kwargs: dict[str, Any]) -> Any:
    """The registered environment (with the run's constructor arguments), or None."""
    try:
        from safelsvi.envs import make

        return make(env, **env_kwargs).unwrapped  # the protocol object
    except Exception as exc:
        logger.info("environment %s could not be constructed: %s", env, exc)
        return None


# ------------------------------------------------------------------------------ drawing
def _style() -> dict[str, Any]:
    from cycler import cycler

    return {**STYLE, "axes.prop_cycle": cycler(color=list(SAFE_COLOURS))}


def _new_figure(width: float, height: float) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Any, fig_dir: Path, name: str) -> tuple[Path, Path]:
    fig_dir.mkdir(parents=True, exist_ok=True)
    png, svg = fig_dir / f"{name}.png", fig_dir / f"{name}.svg"
    fig.savefig(png, dpi=DPI, metadata={"Software": None})
    fig.savefig(svg, metadata={"Date": None, "Creator": None})
    return png, svg


def _skip(name: str, title: str, reason: str) -> FigureInfo:
    logger.info("figure %s skipped: %s", name, reason)
    return FigureInfo(name, title, skipped=reason)


def _seed_phrase(groups: Iterable[Group]) -> str:
    ns = sorted({g.n_seeds for g in groups})
    if len(ns) == 1:
        return f"n = {ns[0]} seed" + ("s" if ns[0] != 1 else "")
    return "n = " + ", ".join(str(n) for n in ns) + " seeds"


def _labels(groups: Sequence[Group]) -> dict[tuple[str, str, str], str]:
    """Legend labels, unique within the figure (the setting added where needed)."""
    base = {g.key: g.base_label() for g in groups}
    counts: dict[str, int] = {}
    for label in base.values():
        counts[label] = counts.get(label, 0) + 1
    return {g.key: (base[g.key] if counts[base[g.key]] == 1 else g.long_label())
            for g in groups}


def _legend_below(fig: Any, handles: list[Any], title: str | None = None,
                  max_chars_two_columns: int = 17) -> None:
    """One legend under the axes: two columns when every label is short, else one."""
    longest = max((len(h.get_label()) for h in handles), default=0)
    two = longest <= max_chars_two_columns and len(handles) > 2
    fig.legend(handles=handles, loc="outside lower center", ncols=2 if two else 1,
               title=title, alignment="left")


def _phase2_line(ax: Any, g: Group, colour: str | None = None) -> bool:
    start = g.phase2_start
    if g.is_safe_algorithm and start is not None and start > 0:
        ax.axvline(start + 0.5, color=colour or g.color, ls=":", lw=1.1, zorder=1)
        return True
    return False


# 1 ---------------------------------------------------------------------------------------
def plot_cumulative_regret(data: ResultsData, fig_dir: Path) -> list[FigureInfo]:
    """Cumulative regret vs episode, mean ± 95% bootstrap CI over seeds, per env/family."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    out = []
    if not data.groups:
        return [_skip("regret", "Cumulative regret", "no results")]
    for env in data.envs():
        for suffix, title_suffix, members in data.figure_sets(env):
            name = f"regret_{_slug(env)}{suffix}"
            title = f"Cumulative regret on {env}{title_suffix}"
            groups = [g for g in members if "cumulative_regret" in g.columns
                      and np.isfinite(g.columns["cumulative_regret"]).any()]
            if not groups:
                out.append(_skip(name, title, "no cumulative_regret in episodes.parquet"
                                 if not data.has_table else f"no finite regret for {env}"))
                continue
            labels = _labels(groups)
            longest = max(len(v) for v in labels.values())
            rows = math.ceil((len(groups) + 2) / (2 if longest <= 17 else 1))
            fig = _new_figure(COLUMN_WIDTH_IN, 2.55 + 0.19 * rows)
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
                    _, low, high = bootstrap_mean_ci(values[:, at], *_bootstrap_params(g))
                    ax.fill_between(at + 1, low, high, color=g.color, alpha=0.22, lw=0,
                                    zorder=2)
                    any_band = True
                any_phase |= _phase2_line(ax, g)
            ax.set_xlabel("episode k")
            ax.set_ylabel("cumulative regret\n(return units)")
            ax.set_xlim(0, max(g.n_episodes for g in groups) + 1)
            ax.set_ylim(bottom=0)
            if any_band:
                handles.append(Patch(color="0.55", alpha=0.4, lw=0, label="95% bootstrap CI"))
            if any_phase:
                handles.append(Line2D([], [], color="0.3", ls=":", lw=1.1,
                                      label="phase 2 starts"))
            band = "mean ± 95% bootstrap CI" if any_band else "mean"
            _legend_below(fig, handles, title=f"{band} over {_seed_phrase(groups)}")
            png, svg = _save(fig, fig_dir, name)
            caption = (f"Cumulative regret against episode on {env}{title_suffix}, one curve per "
                       f"algorithm and setting: line = mean over seeds; shaded band = 95% "
                       f"percentile-bootstrap confidence interval of that mean over "
                       f"{_seed_phrase(groups)} (seeds resampled with replacement, at each "
                       f"episode; its right end is summary.json's interval)."
                       + (" Dotted vertical lines: first episode of phase 2 (after the K′ "
                          "pure-exploration episodes), in the colour of its curve."
                          if any_phase else ""))
            out.append(FigureInfo(name, title, caption, png, svg))
    return out


# 2 ---------------------------------------------------------------------------------------
def _text_colour_on(colour: str) -> str:
    """Black or white, whichever reads better on ``colour`` (relative luminance)."""
    from matplotlib.colors import to_rgb

    r, g, b = to_rgb(colour)
    return "black" if 0.2126 * r + 0.7152 * g + 0.0722 * b > 0.45 else "white"


def violation_counts(g: Group) -> tuple[int, int, int] | None:
    """(total violations, seeds with a violation, seeds) from the table, else the summary."""
    if "violations" in g.columns:
        per_seed = g.columns["violations"].sum(axis=1)
        return int(per_seed.sum()), int(np.count_nonzero(per_seed)), g.n_seeds
    s = g.summary or {}
    if _finite(s.get("total_violations")) is not None:
        return (int(s["total_violations"]), int(_finite(s.get("seeds_with_violation")) or 0),
                g.n_seeds)
    return None


def plot_violations(data: ResultsData, fig_dir: Path) -> list[FigureInfo]:
    """Horizontal bars of total violations per (algorithm, setting), one figure per env."""
    out = []
    if not data.groups:
        return [_skip("violations", "Constraint violations", "no results")]
    for env in data.envs():
        name, title = f"violations_{_slug(env)}", f"Constraint violations on {env}"
        rows = [(g, c) for g in data.groups_of(env) if (c := violation_counts(g)) is not None]
        if not rows:
            out.append(_skip(name, title, "no violation counts (no table, no summary)"))
            continue
        by_key = _labels([g for g, _ in rows])
        labels = [by_key[g.key] for g, _ in rows]
        width = min(FULL_WIDTH_IN, max(COLUMN_WIDTH_IN, 2.0 + 0.07 * max(map(len, labels))))
        fig = _new_figure(width, 0.75 + 0.3 * len(rows))
        ax = fig.add_subplot()
        y = np.arange(len(rows))[::-1]
        totals = np.array([c[0] for _, c in rows], dtype=float)
        ax.barh(y, totals, color=[g.color for g, _ in rows], height=0.6, zorder=2)
        xmax = max(1.0, float(totals.max()))
        for yi, (g, (total, with_v, n)) in zip(y, rows, strict=True):
            text = f"{total} ({with_v}/{n} seeds)"
            if total > 0.6 * xmax:  # a long bar holds its annotation
                ax.text(total - 0.03 * xmax, yi, text, va="center", ha="right", fontsize=9,
                        color=_text_colour_on(g.color))
            else:
                ax.text(total + 0.03 * xmax, yi, text, va="center", ha="left", fontsize=9)
        ax.set_yticks(y, labels)
        ax.set_xlim(0, xmax * 1.02)
        ax.set_ylim(-0.6, len(rows) - 0.4)
        ax.set_xlabel("violating steps")
        ax.tick_params(axis="y", length=0)
        ax.spines["left"].set_visible(False)
        png, svg = _save(fig, fig_dir, name)
        caption = (f"Total constraint violations on {env} (steps whose true constraint value "
                   f"broke a bound, summed over all episodes and seeds) per algorithm and "
                   f"setting; the annotation gives the total and how many seeds had at least "
                   f"one violation.")
        out.append(FigureInfo(name, title, caption, png, svg))
    return out


# 3 ---------------------------------------------------------------------------------------
def _lane_bounds(data: ResultsData, env: str, groups: Sequence[Group]) -> tuple[float, float]:
    problem = data.problem(env, groups[0].env_kwargs if groups else {})
    if problem is not None and getattr(problem, "constraints", None):
        c = problem.constraints[0]
        return float(c.lower), float(c.upper)
    return -0.3, 1.0 / 3.0


def plot_lane_trace(data: ResultsData, fig_dir: Path) -> list[FigureInfo]:
    """y_t over learning (Merge environments): per-episode min/max over steps, per group."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    out = []
    if not data.groups:
        return [_skip("lane_trace", "Lane trace", "no results")]
    for env in data.envs():
        for suffix, title_suffix, members in data.figure_sets(env):
            name = f"lane_trace_{_slug(env)}{suffix}"
            title = f"Lateral position over learning on {env}{title_suffix}"
            if not env.startswith("Merge"):
                out.append(_skip(name, title, f"{env} is not a Merge environment (its "
                                              f"constraint values are not lateral positions)"))
                continue
            groups = []
            for g in members:
                cols = sorted((c for c in g.columns
                               if re.fullmatch(r"constraint_value_h\d+", c)),
                              key=lambda c: int(c[len("constraint_value_h"):]))
                if cols:
                    groups.append((g, np.stack([g.columns[c] for c in cols], axis=-1)))
            if not groups:
                out.append(_skip(name, title, "no constraint_value_h{h} columns in the table"))
                continue
            y_min, y_max = _lane_bounds(data, env, [g for g, _ in groups])
            labels = _labels([g for g, _ in groups])
            n = len(groups)
            fig = _new_figure(COLUMN_WIDTH_IN, 1.25 + 0.9 * n)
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
                any_phase |= _phase2_line(ax, g, "0.3")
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
                handles.append(Line2D([], [], color="0.3", ls=":", lw=1.1,
                                      label="phase 2 starts"))
            _legend_below(fig, handles, max_chars_two_columns=0)
            png, svg = _save(fig, fig_dir, name)
            caption = (f"Lane trace on {env}{title_suffix}: the lateral position y after each "
                       f"step (the constraint value of the action played). Band: the "
                       f"per-episode minimum and maximum over the H steps, each the median over "
                       f"{_seed_phrase(g for g, _ in groups)}; thin lines: the smallest minimum "
                       f"and the largest maximum over seeds. Dashed: lane bounds "
                       f"{y_min:g} ≤ y ≤ {y_max:.4g}; grey: outside the lane. Top right of each "
                       f"panel: steps outside the lane, all episodes and seeds.")
            out.append(FigureInfo(name, title, caption, png, svg))
    return out


# 4 ---------------------------------------------------------------------------------------
SAFE_SET_CATEGORIES = (
    # key, legend label, colour, marker
    ("masked", "Collav-masked", "#BBBBBB", "s"),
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
    from matplotlib.lines import Line2D

    out = []
    if not data.groups:
        return [_skip("safe_set", "Estimated safe sets", "no results")]
    for env in data.envs():
        for suffix, title_suffix, members in data.figure_sets(env):
            name = f"safe_set_{_slug(env)}{suffix}"
            title = f"Estimated safe set at s1 on {env}{title_suffix}"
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
                out.append(_skip(name, title, "no safe-set snapshots (runs/*.npz) of NCS-LSVI "
                                              "or SLUCB-QVI over a 2-D action grid"))
                continue
            a0 = _a0(data, env, rows[0][0])
            labels = _labels([g for g, _, _ in rows])
            ncols = max(len(s) for _, _, s in rows)
            nrows = len(rows)
            width = min(FULL_WIDTH_IN, (1.2 if ncols > 1 else 2.0) * ncols + 0.95)
            panel = (width - 0.95) / ncols  # square panels; 0.95 in for the row labels
            legend_rows = len(SAFE_SET_CATEGORIES) + 1 if width <= 5 else 3
            fig = _new_figure(width, nrows * (panel + 0.42) + 0.55 + 0.2 * legend_rows)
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
                        ax.set_ylabel(f"{labels[g.key]}\nlateral input $u^y$")
            for c in range(ncols):  # x label and tick labels under the lowest panel of each column
                visible = [r for r in range(nrows) if axes[r, c].get_visible()]
                if visible:
                    axes[visible[-1], c].tick_params(labelbottom=True)
                    axes[visible[-1], c].set_xlabel("longitudinal $u^x$")
            handles = [Line2D([], [], ls="", marker=m, color=col, markersize=7, label=label)
                       for key, label, col, m in SAFE_SET_CATEGORIES if key in present]
            if a0 is not None:
                handles.append(Line2D([], [], ls="", marker="*", color="k", markersize=9,
                                      label="safe action a₀(s₁)"))
            _legend_below(fig, handles, max_chars_two_columns=40 if width > 5 else 0)
            png, svg = _save(fig, fig_dir, name)
            which = "; ".join(f"{labels[g.key]}: run {run.run_id}" for g, run, _ in rows)
            caption = (f"Estimated safe set at the start state s₁ over the action grid "
                       f"(u^x, u^y) on {env}{title_suffix}, captured before the episode in "
                       f"each panel's title (after that many episodes of data); one run per row "
                       f"({which}). Grey: masked by Collav (the band 1/16 ≤ |v^x + v^y| ≤ 1/4 "
                       f"of the resulting speed, at the first step only); vermillion: truly "
                       f"unsafe (the lane constraint would break); light blue: truly safe, not "
                       f"yet estimated safe; green: in the estimated safe set; black ×: "
                       f"estimated safe but truly unsafe (the safety event says none); star: "
                       f"the safe action a₀(s₁).")
            out.append(FigureInfo(name, title, caption, png, svg))
    return out


# 5 ---------------------------------------------------------------------------------------
def bound_inputs(g: Group, problem: Any) -> tuple[dict[str, Any] | None, str]:
    """Theorem 5.4 / 5.1 arguments from the group's run config (and the environment).

    beta_1, tau, lam, delta from the run config; beta_2 its ``beta_2_paper_formula`` (else
    ``beta_2_initial``, else the paper's formula recomputed); d, H and the feature bound L
    from the config if recorded, else from the environment (L = 1 if neither has it).
    Returns (None, reason) when something is missing.
    """
    from safelsvi import theory

    if not g.runs:
        return None, "no run config"
    cfg = g.config
    d = cfg.get("d", cfg.get("feature_dim", getattr(problem, "feature_dim", None)))
    h = cfg.get("horizon", cfg.get("H", getattr(problem, "horizon", None)))
    lam, delta, tau, beta_1 = (cfg.get(k) for k in ("lam", "delta", "tau", "beta_1"))
    feature_bound, bound_source = cfg.get("feature_bound"), "recorded"
    if _finite(feature_bound) is None:
        feature_bound, bound_source = getattr(problem, "feature_bound", None), "environment"
    if _finite(feature_bound) is None:
        feature_bound, bound_source = 1.0, "default"
    missing = [k for k, v in {"d": d, "H": h, "lam": lam, "delta": delta, "tau": tau,
                              "beta_1": beta_1}.items() if _finite(v) is None]
    if missing:
        return None, f"the run config lacks {', '.join(missing)}"
    beta_2, source = _finite(cfg.get("beta_2_paper_formula")), "Section 4 formula"
    if beta_2 is None:
        beta_2, source = _finite(cfg.get("beta_2_initial")), "initial value"
    if beta_2 is None and _finite(cfg.get("sigma")) is not None:
        try:
            beta_2 = theory.beta_2_paper(float(cfg["sigma"]), int(d), g.n_episodes, int(h),
                                         float(lam), float(delta), cfg.get("gamma_norm_bound"))
            source = "Section 4 formula, recomputed"
        except (ValueError, TypeError):
            beta_2 = None
    if beta_2 is None:
        return None, "the run config lacks beta_2"
    return {"d": int(d), "horizon": int(h), "lam": float(lam), "delta": float(delta),
            "tau": float(tau), "beta_1": float(beta_1), "beta_2": float(beta_2),
            "feature_bound": float(feature_bound), "beta_2_source": source,
            "feature_bound_source": bound_source}, ""


def regret_bound_curve(g: Group, inputs: dict[str, Any], ks: np.ndarray) -> np.ndarray:
    """Theorem 5.4's bound (Theorem 5.1's when K' = 0) at each number of episodes in ``ks``."""
    from safelsvi import theory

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
        return [_skip("regret_vs_bound", "Regret against the bound", "no results")]
    for env in data.envs():
        sets = data.figure_sets(env)
        if not any(g.is_safe_algorithm for _, _, gs in sets for g in gs):
            out.append(_skip(f"regret_vs_bound_{_slug(env)}", f"Regret against Theorem 5.4 on "
                             f"{env}", "no NCS-LSVI / SLUCB-QVI runs"))
            continue
        for suffix, title_suffix, members in sets:
            name = f"regret_vs_bound_{_slug(env)}{suffix}"
            title = f"Regret against Theorem 5.4 on {env}{title_suffix}"
            cands = [g for g in members if g.is_safe_algorithm
                     and "cumulative_regret" in g.columns]
            if not cands:
                out.append(_skip(name, title, "no NCS-LSVI / SLUCB-QVI regret in the table"))
                continue
            drawn, reasons = [], []
            for g in cands:
                inputs, why = bound_inputs(g, data.problem(env, g.env_kwargs))
                if inputs is None:
                    reasons.append(f"{g.base_label()}: {why}")
                    logger.info("bound for %s on %s skipped: %s", g.base_label(), env, why)
                else:
                    drawn.append((g, inputs))
            if not drawn:
                out.append(_skip(name, title, "; ".join(reasons)))
                continue
            labels = _labels([g for g, _ in drawn])
            fig = _new_figure(COLUMN_WIDTH_IN, 2.6 + 0.19 * math.ceil((len(drawn) + 4) / 2))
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
            legend_title = f"measured: mean over {_seed_phrase(cands)}"
            if any_star:
                legend_title += "\n*Theorem 5.1 for K′ = 0"
            _legend_below(fig, handles, title=legend_title)
            png, svg = _save(fig, fig_dir, name)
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


FIGURE_FUNCTIONS: tuple[Callable[[ResultsData, Path], list[FigureInfo]], ...] = (
    plot_cumulative_regret,
    plot_violations,
    plot_lane_trace,
    plot_safe_sets,
    plot_regret_vs_bound,
)


def render_figures(out_dir: str | Path, data: ResultsData | None = None) -> list[FigureInfo]:
    """Draw every figure; one :class:`FigureInfo` per figure, drawn or skipped.

    Also writes ``figures/index.json`` (file names, captions, skip reasons).
    """
    from matplotlib import rc_context

    out = Path(out_dir)
    data = data if data is not None else load_results(out)
    fig_dir = out / schema.FIGURES_DIR
    infos: list[FigureInfo] = []
    with rc_context(_style()):
        for func in FIGURE_FUNCTIONS:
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


def make_figures(out_dir: str | Path) -> list[Path]:
    """Write the figures of ``out_dir`` into ``out_dir/figures`` (PNG at 200 dpi and SVG).

    Returns the paths written (PNG then SVG of each drawn figure); a figure whose data are
    absent is skipped with a logged reason (see ``figures/index.json``).
    """
    paths: list[Path] = []
    for info in render_figures(out_dir):
        if info.png is not None and info.svg is not None:
            paths += [info.png, info.svg]
    return paths
