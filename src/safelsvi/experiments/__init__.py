"""Experiments: specs and sweep files, a resumable runner, backends, result files.

>>> from safelsvi.experiments import ExperimentSpec, RunSpec, load_sweep, run_experiment
>>> spec = load_sweep("examples/sweeps/merge_kprime.toml")          # doctest: +SKIP
>>> run_experiment(spec, "results/merge-kprime", backend="local")  # doctest: +SKIP

* :mod:`~safelsvi.experiments.spec`: :class:`RunSpec`, :class:`ExperimentSpec`, the sweep
  TOML format, settings, fingerprints;
* :mod:`~safelsvi.experiments.runner`: :func:`run_experiment` (resume, atomic files);
* :mod:`~safelsvi.experiments.worker`: :func:`execute_run`, one run in a worker;
* :mod:`~safelsvi.experiments.lock`: one writer per results directory;
* :mod:`~safelsvi.experiments.backends`: ``serial``, ``local``, ``ray``;
* :mod:`~safelsvi.experiments.results`: tables, merging, summary.json;
* :mod:`~safelsvi.experiments.progress`: progress output;
* :mod:`~safelsvi.experiments.schema`: the results-directory layout and table columns.
"""

from safelsvi.experiments import paper_report, provider
from safelsvi.experiments.backends import BACKENDS, BackendError
from safelsvi.experiments.runner import ResultsDirBusyError, ResultsDirError, run_experiment
from safelsvi.experiments.spec import (
    ExperimentSpec,
    RunSpec,
    SpecError,
    load_sweep,
    parse_seeds,
    spec_from_dict,
)
from safelsvi.experiments.worker import RunFailedError, execute_run

# The composition root of this layer: results directories are read against the paper's
# claims unless a provider is given (safelsvi.experiments.provider; --provider none).
provider.set_default(paper_report.PROVIDER)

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
