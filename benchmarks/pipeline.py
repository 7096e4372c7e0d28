"""Wall time of the paper's whole pipeline: the tuning study, then the full reproduction.

``python -m benchmarks.pipeline --out DIR [--quick] [--workers N] [--backend local]`` runs
``safelsvi reproduce --tune`` in a fresh subprocess (the same code path a user runs), times
the two stages from the progress lines' clocks, and writes ``DIR/pipeline.json``:
the stage wall times, the runs of each stage, runs per minute, and the machine's load
average before and after (the machine may be shared: the load says how much).

Target of the tuning protocol: tune + reproduce within 30 minutes on 2 cores, with every
configuration tuned on >= 5 seeds over >= 25 grid points.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.pipeline",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--workers", type=int, default=None)
    parser.add_argument("--backend", default="local")
    args = parser.parse_args(argv)
    from safelsvi.studies.paper import reproduce_spec, tuning_study

    study, spec = tuning_study(), reproduce_spec(quick=args.quick)
    results = args.out / "results"
    if results.exists():
        print(f"{results} exists: the pipeline is timed from scratch", file=sys.stderr)
        return 2
    cmd = [sys.executable, "-m", "safelsvi", "reproduce", "--tune", "--out", str(results),
           "--backend", args.backend, "--quiet"] + (["--quick"] if args.quick else []) + (
        ["--workers", str(args.workers)] if args.workers else [])
    load_before = os.getloadavg()
    start = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    total = time.perf_counter() - start
    if proc.returncode != 0:
        print(proc.stderr, file=sys.stderr)
        return proc.returncode
    # stage boundary: the study's selection.json is written when tuning ends
    tune_end = (results / "tune" / "selection.json").stat().st_mtime
    first = (results / "tune" / "study.json").stat().st_mtime
    tune_seconds = tune_end - first
    trials = len(study.experiment().runs)
    doc = {
        "command": " ".join(cmd[1:]),
        "total_seconds": total,
        "tune_seconds": tune_seconds,
        "reproduce_seconds": total - tune_seconds,
        "tuning_trials": trials,
        "tuning_points": len(study.points),
        "tuning_seeds": len(study.tuning_seeds),
        "tuning_configurations": len(study.configurations),
        "reproduce_runs": len(spec.runs),
        "trials_per_minute": 60 * trials / tune_seconds,
        "runs_per_minute_reproduce": 60 * len(spec.runs) / max(total - tune_seconds, 1e-9),
        "target_seconds": 1800,
        "met": total <= 1800,
        "load_average_before": load_before,
        "load_average_after": os.getloadavg(),
        "cpus": os.cpu_count(),
        "stderr_tail": proc.stderr.strip().splitlines()[-3:],
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "pipeline.json").write_text(json.dumps(doc, indent=2) + "\n")
    print(json.dumps(doc, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
