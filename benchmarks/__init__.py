"""Performance benchmarks of safelsvi's backward induction and training runs.

Run with ``python -m benchmarks [--smoke] [--out benchmarks/results.json]
[--rlberry-venv PATH]``; see ``benchmarks/README.md`` for what is measured and how.

Modules:

* :mod:`benchmarks.core` -- the driver: sizes, one subprocess per configuration, the
  tables, the JSON and the targets.
* :mod:`benchmarks.worker` -- what runs inside each subprocess (``python -m
  benchmarks.worker TASK.json OUT.json``).
* :mod:`benchmarks.plan` -- item 1 and 2a: ns per (stored transition, candidate) pair of
  one phase-2 backward induction (``agent._plan()``), and the plain reference on the same
  data in the same process.
* :mod:`benchmarks.reference` -- the plain reference planner (Algorithm 1 transcribed with
  per-state, per-action NumPy).
* :mod:`benchmarks.peer_rlberry` -- rlberry-scool's ``LSVIUCBAgent`` on the same linear MDP,
  run in its own virtual environment (the peer is never a dependency of safelsvi).
"""
