"""What the studies' command lines share: their arguments and the pages they write."""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["study_parser", "write_page"]


def study_parser(prog: str, doc: str, quick_help: str, seeds_help: str
                 ) -> argparse.ArgumentParser:
    """``--out`` (required), ``--quick``, ``--episodes``, ``--seeds N``, ``--backend`` and
    ``--workers``; the description is the first paragraph of ``doc``."""
    parser = argparse.ArgumentParser(prog=prog, description=doc.split("\n\n")[0])
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--quick", action="store_true", help=quick_help)
    parser.add_argument("--episodes", type=int, default=None)
    parser.add_argument("--seeds", type=int, default=None, metavar="N", help=seeds_help)
    parser.add_argument("--backend", default="local")
    parser.add_argument("--workers", type=int, default=None)
    return parser


def write_page(path: Path, lines: list[str]) -> Path:
    """Write a Markdown page (its lines joined) and return its path."""
    path.write_text("\n".join(lines))
    return path
