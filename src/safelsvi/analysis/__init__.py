"""Reading results directories: tables, statistics, figures, reports, comparisons.

Nothing here runs an agent: every module reads what :mod:`safelsvi.running` wrote.

* :mod:`~safelsvi.analysis.schema`: the results-directory layout and table columns;
* :mod:`~safelsvi.analysis.data`: a results directory as groups of runs;
* :mod:`~safelsvi.analysis.statistics`: confidence intervals, slopes, the tail verdict;
* :mod:`~safelsvi.analysis.plots` (with :mod:`~safelsvi.analysis.style`): the figures;
* :mod:`~safelsvi.analysis.report`: report.md, with the claims of a
  :mod:`~safelsvi.analysis.provider` (the paper's are :mod:`safelsvi.studies.paper_report`'s,
  set as the default by the command line);
* :mod:`~safelsvi.analysis.tuning`, :mod:`~safelsvi.analysis.tune_plots`: a tuning
  study's section and figures, read from its selection.json;
* :mod:`~safelsvi.analysis.compare`: are two results directories the same numbers?
"""
