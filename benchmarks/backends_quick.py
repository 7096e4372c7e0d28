"""Runs per minute of one small experiment on each backend (a quick check, not the suite).

``python -m benchmarks.backends_quick serial local ray``: 12 runs of NCS-LSVI on Merge-v0
(K' = 100, 600 episodes, the 2^k schedule), the wall time of ``run_experiment`` on each
backend named (2 workers for the pool and Ray, whose start-up is included).  Every
measurement runs in a fresh Python process (imports done, nothing else warm), so that the
serial backend, which runs in its own process, does not inherit a loaded Numba cache or a
computed V* from an earlier measurement.  ``--runs N --episodes E`` sizes the experiment;
``--repeat R`` measures the backends R times, reversing their order every other round (so
that a slow spell of the machine falls on each side alike), and prints each round's ratios
and their median.

Two rates are printed per backend, because they answer different questions:

* **end to end**: runs / wall time of ``run_experiment``, start-up included.  A worker's
  start-up (spawn, imports, loading the Numba cache, Merge-v0's exact V*) is paid once per
  process, concurrently in the workers, and once in the serial process too; it is the
  serial fraction of Amdahl's law, so the end-to-end ratio of a 2-worker pool grows with
  the experiment's size towards the steady-state ratio.
* **steady state**: ``processes x 60 / median run time``, where a run's time is the sum of
  its episodes' ``wall_time_s`` (recorded in its table).  The median leaves out each
  process's first run, which carries the start-up, so this is the rate of a warm pool.

``outside episodes`` is what the wall time has beyond the episodes' own time per process,
``wall - sum(run times) / processes``: the start-up, each run's set-up (its environment,
the agent, V*), the writing of its files and the driver's merge of the tables.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

WORKERS = 2


def measure_one(backend: str, n_runs: int, episodes: int) -> dict[str, object]:
    """Wall time and each run's episode time of one experiment on ``backend``, here."""
    import pyarrow.parquet as pq

    from safelsvi.running import run_experiment
    from safelsvi.running.spec import ExperimentSpec, RunSpec

    runs = [RunSpec("Merge-v0", {}, "ncs-lsvi", {"k_prime": 100, "update_schedule": "doubling"},
                    seed, episodes) for seed in range(n_runs)]
    spec = ExperimentSpec("backends-quick", runs)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / backend
        start = time.perf_counter()
        run_experiment(spec, out, backend=backend,
                       workers=None if backend == "serial" else WORKERS, quiet=True)
        wall = time.perf_counter() - start
        seconds = [float(np.sum(pq.read_table(f, columns=["wall_time_s"])
                                .column("wall_time_s").to_numpy()))
                   for f in sorted((out / "runs").glob("*.parquet"))]
    return {"backend": backend, "wall": wall, "seconds": seconds}


def measure(backends: list[str], n_runs: int, episodes: int) -> dict[str, tuple[float, float]]:
    """One round: each backend once, each in a fresh process; the ratios to serial."""
    rates: dict[str, tuple[float, float]] = {}
    for backend in backends:
        line = subprocess.run(
            [sys.executable, "-m", "benchmarks.backends_quick", "--one", backend,
             "--runs", str(n_runs), "--episodes", str(episodes)],
            check=True, capture_output=True, text=True).stdout.strip().splitlines()[-1]
        m = json.loads(line)
        wall, seconds = float(m["wall"]), np.array(m["seconds"])
        processes = 1 if backend == "serial" else WORKERS
        end_to_end = 60 * n_runs / wall
        steady = processes * 60 / float(np.median(seconds))
        rates[backend] = (end_to_end, steady)
        print(f"{backend:<7} {wall:6.1f}s {end_to_end:8.1f} run/min "
              f"{np.median(seconds):10.3f}s {steady:10.1f} run/min "
              f"{wall - seconds.sum() / processes:16.2f}s", flush=True)
    out: dict[str, tuple[float, float]] = {}
    if "serial" in rates:
        for backend, (end_to_end, steady) in rates.items():
            if backend != "serial":
                out[backend] = (end_to_end / rates["serial"][0], steady / rates["serial"][1])
                print(f"{backend} / serial: {out[backend][0]:.2f}x end to end, "
                      f"{out[backend][1]:.2f}x steady state", flush=True)
    return out


def main(backends: list[str], n_runs: int = 12, episodes: int = 600, repeat: int = 1) -> None:
    print(f"{n_runs} runs x {episodes} episodes; {WORKERS} processes for local and ray")
    print(f"{'backend':<7} {'wall':>7} {'end to end':>14} {'median run':>11} "
          f"{'steady state':>16} {'outside episodes':>17}")
    ratios: dict[str, list[tuple[float, float]]] = {}
    for r in range(repeat):
        order = backends if r % 2 == 0 else backends[::-1]
        for name, pair in measure(order, n_runs, episodes).items():
            ratios.setdefault(name, []).append(pair)
    if repeat > 1:
        for name, pairs in ratios.items():
            e2e, steady = np.median(np.array(pairs), axis=0)
            print(f"median over {repeat} rounds, {name} / serial: {e2e:.2f}x end to end, "
                  f"{steady:.2f}x steady state (rounds: "
                  + ", ".join(f"{a:.2f}/{b:.2f}" for a, b in pairs) + ")")


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(prog="python -m benchmarks.backends_quick",
                                     description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("backends", nargs="*", default=["serial", "local"])
    parser.add_argument("--runs", type=int, default=12)
    parser.add_argument("--episodes", type=int, default=600)
    parser.add_argument("--repeat", type=int, default=1)
    parser.add_argument("--one", metavar="BACKEND", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        print(json.dumps(measure_one(args.one, args.runs, args.episodes)))
    else:
        main(args.backends, args.runs, args.episodes, args.repeat)
