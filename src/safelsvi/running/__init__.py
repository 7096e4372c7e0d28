"""Running experiments: specs and sweep files, a resumable runner, backends, result files.

>>> from safelsvi.running import ExperimentSpec, RunSpec, load_sweep, run_experiment
>>> spec = load_sweep("examples/sweeps/merge_kprime.toml")          # doctest: +SKIP
>>> run_experiment(spec, "results/merge-kprime", backend="local")  # doctest: +SKIP

* :mod:`~safelsvi.running.spec`: :class:`RunSpec`, :class:`ExperimentSpec`, the sweep
  TOML format, settings, fingerprints;
* :mod:`~safelsvi.running.runner`: :func:`run_experiment` (resume, atomic files);
* :mod:`~safelsvi.running.worker`: :func:`execute_run`, one run in a worker;
* :mod:`~safelsvi.running.lock`: one writer per results directory;
* :mod:`~safelsvi.running.backends`: ``serial``, ``local``, ``ray``;
* :mod:`~safelsvi.running.results`: tables, merging, summary.json;
* :mod:`~safelsvi.running.progress`: progress output.

The layout and columns of a results directory are :mod:`safelsvi.analysis.schema`'s:
the reading side owns the format, and this side writes it.
"""

from safelsvi.running.backends import BACKENDS, BackendError
from safelsvi.running.runner import ResultsDirBusyError, ResultsDirError, run_experiment
from safelsvi.running.spec import (
    ExperimentSpec,
    RunSpec,
    SpecError,
    parse_seeds,
)
from safelsvi.running.sweep import load_sweep, spec_from_dict
from safelsvi.running.worker import RunFailedError, execute_run

__all__ = [
    "BACKENDS",
    "BackendError",
    "ExperimentSpec",
    "ResultsDirBusyError",
    "ResultsDirError",
    "RunFailedError",
    "RunSpec",
    "SpecError",
    "execute_run",
    "load_sweep",
    "parse_seeds",
    "run_experiment",
    "spec_from_dict",
]
