"""Long-run throughput: whole-process wall time and peak memory of the long experiments.

``python -m benchmarks.throughput [CASE ...] [--against REV] [--repeat R] [--record]``

Each measurement is one fresh process (``python benchmarks/throughput.py --worker CASE``)
that imports safelsvi, builds the environment, trains and reports its wall time (start to
end of the process's work, imports included) and its peak resident memory
(``ru_maxrss``).  The worker uses only the public ``safelsvi.train`` and ``safelsvi.make``,
so the same file measures an older commit: ``--against REV`` checks REV out into a git
worktree under ``benchmarks/.worktrees/`` (git-ignored) and runs the worker with that
tree's ``src`` first on ``PYTHONPATH``, alternating the order of the two trees every
round, and prints the median ratio of the paired rounds.  A ratio measured within one run
is what may be compared across commits; absolute seconds depend on the machine's load.

``--record`` appends each case's figures, with the commit measured and the date, to
``benchmarks/results/throughput.csv`` (the table that keeps the history).

Cases (``CASES``):

* ``lmdp5000``: LinearMDP-v0, NCS-LSVI K' = 100, 2^k schedule, 5000 episodes, one seed
  (the practical preset, as in every case on LinearMDP-v0);
* ``paper``: Merge-v0, NCS-LSVI K' = 2000 then 1000 phase-2 episodes, every-episode
  updates, the theory preset (the paper's largest configuration);
* ``merge1e5``: Merge-v0, NCS-LSVI K' = 300, 2^k schedule, 10^5 episodes;
* ``study``: 20 seeds x 10^4 episodes of LinearMDP-v0 (NCS-LSVI K' = 100, 2^k schedule)
  through ``safelsvi run`` on the local pool, two workers;
* ``expansion``: the default on a finite linear MDP, the ``linear-expansion`` preset (no
  preset set), on an evaluation instance where its safe-set expansion works hardest
  (LinearMDP-v0 local-point d = 16, H = 5, instance seed 201), NCS-LSVI K' = 100, 2^k
  schedule, 2000 episodes; compare with commits since the preset became the default.
"""

from __future__ import annotations

import argparse
import csv
import datetime as _dt
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results" / "throughput.csv"
WORKTREES = ROOT / "benchmarks" / ".worktrees"

#: case -> (description, train arguments); ``study`` runs the command line instead.  The
#: LinearMDP-v0 cases set the practical preset, the default of the commits they are compared
#: with (LinearMDP-v0's default is now the linear preset), so every commit does the same work
CASES: dict[str, dict[str, Any]] = {
    "lmdp5000": {"env": "LinearMDP-v0", "algorithm": "ncs-lsvi", "episodes": 5000,
                 "hyperparameters": {"k_prime": 100, "update_schedule": "doubling",
                                     "preset": "practical"}},
    "paper": {"env": "Merge-v0", "algorithm": "ncs-lsvi", "episodes": 3000,
              "hyperparameters": {"k_prime": 2000, "update_schedule": "every",
                                  "preset": "theory"}},
    "merge1e5": {"env": "Merge-v0", "algorithm": "ncs-lsvi", "episodes": 100_000,
                 "hyperparameters": {"k_prime": 300, "update_schedule": "doubling"}},
    "study": {"env": "LinearMDP-v0", "algorithm": "ncs-lsvi", "episodes": 10_000,
              "seeds": "0-19", "workers": 2,
              "hyperparameters": {"k_prime": 100, "update_schedule": "doubling",
                                  "preset": "practical"}},
    "expansion": {"env": "LinearMDP-v0", "algorithm": "ncs-lsvi", "episodes": 2000,
                  "env_kwargs": {"geometry": "local-point", "d": 16, "horizon": 5,
                                 "n_actions": 20, "seed": 201},
                  "hyperparameters": {"k_prime": 100, "update_schedule": "doubling"}},
}
FIELDS = ["date", "commit", "case", "wall_s", "maxrss_mib", "ratio_to", "ratio_wall",
          "ratio_rss", "note"]


def _maxrss_mib(who: int = resource.RUSAGE_SELF) -> float:
    scale = 1 if sys.platform == "darwin" else 1024
    return resource.getrusage(who).ru_maxrss * scale / 2**20


def worker(case: str) -> dict[str, Any]:
    """One measurement, in this process (imports included in the wall time)."""
    start = time.perf_counter()
    spec = CASES[case]
    if case == "study":
        with tempfile.TemporaryDirectory() as out:
            hyper = [f"--set={k}={v}" for k, v in spec["hyperparameters"].items()]
            cmd = [sys.executable, "-m", "safelsvi", "run", spec["env"], spec["algorithm"],
                   "--episodes", str(spec["episodes"]), "--seeds", spec["seeds"],
                   "--backend", "local", "--workers", str(spec["workers"]), "--quiet",
                   "--out", out, *hyper]
            subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
        return {"wall_s": time.perf_counter() - start,
                "maxrss_mib": _maxrss_mib(resource.RUSAGE_CHILDREN)}
    import warnings

    import safelsvi

    hyper = dict(spec["hyperparameters"])
    try:  # a tree from before the presets: its defaults are the theory preset's
        import safelsvi.agents.presets
    except ImportError:
        if hyper.pop("preset", "theory") != "theory":
            raise
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = (safelsvi.make(spec["env"], **spec["env_kwargs"]) if "env_kwargs" in spec
               else spec["env"])
        record = safelsvi.train(env, spec["algorithm"], spec["episodes"], seed=0, **hyper)
    return {"wall_s": time.perf_counter() - start, "maxrss_mib": _maxrss_mib(),
            "final_regret": float(record["cumulative_regret"][-1]),
            "source": str(Path(safelsvi.__file__).parent),
            "violations": int(record["violations"].sum())}


def _tree(rev: str | None) -> Path:
    """The source tree of ``rev`` (a git worktree), or this checkout for None."""
    if rev is None:
        return ROOT
    sha = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", rev], check=True,
                         capture_output=True, text=True).stdout.strip()
    path = WORKTREES / sha
    if not path.exists():
        WORKTREES.mkdir(parents=True, exist_ok=True)
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(path), sha],
                       check=True, capture_output=True)
    return path


WARMUP = ("import warnings, safelsvi; warnings.simplefilter('ignore'); "
          "safelsvi.train('LinearMDP-v0', 'ncs-lsvi', 30, k_prime=5, "
          "update_schedule='doubling'); safelsvi.train('Merge-v0', 'ncs-lsvi', 20, k_prime=5)")


def _user_env(tree: Path) -> dict[str, str]:
    """The environment of a measured process: ``tree``'s sources first, no debug mode, and
    the bytecode cache allowed, as in an installed package (the warm-up writes it), so that
    no round pays for compiling the sources."""
    env = dict(os.environ, PYTHONPATH=str(tree / "src"))
    for name in ("SAFELSVI_DEBUG_SAFETY", "PYTHONDONTWRITEBYTECODE"):
        env.pop(name, None)
    return env


def warm_up(tree: Path) -> None:
    """Compile (or load) the tree's Numba kernels once, outside every measurement.

    The warm-up forces the Numba kernel: under ``auto`` its short runs would stay on NumPy
    and leave the compilation to the first measurement that passes 10^7 pairs."""
    env = dict(_user_env(tree), SAFELSVI_KERNEL="numba")
    subprocess.run([sys.executable, "-c", WARMUP], check=True, capture_output=True, env=env,
                   cwd=str(tree))


def measure(case: str, tree: Path) -> dict[str, Any]:
    """One fresh process on ``tree``'s sources."""
    env = _user_env(tree)
    out = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--worker", case],
                         check=True, capture_output=True, text=True, env=env, cwd=str(tree))
    return json.loads(out.stdout.strip().splitlines()[-1])


def _commit(tree: Path) -> str:
    status = subprocess.run(["git", "-C", str(tree), "status", "--porcelain", "--", "src"],
                            capture_output=True, text=True).stdout.strip()
    # a checkout with uncommitted sources is marked, so that no figure is filed under a
    # commit it was not measured on
    sha = subprocess.run(["git", "-C", str(tree), "rev-parse", "--short", "HEAD"],
                         capture_output=True, text=True).stdout.strip()
    return sha + ("+dirty" if status else "")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.throughput",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("cases", nargs="*", default=["lmdp5000", "paper"],
                        help=f"among {', '.join(CASES)} (default: lmdp5000 paper)")
    parser.add_argument("--against", metavar="REV", help="also measure commit REV, "
                        "interleaved, and print the median ratio this/REV")
    parser.add_argument("--this", metavar="REV", dest="this",
                        help="measure commit REV (a worktree) instead of this checkout")
    parser.add_argument("--repeat", type=int, default=1, help="rounds per case (default 1)")
    parser.add_argument("--record", action="store_true",
                        help=f"append the figures to {RESULTS.relative_to(ROOT)}")
    parser.add_argument("--worker", metavar="CASE", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(args.worker)))
        return
    unknown = [c for c in args.cases if c not in CASES]
    if unknown:
        parser.error(f"unknown case {unknown[0]!r}; known: {', '.join(CASES)}")
    here = _tree(args.this)
    other = _tree(args.against) if args.against else None
    for tree in [here] + ([other] if other is not None else []):
        warm_up(tree)
    rows = []
    for case in args.cases:
        mine, theirs = [], []
        for r in range(args.repeat):
            order = [(here, mine), (other, theirs)] if other is not None else [(here, mine)]
            if r % 2:
                order.reverse()
            for tree, into in order:
                into.append(measure(case, tree))
                print(f"{case} {'this' if tree is here else args.against}: "
                      f"{into[-1]['wall_s']:.2f} s, {into[-1]['maxrss_mib']:.0f} MiB",
                      flush=True)
        row = {"date": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M"),
               "commit": _commit(here), "case": case,
               "wall_s": round(statistics.median(m["wall_s"] for m in mine), 3),
               "maxrss_mib": round(statistics.median(m["maxrss_mib"] for m in mine), 1),
               "ratio_to": "", "ratio_wall": "", "ratio_rss": "",
               "note": f"median of {len(mine)} fresh processes"}
        if theirs:
            row["ratio_to"] = args.against
            row["ratio_wall"] = round(statistics.median(
                a["wall_s"] / b["wall_s"] for a, b in zip(mine, theirs, strict=True)), 3)
            row["ratio_rss"] = round(statistics.median(
                a["maxrss_mib"] / b["maxrss_mib"] for a, b in zip(mine, theirs, strict=True)), 3)
            print(f"{case}: this / {args.against} = {row['ratio_wall']}x time, "
                  f"{row['ratio_rss']}x memory")
        rows.append(row)
    if args.record:
        new = not RESULTS.exists()
        with RESULTS.open("a", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=FIELDS)
            if new:
                writer.writeheader()
            writer.writerows(rows)


if __name__ == "__main__":
    main()
