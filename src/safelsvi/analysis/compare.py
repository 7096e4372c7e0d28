"""Are two results directories the same experiment's same numbers?

``safelsvi compare A B`` (or :func:`compare_results`) checks that two results directories
written by the runner hold identical data in everything but wall-clock time:

- every Parquet table (the merged ``episodes.parquet`` and each ``runs/*.parquet``): the same
  schema and bit-identical values, apart from :data:`schema.NONDETERMINISTIC_COLUMNS`;
- every JSON file (``summary.json``, ``config.json``, each run's config): equal after the
  keys in :data:`VOLATILE_KEYS` (the package version, wall time) are dropped; floats are
  compared exactly, as Python reads them back;
- every ``.npz`` (the safe-set snapshots): the same arrays, bit for bit.

Figures and ``report.md`` are derived from these files, so they are not compared: the report
carries the version, and image bytes depend on the matplotlib build.  It is the check behind
"a reproduction's tables are bit-identical before and after a change"; a refactoring is
verified by running the same command on the commit before and after and comparing.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from safelsvi.analysis.schema import NONDETERMINISTIC_COLUMNS
from safelsvi.validation import DiffStyle, first_nested_difference

__all__ = ["VOLATILE_KEYS", "compare_results"]

#: JSON keys whose values may differ between two runs of the same experiment.
VOLATILE_KEYS = frozenset({"safelsvi_version", "wall_time_s"})

_SUFFIXES = (".parquet", ".json", ".npz")
_SKIPPED_DIRS = {"figures"}


def _files(root: Path) -> set[str]:
    out = set()
    for p in root.rglob("*"):
        rel = p.relative_to(root)
        if p.is_file() and p.suffix in _SUFFIXES and not (_SKIPPED_DIRS & set(rel.parts[:-1])):
            out.add(rel.as_posix())
    return out


def _strip(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _strip(v) for k, v in obj.items() if k not in VOLATILE_KEYS}
    if isinstance(obj, list):
        return [_strip(v) for v in obj]
    return obj


def _json_leaf(where: str, a: Any, b: Any) -> str | None:
    if isinstance(a, float) and math.isnan(a) and math.isnan(b):  # NaN as written twice
        return None
    return None if a == b else f"{where or '.'}: {a!r} vs {b!r}"


#: the JSON files' wording: ``.key``, ``[i]``, ``.`` for the root; types must match
JSON_DIFF = DiffStyle(
    key=lambda where, k: f"{where}.{k}", index=lambda where, i: f"{where}[{i}]",
    keys=lambda where, a, b: f"{where or '.'}: keys {sorted(a.keys() ^ b.keys())} in one only",
    length=lambda where, n, m: f"{where or '.'}: length {n} vs {m}", leaf=_json_leaf,
    sequences=(list,), strict_types=True,
    type_message=lambda where, a, b: f"{where or '.'}: {type(a).__name__} vs "
                                     f"{type(b).__name__}")


def _first_json_difference(a: Any, b: Any, where: str = "") -> str | None:
    return first_nested_difference(a, b, where, JSON_DIFF)


def _compare_parquet(a: Path, b: Path) -> str | None:
    import pyarrow.parquet as pq  # optional dependency (the tables extra)

    ta, tb = pq.read_table(str(a)), pq.read_table(str(b))
    drop = [c for c in NONDETERMINISTIC_COLUMNS if c in ta.column_names]
    ta = ta.replace_schema_metadata(None).drop_columns(drop)
    tb = tb.replace_schema_metadata(None).drop_columns(
        [c for c in NONDETERMINISTIC_COLUMNS if c in tb.column_names])
    if ta.schema != tb.schema:
        return f"schemas differ: {ta.schema.names} vs {tb.schema.names}"
    if ta.num_rows != tb.num_rows:
        return f"{ta.num_rows} vs {tb.num_rows} rows"
    for name in ta.column_names:
        if not ta.column(name).equals(tb.column(name)):
            return f"column {name!r} differs"
    return None


def _compare_npz(a: Path, b: Path) -> str | None:
    with np.load(a) as za, np.load(b) as zb:
        if set(za.files) != set(zb.files):
            return f"arrays {sorted(set(za.files) ^ set(zb.files))} in one only"
        for k in za.files:
            x, y = za[k], zb[k]
            if x.dtype != y.dtype or x.shape != y.shape or x.tobytes() != y.tobytes():
                return f"array {k!r} differs"
    return None


def _compare_json(a: Path, b: Path) -> str | None:
    ja, jb = (_strip(json.loads(p.read_text())) for p in (a, b))
    return _first_json_difference(ja, jb)


def _differences(a: Path, b: Path) -> Iterator[str]:
    fa, fb = _files(a), _files(b)
    for rel in sorted(fa - fb):
        yield f"{rel}: only in {a}"
    for rel in sorted(fb - fa):
        yield f"{rel}: only in {b}"
    compare = {".parquet": _compare_parquet, ".json": _compare_json, ".npz": _compare_npz}
    for rel in sorted(fa & fb):
        diff = compare[Path(rel).suffix](a / rel, b / rel)
        if diff:
            yield f"{rel}: {diff}"


def compare_results(a: str | Path, b: str | Path) -> list[str]:
    """The differences between two results directories, one line each (empty: identical
    apart from wall-clock time and the package version)."""
    pa, pb = Path(a), Path(b)
    for p in (pa, pb):
        if not p.is_dir():
            raise FileNotFoundError(f"not a results directory: {p}")
    return list(_differences(pa, pb))
