"""One run validates its config once and builds its environment once (counted)."""

from __future__ import annotations

import functools
import pickle

import numpy as np
import pytest

from safelsvi.agents import LSVIUCBConfig, NCSLSVIConfig
from safelsvi.agents.presets import PRESETS
from safelsvi.cli import main
from safelsvi.envs.linear_mdp import LinearMDPEnv
from safelsvi.running import ExperimentSpec, RunSpec, SpecError, run_experiment


@pytest.fixture
def counts(monkeypatch):
    """Calls of NCSLSVIConfig.validate and LinearMDPEnv.__init__."""
    seen = {"validate": 0, "env": 0}
    validate, init = NCSLSVIConfig.validate, LinearMDPEnv.__init__

    def counting_validate(self):
        seen["validate"] += 1
        return validate(self)

    @functools.wraps(init)  # keeps the signature that env_defaults reads (and caches)
    def counting_init(self, *args, **kwargs):
        seen["env"] += 1
        return init(self, *args, **kwargs)

    monkeypatch.setattr(NCSLSVIConfig, "validate", counting_validate)
    monkeypatch.setattr(LinearMDPEnv, "__init__", counting_init)
    return seen


def test_one_run_validates_once_and_builds_its_environment_once(counts, tmp_path):
    run = RunSpec("LinearMDP-v0", {}, "ncs-lsvi", {"k_prime": 2}, 0, 4)
    assert counts == {"validate": 1, "env": 0}
    assert isinstance(run.config, NCSLSVIConfig)
    assert run.config.k_prime == 2 and run.config.episodes == 4
    # the problem's default preset, known from the class: no environment built for it
    assert run.config.preset == "linear-expansion"
    assert run.effective_hyperparameters()["preset"] == "linear-expansion"
    # a default other than practical is part of the run's identity
    assert run.hyperparameters["preset"] == "linear-expansion" and counts["env"] == 0
    assert run.run_id == RunSpec("LinearMDP-v0", {}, "ncs-lsvi", {"k_prime": 2,
                                 "preset": "linear-expansion"}, 0, 4).run_id
    counts["validate"] -= 1  # that run's own validation
    assert RunSpec("LinearMDP-v0", {}, "ncs-lsvi", {"k_prime": 2, "preset": "practical"}, 0,
                   4).config.nu_scale == PRESETS["practical"].values["nu_scale"]
    counts["validate"] -= 1  # that second run's own validation
    spec = ExperimentSpec("once", [run])
    run_experiment(spec, tmp_path / "out", backend="serial", quiet=True)
    assert counts == {"validate": 1, "env": 1}


def test_the_command_line_validates_once_per_run(counts, tmp_path, capsys):
    code = main(["run", "LinearMDP-v0", "ncs-lsvi", "--episodes", "4", "--k-prime", "2",
                 "--seeds", "0-1", "--backend", "serial", "--quiet",
                 "--out", str(tmp_path / "out")])
    assert code == 0, capsys.readouterr().err
    # two runs, one environment configuration: two configs validated, one environment
    assert counts == {"validate": 2, "env": 1}


def test_a_pickled_task_keeps_its_validated_config_and_environment(counts):
    spec = ExperimentSpec("once", [RunSpec("LinearMDP-v0", {}, "ncs-lsvi", {"k_prime": 2}, 0, 4)])
    run = pickle.loads(pickle.dumps(spec.runs[0]))  # what a process-pool worker receives
    assert run.config == spec.runs[0].config
    assert run.environment() is not None
    assert counts == {"validate": 1, "env": 1}


def test_bad_values_fail_when_the_run_is_built():
    with pytest.raises(SpecError, match=r"ncs-lsvi: k_prime must be an integer >= 0"):
        RunSpec("LinearMDP-v0", {}, "ncs-lsvi", {"k_prime": -5}, 0, 4)
    with pytest.raises(SpecError, match=r"did you mean 'k_prime'"):
        RunSpec("LinearMDP-v0", {}, "ncs-lsvi", {"kprime": 5}, 0, 4)


def test_numpy_values_in_a_run_spec_match_python_values():
    a = RunSpec("Merge-v0", {}, "lsvi-ucb", {"lam": np.float32(0.5), "refactor_every":
                                            np.int64(64)}, np.int64(1), np.int32(3))
    b = RunSpec("Merge-v0", {}, "lsvi-ucb", {"lam": 0.5, "refactor_every": 64}, 1, 3)
    assert a == b and a.run_id == b.run_id
    # the preset left unset is Merge-v0's default, read from its class
    assert a.config == b.config == LSVIUCBConfig(lam=0.5, refactor_every=64, episodes=3,
                                                 preset="practical")


def test_numpy_counts_are_accepted_by_the_runner(tmp_path):
    spec = ExperimentSpec("np", [RunSpec("LinearMDP-v0", {}, "lsvi-ucb", {}, np.int64(0), 3)],
                          root_seed=np.int64(4))
    out = run_experiment(spec, tmp_path / "out", backend="serial", workers=np.int64(1),
                         quiet=True)
    assert (out / "episodes.parquet").is_file() and spec.root_seed == 4


MODULE = '''
import gymnasium as gym

from safelsvi.envs.linear_mdp import LinearMDPEnv


def linear_factory(**kwargs):  # a factory: what it builds is known once it runs
    return LinearMDPEnv(**kwargs)


class Wrapped(gym.Wrapper):  # a wrapper class: the linear MDP is its unwrapped env
    def __init__(self, **kwargs):
        super().__init__(LinearMDPEnv(**kwargs))


class SaysItWhenBuilt(LinearMDPEnv):  # the class is silent, its instances say it
    linear_mdp = property(lambda self: self._linear)

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self._linear = True


for name, point in (("PresetFactory-v0", linear_factory), ("PresetWrapped-v0", Wrapped),
                    ("PresetSilentClass-v0", SaysItWhenBuilt)):
    if name not in gym.registry:
        gym.register(name, entry_point=point)
'''


def test_a_run_and_train_pick_the_same_default_preset(tmp_path, monkeypatch):
    """Where the class does not say whether it is a linear MDP (a factory, a wrapper, a
    property), the run builds the environment to ask it, as the agent does."""
    from safelsvi import train

    (tmp_path / "presetmod.py").write_text(MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    for name in ("PresetFactory-v0", "PresetWrapped-v0", "PresetSilentClass-v0"):
        env_id = f"presetmod:{name}"
        run = RunSpec(env_id, {}, "ncs-lsvi", {"k_prime": 1}, 0, 2)
        record = train(env_id, "ncs-lsvi", episodes=2, seed=0, k_prime=1)
        assert run.config.preset == record.config["preset"] == "linear-expansion", name
        assert run.config.nu_scale == PRESETS["linear-expansion"].values["nu_scale"]
    merge = RunSpec("Merge-v0", {}, "ncs-lsvi", {"k_prime": 1}, 0, 2)
    assert merge.config.preset == "practical" and "preset" not in merge.hyperparameters
