"""Command-line interface: ``safelsvi <command>`` (also ``python -m safelsvi``).

Commands:
    demo       roll out the safe policy on Merge-v0 and print the optimal safe value V*(s1)
    run        train one algorithm on one environment over seeds into a results directory
    sweep      run a sweep file (TOML, see safelsvi.experiments.spec) into a directory
    reproduce  run the paper's experiment (--quick: a small version), then plot and report
    plot       make the figures and the report of a results directory
    envs       list the environments and their constructor arguments with defaults
    algos      list the algorithms and their hyperparameters with defaults

Bad input (unknown names, malformed values or files, an unusable --out) prints one line on
stderr and exits with status 2 before anything is written; a failed run exits with 1.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from collections.abc import Sequence
from pathlib import PurePath
from typing import Any, NoReturn

import numpy as np


class _UsageError(Exception):
    """Bad command-line usage (exit 2)."""


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (no usage block)."""

    def error(self, message: str) -> NoReturn:
        raise _UsageError(f"{message} (see '{self.prog} --help')")


# ------------------------------------------------------------------------------- demo
def _demo(args: argparse.Namespace) -> int:
    import safelsvi

    env = safelsvi.make(args.env)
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
    from safelsvi.envs import ENVIRONMENTS
    from safelsvi.experiments.spec import env_defaults

    for short, (_, _, description) in ENVIRONMENTS.items():
        print(f"{short:<20} {description}  [{_format_defaults(env_defaults(short))}]")
    return 0


def _algos(args: argparse.Namespace) -> int:
    from safelsvi.agents import ALGORITHMS
    from safelsvi.experiments.spec import hyperparameter_defaults

    for name, cls in ALGORITHMS.items():
        doc = (cls.Config.__doc__ or "").strip().splitlines()[0]
        print(f"{name:<14} {doc}  [{_format_defaults(hyperparameter_defaults(name))}]")
        if args.verbose:
            for line in cls.Config.describe().splitlines():
                if not line.startswith("episodes="):
                    print(f"    {line}")
    return 0


# ------------------------------------------------------------------------ experiments
def _parse_assignments(items: Sequence[str] | None, flag: str) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items or ():
        name, sep, text = item.partition("=")
        name = name.strip()
        if not sep or not name:
            raise _UsageError(f"{flag} expects name=value, got {item!r}")
        try:
            value = json.loads(text)
        except ValueError:
            value = text
        out[name] = value
    return out


def _run_spec(args: argparse.Namespace) -> Any:
    from safelsvi.experiments.spec import ExperimentSpec, RunSpec, parse_seeds

    hyper = _parse_assignments(args.set, "--set")
    if args.k_prime is not None:
        if "k_prime" in hyper and hyper["k_prime"] != args.k_prime:
            raise _UsageError("--k-prime and --set k_prime= disagree")
        hyper["k_prime"] = args.k_prime
    env_kwargs = _parse_assignments(args.env_set, "--env-set")
    seeds = parse_seeds(args.seeds, "--seeds")
    runs = [RunSpec(args.env, env_kwargs, args.algorithm, hyper, seed, args.episodes)
            for seed in seeds]
    return ExperimentSpec(f"run {runs[0].env} {runs[0].algorithm}", runs, args.root_seed)


def _execute(spec: Any, args: argparse.Namespace) -> Any:
    from safelsvi.experiments import run_experiment

    return run_experiment(spec, args.out, backend=args.backend, workers=args.workers,
                          ray_address=args.ray_address, quiet=args.quiet)


def _note(args: argparse.Namespace, text: str) -> None:
    if not getattr(args, "quiet", False):
        print(text, file=sys.stderr)


class _PostProcessError(Exception):
    """make_figures or write_report raised (exit 1)."""


def _post_process(out_dir: Any, args: argparse.Namespace) -> None:
    """Figures then the report, each skipped with a message if its module is absent."""
    for module_name, function in (("safelsvi.experiments.plots", "make_figures"),
                                  ("safelsvi.experiments.report", "write_report")):
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name != module_name:
                raise
            _note(args, f"skipping {function}: {module_name} is not available")
            continue
        try:
            result = getattr(module, function)(out_dir)
        except Exception as exc:
            raise _PostProcessError(f"{module_name}.{function} failed: "
                                    f"{type(exc).__name__}: {exc}") from exc
        shown = result if isinstance(result, (str, PurePath)) else "done"
        _note(args, f"{function}: {shown}")


def _run(args: argparse.Namespace) -> int:
    out = _execute(_run_spec(args), args)
    _note(args, f"results in {out}")
    return 0


def _sweep(args: argparse.Namespace) -> int:
    from safelsvi.experiments.spec import load_sweep

    out = _execute(load_sweep(args.spec), args)
    _note(args, f"results in {out}")
    return 0


def _reproduce(args: argparse.Namespace) -> int:
    from safelsvi.experiments.paper import reproduce_spec

    out = _execute(reproduce_spec(quick=args.quick), args)
    _post_process(out, args)
    _note(args, f"results in {out}")
    return 0


def _plot(args: argparse.Namespace) -> int:
    from pathlib import Path

    from safelsvi.experiments.schema import CONFIG_FILE, TABLE_FILE

    out = Path(args.dir)
    if not (out / CONFIG_FILE).is_file() or not (out / TABLE_FILE).is_file():
        raise _UsageError(f"{str(out)!r} is not a finished results directory (no "
                          f"{CONFIG_FILE} and {TABLE_FILE})")
    _post_process(out, args)
    return 0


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


def _k_prime_arg(text: str) -> int | str:
    """--k-prime: an integer or 'auto' (range checks are the config's)."""
    if text.strip().lower() == "auto":
        return "auto"
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expects an integer >= 0 or 'auto', got {text!r}") from None


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="safelsvi", description=__doc__.splitlines()[0],
                     formatter_class=argparse.RawDescriptionHelpFormatter,
                     epilog="\n".join(__doc__.splitlines()[2:]))
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    demo = sub.add_parser("demo", help="roll out the safe policy and print V*(s1)")
    demo.add_argument("--env", default="Merge-v0")
    demo.add_argument("--seed", type=int, default=0)
    demo.set_defaults(func=_demo)

    run = sub.add_parser("run", help="train one algorithm on one environment over seeds")
    run.add_argument("env", help="environment id, e.g. Merge-v0 (see 'safelsvi envs')")
    run.add_argument("algorithm", help="ncs-lsvi, slucb-qvi, lsvi-ucb or safe-baseline")
    run.add_argument("--episodes", type=int, required=True, metavar="N",
                     help="K, episodes per run (both phases)")
    run.add_argument("--k-prime", type=_k_prime_arg, default=None, metavar="K",
                     help="K', an integer or 'auto' (same as --set k_prime=K; with auto, "
                          "--set iota=... and --set k_prime_cap=...)")
    run.add_argument("--seeds", default="0", help="seed indices: 0-9 or 0,3,5 (default 0)")
    run.add_argument("--root-seed", type=int, default=0, metavar="S",
                     help="root of the SeedSequences (default 0)")
    run.add_argument("--set", action="append", metavar="NAME=VALUE",
                     help="a hyperparameter (value parsed as JSON, else a string); repeatable")
    run.add_argument("--env-set", action="append", metavar="NAME=VALUE",
                     help="an environment constructor argument; repeatable")
    _add_common(run)
    run.set_defaults(func=_run)

    sweep = sub.add_parser("sweep", help="run a sweep file (TOML)")
    sweep.add_argument("spec", metavar="SPEC.toml")
    _add_common(sweep)
    sweep.set_defaults(func=_sweep)

    repro = sub.add_parser("reproduce", help="the paper's experiment, figures and report")
    repro.add_argument("--quick", action="store_true", help="a small version (minutes)")
    _add_common(repro)
    repro.set_defaults(func=_reproduce)

    plot = sub.add_parser("plot", help="figures and report of a results directory")
    plot.add_argument("dir", metavar="DIR")
    plot.add_argument("--quiet", action="store_true", help="no messages")
    plot.set_defaults(func=_plot)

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
    from safelsvi.experiments.runner import RunFailedError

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
