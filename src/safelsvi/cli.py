"""Command-line interface: ``safelsvi <command>`` (also ``python -m safelsvi``).

Commands:
    demo       roll out the safe policy on Merge-v0 and print the optimal safe value V*(s1)
    run        train one algorithm on one environment over seeds into a results directory
    sweep      run a sweep file (TOML, see safelsvi.running.spec) into a directory
    tune       a study of the optimism constants (safe: they never touch the safe set)
    reproduce  run the paper's experiment (--quick: a small version), then plot and report
    plot       make the figures and the report of a results directory
    envs       list the environments and their constructor arguments with defaults
    algos      list the algorithms and their hyperparameters with defaults

Bad input (unknown names, malformed values or files, an unusable --out) prints one line on
stderr and exits with status 2 before anything is written; a failed run exits with 1.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import sys
from collections.abc import Sequence
from pathlib import Path, PurePath
from typing import Any, NoReturn

import numpy as np

from safelsvi.agents import ALGORITHMS, planned_phase2_start
from safelsvi.agents.presets import PRESETS, TUNING_SEEDS
from safelsvi.agents.registry import config_class, hyperparameter_defaults
from safelsvi.analysis.compare import compare_results
from safelsvi.analysis.provider import resolve as resolve_provider
from safelsvi.analysis.provider import set_default as set_default_provider
from safelsvi.analysis.schema import CONFIG_FILE, TABLE_FILE, TUNE_DIR
from safelsvi.envs import ENVIRONMENTS, env_defaults, make
from safelsvi.running.lock import DirectoryLock, LockHeldError, describe_holder
from safelsvi.running.runner import run_experiment
from safelsvi.running.spec import (
    ExperimentSpec,
    RunSpec,
    parse_seeds,
)
from safelsvi.running.sweep import load_sweep
from safelsvi.running.worker import RunFailedError
from safelsvi.studies import (
    paper,  # paper.f looked up at call time (tests patch it)
    paper_report,
)
from safelsvi.studies.tune import TuningConfiguration, TuningStudy, parse_grid, run_study


class _UsageError(Exception):
    """Bad command-line usage (exit 2)."""


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (no usage block)."""

    def error(self, message: str) -> NoReturn:
        raise _UsageError(f"{message} (see '{self.prog} --help')")


# ------------------------------------------------------------------------------- demo
def _demo(args: argparse.Namespace) -> int:
    env = make(args.env).unwrapped  # the protocol methods (Gymnasium wrappers)
    obs, _ = env.reset(seed=args.seed)
    print(f"{args.env}: H={env.horizon}, d={env.feature_dim}, L={env.feature_bound:.3f}, "
          f"{len(env.candidate_actions(obs, 0))} candidate actions at s1")
    total, safe = 0.0, True
    for h in range(env.horizon):
        action = env.safe_action(obs, h)
        obs, reward, _, _, info = env.step(action)
        total += info["true_reward"]
        safe &= not info["violation"]
        print(f"  h={h}  a0={np.array2string(action, precision=4)}  y={obs[1]:+.4f}  "
              f"lane margin={info['margin']:.4f}  reward={reward:+.4f} "
              f"(true {info['true_reward']:.4f})")
    v_star = env.optimal_value()
    print(f"safe policy: return {total:.4f}, {'no violation' if safe else 'VIOLATION'}")
    print(f"optimal safe value V*(s1) = {v_star:.4f}  (regret of the safe policy per episode "
          f"{v_star - total:.4f})")
    return 0


# --------------------------------------------------------------------------- listings
def _format_defaults(defaults: dict[str, Any]) -> str:
    return " ".join(f"{k}={json.dumps(v) if not isinstance(v, str) else v}"
                    for k, v in defaults.items())


def _envs(args: argparse.Namespace) -> int:
    for short, (_, _, description) in ENVIRONMENTS.items():
        print(f"{short:<20} {description}  [{_format_defaults(env_defaults(short))}]")
    return 0


def _algos(args: argparse.Namespace) -> int:
    for name, cls in ALGORITHMS.items():
        doc = (cls.Config.__doc__ or "").strip().splitlines()[0]
        print(f"{name:<14} {doc}  [{_format_defaults(hyperparameter_defaults(name))}]")
        if args.verbose:
            for line in cls.Config.describe().splitlines():
                if not line.startswith("episodes="):
                    print(f"    {line}")
    return 0


# ------------------------------------------------------------------------ experiments
def _value(text: str) -> Any:
    """A command-line value: JSON if it parses (3, 0.5, null, true), else the string."""
    try:
        return json.loads(text)
    except ValueError:
        return text


def _parse_assignments(items: Sequence[str] | None, flag: str) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items or ():
        name, sep, text = item.partition("=")
        name = name.strip()
        if not sep or not name:
            raise _UsageError(f"{flag} expects name=value, got {item!r}")
        out[name] = _value(text)
    return out


# ------------------------------------------------------- flags from the config dataclasses
_FLAG_PREFIX = "hp_"  # argparse dest of a generated hyperparameter flag


def hyperparameter_fields() -> dict[str, tuple[Any, dict[str, Any]]]:
    """Every hyperparameter of the algorithms' config dataclasses (``episodes`` aside).

    name -> (the dataclass field of the first algorithm that has it, {algorithm: default}).
    """
    out: dict[str, tuple[Any, dict[str, Any]]] = {}
    for algorithm, cls in ALGORITHMS.items():
        for f in dataclasses.fields(cls.Config):
            if f.name == "episodes":
                continue
            default = None if f.default is dataclasses.MISSING else f.default
            out.setdefault(f.name, (f, {}))[1][algorithm] = default
    return out


def add_hyperparameter_flags(parser: argparse.ArgumentParser) -> None:
    """One ``--name`` flag per hyperparameter, its help and defaults from the dataclasses.

    The value is read as ``--set`` reads it (JSON, else a string) and checked by the
    algorithm's config, so a flag accepts exactly what the config accepts.  A flag that
    the parser already has is left to it.
    """
    group = parser.add_argument_group(
        "hyperparameters", "fields of the algorithm's config dataclass (see 'safelsvi algos "
        "-v'); the same as --set NAME=VALUE")
    for name, (f, defaults) in hyperparameter_fields().items():
        flag = "--" + name.replace("_", "-")
        if flag in parser._option_string_actions:
            continue
        by_value: dict[str, list[str]] = {}
        for algorithm, default in defaults.items():
            by_value.setdefault(json.dumps(default), []).append(algorithm)
        if len(by_value) == 1 and len(defaults) == len(ALGORITHMS):
            shown = f"default {next(iter(by_value))}"
        else:
            shown = "default " + ", ".join(f"{v} ({', '.join(a)})" for v, a in by_value.items())
        text = f"{f.metadata.get('help', '')} [{shown}]".replace("%", "%%")
        group.add_argument(flag, dest=_FLAG_PREFIX + name, type=_value,
                           default=argparse.SUPPRESS,  # absent unless given ("null" is None)
                           metavar=str(f.type).split("|")[0].strip().upper(), help=text)


def hyperparameter_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The hyperparameters given on the command line: ``--set`` and the generated flags."""
    hyper = _parse_assignments(getattr(args, "set", None), "--set")
    for dest, value in sorted(vars(args).items()):
        if not dest.startswith(_FLAG_PREFIX):
            continue
        name = dest[len(_FLAG_PREFIX):]
        if name in hyper and hyper[name] != value:
            raise _UsageError(f"--{name.replace('_', '-')} and --set {name}= disagree")
        hyper[name] = value
    return hyper


def _run_spec(args: argparse.Namespace) -> Any:
    hyper = hyperparameter_overrides(args)
    _apply_preset(hyper, args.preset, args.algorithm)
    env_kwargs = _parse_assignments(args.env_set, "--env-set")
    seeds = parse_seeds(args.seeds, "--seeds")
    runs = [RunSpec(args.env, env_kwargs, args.algorithm, hyper, seed, args.episodes)
            for seed in seeds]
    return ExperimentSpec(f"run {runs[0].env} {runs[0].algorithm}", runs, args.root_seed)


def _apply_preset(hyper: dict[str, Any], preset: str | None, algorithm: str) -> bool:
    """Put ``--preset`` into a run's hyperparameters where the algorithm has presets."""
    if preset is None:
        return False
    if preset not in PRESETS:
        raise _UsageError(f"unknown preset {preset!r}; known: {', '.join(PRESETS)}")
    if "preset" not in config_class(algorithm).names():
        return False
    if "preset" in hyper and hyper["preset"] != preset:
        raise _UsageError(f"--preset {preset} and the run's preset={hyper['preset']} disagree")
    hyper["preset"] = preset
    return True


def _with_preset(spec: Any, preset: str | None) -> Any:
    """A sweep's runs with ``--preset`` applied (runs of algorithms without presets as is)."""
    if preset is None:
        return spec
    runs = []
    for run in spec.runs:
        hyper = dict(run.hyperparameters)
        _apply_preset(hyper, preset, run.algorithm)
        runs.append(RunSpec(run.env, run.env_kwargs, run.algorithm, hyper, run.seed,
                            run.episodes, run.snapshot_episodes))
    return ExperimentSpec(spec.name, runs, spec.root_seed)


def _execute(spec: Any, args: argparse.Namespace) -> Any:
    return run_experiment(spec, args.out, backend=args.backend, workers=args.workers,
                          ray_address=args.ray_address, quiet=args.quiet)


def _note(args: argparse.Namespace, text: str) -> None:
    if not getattr(args, "quiet", False):
        print(text, file=sys.stderr)


class _PostProcessError(Exception):
    """make_figures or write_report raised (exit 1)."""


def _post_process(out_dir: Any, args: argparse.Namespace) -> None:
    """Figures then the report, each skipped with a message if its module is absent.

    Written under the directory's writer lock (another writer there: exit 2).
    """
    lock = DirectoryLock(out_dir)
    try:
        lock.acquire()
    except LockHeldError as exc:
        raise _UsageError(f"another process is writing {out_dir} "
                          f"({describe_holder(exc.holder)})") from None
    try:
        _write_figures_and_report(out_dir, args)
    finally:
        lock.release()


def _write_figures_and_report(out_dir: Any, args: argparse.Namespace) -> None:
    for module_name, function in (("safelsvi.analysis.plots", "make_figures"),
                                  ("safelsvi.analysis.report", "write_report")):
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name != module_name:
                raise
            _note(args, f"skipping {function}: {module_name} is not available")
            continue
        try:
            provider = getattr(args, "provider", None)
            kwargs = {"provider": provider} if provider is not None else {}
            result = getattr(module, function)(out_dir, **kwargs)
        except Exception as exc:
            raise _PostProcessError(f"{module_name}.{function} failed: "
                                    f"{type(exc).__name__}: {exc}") from exc
        shown = result if isinstance(result, (str, PurePath)) else "done"
        _note(args, f"{function}: {shown}")


def _warn_tuning_seeds(spec: Any) -> None:
    """One line on stderr when an experiment's seeds are tuning seeds: its runs replay the
    streams the practical preset was selected on, so they are not held out."""
    overlap = sorted({run.seed for run in spec.runs} & set(TUNING_SEEDS))
    if overlap:
        which = (f"seed {overlap[0]} is a tuning seed" if len(overlap) == 1 else
                 f"seeds {', '.join(map(str, overlap))} are tuning seeds")
        print(f"safelsvi: warning: {which} "
              f"(presets.TUNING_SEEDS): these runs replay the tuning streams and are not "
              f"held-out evaluations", file=sys.stderr)


def _run(args: argparse.Namespace) -> int:
    spec = _run_spec(args)
    _warn_tuning_seeds(spec)
    out = _execute(spec, args)
    _note(args, f"results in {out}")
    return 0


def _sweep(args: argparse.Namespace) -> int:
    spec = _with_preset(load_sweep(args.spec), args.preset)
    _warn_tuning_seeds(spec)
    out = _execute(spec, args)
    _note(args, f"results in {out}")
    return 0


def _reproduce(args: argparse.Namespace) -> int:
    spec = paper.reproduce_spec(quick=args.quick)
    if args.tune:
        study = paper.tuning_study(evaluation_seeds=sorted({r.seed for r in spec.runs}))
        selection = run_study(study, Path(args.out) / TUNE_DIR, backend=args.backend,
                              workers=args.workers, ray_address=args.ray_address,
                              quiet=args.quiet)
        verdict = paper.compare_with_preset(selection)
        with open(Path(args.out) / TUNE_DIR / "tuning.md", "a", encoding="utf-8") as f:
            f.write(f"**{verdict}.**\n")
        _note(args, verdict)
    out = _execute(spec, args)
    _post_process(out, args)
    _note(args, f"results in {out}")
    return 0


def _tune(args: argparse.Namespace) -> int:
    grid = dict(parse_grid(g) for g in args.grid) if args.grid else dict(paper.TUNING_GRID)
    hyper = _parse_assignments(args.set, "--set")
    env_kwargs = _parse_assignments(args.env_set, "--env-set")
    _apply_preset(hyper, args.preset, args.algorithm)
    if (args.episodes is None) == (args.phase2_episodes is None):
        raise _UsageError("give exactly one of --episodes (K, both phases) and "
                          "--phase2-episodes (K = K' + this)")
    k_primes: list[int | str | None] = [None]
    if args.k_prime is not None:
        listed = [part.strip() for part in str(args.k_prime).split(",")]
        fixed = ",".join(part for part in listed if part != "auto")
        k_primes = ([*parse_seeds(fixed, "--k-prime")] if fixed else []) + (
            ["auto"] if "auto" in listed else [])
    configurations = []
    for k in k_primes:
        h = dict(hyper)
        if k is not None:
            h["k_prime"] = k
        # K = K' + phase-2 episodes, the one rule (K' = "auto": its cap)
        episodes = args.episodes if args.episodes is not None else (
            planned_phase2_start(args.algorithm, h) + args.phase2_episodes)
        name = f"{args.algorithm} {args.env}" + (f" K'={k}" if k is not None else "")
        configurations.append(TuningConfiguration(name, args.env, args.algorithm, h, episodes,
                                                  env_kwargs))
    seeds = parse_seeds(args.tuning_seeds, "--tuning-seeds")
    evaluation = parse_seeds(args.eval_seeds, "--eval-seeds") if args.eval_seeds else ()
    study = TuningStudy(args.name or f"{args.algorithm} {args.env}", configurations, grid,
                        seeds, evaluation, objective=args.objective, window=args.window,
                        rule=args.rule, root_seed=args.root_seed)
    selection = run_study(study, args.out, backend=args.backend, workers=args.workers,
                          ray_address=args.ray_address, quiet=args.quiet)
    chosen = selection["selected"] or {n: e["best"] for n, e in
                                       selection["per_configuration"].items()}
    print(json.dumps({"selected": chosen, "total_violations": selection["total_violations"]}))
    _note(args, f"study in {args.out} (selection.json, trials.parquet, tuning.md, figures/)")
    return 0


def _plot(args: argparse.Namespace) -> int:
    out = Path(args.dir)
    if args.provider is not None:
        resolve_provider(args.provider)  # a bad entry point: one line, exit 2, nothing written
    if not (out / CONFIG_FILE).is_file() or not (out / TABLE_FILE).is_file():
        raise _UsageError(f"{str(out)!r} is not a finished results directory (no "
                          f"{CONFIG_FILE} and {TABLE_FILE})")
    _post_process(out, args)
    return 0


def _compare(args: argparse.Namespace) -> int:
    for d in (args.a, args.b):
        if not Path(d).is_dir():
            raise _UsageError(f"{d!r} is not a directory")
    diffs = compare_results(args.a, args.b)
    for line in diffs:
        print(line)
    if not diffs:
        print(f"identical: every table, JSON file and snapshot of {args.a} and {args.b} "
              "agrees bit for bit (wall time and package version aside)")
    return 1 if diffs else 0


# ----------------------------------------------------------------------------- parser
def _add_common(p: argparse.ArgumentParser, out: bool = True) -> None:
    if out:
        p.add_argument("--out", required=True, metavar="DIR",
                       help="results directory (new, empty, or this experiment's: resume)")
    p.add_argument("--backend", choices=("serial", "local", "ray"), default="local",
                   help="where runs execute (default: local, a process pool)")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="worker processes (default: the number of CPUs; a local Ray: 2)")
    p.add_argument("--ray-address", default=None, metavar="ADDR",
                   help="address of a running Ray cluster, e.g. auto")
    p.add_argument("--quiet", action="store_true", help="no progress output")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="safelsvi", description=__doc__.splitlines()[0],
                     formatter_class=argparse.RawDescriptionHelpFormatter,
                     epilog="\n".join(__doc__.splitlines()[2:]))
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    preset_help = ("where unset constants come from: practical, linear or theory (default: "
                   "linear on a problem that declares itself a linear MDP, else practical; "
                   "see safelsvi.agents.presets)")
    demo = sub.add_parser("demo", help="roll out the safe policy and print V*(s1)")
    demo.add_argument("--env", default="Merge-v0")
    demo.add_argument("--seed", type=int, default=0)
    demo.set_defaults(func=_demo)

    run = sub.add_parser("run", help="train one algorithm on one environment over seeds")
    run.add_argument("env", help="environment id, e.g. Merge-v0 (see 'safelsvi envs')")
    run.add_argument("algorithm", help="ncs-lsvi, slucb-qvi, lsvi-ucb or safe-baseline")
    run.add_argument("--episodes", type=int, required=True, metavar="N",
                     help="K, episodes per run (both phases)")
    run.add_argument("--seeds", default="0", help="seed indices: 0-9 or 0,3,5 (default 0)")
    run.add_argument("--root-seed", type=int, default=0, metavar="S",
                     help="root of the SeedSequences (default 0)")
    run.add_argument("--set", action="append", metavar="NAME=VALUE",
                     help="a hyperparameter (value parsed as JSON, else a string); repeatable")
    run.add_argument("--env-set", action="append", metavar="NAME=VALUE",
                     help="an environment constructor argument; repeatable")
    run.add_argument("--preset", default=None, metavar="NAME",
                     help=preset_help)
    _add_common(run)
    add_hyperparameter_flags(run)  # --k-prime, --lam, --beta-2-form, ...
    run.set_defaults(func=_run)

    sweep = sub.add_parser("sweep", help="run a sweep file (TOML)")
    sweep.add_argument("spec", metavar="SPEC.toml")
    sweep.add_argument("--preset", default=None, metavar="NAME", help=preset_help)
    _add_common(sweep)
    sweep.set_defaults(func=_sweep)

    tune = sub.add_parser(
        "tune", help="a study of the optimism constants (beta_1_scale, nu_scale)",
        description="Grid study of the optimism multipliers, which never touch the safe set "
                    "(see safelsvi.studies.tune): every trial is as safe as the "
                    "algorithm. The safety side (beta_2, its scale and form, S, sigma, "
                    "delta) is refused in the grid.")
    tune.add_argument("env", help="environment id: Merge-v0, or a user's module:Env-v0")
    tune.add_argument("algorithm", help="ncs-lsvi, slucb-qvi or lsvi-ucb")
    tune.add_argument("--episodes", type=int, default=None, metavar="N",
                      help="K, episodes per trial (both phases)")
    tune.add_argument("--phase2-episodes", type=int, default=None, metavar="N",
                      help="K = K' + N per configuration (instead of --episodes)")
    tune.add_argument("--k-prime", default=None, metavar="LIST",
                      help="K' of each configuration: 300, 1,300,2000 or auto (one study)")
    tune.add_argument("--grid", action="append", metavar="NAME=LOW:HIGH:N|V1,V2",
                      help="a searched multiplier (beta_1_scale, nu_scale) on a log grid "
                           "or a list; repeatable; default: the paper study's 5 x 5 grid")
    default_seeds = f"{min(TUNING_SEEDS)}-{max(TUNING_SEEDS)}"
    tune.add_argument("--tuning-seeds", default=default_seeds, metavar="SEEDS",
                      help=f"seeds of the trials (default {default_seeds})")
    tune.add_argument("--eval-seeds", default=None, metavar="SEEDS",
                      help="evaluation seeds to keep apart from the tuning seeds (checked)")
    tune.add_argument("--objective", default="auto", choices=("auto", "regret", "return"),
                      help="regret per episode / V* over the last window of phase 2, or minus "
                           "the mean return there; auto: regret where V* is exact")
    tune.add_argument("--window", type=float, default=0.5, metavar="F",
                      help="fraction of phase 2 (its end) the objective averages (default 0.5)")
    tune.add_argument("--rule", default="pooled", choices=("pooled", "per-configuration"),
                      help="selection rule (default pooled: one point for all configurations)")
    tune.add_argument("--name", default=None, help="study name")
    tune.add_argument("--root-seed", type=int, default=0, metavar="S")
    tune.add_argument("--set", action="append", metavar="NAME=VALUE",
                      help="a fixed hyperparameter of every trial; repeatable")
    tune.add_argument("--env-set", action="append", metavar="NAME=VALUE",
                      help="an environment constructor argument; repeatable")
    tune.add_argument("--preset", default=None, metavar="NAME", help=preset_help)
    _add_common(tune)
    tune.set_defaults(func=_tune)

    repro = sub.add_parser("reproduce", help="the paper's experiment, figures and report")
    repro.add_argument("--quick", action="store_true", help="a small version (minutes)")
    repro.add_argument("--tune", action="store_true",
                       help="first rerun the tuning study behind the practical preset (into "
                            "OUT/tune) and say whether it selects the frozen point")
    _add_common(repro)
    repro.set_defaults(func=_reproduce)

    plot = sub.add_parser("plot", help="figures and report of a results directory")
    plot.add_argument("dir", metavar="DIR")
    plot.add_argument("--provider", default=None, metavar="NAME",
                      help="what the figures and report read the directory against: "
                           "'none' (its files only), or a 'module:NAME' entry point of a "
                           "safelsvi.analysis.provider.Provider (default: the paper's "
                           "claims, safelsvi.studies.paper_report:PROVIDER)")
    plot.add_argument("--quiet", action="store_true", help="no messages")
    plot.set_defaults(func=_plot)

    compare = sub.add_parser(
        "compare", help="whether two results directories hold the same numbers (exit 1 "
                        "and one line per difference if not)")
    compare.add_argument("a", metavar="DIR_A")
    compare.add_argument("b", metavar="DIR_B")
    compare.set_defaults(func=_compare)

    envs = sub.add_parser("envs", help="list the environments with their arguments")
    envs.set_defaults(func=_envs)
    algos = sub.add_parser("algos", help="list the algorithms with their hyperparameters")
    algos.add_argument("-v", "--verbose", action="store_true",
                       help="one line per hyperparameter with its documentation")
    algos.set_defaults(func=_algos)
    return parser


def _error(text: Any) -> None:
    print(f"safelsvi: error: {' '.join(str(text).split())}", file=sys.stderr)


def main(argv: Sequence[str] | None = None) -> int:
    # the composition root: results directories are read against the paper's claims
    # unless --provider says otherwise (safelsvi.analysis.provider)
    set_default_provider(paper_report.PROVIDER)
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if getattr(args, "workers", None) is not None and args.workers < 1:
            raise _UsageError(f"--workers must be >= 1, got {args.workers}")
        return int(args.func(args))
    except _UsageError as exc:
        _error(exc)
        return 2
    except (RunFailedError, _PostProcessError) as exc:
        _error(exc)
        return 1
    except ValueError as exc:  # SpecError, ResultsDirError, BackendError, ...
        _error(exc)
        return 2
    except KeyboardInterrupt:
        _error("interrupted; run the same command again to resume")
        return 130


if __name__ == "__main__":
    sys.exit(main())
