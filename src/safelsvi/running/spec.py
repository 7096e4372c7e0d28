"""Experiment specifications: runs, sweeps, canonical JSON, fingerprints and settings.

A **run** (:class:`RunSpec`) is one training run: an environment (with constructor
arguments), an algorithm, its hyperparameters, a seed index and a number of episodes.
An **experiment** (:class:`ExperimentSpec`) is a named, ordered list of runs and a root
seed.  Run ``i`` draws all its randomness from
``numpy.random.SeedSequence(root_seed, spawn_key=(seed,))``: a run's results depend on
its own spec and the root seed only, never on the number of workers or the run order,
and runs of different algorithms with the same seed index share the environment noise
(common random numbers).

Every spec is validated when it is constructed (:class:`SpecError`, a ``ValueError`` with a
one-line message): unknown environment, algorithm, hyperparameter or environment-argument
names (with a did-you-mean), values of the wrong type or out of range (each algorithm's
config is built with ``Config.from_overrides`` and each environment and agent is
constructed once), duplicate runs and runs the results table could not tell apart.

Canonical form and fingerprint
------------------------------
:meth:`ExperimentSpec.canonical_json` is ``{"name", "root_seed", "runs": [...]}`` dumped
with sorted keys and no whitespace; :attr:`ExperimentSpec.fingerprint` is its SHA-256.
Each run also has a canonical JSON and a ``run_id``,
``<env>_<algorithm>_seed<seed>_<first 10 hex digits of its SHA-256>``.

Settings
--------
The ``setting`` label of a run names its value of every *swept* hyperparameter:
a hyperparameter is swept when its effective value (the given one, else the default of
the algorithm's config dataclass) differs between two runs of the experiment whose
algorithms have that hyperparameter.  The label is ``"k=v,k2=v2"`` over the swept
hyperparameters the run's algorithm has, sorted by name (strings bare, other values as
JSON), or ``"default"`` when there are none.  Environment arguments that differ between
runs of the same environment enter the label the same way, prefixed ``env.`` (e.g.
``"env.cost_noise=0.1,k_prime=30"``).  So ``k_prime = [1, 30]`` over NCS-LSVI and a
SLUCB-QVI run give ``"k_prime=1"``, ``"k_prime=30"`` and ``"k_prime=0"``; an LSVI-UCB run
(no ``k_prime``) is ``"default"``.  Two runs with the same (env, algorithm, setting, seed)
are refused, as are runs of one (env, algorithm, setting) with different episode counts.

Sweep files (TOML) are :mod:`safelsvi.running.sweep`'s: they expand to these specs.
"""

from __future__ import annotations

import copy
import hashlib
import json
import re
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from safelsvi.agents import ALGORITHMS, make_agent, resolve_algorithm
from safelsvi.agents.config import HyperparameterError
from safelsvi.agents.presets import DEFAULT_PRESET, default_preset
from safelsvi.agents.registry import config_class, hyperparameter_defaults
from safelsvi.envs import env_accepts_any, env_class, env_defaults, make, resolve_id
from safelsvi.problem import is_linear_mdp
from safelsvi.validation import check_int, json_value, suggest

__all__ = [
    "ExperimentSpec",
    "RunSpec",
    "SpecError",
    "canonical_json",
    "instance_label",
    "parse_seeds",
    "seed_sequence",
]


class SpecError(ValueError):
    """An invalid experiment specification (one-line message, raised before any run)."""


# ----------------------------------------------------------------------------- helpers
def canonical_json(obj: Any) -> str:
    """Sorted keys, no whitespace, no NaN: the form that is hashed."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True,
                      allow_nan=False)


def _sha256(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def _one_line(text: Any) -> str:
    return " ".join(str(text).split())


def _jsonable(value: Any, where: str) -> Any:
    """A JSON value (:func:`safelsvi.validation.json_value`), as a SpecError otherwise."""
    return json_value(value, where, error=SpecError)


def _to_python(value: Any) -> Any:
    """JSON lists back to tuples (environment arguments such as ``goal=(3.0, 1.0)``)."""
    if isinstance(value, list):
        return tuple(_to_python(v) for v in value)
    if isinstance(value, dict):
        return {k: _to_python(v) for k, v in value.items()}
    return value


def _check_int(value: Any, where: str, minimum: int = 0) -> int:
    """The package's integer rule (:func:`safelsvi.validation.check_int`), as a SpecError."""
    return check_int(where, value, minimum, error=SpecError)


def _label_value(value: Any) -> str:
    return value if isinstance(value, str) else canonical_json(value)


_SEED_RANGE = re.compile(r"^\s*(\d+)\s*-\s*(\d+)\s*$")


def parse_seeds(value: Any, where: str = "seeds") -> tuple[int, ...]:
    """Seed indices from ``"0-4"`` (inclusive), ``"0,3,5"``, ``3`` or ``[0, 3, 5]``."""
    if isinstance(value, str):
        text = value.strip()
        m = _SEED_RANGE.match(text)
        if m:
            lo, hi = int(m.group(1)), int(m.group(2))
            if lo > hi:
                raise SpecError(f"malformed {where} {value!r}: range start {lo} > end {hi}")
            seeds: list[Any] = list(range(lo, hi + 1))
        else:
            parts = [p.strip() for p in text.split(",")]
            if not text or not all(p.isdigit() for p in parts):
                raise SpecError(f"malformed {where} {value!r}: expected e.g. '0-4' or "
                                f"'0,3,5' (non-negative integers)")
            seeds = [int(p) for p in parts]
    elif isinstance(value, (list, tuple)):
        seeds = list(value)
    else:
        seeds = [value]
    if not seeds:
        raise SpecError(f"malformed {where} {value!r}: no seeds")
    out = tuple(_check_int(s, f"each of {where}") for s in seeds)
    if len(set(out)) != len(out):
        raise SpecError(f"malformed {where} {value!r}: repeated seed")
    return out


# ------------------------------------------------------------------ envs and algorithms
def _resolve_env(name: Any) -> str:
    try:
        full = resolve_id(name)
        return full if ":" in full else full.split("/", 1)[1]
    except ValueError as exc:
        raise SpecError(_one_line(exc)) from None


def _resolve_algorithm(name: Any) -> str:
    try:
        cls = resolve_algorithm(name)
    except ValueError as exc:
        raise SpecError(_one_line(exc)) from None
    return next(k for k, v in ALGORITHMS.items() if v is cls)


def _build_config(algorithm: str, hyper: Mapping[str, Any], episodes: int) -> Any:
    """The algorithm's validated config dataclass, or SpecError naming the problem."""
    try:
        return config_class(algorithm).from_overrides(**hyper, episodes=episodes)
    except HyperparameterError as exc:
        raise SpecError(f"{algorithm}: {_one_line(exc)}") from None
    except TypeError as exc:
        raise SpecError(f"{algorithm}: wrong hyperparameter value: {_one_line(exc)}") from None


def _env_class(env: str) -> Any:
    """The class behind an environment id (None if it cannot be loaded, or is a factory
    rather than a class: the environment's own validation reports a failure)."""
    try:
        point = env_class(env)[0]
    except Exception:  # an unknown id or a module that does not import
        return None
    return point if isinstance(point, type) else None


def _built(run: Any) -> Any:
    """The run's environment, built once, to ask what it says it is (None if it cannot be
    built: the experiment's validation reports why)."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return run.environment()
    except Exception:  # reported by _validate_values with the run's context
        return None


def seed_sequence(root_seed: int, seed: int) -> np.random.SeedSequence:
    """The one rule of a run's randomness: ``SeedSequence(root_seed, spawn_key=(seed,))``
    (the module docstring says why); :meth:`RunSpec.seed_sequence` uses it."""
    return np.random.SeedSequence(root_seed, spawn_key=(seed,))


def _set(spec: Any, **values: Any) -> None:
    """Set fields of a frozen spec while it is built (its normalised values, its caches):
    the one place the specs bypass their frozenness."""
    for name, value in values.items():
        object.__setattr__(spec, name, value)


def instance_label(env: Any) -> str:
    """The name of an environment instance in the tables: its Gymnasium id, else its
    class's name."""
    base = getattr(env, "unwrapped", env)
    spec = getattr(base, "spec", None)
    return getattr(spec, "id", None) or type(base).__name__


# ---------------------------------------------------------------------------- RunSpec
@dataclass(frozen=True)
class RunSpec:
    """One run: ``train(make(env, **env_kwargs), algorithm, episodes, seed=SeedSequence(
    root_seed, spawn_key=(seed,)), snapshot_episodes=..., **hyperparameters)``.

    ``env`` may also be an environment instance (the Python API, as the tuner's
    configurations allow): the run then trains on a deep copy of it, ``env`` becomes its
    :func:`instance_label`, and the run cannot be rebuilt from its dict (no resume).

    Normalised on construction: ``env`` becomes the short id (``"Merge-v0"``),
    ``algorithm`` the command-line name, values JSON values, ``snapshot_episodes`` a
    sorted tuple.  The algorithm's config is built and validated here, once
    (:attr:`config`, the object the run trains with); the environment is built once, by
    :class:`ExperimentSpec`'s validation or on the first call of :meth:`environment`, and
    the run uses that instance.  Errors raise :class:`SpecError`.
    """

    env: str
    env_kwargs: dict[str, Any]
    algorithm: str
    hyperparameters: dict[str, Any]
    seed: int
    episodes: int
    snapshot_episodes: tuple[int, ...] = field(default=())
    #: the validated config dataclass of the algorithm (hyperparameters and episodes)
    config: Any = field(default=None, init=False, compare=False, repr=False)

    def __post_init__(self) -> None:
        if isinstance(self.env, str):
            env = _resolve_env(self.env)
        else:  # an environment instance (the Python API): a copy of it is the environment
            _set(self, _env=copy.deepcopy(self.env))
            env = instance_label(self.env)
        algorithm = _resolve_algorithm(self.algorithm)
        if not isinstance(self.env_kwargs, Mapping):
            raise SpecError(f"env_kwargs must be a table, got {self.env_kwargs!r}")
        if not isinstance(self.hyperparameters, Mapping):
            raise SpecError(f"hyperparameters must be a table, got {self.hyperparameters!r}")
        env_kwargs = _jsonable(dict(self.env_kwargs), f"{env} env_kwargs")
        hyper = _jsonable(dict(self.hyperparameters), f"{algorithm} hyperparameters")
        if "episodes" in hyper:
            raise SpecError("'episodes' is set per run (the spec's episodes), not as a "
                            "hyperparameter")
        seed = _check_int(self.seed, "seed")
        episodes = _check_int(self.episodes, "episodes", 1)
        snaps = self.snapshot_episodes
        if snaps is None:
            snaps = ()
        if not isinstance(snaps, (list, tuple)):
            raise SpecError(f"snapshot_episodes must be a list of episode indices, got "
                            f"{snaps!r}")
        snaps = tuple(sorted({_check_int(e, "each snapshot episode") for e in snaps}))
        if snaps and snaps[-1] >= episodes:
            raise SpecError(f"snapshot episode {snaps[-1]} is not below episodes={episodes} "
                            f"(0-based)")
        # a preset left unset is the problem's default (presets.default_preset), as the
        # agent would resolve it: from the given instance, else from the environment's class
        # where the class says (no environment built), else from the environment built once.
        # A default other than DEFAULT_PRESET enters the hyperparameters, so the run's id
        # tells it apart from a run made when every default was DEFAULT_PRESET (a results
        # directory of those is then another experiment, not one to resume)
        has_preset = "preset" in config_class(algorithm).names()
        if has_preset and hyper.get("preset") is None:
            hyper.pop("preset", None)
            problem = self.__dict__.get("_env")
            if problem is None:
                problem = _env_class(env)
                if is_linear_mdp(problem) is None:  # the class does not say (or is unknown)
                    _set(self, env=env, env_kwargs=env_kwargs)
                    problem = _built(self)
            if (preset := default_preset(problem)) != DEFAULT_PRESET:
                hyper["preset"] = preset
        config = _build_config(algorithm, {"preset": DEFAULT_PRESET, **hyper} if has_preset
                               else hyper, episodes)
        _set(self, env=env, algorithm=algorithm, env_kwargs=env_kwargs, hyperparameters=hyper,
             seed=seed, episodes=episodes, snapshot_episodes=snaps, config=config)

    def environment(self) -> Any:
        """The run's environment, built once (``make(env, **env_kwargs)``) and kept."""
        env = self.__dict__.get("_env")
        if env is None:
            env = make(self.env, **_to_python(self.env_kwargs))
            _set(self, _env=env)
        return env

    def to_dict(self) -> dict[str, Any]:
        return {"env": self.env, "env_kwargs": dict(self.env_kwargs),
                "algorithm": self.algorithm, "hyperparameters": dict(self.hyperparameters),
                "seed": self.seed, "episodes": self.episodes,
                "snapshot_episodes": list(self.snapshot_episodes)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> RunSpec:
        known = ("env", "env_kwargs", "algorithm", "hyperparameters", "seed", "episodes",
                 "snapshot_episodes")
        for key in data:
            if key not in known:
                raise SpecError(f"unknown run key {key!r}{suggest(key, known)}")
        try:
            return cls(data["env"], data.get("env_kwargs", {}), data["algorithm"],
                       data.get("hyperparameters", {}), data["seed"], data["episodes"],
                       tuple(data.get("snapshot_episodes", ())))
        except KeyError as exc:
            raise SpecError(f"run is missing {exc.args[0]!r}") from None

    def canonical_json(self) -> str:
        return canonical_json(self.to_dict())

    @property
    def fingerprint(self) -> str:
        return _sha256(self.canonical_json())

    @property
    def run_id(self) -> str:
        """``<env>_<algorithm>_seed<seed>_<hash>``: unique, deterministic, filesystem-safe."""
        env = re.sub(r"[^A-Za-z0-9._-]", "-", self.env)  # a module:Env-v0 id made safe
        return f"{env}_{self.algorithm}_seed{self.seed}_{self.fingerprint[:10]}"

    def seed_sequence(self, root_seed: int) -> np.random.SeedSequence:
        return seed_sequence(root_seed, self.seed)

    def effective_hyperparameters(self) -> dict[str, Any]:
        """Every hyperparameter's value for this run: the given ones, the preset's for the
        fields a preset fills (the run's own preset, or the problem's default one, as the
        agent resolves it: presets.default_preset), else the default."""
        out = {**hyperparameter_defaults(self.algorithm), **self.hyperparameters}
        if "preset" in out:  # the config's, the problem's default where none was given
            out["preset"] = self.config.preset
        for name in getattr(self.config, "_from_preset", ()):  # the validated config's
            out[name] = _jsonable(getattr(self.config, name), name)
        return out

    def effective_env_kwargs(self) -> dict[str, Any]:
        return {**env_defaults(self.env), **self.env_kwargs}


# --------------------------------------------------------------------- ExperimentSpec
@dataclass(frozen=True)
class ExperimentSpec:
    """A named, ordered list of runs and the root seed; validated on construction."""

    name: str
    runs: list[RunSpec]
    root_seed: int = 0

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name.strip():
            raise SpecError(f"name must be a non-empty string, got {self.name!r}")
        _set(self, root_seed=_check_int(self.root_seed, "root_seed"))
        runs = []
        for run in self.runs:
            runs.append(run if isinstance(run, RunSpec) else RunSpec.from_dict(run))
        if not runs:
            raise SpecError("the experiment has no runs")
        _set(self, runs=runs)
        _validate_values(runs)
        swept, env_swept = _swept(runs)
        _set(self, _swept=swept, _env_swept=env_swept)
        labels = [_setting(run, swept, env_swept) for run in runs]
        _set(self, _settings=labels)
        _check_distinct(runs, labels)

    # ---------------------------------------------------------------- derived views
    @property
    def swept_hyperparameters(self) -> list[str]:
        """Names of the hyperparameters that vary across runs (the table's extra columns)."""
        return list(self._swept)  # type: ignore[attr-defined]

    @property
    def swept_env_kwargs(self) -> dict[str, list[str]]:
        """env -> names of its constructor arguments that vary across its runs."""
        return {k: list(v) for k, v in self._env_swept.items()}  # type: ignore[attr-defined]

    @property
    def settings(self) -> list[str]:
        """The setting label of each run, in run order."""
        return list(self._settings)  # type: ignore[attr-defined]

    def setting(self, index: int) -> str:
        return self._settings[index]  # type: ignore[attr-defined]

    @property
    def run_ids(self) -> list[str]:
        return [run.run_id for run in self.runs]

    def swept_values(self, index: int) -> dict[str, Any]:
        """Run ``index``'s value of each swept hyperparameter (None: not applicable)."""
        run = self.runs[index]
        effective = run.effective_hyperparameters()
        return {name: effective.get(name) for name in self._swept}  # type: ignore[attr-defined]

    # -------------------------------------------------------------- canonical forms
    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "root_seed": self.root_seed,
                "runs": [run.to_dict() for run in self.runs]}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ExperimentSpec:
        """Inverse of :meth:`to_dict` (extra keys of a config.json are ignored)."""
        try:
            return cls(data["name"], [RunSpec.from_dict(r) for r in data["runs"]],
                       data.get("root_seed", 0))
        except (KeyError, TypeError) as exc:
            raise SpecError(f"malformed experiment: {_one_line(exc)}") from None

    def canonical_json(self) -> str:
        return canonical_json(self.to_dict())

    @property
    def fingerprint(self) -> str:
        """SHA-256 of the canonical JSON: identifies the experiment's results directory."""
        return _sha256(self.canonical_json())


# ------------------------------------------------------------------------- validation
def _validate_values(runs: Sequence[RunSpec]) -> None:
    """Every environment and agent is constructible.

    The configs were validated when each run was built; here each distinct environment is
    built once and handed to its runs (:meth:`RunSpec.environment`), and each distinct
    agent is built once from the run's config (no second validation).
    """
    envs: dict[str, Any] = {}
    agents: set[str] = set()
    for run in runs:
        env_key = canonical_json([run.env, run.env_kwargs])
        if env_key not in envs:
            if not env_accepts_any(run.env):
                known = [k for k in env_defaults(run.env)]
                for key in run.env_kwargs:
                    if key not in known:
                        raise SpecError(f"unknown argument {key!r} of environment "
                                        f"{run.env}{suggest(key, known)}; known: "
                                        f"{', '.join(known)}")
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    envs[env_key] = run.environment()
            except Exception as exc:  # any failure to construct is a bad argument
                raise SpecError(f"{run.env} env_kwargs: {_one_line(exc) or type(exc).__name__}"
                                ) from None
        elif "_env" not in run.__dict__:
            _set(run, _env=envs[env_key])
        agent_key = canonical_json([env_key, run.algorithm, run.hyperparameters,
                                    run.episodes])
        if agent_key in agents:
            continue
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                make_agent(envs[env_key], run.algorithm, rng=np.random.default_rng(0),
                           config=run.config)
        except Exception as exc:  # the agent cannot be built from this configuration
            raise SpecError(f"{run.algorithm} on {run.env}: "
                            f"{_one_line(exc) or type(exc).__name__}") from None
        agents.add(agent_key)


def _swept(runs: Sequence[RunSpec]) -> tuple[list[str], dict[str, list[str]]]:
    values: dict[str, set[str]] = {}
    for run in runs:
        for name, value in run.effective_hyperparameters().items():
            values.setdefault(name, set()).add(canonical_json(value))
    swept = sorted(name for name, seen in values.items() if len(seen) > 1)
    env_values: dict[str, dict[str, set[str]]] = {}
    for run in runs:
        per_env = env_values.setdefault(run.env, {})
        for name, value in run.effective_env_kwargs().items():
            per_env.setdefault(name, set()).add(canonical_json(value))
    env_swept = {env: sorted(n for n, seen in names.items() if len(seen) > 1)
                 for env, names in env_values.items()}
    return swept, {env: names for env, names in env_swept.items() if names}


def _setting(run: RunSpec, swept: Sequence[str], env_swept: Mapping[str, Sequence[str]]) -> str:
    effective = run.effective_hyperparameters()
    parts = [(name, effective[name]) for name in swept if name in effective]
    env_effective = run.effective_env_kwargs()
    parts += [(f"env.{name}", env_effective[name]) for name in env_swept.get(run.env, ())]
    parts.sort(key=lambda kv: kv[0])
    if not parts:
        return "default"
    return ",".join(f"{k}={_label_value(v)}" for k, v in parts)


def _check_distinct(runs: Sequence[RunSpec], labels: Sequence[str]) -> None:
    seen_ids: dict[str, int] = {}
    keys: dict[tuple[str, str, str, int], int] = {}
    episodes: dict[tuple[str, str, str], tuple[int, int]] = {}
    for i, (run, label) in enumerate(zip(runs, labels, strict=True)):
        if run.run_id in seen_ids:
            raise SpecError(f"runs {seen_ids[run.run_id]} and {i} are identical "
                            f"({run.env} {run.algorithm} {label} seed {run.seed})")
        seen_ids[run.run_id] = i
        key = (run.env, run.algorithm, label, run.seed)
        if key in keys:
            raise SpecError(f"runs {keys[key]} and {i} have the same env, algorithm, setting "
                            f"and seed ({run.env} {run.algorithm} {label} seed {run.seed}): the "
                            f"table cannot tell them apart (they differ only in episodes, "
                            f"snapshot_episodes or values equal to the defaults)")
        keys[key] = i
        group = key[:3]
        if group in episodes and episodes[group][0] != run.episodes:
            raise SpecError(f"runs {episodes[group][1]} and {i} ({run.env} {run.algorithm} "
                            f"{label}) have different episodes ({episodes[group][0]} and "
                            f"{run.episodes}); give them different hyperparameters or "
                            f"make the episodes equal")
        episodes.setdefault(group, (run.episodes, i))
