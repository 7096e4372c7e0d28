"""The worker side of the runner: execute one run and write its files, check a run's files.

What a worker process (the ``local`` pool, a Ray worker) or the ``serial`` backend calls,
apart from the driver: :func:`execute_run` runs one task of
:func:`safelsvi.running.runner.make_tasks` and writes the run's files
(:func:`write_payload`, atomically, the parquet last); :func:`run_status` tells whether a
run's files are complete.  The driver (:mod:`safelsvi.running.runner`) and the backends
(:mod:`safelsvi.running.backends`) both import this module, and it imports neither, so
the runner and its backends do not import each other.
"""

from __future__ import annotations

import json
import time
import warnings
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from safelsvi.agents import train
from safelsvi.analysis.schema import BASE_COLUMNS
from safelsvi.running import results
from safelsvi.running.spec import RunSpec

__all__ = ["RunFailedError", "execute_run", "run_status", "write_payload"]


class RunFailedError(RuntimeError):
    """A run raised; the runs finished before it keep their files (re-run to resume)."""


def execute_run(task: Mapping[str, Any], callback: Callable[[int, Any], None] | None = None
                ) -> dict[str, Any]:
    """Execute one run (a task of :func:`~safelsvi.running.runner.make_tasks`), write its files.

    Module-level so that process pools and Ray workers can import it.  With
    ``task["write"]`` false the files are not written; with ``task["return_payload"]``
    their bytes are returned under ``"payload"`` (a driver on another machine writes them).
    """
    # the validated RunSpec itself (its config and environment are reused, not rebuilt);
    # a task holding only the run's dict (older callers) is validated here
    run = task.get("spec")
    if not isinstance(run, RunSpec):
        run = RunSpec.from_dict(task["run"])
    root_seed = int(task["root_seed"])
    env = run.environment()
    start = time.perf_counter()
    with warnings.catch_warnings():
        # guarantee warnings are recorded in the config (guarantee_notes)
        warnings.simplefilter("ignore")
        record = train(env, run.algorithm, run.episodes, seed=run.seed_sequence(root_seed),
                       snapshot_episodes=run.snapshot_episodes, callback=callback,
                       config=run.config)
    seconds = time.perf_counter() - start
    run_id = task["run_id"]
    config = {**record.config, "env": run.env, "run_id": run_id, "run_seed": run.seed,
              "root_seed": root_seed, "spawn_key": [run.seed],
              "env_kwargs": run.env_kwargs, "setting": task["setting"],
              "optimal_value": float(record.optimal_value)}
    table = results.run_table(record, env=run.env, algorithm=run.algorithm,
                              setting=task["setting"], seed=run.seed,
                              swept=[tuple(s) for s in task["swept"]],
                              metadata={"safelsvi.run_id": run_id})
    payload = {f"{run_id}.json": results.json_bytes(config),
               f"{run_id}.parquet": results.table_bytes(table)}
    if run.snapshot_episodes:
        payload[f"{run_id}.npz"] = results.npz_bytes(results.snapshot_arrays(record.snapshots))
    if task.get("write", True) and (not task.get("return_payload", False)
                                    or Path(task["runs_dir"]).is_dir()):
        write_payload(task["runs_dir"], payload)
    regret = record["cumulative_regret"]
    out = {"run_id": run_id, "episodes": len(record),
           "final_cumulative_regret": float(regret[-1]) if len(record) else 0.0,
           "total_violations": record.total_violations, "seconds": seconds}
    if task.get("return_payload", False):
        out["payload"] = payload
    return out


def write_payload(runs_dir: str | Path, payload: Mapping[str, bytes]) -> None:
    """Write a run's files atomically, the parquet (the completion marker) last."""
    runs_dir = Path(runs_dir)
    for name in sorted(payload, key=lambda n: n.endswith(".parquet")):
        results.atomic_write_bytes(runs_dir / name, payload[name])




def run_status(runs_dir: Path, task: Mapping[str, Any]) -> str:
    """``"complete"``, ``"missing"`` or a reason why the run's files are corrupt."""
    run_id = task["run_id"]
    parquet = runs_dir / f"{run_id}.parquet"
    json_file = runs_dir / f"{run_id}.json"
    npz = runs_dir / f"{run_id}.npz"
    wants_npz = bool(task["run"]["snapshot_episodes"])
    present = [p for p in (parquet, json_file, npz) if p.exists()]
    if not parquet.exists():
        return "missing" if not present else "incomplete (no parquet)"
    try:
        table = results.read_table(parquet)
        meta = table.schema.metadata or {}
        if meta.get(b"safelsvi.run_id", b"").decode() != run_id:
            return "unreadable parquet (wrong run id)"
        if table.num_rows != task["run"]["episodes"]:
            return f"unreadable parquet ({table.num_rows} rows)"
        names = table.column_names
        swept = [s[0] for s in task["swept"]]
        if tuple(names[:len(BASE_COLUMNS)]) != BASE_COLUMNS or (
                swept and names[-len(swept):] != swept):
            return "unreadable parquet (columns)"
    except Exception as exc:  # any read failure means a corrupt file
        return f"unreadable parquet ({type(exc).__name__})"
    try:
        config = json.loads(json_file.read_text())
        if config.get("run_id") != run_id:
            return "wrong run JSON"
    except (OSError, ValueError):
        return "missing or unreadable run JSON"
    if wants_npz:
        try:
            with np.load(npz) as data:
                data["episodes"]
        except Exception:
            return "missing or unreadable snapshot file"
    return "complete"
