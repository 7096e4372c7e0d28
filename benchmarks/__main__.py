"""``python -m benchmarks [--smoke] [--out benchmarks/results.json] [--rlberry-venv PATH]``."""

from __future__ import annotations

import argparse
from pathlib import Path

from benchmarks.core import run


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks",
        description="Benchmarks of safelsvi: ns per (transition, candidate) pair of one "
                    "backward induction, the plain reference and rlberry-scool on the same "
                    "data, training wall time and memory, multi-seed throughput.")
    parser.add_argument("--smoke", action="store_true",
                        help="tiny sizes (a minute at most); rlberry-scool only with "
                             "--rlberry-venv")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results.json"),
                        help="where the JSON goes (default: benchmarks/results.json)")
    parser.add_argument("--rlberry-venv", default=None, metavar="PATH",
                        help="a virtual environment with rlberry-scool installed (default: "
                             "benchmarks/.venv-rlberry, created if missing)")
    args = parser.parse_args(argv)
    run(args.smoke, args.out, args.rlberry_venv)


if __name__ == "__main__":
    main()
