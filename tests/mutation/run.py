"""Mutation testing of the safety-critical code with cosmic-ray (outside the default suite).

    python tests/mutation/run.py                 # every target, report in tests/MUTATION.md
    python tests/mutation/run.py radii kernel-numba   # some targets

Why cosmic-ray: it writes each mutant to the source file on disk and runs the tests in a
fresh process, so the Numba kernel is recompiled with the mutation and the JIT path that
production runs is what gets tested (mutmut 3 swaps functions through trampolines at
import time, which cannot reach inside ``numba.njit`` code).  It is maintained, its
sessions are SQLite files that resume, and its operators are the usual ones (arithmetic,
comparison, boolean, number, unary, keyword, break/continue, zero-iteration loops).

Each target (``TARGETS`` below) names a module, the functions in it that carry the
safety argument (only mutants inside them are run: the line ranges come from the
module's AST, so edits elsewhere in the file do not shift them), and a fast test subset
(seconds per mutant).  Bitwise, shift, floor-division and modulo replacements of
arithmetic operators are skipped: on float arithmetic they raise TypeError at the first
call and are killed by any test, so they would only inflate the score.

The run happens in a temporary copy of ``src/``, ``tests/``, ``benchmarks/`` and
``pyproject.toml``: the working tree is never modified, and an interrupted run leaves
nothing behind.  The result of each target (score, and every surviving mutant with its
diff) is written to ``tests/mutation/reports/<target>.json``; ``tests/MUTATION.md``
holds the analysed report.
"""

from __future__ import annotations

import argparse
import ast
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
RESULTS = Path(__file__).resolve().parent / "reports"
PYTEST = "python -m pytest -q -x -p no:cacheprovider"
CAP = "tests/agents/test_exploration_cap.py"
ALGO = "tests/agents/test_algorithms.py"

SAFE_SET_TESTS = ["tests/agents/test_safe_set.py",
                  CAP + "::test_explore_action_draws_at_the_cauchy_schwarz_radius",
                  CAP + "::test_explore_action_plays_a0_without_slack",
                  CAP + "::test_explore_action_plays_a0_when_the_sampler_finds_nothing",
                  ALGO + "::test_exact_gamma_and_zero_radius_give_the_true_safe_set",
                  ALGO + "::test_fast_path_matches_slow_reference",
                  CAP + "::test_phase_one_on_drift_lane_never_violates",
                  CAP + "::test_the_cap_binds_at_every_reachable_state_and_the_uncapped_draw_"
                  "is_unsafe",
                  ALGO + "::test_debug_mode_catches_a_truly_unsafe_action_in_the_safe_set"]

TARGETS: dict[str, dict] = {
    # the safe-set test and the bonuses (Algorithm 1, lines 11-12)
    "safe-set": {
        "module": "src/safelsvi/agents/planner.py",
        "functions": ["evaluate", "q_bonus", "safety_width", "safety_bonus"],
        "tests": SAFE_SET_TESTS,
    },
    # the exploration draw and its cap, and the thresholds it and the safe set compare with
    "exploration": {
        "module": "src/safelsvi/agents/common.py",
        "functions": ["explore_action", "translated_thresholds"],
        "tests": SAFE_SET_TESTS,
    },
    # the radii as the agent resolves them, and the guarantee bookkeeping
    "radii": {
        "module": "src/safelsvi/agents/ncs_lsvi.py",
        "functions": ["NCSLSVI._beta_2", "NCSLSVI._check_guarantee"],
        "tests": ["tests/agents/test_radii.py",
                  ALGO + "::test_theory_preset_follows_the_theory",
                  ALGO + "::test_scaled_radius_warns_and_is_recorded",
                  ALGO + "::test_fast_path_matches_slow_reference"],
    },
    "theory": {
        "module": "src/safelsvi/theory.py",
        "functions": ["beta_2_paper", "beta_2_logdet", "nu_paper", "iota_default"],
        "tests": ["tests/test_estimators.py", "tests/test_validation.py"],
    },
    # the input rules the radii's arguments pass (delta in (0, 1), tau > 0, counts)
    "validation": {
        "module": "src/safelsvi/validation.py",
        "functions": ["is_int", "is_real", "check_int", "check_real", "check_positive",
                      "check_probability"],
        "tests": ["tests/test_validation.py", "tests/test_estimators.py"],
    },
    "theory-regret": {
        "module": "src/safelsvi/theory.py",
        "functions": ["beta_1_paper", "beta_lsvi_ucb", "k_prime_lower_bound",
                      "regret_bound_local_point", "regret_bound_star_convex"],
        "tests": ["tests/test_estimators.py", "tests/test_theory_generic_values.py"],
    },
    # violation and regret accounting of an episode
    "accounting": {
        "module": "src/safelsvi/agents/common.py",
        "functions": ["episode_row"],
        "tests": ["tests/agents/test_accounting.py",
                  ALGO + "::test_record_columns_and_regret_definition"],
    },
    # ridge regression, Sherman-Morrison and the log-determinant
    "ridge": {
        "module": "src/safelsvi/estimators.py",
        "functions": ["weighted_norms", "RidgeRegression.update", "RidgeRegression.refactor",
                      "RidgeRegression.estimate", "RidgeRegression.solve",
                      "RidgeRegression.norms", "RidgeRegression.log_det_ratio"],
        "tests": ["tests/test_estimators.py", "tests/test_ridge_bookkeeping.py"],
    },
    # the Woodbury updates and the fused safe-set/bonus kernel, each implementation.  The
    # Numba source runs as Python (NUMBA_DISABLE_JIT=1: the same statements, 4 s instead of
    # 12 s of compilation per mutant), restricted to the lines of the safety bonus, the
    # safe-set test and the safety Woodbury downdate; see tests/MUTATION.md for the mutants
    # checked with the JIT on.
    "kernel-numba": {
        "module": "src/safelsvi/kernels_numba.py",
        "functions": ["_downdate", "_values_rows"],
        "lines": r"width|ok\[|upper|lower|up\b|low\b|horizon|best|p0|z0|pred|jg|mg|qg|acc|"
                 r"mjl",
        "tests": ["tests/agents/test_kernels.py -k 'numba or agree'"],
        "env": {"SAFELSVI_KERNEL": "numba", "NUMBA_DISABLE_JIT": "1"},
    },
    "kernel-numpy": {
        "module": "src/safelsvi/kernels.py",
        "functions": ["exact_quadratic_forms", "_project", "_woodbury_numpy", "_values_numpy"],
        # (-k filters every file named: the ridge file's case is named by its words)
        "tests": ["tests/agents/test_kernels.py tests/test_ridge_bookkeeping.py "
                  "-k 'numpy or agree or exact_quadratic_forms'"],
        "env": {"SAFELSVI_KERNEL": "numpy"},
    },
    # the Woodbury terms of the agent's cache
    "woodbury": {
        "module": "src/safelsvi/agents/storage.py",
        "functions": ["woodbury_terms", "quad"],
        "tests": ["tests/agents/test_algorithms.py::test_fast_path_matches_slow_reference",
                  "tests/agents/test_kernels.py::test_cached_quadratic_forms_stay_within_1e9_"
                  "of_exact_after_many_updates",
                  "tests/test_ridge_bookkeeping.py"],
    },
    "collav": {
        "module": "src/safelsvi/envs/merge.py",
        "functions": ["MergeEnv.is_masked", "MergeEnv._in_band", "MergeEnv.candidate_actions",
                      "MergeEnv._constraint_batch", "MergeEnv._applied_action"],
        "tests": ["tests/envs/test_merge.py", "tests/envs/test_collav_mask.py"],
    },
    # the statistics the summaries, the figures' bands and the report's verdicts read
    "statistics": {
        "module": "src/safelsvi/analysis/statistics.py",
        "functions": ["_resamples", "_percentile_ci", "bootstrap_ci", "bootstrap_mean_ci",
                      "loglog_slope", "phase2_cumulative_regret", "phase2_slope", "slope_ci",
                      "tail_length", "tail_regret"],
        "tests": ["tests/experiments/test_statistics.py",
                  "tests/experiments/test_statistics_phase2.py"],
    },
}

SKIPPED_OPERATORS = re.compile(
    r"ReplaceBinaryOperator_\w+_(RShift|LShift|BitOr|BitAnd|BitXor|FloorDiv|Mod)$")


def function_ranges(path: Path, names: list[str]) -> list[tuple[int, int]]:
    """1-based inclusive line ranges of the named functions ("f" or "Class.method")."""
    tree = ast.parse(path.read_text())
    found: dict[str, tuple[int, int]] = {}

    def visit(body, prefix):
        for node in body:
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                found[prefix + node.name] = (node.lineno, node.end_lineno)
            elif isinstance(node, ast.ClassDef):
                visit(node.body, prefix + node.name + ".")
            elif isinstance(node, ast.If):  # functions defined under `if numba: ...`
                visit(node.body, prefix)

    visit(tree.body, "")
    missing = [n for n in names if n not in found]
    if missing:
        raise SystemExit(f"{path}: no function named {', '.join(missing)}")
    return [found[n] for n in names]


def _config(target: dict, workdir: Path) -> Path:
    tests = " ".join(target["tests"])
    text = (
        "[cosmic-ray]\n"
        f'module-path = "{target["module"]}"\n'
        f"timeout = {target.get('timeout', 120.0)}\n"
        "excluded-modules = []\n"
        f"test-command = \"{PYTEST} {tests}\"\n\n"
        "[cosmic-ray.distributor]\n"
        'name = "local"\n'
    )
    path = workdir / "cosmic-ray.toml"
    path.write_text(text)
    return path


def annotation_spans(source: str) -> list[tuple[tuple[int, int], tuple[int, int]]]:
    """(start, end) positions of every annotation, if the module postpones their evaluation
    (``from __future__ import annotations``): a mutant there changes nothing that runs."""
    if "from __future__ import annotations" not in source:
        return []
    spans = []
    for node in ast.walk(ast.parse(source)):
        found = []
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            a = node.args
            found = [x.annotation for x in (*a.posonlyargs, *a.args, *a.kwonlyargs,
                                             a.vararg, a.kwarg) if x is not None]
            found.append(node.returns)
        elif isinstance(node, ast.AnnAssign):
            found = [node.annotation]
        spans += [((n.lineno, n.col_offset), (n.end_lineno, n.end_col_offset))
                  for n in found if n is not None]
    return spans


def _restrict(session: Path, ranges: list[tuple[int, int]], lines: list[str],
              pattern: str | None) -> tuple[int, int]:
    """Mark mutants outside the ranges, off the lines matching ``pattern`` (when given), of
    a skipped operator or inside an annotation as skipped."""
    from cosmic_ray.work_db import WorkDB
    from cosmic_ray.work_item import WorkerOutcome, WorkResult

    kept = skipped = 0
    spans = annotation_spans("\n".join(lines))
    db = WorkDB(str(session), WorkDB.Mode.open)
    try:
        for item in db.work_items:
            m = item.mutations[0]
            inside = any(lo <= m.start_pos[0] <= hi for lo, hi in ranges)
            if pattern is not None:
                inside = inside and re.search(pattern, lines[m.start_pos[0] - 1]) is not None
            at = tuple(m.start_pos)
            if any(lo <= at < hi for lo, hi in spans):
                inside = False
            if inside and not SKIPPED_OPERATORS.search(m.operator_name):
                kept += 1
            else:
                skipped += 1
                db.set_result(item.job_id, WorkResult(worker_outcome=WorkerOutcome.SKIPPED))
    finally:
        db.close()
    return kept, skipped


def _collect(session: Path, name: str, target: dict, seconds: float) -> dict:
    from cosmic_ray.work_db import WorkDB
    from cosmic_ray.work_item import TestOutcome, WorkerOutcome

    db = WorkDB(str(session), WorkDB.Mode.open)
    killed, survived, incompetent, other = 0, [], 0, 0
    try:
        for item, result in db.completed_work_items:
            if result.worker_outcome == WorkerOutcome.SKIPPED:
                continue
            m = item.mutations[0]
            if result.worker_outcome != WorkerOutcome.NORMAL:
                other += 1
                killed += 1  # a crash of the mutated code is a detection
            elif result.test_outcome == TestOutcome.SURVIVED:
                survived.append({"job": item.job_id, "operator": m.operator_name,
                                 "occurrence": m.occurrence, "line": m.start_pos[0],
                                 "diff": result.diff})
            elif result.test_outcome == TestOutcome.INCOMPETENT:
                incompetent += 1
                killed += 1
            else:
                killed += 1
    finally:
        db.close()
    total = killed + len(survived)
    return {"target": name, "module": target["module"], "functions": target["functions"],
            "tests": target["tests"], "mutants": total, "killed": killed,
            "incompetent": incompetent, "crashed": other, "survived": survived,
            "score": killed / total if total else None, "seconds": round(seconds, 1)}


def run_target(name: str, workdir: Path, count_only: bool = False) -> dict:
    target = TARGETS[name]
    env = {**os.environ, "PYTHONPATH": str(workdir / "src"), **target.get("env", {})}
    env.setdefault("SAFELSVI_DEBUG_SAFETY", "1")
    start = time.perf_counter()
    config = _config(target, workdir)
    session = workdir / f"{name}.sqlite"
    if session.exists():
        session.unlink()
    subprocess.run(["cosmic-ray", "init", str(config), str(session)], cwd=workdir, env=env,
                   check=True)
    module = workdir / target["module"]
    kept, skipped = _restrict(session, function_ranges(module, target["functions"]),
                              module.read_text().splitlines(), target.get("lines"))
    print(f"[{name}] {kept} mutants to run ({skipped} outside the targets or skipped)",
          flush=True)
    if count_only:
        return {"target": name, "mutants": kept}
    base = subprocess.run(f"{PYTEST} {' '.join(target['tests'])}", shell=True, cwd=workdir,
                          env=env, capture_output=True, text=True)
    if base.returncode != 0:
        raise SystemExit(f"[{name}] the unmutated tests fail:\n{base.stdout[-2000:]}")
    subprocess.run(["cosmic-ray", "exec", str(config), str(session)], cwd=workdir, env=env,
                   check=True)
    out = _collect(session, name, target, time.perf_counter() - start)
    print(f"[{name}] killed {out['killed']}/{out['mutants']}, "
          f"{len(out['survived'])} survived, {out['seconds']} s", flush=True)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("targets", nargs="*", help=f"default: all of {', '.join(TARGETS)}")
    parser.add_argument("--count", action="store_true", help="only count the mutants")
    args = parser.parse_args(argv)
    unknown = [t for t in args.targets if t not in TARGETS]
    if unknown:
        print(f"unknown target(s) {', '.join(unknown)}; choose from {', '.join(TARGETS)}",
              file=sys.stderr)
        return 2
    RESULTS.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="safelsvi-mutation-") as tmp:
        workdir = Path(tmp)
        for part in ("src", "tests", "benchmarks"):
            shutil.copytree(ROOT / part, workdir / part,
                            ignore=shutil.ignore_patterns("__pycache__", "results", "reports"))
        shutil.copy(ROOT / "pyproject.toml", workdir / "pyproject.toml")
        for name in args.targets or list(TARGETS):
            out = run_target(name, workdir, count_only=args.count)
            if not args.count:
                (RESULTS / f"{name}.json").write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
