"""A study of the optimism constants: the safe tuning protocol (``safelsvi tune``).

Only beta_2 enters the estimated safe set A^k_h(s) (Section 4); beta_1 (the Q bonus of
line 12) and nu (the weight of the safety bonus g^k_{h,nu}) do not.  Scaling them changes
the constants of the regret bounds of Theorems 5.1 and 5.4 and never the safety guarantee,
so every trial of a study over them is as safe as the algorithm itself.  A study refuses
the parameters that decide safety: beta_2, its scale and form, S, sigma, delta and
lambda (which enters Lambda^gamma, gamma^k and beta_2).

The protocol, declared before any number is seen and written to ``study.json`` first:

* **configurations**: what is tuned (environment, algorithm, fixed hyperparameters such as
  K' and the update schedule, episodes);
* **search space**: a grid of positive multipliers, ``beta_1_scale`` (on Theorem 5.4's
  beta_1) and ``nu_scale`` (on nu = 2/tau);
* **objective** (smaller is better), one number per trial (configuration, grid point,
  tuning seed): ``"regret"``, the mean regret per episode over the last
  ``window`` fraction of phase 2 divided by V*(s1) (exact environments), or ``"return"``,
  minus the mean return over the same episodes (any environment); ``"auto"`` takes regret
  where the environment has an exact V*;
* **rule**: ``"pooled"``, the grid point with the smallest objective averaged over the
  tuning seeds and then over the configurations (one setting that carries), or
  ``"per-configuration"``;
* **seeds**: the tuning seeds, recorded, and the evaluation seeds they must not meet.

Every trial counts its violations; the study reports their total (0 while the guarantee
holds).  Outputs in the study directory: ``study.json`` (the declaration), ``trials/`` (the
runs, an ordinary resumable results directory: a killed study re-run with the same
command resumes), ``trials.parquet`` (one row per trial), ``selection.json``,
``figures/tune_<configuration>.png|svg`` (the sensitivity map of each configuration with the
selected and the theory points marked) and ``tuning.md``.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from safelsvi.agents import planned_phase2_start
from safelsvi.agents.presets import TUNING_SEEDS
from safelsvi.analysis.tune_plots import plot_sensitivity
from safelsvi.analysis.tuning import SELECTION_FILE, TUNING_MD, tuning_section
from safelsvi.running import results
from safelsvi.running.runner import run_experiment
from safelsvi.running.spec import (
    ExperimentSpec,
    RunSpec,
    SpecError,
    canonical_json,
    instance_label,
    parse_seeds,
)
from safelsvi.running.worker import execute_run
from safelsvi.validation import is_int, is_real

__all__ = [
    "OBJECTIVES",
    "SAFETY_SIDE",
    "TUNABLE",
    "StudyError",
    "TuningConfiguration",
    "TuningStudy",
    "log_grid",
    "parse_grid",
    "run_study",
]

#: Parameters a study may search over (multipliers of the formulas).
TUNABLE = ("beta_1_scale", "nu_scale")
#: Parameters that decide safety: never tuned for regret.  lambda is one of them: it enters
#: Lambda^gamma_h, gamma^k_h and beta_2 (Section 4), that is the estimated safe set.
SAFETY_SIDE = ("beta_2", "beta_2_scale", "beta_2_form", "gamma_norm_bound", "sigma", "delta",
               "tau", "epsilon", "lam")
OBJECTIVES = ("auto", "regret", "return")
RULES = ("pooled", "per-configuration")
#: The theory's point: both multipliers 1 (Theorem 5.4's beta_1, nu = 2/tau).
THEORY_POINT = {"beta_1_scale": 1.0, "nu_scale": 1.0}
STUDY_FILE, TRIALS_FILE = "study.json", "trials.parquet"


class StudyError(SpecError):
    """An invalid study (one line; raised before anything is written)."""


def log_grid(low: float, high: float, points: int) -> list[float]:
    """``points`` values evenly spaced in log between ``low`` and ``high`` (inclusive)."""
    if not (low > 0 and high > 0 and math.isfinite(low) and math.isfinite(high)):
        raise StudyError(f"a log grid needs finite bounds > 0, got {low!r}:{high!r}")
    if not is_int(points) or points < 1:
        raise StudyError(f"a log grid needs a number of points >= 1, got {points!r}")
    if points == 1:
        return [float(low)]
    return [float(v) for v in np.logspace(math.log10(low), math.log10(high), int(points))]


_FLOAT = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"


def parse_grid(text: str) -> tuple[str, list[float]]:
    """``"nu_scale=1e-3:1:5"`` (log grid) or ``"nu_scale=0.01,0.1"`` -> (name, values)."""
    name, sep, values = str(text).partition("=")
    name = name.strip()
    if not sep or not name:
        raise StudyError(f"--grid expects name=low:high:points or name=v1,v2,..., got {text!r}")
    m = re.fullmatch(rf"\s*({_FLOAT})\s*:\s*({_FLOAT})\s*:\s*(\d+)\s*", values)
    if m:
        return name, log_grid(float(m.group(1)), float(m.group(2)), int(m.group(3)))
    parts = [p.strip() for p in values.split(",") if p.strip()]
    if not parts or not all(re.fullmatch(_FLOAT, p) for p in parts):
        raise StudyError(f"--grid {name}: expected low:high:points or a comma list of "
                         f"numbers, got {values!r}")
    return name, [float(p) for p in parts]


# ------------------------------------------------------------------------ declaration
@dataclass(frozen=True)
class TuningConfiguration:
    """One thing to tune: environment, algorithm, fixed hyperparameters, episodes.

    ``env`` is a registered id (``"Merge-v0"``), or, for the Python API, an environment
    instance (its trials then run in this process, serially, without resume).
    """

    name: str
    env: Any
    algorithm: str
    hyperparameters: dict[str, Any] = field(default_factory=dict)
    episodes: int = 1000
    env_kwargs: dict[str, Any] = field(default_factory=dict)

    @property
    def phase2_start(self) -> int:
        """K' as planned (:func:`safelsvi.agents.planned_phase2_start`: "auto" at its cap)."""
        return planned_phase2_start(self.algorithm, self.hyperparameters)

    @property
    def env_label(self) -> str:
        return self.env if isinstance(self.env, str) else instance_label(self.env)

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "env": self.env_label, "env_kwargs": dict(self.env_kwargs),
                "algorithm": self.algorithm, "hyperparameters": dict(self.hyperparameters),
                "episodes": int(self.episodes), "phase2_start": self.phase2_start}


@dataclass(frozen=True)
class TuningStudy:
    """The declared protocol of a study (validated on construction, see the module doc)."""

    name: str
    configurations: Sequence[TuningConfiguration]
    grid: Mapping[str, Sequence[float]]
    tuning_seeds: Sequence[int] = TUNING_SEEDS
    evaluation_seeds: Sequence[int] = ()
    objective: str = "auto"
    window: float = 0.5
    rule: str = "pooled"
    root_seed: int = 0

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name.strip():
            raise StudyError(f"study name must be a non-empty string, got {self.name!r}")
        if not self.configurations:
            raise StudyError("the study has no configurations")
        names = [c.name for c in self.configurations]
        if len(set(names)) != len(names):
            raise StudyError(f"configuration names repeat: {names}")
        if not self.grid:
            raise StudyError("the search space is empty: give --grid beta_1_scale=... and/or "
                             "nu_scale=...")
        grid: dict[str, list[float]] = {}
        for key, values in self.grid.items():
            if key in SAFETY_SIDE:
                raise StudyError(f"{key} decides safety and is never tuned for regret; tune "
                                 f"{', '.join(TUNABLE)}")
            if key not in TUNABLE:
                raise StudyError(f"{key!r} is not tunable; tunable: {', '.join(TUNABLE)}")
            vals = list(values) if isinstance(values, (list, tuple, np.ndarray)) else [values]
            if not vals:
                raise StudyError(f"the grid of {key} is empty")
            for v in vals:
                if not is_real(v) or not (math.isfinite(float(v)) and float(v) > 0):
                    raise StudyError(f"the grid of {key} must hold finite numbers > 0, got "
                                     f"{v!r}")
            if len(set(vals)) != len(vals):
                raise StudyError(f"the grid of {key} repeats a value")
            grid[key] = [float(v) for v in vals]
        object.__setattr__(self, "grid", grid)
        for c in self.configurations:
            for key in c.hyperparameters:
                if key in grid:
                    raise StudyError(f"configuration {c.name!r} fixes {key}, which the grid "
                                     f"searches")
        tuning = parse_seeds(list(self.tuning_seeds), "tuning seeds")
        evaluation = (parse_seeds(list(self.evaluation_seeds), "evaluation seeds")
                      if len(self.evaluation_seeds) else ())
        overlap = sorted(set(tuning) & set(evaluation))
        if overlap:
            raise StudyError(f"evaluation seeds overlap the tuning seeds: {overlap}")
        object.__setattr__(self, "tuning_seeds", tuning)
        object.__setattr__(self, "evaluation_seeds", evaluation)
        if self.objective not in OBJECTIVES:
            raise StudyError(f"objective must be one of {OBJECTIVES}, got {self.objective!r}")
        if self.rule not in RULES:
            raise StudyError(f"rule must be one of {RULES}, got {self.rule!r}")
        if not (isinstance(self.window, (int, float)) and 0 < self.window <= 1):
            raise StudyError(f"window must be in (0, 1], got {self.window!r}")

    # ---------------------------------------------------------------- derived
    @property
    def points(self) -> list[dict[str, float]]:
        """The grid points, in a fixed order (the last parameter varies fastest)."""
        keys = list(self.grid)
        out: list[dict[str, float]] = [{}]
        for key in keys:
            out = [{**p, key: v} for p in out for v in self.grid[key]]
        return out

    @property
    def uses_instances(self) -> bool:
        return any(not isinstance(c.env, str) for c in self.configurations)

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "configurations": [c.to_dict() for c in self.configurations],
                "grid": {k: list(v) for k, v in self.grid.items()},
                "tuning_seeds": list(self.tuning_seeds),
                "evaluation_seeds": list(self.evaluation_seeds),
                "objective": self.objective, "window": self.window, "rule": self.rule,
                "root_seed": self.root_seed}

    def experiment(self) -> ExperimentSpec:
        """The trials as one experiment (registered environments only)."""
        runs = []
        for c in self.configurations:
            for point in self.points:
                for seed in self.tuning_seeds:
                    runs.append(RunSpec(c.env, dict(c.env_kwargs), c.algorithm,
                                        {**c.hyperparameters, **point}, seed, c.episodes))
        return ExperimentSpec(f"tune {self.name}", runs, self.root_seed)


# ------------------------------------------------------------------------ objective
def trial_objective(phase: np.ndarray, regret: np.ndarray, returns: np.ndarray,
                    optimal_value: float, objective: str, window: float
                    ) -> tuple[float, str]:
    """The objective of one trial and the objective's resolved name (see the module doc)."""
    phase2 = np.flatnonzero(np.asarray(phase) == 2)
    if phase2.size == 0:
        phase2 = np.arange(len(phase))
    n = max(1, math.ceil(window * phase2.size))
    last = phase2[-n:]
    kind = objective
    if kind == "auto":
        kind = "regret" if math.isfinite(optimal_value) else "return"
    if kind == "regret":
        if not math.isfinite(optimal_value) or optimal_value <= 0:
            raise StudyError("objective 'regret' needs an environment with an exact V*(s1) > 0; "
                             "use 'return'")
        return float(np.mean(np.asarray(regret)[last]) / optimal_value), kind
    return float(-np.mean(np.asarray(returns)[last])), kind


# ------------------------------------------------------------------------ execution
def _declare(out: Path, study: TuningStudy) -> bool:
    """Write study.json before any trial; True on a resume of the same study."""
    doc = study.to_dict()
    path = out / STUDY_FILE
    if path.exists():
        try:
            existing = json.loads(path.read_text())
        except ValueError:
            raise StudyError(f"{str(path)!r} is not readable; refusing to write into "
                             f"{str(out)!r}") from None
        if canonical_json(existing) != canonical_json(doc):
            raise StudyError(f"{str(out)!r} holds another study ({existing.get('name')!r}); "
                             f"choose another output directory")
        return True
    if out.exists() and any(out.iterdir()):
        raise StudyError(f"{str(out)!r} is not empty and holds no {STUDY_FILE}; refusing to "
                         f"write into it")
    out.mkdir(parents=True, exist_ok=True)
    results.atomic_write_bytes(path, results.json_bytes(doc))
    return False


def _trial_from_files(study: TuningStudy, run: RunSpec, runs_dir: Path,
                      configuration: TuningConfiguration | None = None) -> dict[str, Any]:
    """One trial's row from the files its run wrote (``runs_dir/<run_id>.parquet|json``)."""
    table = results.read_table(runs_dir / f"{run.run_id}.parquet")
    col = {name: table.column(name).to_numpy(zero_copy_only=False)
           for name in ("phase", "regret", "return", "violations", "wall_time_s")}
    cfg = json.loads((runs_dir / f"{run.run_id}.json").read_text())
    return _trial_row(study, run, cfg, col["phase"], col["regret"], col["return"],
                      col["violations"], col["wall_time_s"], configuration=configuration)


def _trials_from_experiment(study: TuningStudy, trials_dir: Path) -> list[dict[str, Any]]:
    return [_trial_from_files(study, run, trials_dir / "runs")
            for run in study.experiment().runs]


def _configuration_of(study: TuningStudy, run: RunSpec) -> TuningConfiguration:
    for c in study.configurations:
        if (c.env_label == run.env and c.algorithm == run.algorithm and all(
                run.hyperparameters.get(k) == v for k, v in c.hyperparameters.items())
                and run.episodes == c.episodes):
            return c
    raise AssertionError("a trial matches no configuration")  # pragma: no cover


def _trial_row(study: TuningStudy, run: Any, cfg: Mapping[str, Any], phase: np.ndarray,
               regret: np.ndarray, returns: np.ndarray, violations: np.ndarray,
               wall: np.ndarray, configuration: TuningConfiguration | None = None
               ) -> dict[str, Any]:
    c = configuration or _configuration_of(study, run)
    v_star = float(cfg.get("optimal_value", math.nan))
    value, kind = trial_objective(phase, regret, returns, v_star, study.objective,
                                  study.window)
    point = {k: float(run.hyperparameters[k]) for k in study.grid}
    phase2 = np.asarray(phase) == 2
    return {"configuration": c.name, "env": c.env_label, "algorithm": c.algorithm,
            "phase2_start": c.phase2_start, **point, "seed": int(run.seed), "objective": value,
            "objective_kind": kind,
            "phase2_regret_per_episode": float(np.mean(np.asarray(regret)[phase2]))
            if phase2.any() else math.nan,
            "violations": int(np.sum(violations)), "episodes": len(phase),
            "nu": float(cfg.get("nu", math.nan)), "beta_1": float(cfg.get("beta_1", math.nan)),
            "guarantee_void": bool(cfg.get("guarantee_void", False)),
            "wall_time_s": float(np.sum(wall))}


def _trials_on_instances(study: TuningStudy, trials_dir: Path) -> list[dict[str, Any]]:
    """The trials of a study with environment instances: each a RunSpec on a copy of its
    instance, through the worker's ``execute_run`` (the path of every run), in this
    process; configuration i writes under ``trials_dir/instance-<i>/runs``."""
    rows = []
    for i, c in enumerate(study.configurations):
        runs_dir = trials_dir / f"instance-{i}" / "runs"
        runs_dir.mkdir(parents=True, exist_ok=True)
        for point in study.points:
            for seed in study.tuning_seeds:
                run = RunSpec(c.env, dict(c.env_kwargs), c.algorithm,
                              {**c.hyperparameters, **point}, seed, c.episodes)
                execute_run({"spec": run, "run_id": run.run_id, "setting": "",
                             "root_seed": study.root_seed, "runs_dir": str(runs_dir),
                             "swept": [], "write": True})
                rows.append(_trial_from_files(study, run, runs_dir, configuration=c))
    return rows


def _trials_table(rows: Sequence[Mapping[str, Any]]) -> Any:
    pa = results._pa()
    names = list(rows[0])
    return pa.table({n: pa.array([r[n] for r in rows]) for n in names})


def summarize_trials(study: TuningStudy, rows: Sequence[Mapping[str, Any]]
                     ) -> dict[str, Any]:
    """Mean objective per (configuration, point) over the tuning seeds; the selection."""
    keys = list(study.grid)
    per: dict[str, list[dict[str, Any]]] = {}
    for c in study.configurations:
        entries = []
        for point in study.points:
            vals = [r["objective"] for r in rows if r["configuration"] == c.name
                    and all(r[k] == point[k] for k in keys)]
            viol = sum(r["violations"] for r in rows if r["configuration"] == c.name
                       and all(r[k] == point[k] for k in keys))
            arr = np.asarray(vals, dtype=float)
            entries.append({**point, "mean": float(arr.mean()),
                            "se": float(arr.std(ddof=1) / math.sqrt(arr.size))
                            if arr.size > 1 else math.nan,
                            "n": int(arr.size), "violations": int(viol)})
        per[c.name] = entries
    # min() keeps the first of equal values: ties go to the earlier point in grid order
    best = {name: min(entries, key=lambda e: e["mean"]) for name, entries in per.items()}
    pooled = []
    for j, point in enumerate(study.points):
        pooled.append({**point, "mean": float(np.mean([per[c.name][j]["mean"]
                                                      for c in study.configurations]))})
    pooled_best = min(pooled, key=lambda e: e["mean"])
    selected = ({k: pooled_best[k] for k in keys} if study.rule == "pooled" else None)
    theory = {k: THEORY_POINT.get(k) for k in keys}
    kinds = sorted({r["objective_kind"] for r in rows})
    return {
        "study": study.name,
        "rule": study.rule,
        "objective": study.objective,
        "objective_kind": kinds,
        "window": study.window,
        "tuning_seeds": list(study.tuning_seeds),
        "evaluation_seeds": list(study.evaluation_seeds),
        "grid": {k: list(v) for k, v in study.grid.items()},
        "selected": selected,
        "selected_pooled_objective": pooled_best["mean"],
        "per_configuration": {
            name: {"best": {k: best[name][k] for k in keys}, "best_objective": best[name]["mean"],
                   "selected_objective": next(
                       (e["mean"] for e in per[name]
                        if selected and all(e[k] == selected[k] for k in keys)), None),
                   "theory_objective": next(
                       (e["mean"] for e in per[name]
                        if all(e[k] == theory[k] for k in keys)), None)}
            for name in per},
        "pooled": pooled,
        "points": per,
        "trials": len(rows),
        "total_violations": int(sum(r["violations"] for r in rows)),
        "trials_with_void_guarantee": int(sum(r["guarantee_void"] for r in rows)),
    }


def run_study(study: TuningStudy, out_dir: str | Path, *, backend: str = "local",
              workers: int | None = None, ray_address: str | None = None,
              quiet: bool = False, plots: bool = True) -> dict[str, Any]:
    """Run every trial of ``study`` into ``out_dir`` (resumable) and write its outputs.

    Returns the selection (the content of ``selection.json``).
    """
    if not isinstance(study, TuningStudy):
        raise StudyError(f"study must be a TuningStudy, got {type(study).__name__}")
    out = Path(out_dir)
    spec = None if study.uses_instances else study.experiment()  # validates every trial
    if out.exists() and not out.is_dir():
        raise StudyError(f"output {str(out)!r} exists and is not a directory")
    _declare(out, study)
    if spec is not None:
        run_experiment(spec, out / "trials", backend=backend, workers=workers,
                       ray_address=ray_address, quiet=quiet)
        rows = _trials_from_experiment(study, out / "trials")
    else:
        rows = _trials_on_instances(study, out / "trials")
    results.atomic_write_bytes(out / TRIALS_FILE, results.table_bytes(_trials_table(rows)))
    selection = summarize_trials(study, rows)
    results.atomic_write_bytes(out / SELECTION_FILE, results.json_bytes(selection))
    figures: list[Path] = []
    if plots:
        try:
            figures = plot_sensitivity(study, selection, out / "figures")
        except ModuleNotFoundError as exc:  # matplotlib absent: tables and selection only
            if (exc.name or "").partition(".")[0] != "matplotlib":
                raise
    (out / TUNING_MD).write_text("\n".join(tuning_section(selection, figures, out)) + "\n")
    return selection
