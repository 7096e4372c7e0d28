"""Result files: per-run tables, atomic writes, the merged table and summary.json.

The layout and the columns are those of :mod:`safelsvi.analysis.schema`.  Details
fixed here:

* **dtypes** are stable: ``int64``, ``float64`` and ``string`` only (a swept
  hyperparameter's column is ``int64`` if all its values are integers, ``float64`` if all
  are numbers, else ``string`` with non-strings as JSON; null where the run's algorithm
  has no such hyperparameter or its value is None).
* **per-step columns**, grouped by pattern then step (then constraint):
  ``safe_set_size_h0..h{H-1}``, ``constraint_value_h0..`` (``constraint_value_h{h}_c{j}``
  when the problem has m > 1 constraints), ``margin_h0..`` (min over constraints).  A
  merged table over environments of different H or m has the union, null where absent.
* **atomic writes**: every file is written to ``.<name>.<pid>.<random>.tmp`` in the same
  directory, fsynced, then ``os.replace``-d onto its name (and the directory fsynced), so
  a killed run never leaves a partial file under a final name.  Within a run the
  ``.npz`` and ``.json`` are written first and the ``.parquet`` last: a readable run
  parquet means the run is complete.
* **snapshots** (``runs/<run_id>.npz``): ``episodes`` (int64, the snapshot episodes) and,
  for each episode ``k``, ``ep{k}_actions``, ``ep{k}_estimated``, ``ep{k}_masked``
  and ``ep{k}_truly_safe`` (see
  :func:`safelsvi.agents.safe_set_snapshot`).
* **runs/<run_id>.json** is the record's config (``TrainingRecord.config``; its ``seed``
  is the SeedSequence entropy, i.e. the root seed, and ``env`` the short id) plus
  ``run_id``, ``run_seed`` (the seed index of the table), ``root_seed``, ``spawn_key``,
  ``env_kwargs``, ``setting`` and ``optimal_value``.

summary.json
------------
A JSON list, one object per (env, algorithm, setting) in order of first appearance in the
run list, with the keys :data:`~safelsvi.analysis.schema.SUMMARY_KEYS`:

* ``final_cumulative_regret_mean``: mean over seeds of each seed's last
  ``cumulative_regret``; ``final_cumulative_regret_ci95``: ``[low, high]``, the 2.5 and
  97.5 percentiles of the means of ``bootstrap_resamples`` (10000) resamples of the seeds
  with replacement, drawn with ``numpy.random.default_rng(bootstrap_seed)`` (12345) anew
  for every entry as ``rng.integers(0, n_seeds, size=(resamples, n_seeds))``.
* ``total_violations``: sum of ``violations`` over all episodes and seeds;
  ``seeds_with_violation``: the number of seeds with at least one violation.
* ``loglog_slope_phase2``: the least-squares slope (``numpy.polyfit`` of degree 1) of
  ``log R(t)`` against ``log t`` over phase 2, where ``t = 1, 2, ...`` is the 1-based
  episode index within phase 2 and ``R(t)`` the phase-2 cumulative regret (the sum of
  the regrets of the first ``t`` phase-2 episodes) averaged over seeds; points with
  ``R(t) <= 0`` are skipped; NaN with fewer than two points (e.g. no phase 2).  A slope
  near 0.5 is the sqrt(K) regret of the theory.  A fit over the whole of phase 2 mixes
  the transient with the rate: the tail decides it.
* the tail of phase 2 (:func:`~safelsvi.analysis.statistics.tail_trend`, the seeds'
  phase-2 regrets cut to the shortest): ``tail_rate`` (the local log-log slope of the
  seed-mean cumulative regret over the last decade of phase 2), ``tail_ratio`` (mean
  per-episode regret over its last 10% divided by that over the 10% ending at mid-run),
  ``tail_regret_per_episode`` (over the last 10%), each with its ``..._ci95`` from the
  same bootstrap, ``tail_episodes`` and ``tail_class`` (``converged``, ``sublinear``,
  ``plateau``, ``not sublinear``, ``inconclusive``: statistics.classify_tail); NaN and
  null with fewer than 20 phase-2 episodes.
* All statistics are :mod:`safelsvi.analysis.statistics`'s.
* ``k_prime``, ``optimal_value``: from the runs' configs (``k_prime`` null for algorithms
  without one); ``guarantee_void``: true if any run's config says so;
  ``guarantee_notes``: the distinct notes of the runs, in order.
* NaN is written as the JSON token ``NaN`` (Python's ``json`` reads it back).
"""

from __future__ import annotations

import io
import json
import math
import os
import re
import secrets
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from safelsvi.agents.record import ENV_COUNTER_PREFIX
from safelsvi.analysis.schema import (
    BASE_COLUMNS,
    NONDETERMINISTIC_COLUMNS,
    RUNS_DIR,
    STEP_COLUMN_PATTERNS,
    SUMMARY_FILE,
    SUMMARY_KEYS,
    TABLE_FILE,
)
from safelsvi.analysis.statistics import (
    BOOTSTRAP_RESAMPLES,
    BOOTSTRAP_SEED,
    bootstrap_ci,
    loglog_slope,
    seed_mean_phase2_curve,
    tail_trend,
)
from safelsvi.validation import is_int, is_real

__all__ = [
    "atomic_write_bytes",
    "merge_tables",
    "read_table",
    "run_table",
    "summarize",
    "swept_column_types",
    "tables_equal",
]

_INT_BASE = {"seed", "episode", "phase", "violations", "unsafe_in_safe_set", "safe_set_size"}
_STR_BASE = {"env", "algorithm", "setting"}
_STEP_RE = re.compile(r"^(safe_set_size|constraint_value|margin)_h(\d+)(?:_c(\d+))?$")
_PATTERN_ORDER = {p.split("_h{h}")[0]: i for i, p in enumerate(STEP_COLUMN_PATTERNS)}


def _pa() -> Any:
    try:
        import pyarrow as pa
        import pyarrow.parquet
    except ModuleNotFoundError:  # pragma: no cover - pyarrow is a test dependency
        raise ImportError("result tables need pyarrow: pip install safelsvi[tables]") from None
    return pa


# ------------------------------------------------------------------------ atomic files
def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a fsynced temporary file and ``os.replace``."""
    path = Path(path)
    tmp = path.parent / f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    try:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view):]
        os.fsync(fd)
    except BaseException:
        os.close(fd)
        tmp.unlink(missing_ok=True)
        raise
    os.close(fd)
    try:
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    try:
        dir_fd = os.open(path.parent, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(dir_fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(dir_fd)


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (set, frozenset, tuple)):
        return list(obj)
    if isinstance(obj, Path):
        return str(obj)
    return repr(obj)


def json_bytes(obj: Any) -> bytes:
    return (json.dumps(obj, indent=2, allow_nan=True, default=_json_default) + "\n").encode()


def table_bytes(table: Any) -> bytes:
    pa = _pa()
    sink = pa.BufferOutputStream()
    pa.parquet.write_table(table, sink)
    return sink.getvalue().to_pybytes()


def npz_bytes(arrays: Mapping[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


def snapshot_arrays(snapshots: Mapping[int, Mapping[str, np.ndarray]]) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {"episodes": np.array(sorted(snapshots), dtype=np.int64)}
    for k in sorted(snapshots):
        for name, array in snapshots[k].items():
            out[f"ep{k}_{name}"] = np.asarray(array)
    return out


# ------------------------------------------------------------------------------ tables
def swept_column_types(values: Iterable[Any]) -> str:
    """``int64``, ``float64`` or ``string`` for a swept hyperparameter's values."""
    present = [v for v in values if v is not None]
    if present and all(is_int(v) for v in present):
        return "int64"
    if present and all(is_real(v) for v in present):
        return "float64"
    return "string"


def _swept_value(value: Any, kind: str) -> Any:
    if value is None:
        return None
    if kind == "int64":
        return int(value)
    if kind == "float64":
        return float(value)
    return value if isinstance(value, str) else json.dumps(value, sort_keys=True)


def _arrow_type(kind: str) -> Any:
    pa = _pa()
    return {"int64": pa.int64(), "float64": pa.float64(), "string": pa.string()}[kind]


def run_table(record: Any, *, env: str, algorithm: str, setting: str, seed: int,
              swept: Sequence[tuple[str, str, Any]] = (),
              metadata: Mapping[str, str] | None = None) -> Any:
    """The tidy table of one run (a ``pyarrow.Table``).

    Args:
        record: the run's :class:`~safelsvi.agents.TrainingRecord`.
        swept: ``(name, kind, value)`` for every swept hyperparameter of the experiment,
            ``kind`` from :func:`swept_column_types`.
        metadata: key/value strings stored in the file's schema metadata.
    """
    pa = _pa()
    n = len(record)
    cols: dict[str, Any] = {}
    ssize = np.asarray(record["safe_set_size"], dtype=np.int64).reshape(n, -1)
    for name in BASE_COLUMNS:
        if name in _STR_BASE:
            value = {"env": env, "algorithm": algorithm, "setting": setting}[name]
            cols[name] = pa.array([value] * n, type=pa.string())
        elif name == "seed":
            cols[name] = pa.array(np.full(n, seed, dtype=np.int64), type=pa.int64())
        elif name == "safe_set_size":
            cols[name] = pa.array(ssize[:, 0], type=pa.int64())
        elif name in _INT_BASE:
            cols[name] = pa.array(np.asarray(record[name]).astype(np.int64), type=pa.int64())
        else:
            cols[name] = pa.array(np.asarray(record[name], dtype=np.float64),
                                  type=pa.float64())
    values = np.asarray(record["step_constraint_values"], dtype=np.float64)
    margins = np.asarray(record["step_margins"], dtype=np.float64)
    horizon = ssize.shape[1]
    values = values.reshape(n, horizon, -1)
    margins = margins.reshape(n, horizon, -1)
    m = values.shape[2]
    for h in range(horizon):
        cols[f"safe_set_size_h{h}"] = pa.array(ssize[:, h], type=pa.int64())
    for h in range(horizon):
        if m == 1:
            cols[f"constraint_value_h{h}"] = pa.array(values[:, h, 0], type=pa.float64())
        else:
            for j in range(m):
                cols[f"constraint_value_h{h}_c{j}"] = pa.array(values[:, h, j],
                                                               type=pa.float64())
    for h in range(horizon):
        cols[f"margin_h{h}"] = pa.array(margins[:, h, :].min(axis=1) if m else
                                        np.full(n, np.nan), type=pa.float64())
    for name in record.columns:  # the environment's own counts (episode_counters)
        if name.startswith(ENV_COUNTER_PREFIX):
            cols[name] = pa.array(np.asarray(record[name]).astype(np.int64), type=pa.int64())
    for name, kind, value in swept:
        cols[name] = pa.array([_swept_value(value, kind)] * n, type=_arrow_type(kind))
    table = pa.table(cols)
    if metadata:
        table = table.replace_schema_metadata({k: str(v) for k, v in metadata.items()})
    return table


def _column_key(name: str, swept: Sequence[str]) -> tuple[int, ...]:
    if name in BASE_COLUMNS:
        return (0, BASE_COLUMNS.index(name))
    m = _STEP_RE.match(name)
    if m:
        return (1, _PATTERN_ORDER[m.group(1)], int(m.group(2)),
                -1 if m.group(3) is None else int(m.group(3)))
    if name in swept:
        return (2, list(swept).index(name))
    return (3,)


def merge_tables(tables: Sequence[Any], swept: Sequence[str] = ()) -> Any:
    """Concatenate run tables in order; the union of their columns, null where absent."""
    pa = _pa()
    types: dict[str, Any] = {}
    for t in tables:
        for f in t.schema:
            types.setdefault(f.name, f.type)
    names = sorted(types, key=lambda c: (_column_key(c, swept), list(types).index(c)))
    schema = pa.schema([(name, types[name]) for name in names])
    parts = []
    for t in tables:
        t = t.replace_schema_metadata(None)
        arrays = [t.column(name) if name in t.column_names
                  else pa.nulls(t.num_rows, type=types[name]) for name in names]
        parts.append(pa.Table.from_arrays(arrays, schema=schema))
    if not parts:
        return schema.empty_table()
    return pa.concat_tables(parts).combine_chunks()


def read_table(path: str | Path) -> Any:
    """A parquet file as a ``pyarrow.Table``."""
    pa = _pa()
    return pa.parquet.read_table(str(path))


def tables_equal(a: Any, b: Any, ignore: Sequence[str] = NONDETERMINISTIC_COLUMNS) -> bool:
    """Equal schemas and values, apart from the ``ignore`` columns (wall-clock time)."""
    def strip(t: Any) -> Any:
        t = t.replace_schema_metadata(None)
        return t.drop_columns([c for c in ignore if c in t.column_names])
    return bool(strip(a).equals(strip(b)))


# ----------------------------------------------------------------------------- summary
def summarize(table: Any, run_configs: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """summary.json entries from the merged table and the runs' JSON configs."""
    cols = {name: table.column(name).to_numpy(zero_copy_only=False)
            for name in ("env", "algorithm", "setting", "seed", "episode", "phase",
                         "regret", "cumulative_regret", "violations")}
    groups: dict[tuple[str, str, str], list[int]] = {}
    for i, key in enumerate(zip(cols["env"], cols["algorithm"], cols["setting"],
                                        strict=True)):
        groups.setdefault(tuple(str(k) for k in key), []).append(i)
    configs: dict[tuple[str, str, str], list[Mapping[str, Any]]] = {}
    for cfg in run_configs:
        key = (str(cfg.get("env")), str(cfg.get("algorithm")), str(cfg.get("setting")))
        configs.setdefault(key, []).append(cfg)
    out = []
    for key, rows in groups.items():
        rows_arr = np.asarray(rows)
        seeds = list(dict.fromkeys(cols["seed"][rows_arr].tolist()))
        finals, curves, violations, seeds_violating, episodes = [], [], 0, 0, 0
        for seed in seeds:
            sel = rows_arr[cols["seed"][rows_arr] == seed]
            sel = sel[np.argsort(cols["episode"][sel], kind="stable")]
            finals.append(float(cols["cumulative_regret"][sel][-1]))
            phase2 = sel[cols["phase"][sel] == 2]
            curves.append(cols["regret"][phase2])
            v = int(cols["violations"][sel].sum())
            violations += v
            seeds_violating += int(v > 0)
            episodes = max(episodes, len(sel))
        cfgs = configs.get(key, [])
        notes: list[str] = []
        for cfg in cfgs:
            for note in cfg.get("guarantee_notes", []) or []:
                if note not in notes:
                    notes.append(note)
        first = cfgs[0] if cfgs else {}
        optimal = first.get("optimal_value")
        entry = {
            "env": key[0],
            "algorithm": key[1],
            "setting": key[2],
            "n_seeds": len(seeds),
            "episodes": int(first.get("episodes", episodes)),
            "k_prime": first.get("k_prime"),
            "final_cumulative_regret_mean": float(np.mean(finals)),
            "final_cumulative_regret_ci95": list(bootstrap_ci(finals)),
            "bootstrap_seed": BOOTSTRAP_SEED,
            "bootstrap_resamples": BOOTSTRAP_RESAMPLES,
            "total_violations": int(violations),
            "seeds_with_violation": int(seeds_violating),
            "loglog_slope_phase2": loglog_slope(seed_mean_phase2_curve(curves)),
            **_tail_entry(curves),
            "optimal_value": math.nan if optimal is None else float(optimal),
            "guarantee_void": bool(any(cfg.get("guarantee_void", False) for cfg in cfgs)),
            "guarantee_notes": notes,
        }
        out.append({k: entry[k] for k in SUMMARY_KEYS})
    return out


def _tail_entry(curves: Sequence[np.ndarray]) -> dict[str, Any]:
    """summary.json's tail keys from the seeds' phase-2 regrets (cut to the shortest)."""
    length = min((len(c) for c in curves), default=0)
    trend = tail_trend(np.array([c[:length] for c in curves], dtype=float)) if length else None
    if trend is None:
        nan2 = [math.nan, math.nan]
        return {"tail_episodes": length, "tail_rate": math.nan, "tail_rate_ci95": nan2,
                "tail_ratio": math.nan, "tail_ratio_ci95": nan2,
                "tail_regret_per_episode": math.nan, "tail_regret_per_episode_ci95": nan2,
                "tail_class": None}
    return trend.to_dict()


def write_merged(out_dir: str | Path, run_ids: Sequence[str], swept: Sequence[str],
                 run_configs: Sequence[Mapping[str, Any]]) -> tuple[Any, list[dict[str, Any]]]:
    """Write episodes.parquet and summary.json from the run files; returns both."""
    out_dir = Path(out_dir)
    tables = [read_table(out_dir / RUNS_DIR / f"{run_id}.parquet") for run_id in run_ids]
    table = merge_tables(tables, swept)
    atomic_write_bytes(out_dir / TABLE_FILE, table_bytes(table))
    summary = summarize(table, run_configs)
    atomic_write_bytes(out_dir / SUMMARY_FILE, json_bytes(summary))
    return table, summary
