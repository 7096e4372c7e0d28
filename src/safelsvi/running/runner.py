"""Run an experiment into a results directory, resumably, on any backend.

:func:`run_experiment` checks the spec and the output directory before anything is
written, writes ``config.json``, runs every run whose files are not complete yet (on the
``serial``, ``local`` or ``ray`` backend, :mod:`safelsvi.running.backends`; each run
by :func:`safelsvi.running.worker.execute_run`), then
merges the run tables into ``episodes.parquet`` and writes ``summary.json``
(layout: :mod:`safelsvi.analysis.schema`; files: :mod:`safelsvi.running.results`).

Resuming: running the same spec into the same directory again skips the runs whose
parquet is readable (with the right run id, rows and columns) and whose JSON (and
snapshot file, if requested) is readable; a truncated or corrupt run is deleted and run
again, with a message.  One process writes a directory at a time: the writer holds
``DIR/.safelsvi.lock`` (:mod:`safelsvi.running.lock`) and a second one refuses at once
with "another process is writing DIR" (:class:`ResultsDirBusyError`), touching nothing;
a lock left by a killed writer is taken over.  Every run draws its randomness from
``SeedSequence(root_seed, spawn_key=(seed,))`` only, so the merged table of an
interrupted and resumed experiment equals that of an uninterrupted one in every column
but :data:`~safelsvi.analysis.schema.NONDETERMINISTIC_COLUMNS`.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from safelsvi import version
from safelsvi.analysis.schema import CONFIG_FILE, RUNS_DIR, TABLE_FILE, TUNE_DIR
from safelsvi.running import results
from safelsvi.running.backends import BackendError, get_backend
from safelsvi.running.lock import (
    LOCK_FILE,
    DirectoryLock,
    LockHeldError,
    describe_holder,
    live_holder,
)
from safelsvi.running.progress import make_progress
from safelsvi.running.spec import ExperimentSpec, SpecError
from safelsvi.running.worker import run_status
from safelsvi.validation import check_int

__all__ = [
    "ResultsDirBusyError",
    "ResultsDirError",
    "check_out_dir",
    "make_tasks",
    "run_experiment",
]

#: format version of config.json (not part of the fingerprint)
CONFIG_FORMAT = 1
SEEDING = "numpy.random.SeedSequence(root_seed, spawn_key=(seed,))"


class ResultsDirError(ValueError):
    """The output directory cannot take this experiment's results (nothing was written)."""


class ResultsDirBusyError(ResultsDirError):
    """Another process is writing the output directory (none of its files was touched)."""


# ------------------------------------------------------------------------ driver side
def _probe_writable(directory: Path, target: Path | None = None) -> None:
    try:
        fd, name = tempfile.mkstemp(prefix=".safelsvi-probe-", dir=directory)
    except OSError as exc:
        what = (f"cannot create {str(target)!r}: {str(directory)!r} is not writable"
                if target is not None else f"cannot write to {str(directory)!r}")
        raise ResultsDirError(f"{what} ({exc.strerror or exc})") from None
    os.close(fd)
    os.unlink(name)


def check_out_dir(out_dir: str | Path, spec: ExperimentSpec) -> bool:
    """Refuse an unusable output directory before anything is written.

    Returns True if the directory already holds this experiment (a resume).  Raises
    :class:`ResultsDirError` if it holds another experiment (another fingerprint), is
    not empty without a config.json, is not a directory, or is not writable.  The writer
    lock's file (:data:`~safelsvi.running.lock.LOCK_FILE`) does not count as content, nor
    does a tuning study's folder ``tune/`` (``reproduce --tune`` runs it first).
    """
    out = Path(out_dir)
    if out.exists() or out.is_symlink():
        if not out.is_dir():
            raise ResultsDirError(f"output {str(out)!r} exists and is not a directory")
        config = out / CONFIG_FILE
        if config.exists():
            try:
                existing = json.loads(config.read_text())
                fingerprint = existing["fingerprint"]
            except (OSError, ValueError, KeyError, TypeError):
                raise ResultsDirError(f"{str(config)!r} is not a readable experiment "
                                      f"config; refusing to write into {str(out)!r}") from None
            if fingerprint != spec.fingerprint:
                raise ResultsDirError(
                    f"{str(out)!r} holds the results of another experiment "
                    f"({existing.get('name')!r}, fingerprint {str(fingerprint)[:12]}, this one "
                    f"{spec.fingerprint[:12]}); choose another output directory")
            _probe_writable(out)
            runs = out / RUNS_DIR
            if runs.exists():
                if not runs.is_dir():
                    raise ResultsDirError(f"{str(runs)!r} is not a directory")
                _probe_writable(runs)
            return True
        try:
            # neither the lock nor a tuning study run first into OUT/tune (reproduce --tune)
            nonempty = any(p.name not in (LOCK_FILE, TUNE_DIR) for p in out.iterdir())
        except OSError as exc:
            raise ResultsDirError(f"cannot read {str(out)!r}: {exc.strerror or exc}") from None
        if nonempty:
            raise ResultsDirError(f"{str(out)!r} is not empty and holds no {CONFIG_FILE}; "
                                  f"refusing to write into it")
        _probe_writable(out)
        return False
    parent = out.absolute().parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise ResultsDirError(f"cannot create {str(out)!r}: {str(parent)!r} is not a "
                              f"directory")
    _probe_writable(parent, out)
    return False


def config_document(spec: ExperimentSpec) -> dict[str, Any]:
    """The content of config.json: the canonical spec, derived views, the fingerprint."""
    return {**spec.to_dict(), "run_ids": spec.run_ids, "settings": spec.settings,
            "swept_hyperparameters": spec.swept_hyperparameters,
            "swept_env_kwargs": spec.swept_env_kwargs, "seeding": SEEDING,
            "format": CONFIG_FORMAT, "safelsvi_version": version.__version__,
            "fingerprint": spec.fingerprint}


def make_tasks(spec: ExperimentSpec, runs_dir: str | Path) -> list[dict[str, Any]]:
    """One picklable task per run, in run order (the input of
    :func:`~safelsvi.running.worker.execute_run`)."""
    swept = spec.swept_hyperparameters
    values = [spec.swept_values(i) for i in range(len(spec.runs))]
    kinds = {name: results.swept_column_types(v[name] for v in values) for name in swept}
    return [{"run": run.to_dict(), "spec": run, "run_id": run.run_id,
             "setting": spec.setting(i),
             "root_seed": spec.root_seed, "runs_dir": str(runs_dir),
             "swept": [[name, kinds[name], values[i][name]] for name in swept],
             "write": True, "return_payload": False}
            for i, run in enumerate(spec.runs)]


def _remove_run(runs_dir: Path, run_id: str) -> None:
    for ext in (".parquet", ".json", ".npz"):
        (runs_dir / f"{run_id}{ext}").unlink(missing_ok=True)


def run_experiment(spec: ExperimentSpec, out_dir: str | Path, backend: str = "local",
                   workers: int | None = None, ray_address: str | None = None,
                   quiet: bool = False) -> Path:
    """Run ``spec`` into ``out_dir`` and return the directory.

    Args:
        spec: the experiment (validated on construction).
        out_dir: the results directory: new, empty, or holding this same experiment
            (then finished runs are kept: a resume).
        backend: ``"serial"``, ``"local"`` (a process pool) or ``"ray"``.
        workers: processes of the pool / CPUs of a local Ray; default ``os.cpu_count()``
            (a local Ray: 2).
        ray_address: address of an existing Ray cluster (e.g. ``"auto"``).
        quiet: no progress output.

    Raises:
        SpecError: an invalid spec (before anything is written).
        ResultsDirError: an unusable directory (before anything is written).
        ResultsDirBusyError: (a ResultsDirError) another process is writing ``out_dir``
            (it holds the directory's lock, :mod:`safelsvi.running.lock`; a lock left by a
            killed process is taken over).
        BackendError: an unknown or unavailable backend.
        RunFailedError: a run raised.
    """
    if not isinstance(spec, ExperimentSpec):
        raise SpecError(f"spec must be an ExperimentSpec, got {type(spec).__name__}")
    runner = get_backend(backend)
    workers = check_int("workers", workers, 1, allow_none=True, error=BackendError)
    out = Path(out_dir)
    holder = live_holder(out) if out.is_dir() else None
    if holder is not None:  # before anything else reads or probes the directory
        raise _busy(out, holder)
    check_out_dir(out, spec)
    lock, taken_over = _lock(out)
    try:
        return _run_locked(spec, out, runner, workers, ray_address, quiet, taken_over)
    finally:
        lock.release()


def _busy(out: Path, holder: Mapping[str, Any]) -> ResultsDirBusyError:
    return ResultsDirBusyError(f"another process is writing {out} "
                               f"({describe_holder(dict(holder))})")


def _lock(out: Path) -> tuple[DirectoryLock, dict[str, Any] | None]:
    """Create ``out`` if needed and take its writer lock; check it again under the lock."""
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    lock = DirectoryLock(out)
    try:
        taken_over = lock.acquire()
    except LockHeldError as exc:
        if created:
            _remove_if_empty(out)
        raise _busy(out, exc.holder) from None
    return lock, taken_over


def _remove_if_empty(directory: Path) -> None:
    try:
        directory.rmdir()
    except OSError:
        pass


def _run_locked(spec: ExperimentSpec, out: Path, runner: Any, workers: int | None,
                ray_address: str | None, quiet: bool, taken_over: dict[str, Any] | None
                ) -> Path:
    resume = check_out_dir(out, spec)  # again: another writer may have finished meanwhile
    runs_dir = out / RUNS_DIR
    if not resume:  # config.json first: a directory killed after this point is resumable
        results.atomic_write_bytes(out / CONFIG_FILE, results.json_bytes(config_document(spec)))
    runs_dir.mkdir(exist_ok=True)
    for stale in runs_dir.glob(".*.tmp"):  # leftovers of killed writers
        stale.unlink(missing_ok=True)
    tasks = make_tasks(spec, runs_dir)
    pending, messages = [], []
    for task in tasks:
        status = run_status(runs_dir, task)
        if status == "complete":
            continue
        if status != "missing":
            messages.append(f"run {task['run_id']}: {status}; deleted, running it again")
            _remove_run(runs_dir, task["run_id"])
        pending.append(task)
    if taken_over is not None:
        messages.insert(0, f"{out}: took over the lock of {describe_holder(taken_over)}, "
                           f"which no longer runs")
    with make_progress(len(tasks), len(tasks) - len(pending), quiet) as progress:
        for text in messages:
            progress.message(text)
        if resume and len(pending) < len(tasks):
            progress.message(f"{out}: resuming, {len(tasks) - len(pending)} of {len(tasks)} "
                             f"runs already complete")
        if pending:
            runner(pending, workers=workers, ray_address=ray_address, progress=progress)
        configs = [json.loads((runs_dir / f"{t['run_id']}.json").read_text()) for t in tasks]
        results.write_merged(out, spec.run_ids, spec.swept_hyperparameters, configs)
        progress.message(f"wrote {out / TABLE_FILE} ({len(tasks)} runs)")
    return out
