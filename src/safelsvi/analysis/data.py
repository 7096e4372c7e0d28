"""One model of a results directory (:mod:`safelsvi.analysis.schema`) for the figures and
the report: :func:`load_results` -> :class:`ResultsData` of :class:`Group` s (one per
(env, algorithm, setting)) and their :class:`RunInfo` s.

What is read, and from where (nothing else is looked at):

* ``episodes.parquet``: each group's per-episode numeric columns as (n_seeds, K) arrays,
  and its value of every swept hyperparameter from the table's typed swept columns
  (``int64`` / ``float64`` / ``string``, null where the algorithm has none;
  :func:`safelsvi.running.results.swept_column_types`) -> :attr:`Group.params`;
* ``summary.json`` (a JSON list, :data:`~safelsvi.analysis.schema.SUMMARY_KEYS`);
* ``runs/<run_id>.json``: the run's resolved config, with its ``setting`` and ``run_seed``
  (the runner writes both), and ``runs/<run_id>.npz``, its safe-set snapshots;
* ``config.json``.

Without a table (a summary-only directory), :attr:`Group.params` are the run configs'
values of the hyperparameters whose recorded values differ between groups.

K' (:attr:`Group.k_prime`) is the ``k_prime`` the runs recorded (their run config; a
directory without run files: summary.json's copy of it; with ``k_prime="auto"`` the
measured phase-2 start); the phase-2 start (:attr:`Group.phase2_start`) is read off the
table's ``phase`` column.  The setting label
is a key, never parsed for values.  The one exception is :func:`match_group`'s matching of
a run config that has no ``setting`` (kept for directories written by hand).

Radii families: the safe groups of an environment whose swept values differ in more than
``k_prime`` are separate families; a family whose run config has every value of one of the
provider's named families (:class:`safelsvi.analysis.provider.Provider`) is shown as
"<name> radii".
"""

from __future__ import annotations

import json
import logging
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from safelsvi.agents import ALGORITHMS, resolve_algorithm
from safelsvi.analysis import schema, statistics
from safelsvi.analysis.provider import Provider, resolve
from safelsvi.analysis.style import REFERENCE_COLOURS, SAFE_COLOURS, slug
from safelsvi.envs import make
from safelsvi.problem import is_linear_mdp

__all__ = [
    "Group",
    "ResultsData",
    "RunInfo",
    "finite",
    "load_results",
    "match_group",
    "short_env",
]

logger = logging.getLogger(__name__)

# the runner writes ep{k}_<field>; the test helpers of the figures write episode{k}_<field>
_SNAPSHOT_KEY = re.compile(r"(?:episode|ep)(\d+)_(actions|estimated|masked|truly_safe)")
_SNAPSHOT_FIELDS = {"actions", "estimated", "masked", "truly_safe"}
_STEP_COLUMN = re.compile("|".join(p.replace("{h}", r"\d+") + r"(?:_c\d+)?"
                                   for p in schema.STEP_COLUMN_PATTERNS))


# ------------------------------------------------------------------------------ helpers
def short_env(env: Any) -> str:
    """The environment id without the ``safelsvi/`` namespace."""
    env = str(env)
    return env.split("/", 1)[1] if env.startswith("safelsvi/") else env


def finite(x: Any) -> float | None:
    """``x`` as a finite float, else None (bools and non-numbers included)."""
    if isinstance(x, bool):
        return None
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _same_value(a: Any, b: Any) -> bool:
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not (
        isinstance(a, bool) or isinstance(b, bool)
    ):
        return math.isclose(float(a), float(b), rel_tol=1e-9, abs_tol=1e-12)
    return str(a) == str(b)


# ------------------------------------------------------------------------------ the model
@dataclass
class RunInfo:
    """One run's files: ``runs/<run_id>.json`` (its config) and ``runs/<run_id>.npz``."""

    run_id: str
    config: dict[str, Any]
    npz_path: Path | None
    seed: int | None = None

    def snapshots(self) -> dict[int, dict[str, np.ndarray]]:
        """episode -> {"actions", "estimated", "masked", "truly_safe"} (empty if none)."""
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
    #: its value of each swept hyperparameter (the table's typed columns; None: not set)
    params: dict[str, Any] = field(default_factory=dict)
    k_prime: int | None = None
    color: str = SAFE_COLOURS[0]
    #: the swept values but k_prime: safe groups with the same family differ only in K'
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
    def phase2_length(self) -> int:
        start = self.phase2_start
        return 0 if start is None else self.n_episodes - start

    @property
    def algorithm_class(self) -> type | None:
        """The registered class of the runs' algorithm (None: one this version does not know)."""
        return ALGORITHMS.get(self.algorithm)

    @property
    def is_safe_algorithm(self) -> bool:
        """An algorithm with an estimated safe set (the class's ``has_safe_set``)."""
        return bool(getattr(self.algorithm_class, "has_safe_set", False))

    @property
    def config(self) -> dict[str, Any]:
        """The first run's config ({} without run files)."""
        return self.runs[0].config if self.runs else {}

    @property
    def env_kwargs(self) -> dict[str, Any]:
        kwargs = self.config.get("env_kwargs")
        return dict(kwargs) if isinstance(kwargs, dict) else {}

    @property
    def bootstrap_params(self) -> tuple[int, int]:
        """(resamples, seed) of the bootstrap: summary.json's, else the statistics' defaults."""
        s = self.summary or {}
        resamples, seed = finite(s.get("bootstrap_resamples")), finite(s.get("bootstrap_seed"))
        return (int(resamples) if resamples and resamples >= 1
                else statistics.BOOTSTRAP_RESAMPLES,
                int(seed) if seed is not None and seed >= 0 else statistics.BOOTSTRAP_SEED)

    def phase2_regret(self) -> np.ndarray | None:
        """Per seed, the cumulative regret of phase 2: shape (n_seeds, phase-2 episodes)."""
        if "regret" not in self.columns:
            return None
        return statistics.phase2_cumulative_regret(self.columns["regret"], self.phase2_start)

    def violation_counts(self) -> tuple[int, int, int] | None:
        """(total violations, seeds with a violation, seeds) from the table, else the summary."""
        if "violations" in self.columns:
            per_seed = self.columns["violations"].sum(axis=1)
            return int(per_seed.sum()), int(np.count_nonzero(per_seed)), self.n_seeds
        s = self.summary or {}
        if finite(s.get("total_violations")) is not None:
            return (int(s["total_violations"]), int(finite(s.get("seeds_with_violation")) or 0),
                    self.n_seeds)
        return None

    def base_label(self) -> str:
        cls = self.algorithm_class
        name = getattr(cls, "label", self.algorithm)
        if getattr(cls, "has_phase_one", False) and self.k_prime is not None:
            return f"{name}, K′={self.k_prime}"
        if self.is_safe_algorithm and not getattr(cls, "has_phase_one", False):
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
    #: what the directory is read against (named families, figures, claims)
    provider: Provider = field(default_factory=lambda: resolve("none"))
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
        return [(f"__{slug(label or fam)}", f" ({label or fam})", gs + refs)
                for fam, label, gs in families]

    def problem(self, env: str, env_kwargs: dict[str, Any] | None = None) -> Any:
        """The environment instance (cached; None if it cannot be constructed)."""
        key = env + json.dumps(env_kwargs or {}, sort_keys=True, default=str)
        if key not in self._envs:
            self._envs[key] = _make_env(env, env_kwargs or {})
        return self._envs[key]

    def problem_of(self, env: str) -> Any:
        """The environment as its first group's runs built it (None if it cannot be)."""
        groups = self.groups_of(env)
        return self.problem(env, groups[0].env_kwargs if groups else {})

    def is_linear_mdp(self, env: str) -> bool | None:
        """Whether the environment is a linear MDP for its features (Assumption 2.1), as
        :func:`safelsvi.problem.is_linear_mdp` reads it; None also if it cannot be built."""
        problem = self.problem_of(env)
        return None if problem is None else is_linear_mdp(problem)

    def is_constraint_linear(self, env: str) -> bool:
        """Whether the constraint is linear in phi (Assumption 2.1's c = <phi, gamma*>):
        False only where the environment says so (``linear_constraint = False``)."""
        return bool(getattr(self.problem_of(env), "linear_constraint", True))

    def is_star_convex(self, env: str) -> bool:
        """Whether the environment declares Assumption 3.1 (star-convex feature sets)."""
        return "3.1" in (getattr(self.problem_of(env), "declared_assumptions", None) or ())


def _make_env(env: str, env_kwargs: dict[str, Any]) -> Any:
    """The registered environment (with the run's constructor arguments), or None."""
    try:
        return make(env, **env_kwargs).unwrapped  # the protocol object
    except Exception as exc:
        logger.info("environment %s could not be constructed: %s", env, exc)
        return None


# ------------------------------------------------------------------------------ matching
def match_group(run: RunInfo, groups: Sequence[Group]) -> Group | None:
    """The group of a run config: its (env, algorithm, ``setting``).

    A config without a ``setting`` (written by hand; the runner always writes one) is
    matched by its values: the only candidate group, else the one whose swept values
    (:attr:`Group.params`, read from the table's typed columns) it has, else the default.
    No setting string is parsed.
    """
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

    def swept(g: Group) -> dict[str, Any]:  # None in a typed column: not set in that run
        return {k: v for k, v in g.params.items() if v is not None}

    matching = [g for g in cands if (values := swept(g)) and all(
        _same_value(value_of(k), v) for k, v in values.items())]
    if len(matching) == 1:
        return matching[0]
    pool = matching or [g for g in cands if g.setting == "default"]
    return max(pool, key=lambda g: len(g.setting)) if pool else None


# ------------------------------------------------------------------------------ loading
def _recorded_k_prime(g: Group) -> int | None:
    """The K' the runs recorded; with ``k_prime="auto"`` the measured phase-2 start."""
    source = g.config if g.runs else (g.summary or {})
    k_prime = source.get("k_prime")
    if finite(k_prime) is not None:
        return int(k_prime)
    if k_prime is not None and g.is_safe_algorithm:  # "auto": where phase 2 began
        return g.phase2_start
    return None


def _config_swept(groups: Sequence[Group]) -> list[str]:
    """Without a table: the hyperparameters whose recorded values differ between groups."""
    values: dict[str, set[str]] = {}
    for g in groups:
        if not g.runs:
            continue
        try:
            names = [n for n in resolve_algorithm(g.algorithm).Config.names() if n != "episodes"]
        except Exception:  # an algorithm this version does not know: no hyperparameters
            continue
        for name in names:
            if name in g.config:
                values.setdefault(name, set()).add(json.dumps(g.config[name], sort_keys=True))
    return sorted(name for name, seen in values.items() if len(seen) > 1)


def _name_families(groups: list[Group], named: Mapping[str, Mapping[str, Any]]) -> None:
    """Set ``family`` and ``family_label`` of the safe groups, environment by environment."""
    def rest_of(g: Group) -> dict[str, Any]:  # the swept values but K', a None is unset
        return {k: v for k, v in sorted(g.params.items()) if k != "k_prime" and v is not None}

    for g in groups:
        g.family = ",".join(f"{k}={v}" for k, v in rest_of(g).items()) or "default"
    for env in dict.fromkeys(g.env for g in groups):
        safe = [g for g in groups if g.env == env and g.is_safe_algorithm]
        if len({g.family for g in safe}) < 2:
            continue
        for g in safe:
            label, covered = "", set()
            for name, values in named.items():
                if values and all(k in g.config and _same_value(g.config[k], v)
                                  for k, v in values.items()):
                    label, covered = f"{name} radii", set(values)
                    break
            rest = [f"{k}={v}" for k, v in rest_of(g).items() if k not in covered]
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


def _read_json(path: Path, notes: list[str]) -> Any:
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text())
    except ValueError as exc:
        notes.append(f"{path.name} could not be read: {exc}")
        return None


def _table_groups(out: Path, notes: list[str]) -> tuple[dict[tuple[str, str, str], Group],
                                                        list[str], bool]:
    """The groups of episodes.parquet, the table's columns and whether it was read."""
    import pyarrow.parquet as pq

    path = out / schema.TABLE_FILE
    if not path.exists():
        notes.append(f"no {schema.TABLE_FILE}")
        return {}, [], False
    try:
        table = pq.read_table(path)
    except Exception as exc:  # unreadable file: say so, draw what we can
        notes.append(f"{schema.TABLE_FILE} could not be read: {exc}")
        return {}, [], False
    names = table.column_names
    needed = {"env", "algorithm", "setting", "seed", "episode"}
    if not needed <= set(names):
        notes.append(f"{schema.TABLE_FILE} lacks columns {sorted(needed - set(names))}")
        return {}, [], False
    cols = {name: table.column(name).to_numpy(zero_copy_only=False) for name in names}
    swept = [c for c in names if c not in schema.BASE_COLUMNS and not _STEP_COLUMN.fullmatch(c)]
    env_col = np.array([short_env(e) for e in cols["env"]], dtype=object)
    algo_col = cols["algorithm"].astype(str).astype(object)
    set_col = cols["setting"].astype(str).astype(object)
    seed_col = cols["seed"].astype(np.int64)
    ep_col = cols["episode"].astype(np.int64)
    numeric = [c for c, v in cols.items()
               if c not in ("env", "algorithm", "setting") and v.dtype.kind in "biuf"]
    groups: dict[tuple[str, str, str], Group] = {}
    for key in dict.fromkeys(zip(env_col, algo_col, set_col, strict=True)):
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
        group_cols = {c: cols[c][idx].astype(np.float64 if cols[c].dtype.kind == "f"
                                             else np.int64) for c in numeric}
        params = {name: table.column(name)[int(rows[0])].as_py() for name in swept}
        groups[key] = Group(*key, seeds=seeds, columns=group_cols, params=params)
    return groups, names, True


def load_results(out_dir: str | Path, provider: Provider | str | None = None) -> ResultsData:
    """Read a results directory (missing parts are noted in ``notes``, never raised).

    ``provider`` (:func:`safelsvi.analysis.provider.resolve`; default the paper's) names
    the radii families.
    """
    reader = resolve(provider)
    out = Path(out_dir)
    notes: list[str] = []
    groups, table_columns, has_table = _table_groups(out, notes)

    summary = _read_json(out / schema.SUMMARY_FILE, notes)
    if summary is None and not (out / schema.SUMMARY_FILE).exists():
        notes.append(f"no {schema.SUMMARY_FILE}")
    for entry in summary if isinstance(summary, list) else []:
        if not isinstance(entry, dict):
            continue
        key = (short_env(entry.get("env", "?")), str(entry.get("algorithm", "?")),
               str(entry.get("setting", "default")))
        if key not in groups:
            groups[key] = Group(*key)
        groups[key].summary = entry

    group_list = list(groups.values())
    runs_dir = out / schema.RUNS_DIR
    for path in sorted(runs_dir.glob("*.json")) if runs_dir.is_dir() else ():
        cfg = _read_json(path, notes)
        if not isinstance(cfg, dict):
            continue
        npz = path.with_suffix(".npz")
        seed = cfg.get("run_seed")
        run = RunInfo(path.stem, cfg, npz if npz.exists() else None,
                      int(seed) if finite(seed) is not None else None)
        g = match_group(run, group_list)
        if g is None:
            notes.append(f"run {path.stem}: no matching (env, algorithm, setting)")
            continue
        g.runs.append(run)
    for g in group_list:
        g.runs.sort(key=lambda r: (r.seed if r.seed is not None else 1 << 62, r.run_id))
        g.k_prime = _recorded_k_prime(g)
    if not has_table:  # no typed columns: the swept values the run configs recorded
        swept = _config_swept(group_list)
        for g in group_list:
            g.params = {name: g.config[name] for name in swept if name in g.config}
    _name_families(group_list, reader.families)
    _assign_colours(group_list)

    config = _read_json(out / schema.CONFIG_FILE, notes)
    return ResultsData(out, group_list, table_columns, has_table, summary is not None,
                       config if isinstance(config, dict) else None, notes, reader)
