"""The bad-input battery of the Python API: each case raises a typed exception with one
clear line that names the problem, before anything runs, and leaves results untouched.

(The command line's battery, exit code 2 with one stderr line, is in
tests/experiments/test_cli.py; this file checks that the API raises the typed errors the
command line turns into those lines.)
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np
import pytest

import safelsvi
from safelsvi.agents import HyperparameterError
from safelsvi.checks import EnvCheckError
from safelsvi.envs.merge import MergeEnv
from safelsvi.problem import ProblemError
from safelsvi.running.runner import ResultsDirError, run_experiment
from safelsvi.running.spec import ExperimentSpec, RunSpec, SpecError
from safelsvi.running.sweep import load_sweep


class NaNFeatures(MergeEnv):
    def features(self, state, actions, h):
        out = super().features(state, actions, h)
        out[-1, 0] = np.nan
        return out


class WrongShapeFeatures(MergeEnv):
    def features(self, state, actions, h):
        return super().features(state, actions, h)[:, :5]


class UnsafeSafeAction(MergeEnv):
    def safe_action_constraint_values(self, state, h):
        return np.array([0.5])  # above y_max = 1/3


class NoSampler:
    horizon, feature_dim, feature_bound = 3, 6, 1.0


API_CASES = [
    # (callable, exception type, message regex)
    (lambda: safelsvi.make("Merg-v0"), ValueError, r"unknown environment id.*did you mean"),
    (lambda: safelsvi.make("Merge-v0", speed_limit=float("nan")), ValueError, "speed_limit"),
    (lambda: safelsvi.make("Merge-v0", cost_noise=float("inf")), ValueError, "cost_noise"),
    (lambda: safelsvi.make("Merge-v0", horizon=0), ValueError, "horizon"),
    (lambda: safelsvi.make("LinearMDP-v0", n_states=0), ValueError, "n_states"),
    (lambda: safelsvi.make("LinearMDP-v0", n_states="3"), ValueError, "n_states"),
    (lambda: safelsvi.make("LinearMDP-v0", tau=0.0), ValueError, "tau"),
    (lambda: safelsvi.make("LinearMDP-v0", eps=0.9), ValueError, "eps"),
    (lambda: safelsvi.make("Merge-v0", start_state=(0, 0)), ValueError, "start_state"),
    (lambda: safelsvi.train("Merge-v0", "ncs-lsvy", episodes=3), ValueError, "did you mean"),
    (lambda: safelsvi.train("Merge-v0", "ncs-lsvi", episodes=3, kprime=3), HyperparameterError,
     "did you mean 'k_prime'"),
    (lambda: safelsvi.train("Merge-v0", "ncs-lsvi", episodes=3, k_prime=-2),
     HyperparameterError, "k_prime"),
    (lambda: safelsvi.train("Merge-v0", "ncs-lsvi", episodes=3, delta=1.5), HyperparameterError,
     "delta"),
    (lambda: safelsvi.train("Merge-v0", "ncs-lsvi", episodes=3, beta_2_scale=0.0),
     HyperparameterError, "beta_2_scale"),
    (lambda: safelsvi.train("Merge-v0", "ncs-lsvi", episodes=3, lam=float("nan")),
     HyperparameterError, "lam"),
    (lambda: safelsvi.train("Merge-v0", "ncs-lsvi", episodes=3, beta_1_scale="big"),
     HyperparameterError, "beta_1_scale"),
    (lambda: safelsvi.train("Merge-v0", "ncs-lsvi", episodes=0), ValueError, "episodes"),
    (lambda: safelsvi.train("Merge-v0", "ncs-lsvi", episodes="10"), ValueError, "episodes"),
    (lambda: safelsvi.train("Merge-v0", "ncs-lsvi", episodes=3, seed=-1), ValueError, "seed"),
    (lambda: safelsvi.train(NaNFeatures(), "ncs-lsvi", episodes=3), ProblemError,
     "non-finite"),
    (lambda: safelsvi.train(WrongShapeFeatures(), "slucb-qvi", episodes=3), ProblemError,
     "shape"),
    (lambda: safelsvi.train(UnsafeSafeAction(), "ncs-lsvi", episodes=3), ProblemError,
     "a0.*not safe"),
    (lambda: safelsvi.train(NoSampler(), "ncs-lsvi", episodes=3), ProblemError,
     "lacks what the algorithm needs"),
    (lambda: safelsvi.check_env(UnsafeSafeAction()), EnvCheckError, "safe"),
    (lambda: ExperimentSpec("x", [RunSpec("Merge-v0", {}, "ncs-lsvi", {"k_prim": 1}, 0, 10)]),
     SpecError, "did you mean"),
    (lambda: RunSpec("Merge-v1", {}, "ncs-lsvi", {}, 0, 10), SpecError, "did you mean"),
    (lambda: ExperimentSpec("x", [RunSpec("Merge-v0", {}, "ncs-lsvi", {"delta": 2.0}, 0, 10)]),
     SpecError, "delta"),
    (lambda: ExperimentSpec("x", []), SpecError, "no runs"),
]


@pytest.mark.parametrize(("call", "exc", "match"), API_CASES,
                         ids=[f"case{i}" for i in range(len(API_CASES))])
def test_api_bad_input_raises_a_typed_one_line_error(call, exc, match):
    with pytest.raises(exc, match=match) as info:
        call()
    assert "\n" not in str(info.value)


def test_the_battery_has_at_least_25_cases():
    assert len(API_CASES) >= 25


@pytest.mark.parametrize(("action", "match"), [(np.array([np.nan, 0.0]), "finite"),
                                               (np.zeros(3), "shape"),
                                               (np.array([2.0, 0.0]), "outside")])
def test_step_rejects_bad_actions_without_moving(action, match):
    env = safelsvi.make("Merge-v0")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.step(action)
    assert env.unwrapped.step_index == 0


def _digest(root: Path) -> str:
    h = hashlib.sha256()
    for path in sorted(root.rglob("*")):
        h.update(str(path.relative_to(root)).encode())
        if path.is_file():
            h.update(path.read_bytes())
    return h.hexdigest()


def _spec(name: str, k_prime: int) -> ExperimentSpec:
    return ExperimentSpec(name, [RunSpec("LinearMDP-v0", {"n_states": 4}, "ncs-lsvi",
                                         {"k_prime": k_prime}, 0, 8)])


def test_results_of_another_config_are_refused_byte_identical(tmp_path):
    out = tmp_path / "out"
    run_experiment(_spec("a", 2), out, backend="serial", quiet=True)
    before = _digest(out)
    with pytest.raises(ResultsDirError):
        run_experiment(_spec("b", 3), out, backend="serial", quiet=True)
    assert _digest(out) == before


def test_malformed_toml_is_refused_and_nothing_is_written(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\n[[grid]\nenv = "Merge-v0"\n')
    with pytest.raises(SpecError):
        load_sweep(bad)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.toml"]


@pytest.mark.skipif(os.geteuid() == 0, reason="root can write anywhere")
def test_unwritable_out_is_refused(tmp_path):  # pragma: no cover - CI runs as root
    out = tmp_path / "ro"
    out.mkdir()
    out.chmod(0o500)
    with pytest.raises(ResultsDirError):
        run_experiment(_spec("a", 2), out / "x", backend="serial", quiet=True)


def test_out_below_a_file_is_refused(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    with pytest.raises(ResultsDirError):
        run_experiment(_spec("a", 2), blocker / "out", backend="serial", quiet=True)
    assert blocker.read_text() == "not a directory"
