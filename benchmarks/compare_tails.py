"""One setting's held-out tails against another's, pair by pair, from committed tables.

``python -m benchmarks.compare_tails STUDY_MD SETTING --against TABLE [--against TABLE ...]
[--setting-against NAME]`` or ``python -m benchmarks.compare_tails STUDY_MD --map``

``STUDY_MD`` is an exploration study's ``study.md`` and ``SETTING`` one of its rows.  Each
``TABLE`` is a ``benchmark.md`` of ``safelsvi.studies.linear_benchmark`` (its per-pair
"regret per episode, last 10%" column) or another ``study.md`` (its row
``--setting-against``); the first table that holds a pair gives it.  Both sides are the
same objective: the mean regret per episode over the last 10% of the run, as % of V*.

Prints the score of each side over the pairs both hold, the mean per-pair difference
(SETTING minus the other) with a 95% bootstrap CI over the pairs (10,000 resamples, seed
12345), and the per-group means (Local Point, star NCS-LSVI, SLUCB-QVI by d).

With ``--map`` it prints instead one Markdown row per setting of ``STUDY_MD``, the rows of
the maps in docs/benchmarks.md: the score, the per-group means in the order of
:data:`GROUP_ORDER` (the groups the study has), the tail classes (sublinear /
inconclusive / plateau or not sublinear) and the tails at most 1% of V*.
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import numpy as np

PAIR = re.compile(r"(local-point|star) d=(\d+) H=(\d+) seed=(\d+) (ncs-lsvi|slucb-qvi)")


#: The groups of a map's row, in the docs' column order (those a study has).
GROUP_ORDER = tuple(f"{kind} d={d}" for kind in ("Local Point", "star NCS-LSVI", "SLUCB-QVI")
                    for d in (6, 10, 16, 8))
CELL = re.compile(r"([\d.]+)% \(([a-z ]+),")


def _read(path: Path) -> list[str]:
    """The lines of a committed table, or a one-line error that names the missing file."""
    if not path.is_file():
        raise SystemExit(f"{path}: no such file (a study writes its study.md when its last "
                         "run ends)")
    return path.read_text().splitlines()


def study_rows(path: Path) -> dict[str, dict[str, str]]:
    """{setting: {column: cell}} of every row of a study.md's map."""
    lines = _read(path)
    try:
        header = [c.strip() for c in next(x for x in lines
                                          if x.startswith("| setting")).split("|")]
    except StopIteration:
        raise SystemExit(f"{path}: no table with a 'setting' column") from None
    rows = {}
    for line in lines:
        cells = [c.strip() for c in line.split("|")]
        # a data row: not the header, not the |---| line under it
        if len(cells) == len(header) and cells[1] != "setting" and not set(cells[1]) <= set("-:"):
            rows[cells[1]] = dict(zip(header, cells, strict=True))
    return rows


def study_tails(path: Path, setting: str) -> dict[str, float]:
    """{pair: tail %} of one row of a study.md."""
    row = study_rows(path).get(setting)
    if row is None:
        raise SystemExit(f"{path}: no row {setting!r}")
    return {h: float(c.split("%")[0]) for h, c in row.items() if PAIR.fullmatch(h)}


def map_row(row: dict[str, str]) -> dict[str, object]:
    """A study row's per-group means (% of V*), tail classes and tails at most 1%."""
    groups: dict[str, list[float]] = {}
    classes = {"sublinear": 0, "inconclusive": 0, "other": 0}
    for h, c in row.items():
        if not PAIR.fullmatch(h):
            continue
        m = CELL.match(c)
        if m is None:
            raise SystemExit(f"column {h!r}: cannot read the cell {c!r} (TAIL% (CLASS, ...))")
        value, kind = float(m.group(1)), m.group(2)
        groups.setdefault(group(h), []).append(value)
        classes[kind if kind in ("sublinear", "inconclusive") else "other"] += 1
    means = {g: float(np.mean(groups[g])) for g in GROUP_ORDER if g in groups}
    tails = [v for vs in groups.values() for v in vs]
    return {"groups": means, "classes": classes, "pairs": len(tails),
            "at_most_1": int(sum(v <= 1.0 for v in tails))}


def benchmark_tails(path: Path) -> dict[str, float]:
    """{pair: tail %} of a linear_benchmark benchmark.md."""
    out = {}
    for line in _read(path):
        cells = [c.strip() for c in line.split("|")]
        if len(cells) > 5 and PAIR.fullmatch(f"{cells[1]} {cells[2]}"):
            out[f"{cells[1]} {cells[2]}"] = float(cells[4].split()[0])
    return out


def group(pair: str) -> str:
    geometry, d, _, _, algorithm = PAIR.fullmatch(pair).groups()
    kind = ("Local Point" if geometry == "local-point"
            else "star NCS-LSVI" if algorithm == "ncs-lsvi" else "SLUCB-QVI")
    return f"{kind} d={d}"


def compare(ours: dict[str, float], theirs: dict[str, float]) -> dict[str, object]:
    pairs = sorted(set(ours) & set(theirs))
    if not pairs:
        raise SystemExit("the two sides share no (instance, algorithm) pair")
    diff = np.array([ours[p] - theirs[p] for p in pairs])
    rng = np.random.default_rng(12345)
    means = diff[rng.integers(0, len(diff), (10_000, len(diff)))].mean(axis=1)
    groups: dict[str, list[tuple[float, float]]] = {}
    for p in pairs:
        groups.setdefault(group(p), []).append((ours[p], theirs[p]))
    return {"pairs": len(pairs), "unmatched": sorted(set(ours) ^ set(theirs)),
            "score": float(np.mean([ours[p] for p in pairs])),
            "score_against": float(np.mean([theirs[p] for p in pairs])),
            "difference": float(diff.mean()),
            "ci95": [float(np.quantile(means, 0.025)), float(np.quantile(means, 0.975))],
            "better": int(np.sum(diff < -0.3)), "worse": int(np.sum(diff > 0.3)),
            "at_most_1": int(sum(ours[p] <= 1.0 for p in pairs)),
            "at_most_1_against": int(sum(theirs[p] <= 1.0 for p in pairs)),
            "groups": {g: (float(np.mean([a for a, _ in v])), float(np.mean([b for _, b in v])))
                       for g, v in sorted(groups.items())}}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.compare_tails")
    parser.add_argument("study", type=Path)
    parser.add_argument("setting", nargs="?")
    parser.add_argument("--against", type=Path, action="append")
    parser.add_argument("--setting-against", default=None)
    parser.add_argument("--map", action="store_true",
                        help="one Markdown row per setting of STUDY: per-group means, tail "
                             "classes, tails at most 1%% of V*")
    args = parser.parse_args(argv)
    if args.map:
        if args.setting or args.against:
            parser.error("--map reads the whole study: give no SETTING and no --against")
        rows = study_rows(args.study)
        maps = {name: map_row(row) for name, row in rows.items()}
        names = next((list(got["groups"]) for got in maps.values()), [])
        print("| setting | score | " + " | ".join(names) + " | tails: sublinear / "
              "inconclusive / plateau or not sublinear | tails <= 1% |")
        print("|---|---:|" + "---:|" * len(names) + "---|---:|")
        for name, got in maps.items():
            kinds = got["classes"]
            means = " | ".join(f"{got['groups'][g]:.2f}" for g in names)
            score = next(cell for h, cell in rows[name].items() if h.startswith("score"))
            print(f"| {name} | {score.rstrip('%')} | {means} | "
                  f"{kinds['sublinear']} / {kinds['inconclusive']} / {kinds['other']} | "
                  f"{got['at_most_1']} / {got['pairs']} |")
        return
    if not args.setting or not args.against:
        parser.error("give SETTING and at least one --against (or --map)")
    ours = study_tails(args.study, args.setting)
    theirs: dict[str, float] = {}
    for table in args.against:
        got = (benchmark_tails(table) if table.name == "benchmark.md"
               else study_tails(table, args.setting_against or args.setting))
        theirs.update({k: v for k, v in got.items() if k not in theirs})
    out = compare(ours, theirs)
    print(f"{out['pairs']} pairs: score {out['score']:.2f}% against {out['score_against']:.2f}%; "
          f"mean difference {out['difference']:+.2f} points, 95% CI "
          f"[{out['ci95'][0]:+.2f}, {out['ci95'][1]:+.2f}]; better by > 0.3 on "
          f"{out['better']}, worse on {out['worse']}; tails <= 1% of V*: {out['at_most_1']} "
          f"against {out['at_most_1_against']}")
    if out["unmatched"]:
        print(f"  left out (on one side only): {', '.join(out['unmatched'])}")
    for g, (a, b) in out["groups"].items():
        print(f"  {g}: {a:.2f} against {b:.2f}")


if __name__ == "__main__":
    main()
