"""Do two commits produce the same reproduction?  ``python scripts/same_results.py REV [REV2]``

Checks out ``REV`` and ``REV2`` (default: the working tree) side by side in temporary git
worktrees, runs ``safelsvi reproduce --quick`` with each one's source (``PYTHONPATH``), and
compares the two results directories with ``safelsvi compare``: every Parquet table, JSON
file and safe-set snapshot, bit for bit, apart from wall time and the package version.  It
also says whether report.md and the figures' index are byte-identical.  Exit 0: identical.

This is the check behind "a refactoring leaves a reproduction's tables bit-identical"
(about 1-2 minutes per side on 2 cores).  ``--full`` runs the full reproduction instead.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _reproduce(src: Path, out: Path, full: bool) -> None:
    env = {**os.environ, "PYTHONPATH": str(src)}
    cmd = [sys.executable, "-m", "safelsvi", "reproduce", "--out", str(out), "--quiet"]
    if not full:
        cmd.insert(4, "--quick")
    subprocess.run(cmd, check=True, env=env, cwd=src.parent)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("rev", help="the commit to compare against (e.g. a tag or a hash)")
    parser.add_argument("rev2", nargs="?", default=None,
                        help="the other commit (default: the working tree)")
    parser.add_argument("--full", action="store_true", help="the full reproduction")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        sides = []
        for i, rev in enumerate((args.rev, args.rev2)):
            if rev is None:
                sides.append(ROOT / "src")
                continue
            tree = tmp / f"tree{i}"
            subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "-q",
                            str(tree), rev], check=True)
            sides.append(tree / "src")
        try:
            outs = [tmp / "a", tmp / "b"]
            for src, out in zip(sides, outs, strict=True):
                print(f"reproducing with {src} ...", flush=True)
                _reproduce(src, out, args.full)
            env = {**os.environ, "PYTHONPATH": str(ROOT / "src")}
            rc = subprocess.run([sys.executable, "-m", "safelsvi", "compare", *map(str, outs)],
                                env=env).returncode
            for rel in ("report.md", "figures/index.json"):
                same = (outs[0] / rel).read_bytes() == (outs[1] / rel).read_bytes()
                print(f"{rel}: {'byte-identical' if same else 'differs'}")
        finally:
            for i in range(2):
                if (tmp / f"tree{i}").exists():
                    subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force",
                                    str(tmp / f"tree{i}")], check=False)
    return rc


if __name__ == "__main__":
    sys.exit(main())
