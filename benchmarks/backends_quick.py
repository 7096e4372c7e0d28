"""Runs per minute of one small experiment on each backend (a quick check, not the suite).

``python -m benchmarks.backends_quick serial local ray``: 12 runs of NCS-LSVI on Merge-v0
(K' = 100, 600 episodes, the 2^k schedule), the wall time of ``run_experiment`` on each
backend named (2 workers for the pool and Ray, whose start-up is included).
``--runs N --episodes E`` sizes the experiment: a worker's start-up (spawn, imports, the
Numba cache, Merge-v0's V*) is paid once per worker, so bigger experiments show the
pool's steady-state rate.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path

from safelsvi.experiments import run_experiment
from safelsvi.experiments.spec import ExperimentSpec, RunSpec


def main(backends: list[str], n_runs: int = 12, episodes: int = 600) -> None:
    runs = [RunSpec("Merge-v0", {}, "ncs-lsvi", {"k_prime": 100, "update_schedule": "doubling"},
                    seed, episodes) for seed in range(n_runs)]
    spec = ExperimentSpec("backends-quick", runs)
    with tempfile.TemporaryDirectory() as tmp:
        for backend in backends:
            out = Path(tmp) / backend
            shutil.rmtree(out, ignore_errors=True)
            start = time.perf_counter()
            run_experiment(spec, out, backend=backend,
                           workers=None if backend == "serial" else 2, quiet=True)
            wall = time.perf_counter() - start
            print(f"{backend:<7} {wall:6.1f} s  {60 * len(runs) / wall:6.1f} runs/min",
                  flush=True)


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(prog="python -m benchmarks.backends_quick")
    parser.add_argument("backends", nargs="*", default=["serial", "local"])
    parser.add_argument("--runs", type=int, default=12)
    parser.add_argument("--episodes", type=int, default=600)
    args = parser.parse_args()
    main(args.backends, args.runs, args.episodes)
