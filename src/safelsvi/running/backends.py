"""Execution backends: ``serial``, ``local`` (a process pool) and ``ray``.

Each backend is a function ``backend(tasks, *, workers, ray_address, progress)`` that
executes every task with :func:`safelsvi.running.worker.execute_run` (which writes the
run's files) and reports each finished run to ``progress``.  Results are bit-identical
across backends (apart from wall-clock times): a run's randomness comes from its own
SeedSequence, and every worker runs BLAS single-threaded.

* ``serial``: in this process, one run after the other (with a per-episode progress bar).
* ``local``: ``concurrent.futures.ProcessPoolExecutor`` with ``workers`` processes
  (default ``os.cpu_count()``), started with the ``spawn`` method and with
  ``OMP_NUM_THREADS=1`` etc. in their environment, so that BLAS never over-subscribes the
  cores.  As with any ``spawn`` pool, a script that calls :func:`run_experiment` with
  this backend must do so under ``if __name__ == "__main__":`` (the command line does).
* ``ray``: ``ray.init(address=ray_address)`` if an address is given (e.g. ``"auto"``), else
  a local Ray with ``num_cpus=workers or 2``; the same environment variables go to the
  workers through ``runtime_env``.  A Ray that is already initialised is used as it is
  (and not shut down).  Workers also return the files' bytes, and the driver writes any
  run file that is not visible on its own file system (a cluster without shared storage).
  Needs ``pip install safelsvi[ray]``.
"""

from __future__ import annotations

import concurrent.futures
import concurrent.futures.process
import multiprocessing
import os
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from safelsvi import kernels
from safelsvi.running.worker import RunFailedError, execute_run, run_status, write_payload
from safelsvi.validation import suggest

__all__ = ["BACKENDS", "THREAD_ENV", "BackendError", "get_backend", "init_worker", "run_local",
           "run_ray", "run_serial"]

#: Environment of every worker: single-threaded BLAS / OpenMP / Numba (the workers are the
#: parallelism; the serial backend lets the kernel use every core).
THREAD_ENV = {
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "VECLIB_MAXIMUM_THREADS": "1",
    "NUMEXPR_NUM_THREADS": "1",
    "NUMBA_NUM_THREADS": "1",  # the backward-induction kernel: one thread per worker
}


class BackendError(ValueError):
    """An unknown or unavailable backend, or bad backend options."""


def _failed(task: Mapping[str, Any], exc: BaseException) -> Exception:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return RunFailedError(f"run {task['run_id']} failed: {type(exc).__name__}: {text}")


# ------------------------------------------------------------------------------ serial
def run_serial(tasks: Sequence[Mapping[str, Any]], *, workers: int | None = None,
               ray_address: str | None = None, progress: Any) -> None:
    for task in tasks:
        callback = progress.run_started(task, per_episode=True)
        try:
            result = execute_run(task, callback=callback)
        except Exception as exc:
            raise _failed(task, exc) from exc
        progress.run_finished(task, result)


# ------------------------------------------------------------------------------- local
def init_worker() -> None:
    """Pool initializer: single-threaded BLAS for anything loaded from now on, and exit
    when the driver dies (a killed driver leaves no orphaned workers; run files are
    written atomically, so an abandoned run leaves nothing partial)."""
    os.environ.update(THREAD_ENV)
    kernels.set_num_threads(1)
    parent = os.getppid()

    def watch() -> None:
        while True:
            time.sleep(0.5)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, name="safelsvi-parent-watch", daemon=True).start()


@contextmanager
def _thread_env() -> Iterator[None]:
    """THREAD_ENV in this process's environment while worker processes start."""
    saved = {k: os.environ.get(k) for k in THREAD_ENV}
    os.environ.update(THREAD_ENV)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


#: Pools of all the workers a run may break (a worker killed: SIGKILL, the OOM killer)
#: before the unfinished runs go one per process; and the times one run may kill its own
#: process there before the experiment stops on it.
POOL_RESTARTS = 2
RUN_RETRIES = 2


class _PoolBroken(Exception):
    """A worker process died; ``unfinished`` are the tasks without a result."""

    def __init__(self, unfinished: list[Mapping[str, Any]]) -> None:
        super().__init__(f"{len(unfinished)} runs unfinished")
        self.unfinished = unfinished


def _pool_round(tasks: Sequence[Mapping[str, Any]], n: int, progress: Any) -> None:
    """The tasks on a fresh pool of n workers; _PoolBroken if a worker dies."""
    context = multiprocessing.get_context("spawn")
    with _thread_env(), concurrent.futures.ProcessPoolExecutor(
            max_workers=n, mp_context=context, initializer=init_worker) as pool:
        futures = {pool.submit(execute_run, task): task for task in tasks}
        done: set[Any] = set()
        try:
            for future in concurrent.futures.as_completed(futures):
                task = futures[future]
                try:
                    result = future.result()
                except concurrent.futures.process.BrokenProcessPool:
                    raise _PoolBroken([t for f, t in futures.items() if f not in done]) from None
                except Exception as exc:
                    raise _failed(task, exc) from exc
                done.add(future)
                progress.run_finished(task, result)
        except BaseException:
            for future in futures:
                future.cancel()
            raise


def run_local(tasks: Sequence[Mapping[str, Any]], *, workers: int | None = None,
              ray_address: str | None = None, progress: Any) -> None:
    """The tasks on a process pool.  A worker that dies takes the pool with it: the runs
    without a result are run again on a fresh pool (every finished run's files are kept,
    and a run rerun from its seed gives the same files), up to ``POOL_RESTARTS`` times;
    then each unfinished run goes alone in its own process, so that a run that keeps
    killing its process is found and named (RunFailedError, after ``RUN_RETRIES``
    retries) while the others finish."""
    n = max(1, min(workers or os.cpu_count() or 1, len(tasks)))
    remaining = list(tasks)
    for _ in range(POOL_RESTARTS + 1):
        try:
            _pool_round(remaining, n, progress)
            return
        except _PoolBroken as broken:
            remaining = broken.unfinished
    failed = None
    for task in remaining:  # one process per run: a death is that run's
        for attempt in range(RUN_RETRIES + 1):
            try:
                _pool_round([task], 1, progress)
                break
            except _PoolBroken:
                if attempt == RUN_RETRIES:
                    failed = failed or task
    if failed is not None:
        raise RunFailedError(f"run {failed['run_id']} lost its worker process "
                             f"{RUN_RETRIES + 1} times in a row (killed: SIGKILL, or out of "
                             f"memory?); every other run finished and is kept")


# --------------------------------------------------------------------------------- ray
def _import_ray() -> Any:
    try:
        import ray
    except ModuleNotFoundError:
        raise BackendError("the ray backend needs Ray, which is not installed: "
                           "pip install safelsvi[ray]") from None
    return ray


def run_ray(tasks: Sequence[Mapping[str, Any]], *, workers: int | None = None,
            ray_address: str | None = None, progress: Any) -> None:
    ray = _import_ray()
    started = False
    if not ray.is_initialized():
        common = {"runtime_env": {"env_vars": dict(THREAD_ENV)}, "log_to_driver": False,
                  "logging_level": "ERROR"}
        if ray_address:
            ray.init(address=ray_address, **common)
        else:
            ray.init(num_cpus=workers or 2, include_dashboard=False, **common)
        started = True
    try:
        # a task whose worker dies is retried by Ray (system failures only; an exception
        # the run raises is not retried), RUN_RETRIES times as on the local pool
        remote = ray.remote(num_cpus=1, max_retries=RUN_RETRIES)(execute_run)
        if not started:  # a Ray initialised elsewhere: the thread limits go per task
            remote = remote.options(runtime_env={"env_vars": dict(THREAD_ENV)})
        refs = {}
        for task in tasks:
            refs[remote.remote({**task, "return_payload": True})] = task
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            task = refs[done[0]]
            try:
                result = ray.get(done[0])
            except Exception as exc:
                for ref in pending:
                    ray.cancel(ref, force=True)
                cause = getattr(exc, "cause", None) or exc
                raise _failed(task, cause) from exc
            payload = result.pop("payload", {})
            runs_dir = Path(task["runs_dir"])
            if run_status(runs_dir, task) != "complete":
                write_payload(runs_dir, payload)
            progress.run_finished(task, result)
    finally:
        if started:
            ray.shutdown()


BACKENDS: dict[str, Callable[..., None]] = {
    "serial": run_serial,
    "local": run_local,
    "ray": run_ray,
}


def get_backend(name: str) -> Callable[..., None]:
    """The backend function of a name; :class:`BackendError` if unknown or unavailable."""
    if name not in BACKENDS:
        raise BackendError(f"unknown backend {name!r}{suggest(name, BACKENDS)}; known: "
                           f"{', '.join(BACKENDS)}")
    if name == "ray":
        _import_ray()
    return BACKENDS[name]
