"""Studies: the paper's experiment and report, tuning, diagnostics, the linear benchmark.

Each composes :mod:`safelsvi.running` (to run) and :mod:`safelsvi.analysis` (to read):

* :mod:`~safelsvi.studies.paper`: the paper's configurations (``safelsvi reproduce``);
* :mod:`~safelsvi.studies.paper_report`: the paper's claims, as a report provider;
* :mod:`~safelsvi.studies.tune`: declared tuning studies of the optimism multipliers;
* :mod:`~safelsvi.studies.diagnostics`: the exact regret decomposition;
* :mod:`~safelsvi.studies.linear_benchmark`: exact linear MDPs with held-out instances.
"""
