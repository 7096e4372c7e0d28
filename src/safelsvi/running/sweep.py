"""Sweep files: a TOML file (or its dict) expanded into an :class:`~.spec.ExperimentSpec`.

::

    name = "merge-kprime"       # required
    root_seed = 0               # default 0
    episodes = 300              # K per run (both phases), or ...
    # phase2_episodes = 1000    # ... K = k_prime + this (k_prime: 0 without phase 1;
    #                           #     k_prime = "auto": k_prime_cap + this)
    seeds = "0-4"               # "0-4" (inclusive), "0,3,5", 3, or [0, 3, 5]; default "0"
    snapshot_episodes = [0, 10] # optional: safe-set snapshots before these episodes

    [[grid]]                    # one or more; the runs of all grids are concatenated
    env = ["Merge-v0"]          # a string or a list
    algorithm = ["ncs-lsvi"]    # a string or a list
    # episodes / phase2_episodes / seeds / snapshot_episodes: per-grid overrides
    [grid.hyperparameters]      # each value a list to sweep (or a single value)
    k_prime = [1, 30]
    beta_2_form = ["logdet"]
    lam = [0.05]
    [grid.env_kwargs]           # optional: fixed constructor arguments (not swept; use
    cost_noise = 0.05           # several grids to vary them)

A grid expands to the cartesian product env x algorithm x each hyperparameter list x
seeds, in that order (seeds innermost).  ``examples/sweeps/`` has complete files.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from safelsvi.agents import planned_phase2_start
from safelsvi.running.spec import (
    ExperimentSpec,
    RunSpec,
    SpecError,
    _check_int,
    _one_line,
    _resolve_algorithm,
    _resolve_env,
    parse_seeds,
)
from safelsvi.validation import suggest

__all__ = ["load_sweep", "spec_from_dict"]


_TOP_KEYS = ("name", "root_seed", "episodes", "phase2_episodes", "seeds",
             "snapshot_episodes", "grid")
_GRID_KEYS = ("env", "algorithm", "hyperparameters", "env_kwargs", "episodes",
              "phase2_episodes", "seeds", "snapshot_episodes")


def _check_keys(table: Mapping[str, Any], known: Sequence[str], where: str) -> None:
    for key in table:
        if key not in known:
            raise SpecError(f"{where}: unknown key {key!r}{suggest(key, known)}; known: "
                            f"{', '.join(known)}")


def _names(value: Any, what: str, where: str) -> list[str]:
    values = value if isinstance(value, list) else [value]
    if not values or not all(isinstance(v, str) for v in values):
        raise SpecError(f"{where}: {what} must be a string or a non-empty list of strings, "
                        f"got {value!r}")
    return values


def _episodes(table: Mapping[str, Any], where: str) -> tuple[int | None, int | None]:
    ep, p2 = table.get("episodes"), table.get("phase2_episodes")
    if ep is not None and p2 is not None:
        raise SpecError(f"{where}: give either episodes or phase2_episodes, not both")
    return (None if ep is None else _check_int(ep, f"{where}: episodes", 1),
            None if p2 is None else _check_int(p2, f"{where}: phase2_episodes", 0))


def spec_from_dict(data: Mapping[str, Any], source: str = "sweep") -> ExperimentSpec:
    """An :class:`ExperimentSpec` from a parsed sweep file (see the module docstring)."""
    if not isinstance(data, Mapping):
        raise SpecError(f"{source}: expected a table at the top level")
    _check_keys(data, _TOP_KEYS, source)
    name = data.get("name")
    if not isinstance(name, str) or not name.strip():
        raise SpecError(f"{source}: name must be a non-empty string, got {name!r}")
    root_seed = _check_int(data.get("root_seed", 0), f"{source}: root_seed")
    top_episodes = _episodes(data, source)
    top_seeds = parse_seeds(data.get("seeds", "0"), f"{source}: seeds")
    top_snaps = data.get("snapshot_episodes", [])
    grids = data.get("grid")
    if isinstance(grids, Mapping):
        grids = [grids]
    if not isinstance(grids, list) or not grids:
        raise SpecError(f"{source}: needs at least one [[grid]] table")
    runs: list[RunSpec] = []
    for g, grid in enumerate(grids, start=1):
        where = f"{source}: grid {g}"
        if not isinstance(grid, Mapping):
            raise SpecError(f"{where}: expected a table, got {grid!r}")
        _check_keys(grid, _GRID_KEYS, where)
        for key in ("env", "algorithm"):
            if key not in grid:
                raise SpecError(f"{where}: missing {key!r}")
        envs = _names(grid["env"], "env", where)
        algorithms = _names(grid["algorithm"], "algorithm", where)
        hyper = grid.get("hyperparameters", {})
        env_kwargs = grid.get("env_kwargs", {})
        for key, table in (("hyperparameters", hyper), ("env_kwargs", env_kwargs)):
            if not isinstance(table, Mapping):
                raise SpecError(f"{where}: {key} must be a table, got {table!r}")
        episodes, phase2 = _episodes(grid, where)
        if episodes is None and phase2 is None:
            episodes, phase2 = top_episodes
        if episodes is None and phase2 is None:
            raise SpecError(f"{where}: episodes (or phase2_episodes) is not given")
        seeds = (parse_seeds(grid["seeds"], f"{where}: seeds") if "seeds" in grid
                 else top_seeds)
        snaps = grid.get("snapshot_episodes", top_snaps)
        if not isinstance(snaps, list):
            raise SpecError(f"{where}: snapshot_episodes must be a list, got {snaps!r}")
        names = list(hyper)
        lists = []
        for hp_name in names:
            values = hyper[hp_name]
            values = values if isinstance(values, list) else [values]
            if not values:
                raise SpecError(f"{where}: hyperparameter {hp_name!r} has an empty list")
            lists.append(values)
        for env in envs:
            env = _resolve_env(env)
            for algorithm in algorithms:
                algorithm = _resolve_algorithm(algorithm)
                for combo in itertools.product(*lists):
                    hp = dict(zip(names, combo, strict=True))
                    k = episodes
                    if k is None:  # K = K' + phase2_episodes, "auto" at its cap
                        k = planned_phase2_start(algorithm, hp) + int(phase2 or 0)
                        if k < 1:
                            raise SpecError(f"{where}: phase2_episodes gives {k} episodes "
                                            f"for {algorithm} {hp}")
                    for seed in seeds:
                        try:
                            runs.append(RunSpec(env, env_kwargs, algorithm, hp, seed, k,
                                                tuple(snaps)))
                        except SpecError as exc:
                            raise SpecError(f"{where}: {exc}") from None
    try:
        return ExperimentSpec(name, runs, root_seed)
    except SpecError as exc:
        raise SpecError(f"{source}: {exc}") from None


def _tomllib() -> Any:
    try:
        import tomllib  # Python >= 3.11
    except ModuleNotFoundError:  # pragma: no cover - Python 3.10
        try:
            import tomli as tomllib
        except ModuleNotFoundError:
            raise SpecError("reading TOML on Python 3.10 needs tomli: pip install tomli"
                            ) from None
    return tomllib


def load_sweep(path: str | Path) -> ExperimentSpec:
    """Read and validate a sweep file (format in the module docstring)."""
    path = Path(path)
    tomllib = _tomllib()
    try:
        text = path.read_bytes().decode("utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise SpecError(f"cannot read sweep file {str(path)!r}: "
                        f"{_one_line(getattr(exc, 'strerror', None) or exc)}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(f"{path.name}: malformed TOML: {_one_line(exc)}") from None
    return spec_from_dict(data, path.name)
