"""Configs validated once, at construction; train's seed governs every form of algorithm."""

from __future__ import annotations

import copy
import pickle
import warnings

import numpy as np
import pytest

from safelsvi.agents import (
    LSVIUCB,
    NCSLSVI,
    HyperparameterError,
    LSVIUCBConfig,
    NCSLSVIConfig,
    SafeBaseline,
    SafeBaselineConfig,
    SLUCBQVIConfig,
    train,
)
from safelsvi.envs.merge import MergeEnv

FAST = {"beta_2_form": "logdet", "lam": 0.05, "beta_1_scale": 0.02}


# ---------------------------------------------------------------- validation at construction
@pytest.mark.parametrize(
    ("cls", "kwargs", "field", "allowed"),
    [
        (NCSLSVIConfig, {"k_prime": -5}, "k_prime", ">= 0"),
        (NCSLSVIConfig, {"k_prime": 2.5}, "k_prime", ">= 0"),
        (NCSLSVIConfig, {"k_prime": True}, "k_prime", ">= 0"),
        (NCSLSVIConfig, {"delta": 1.5}, "delta", "(0, 1)"),
        (NCSLSVIConfig, {"lam": 0.0}, "lam", "> 0"),
        (NCSLSVIConfig, {"beta_2_form": "tight"}, "beta_2_form", "logdet"),
        (NCSLSVIConfig, {"episodes": 0}, "episodes", ">= 1"),
        (SLUCBQVIConfig, {"k_prime": 3}, "k_prime", "must be 0"),
        (LSVIUCBConfig, {"refactor_every": 0}, "refactor_every", ">= 1"),
        (SafeBaselineConfig, {"policy": "greedy"}, "policy", "exploration"),
    ],
)
def test_a_bad_value_fails_where_the_config_is_built(cls, kwargs, field, allowed):
    with pytest.raises(HyperparameterError) as err:
        cls(**kwargs)
    assert field in str(err.value) and allowed in str(err.value)
    assert "\n" not in str(err.value)


def test_replace_and_assignment_validate_and_leave_the_config_valid():
    cfg = NCSLSVIConfig(k_prime=3)
    with pytest.raises(HyperparameterError, match="k_prime"):
        cfg.replace(k_prime=-1)
    with pytest.raises(HyperparameterError, match="k_prime"):
        cfg.k_prime = -1
    assert cfg.k_prime == 3  # the failed assignment is undone
    cfg.k_prime = 7
    assert cfg.replace(lam=0.5) == NCSLSVIConfig(k_prime=7, lam=0.5)


def test_validate_runs_once_per_config_built(monkeypatch):
    calls = []
    original = NCSLSVIConfig.validate
    monkeypatch.setattr(NCSLSVIConfig, "validate",
                        lambda self: (calls.append(1), original(self))[1])
    cfg = NCSLSVIConfig(k_prime=2, preset="practical", **FAST)
    assert len(calls) == 1
    NCSLSVI(MergeEnv(), cfg)  # a given config is copied, not checked again
    copy.deepcopy(cfg)
    pickle.loads(pickle.dumps(cfg))
    assert len(calls) == 1
    NCSLSVI(MergeEnv(), cfg, lam=0.1)  # overrides: one new config, validated once
    assert len(calls) == 2
    # no preset given: the problem's default and the overrides make one config
    unbound = NCSLSVIConfig(k_prime=2, **FAST)
    assert len(calls) == 3
    assert NCSLSVI(MergeEnv(), unbound, lam=0.1).config.preset == "practical"
    assert len(calls) == 4


def test_numpy_scalars_are_accepted_and_stored_as_python_numbers():
    cfg = NCSLSVIConfig(k_prime=np.int64(3), lam=np.float32(0.5), episodes=np.int32(9),
                        beta_2_form=np.str_("logdet"))
    assert cfg == NCSLSVIConfig(k_prime=3, lam=0.5, episodes=9, beta_2_form="logdet")
    assert type(cfg.k_prime) is int and type(cfg.lam) is float and type(cfg.episodes) is int
    with pytest.raises(HyperparameterError, match="k_prime"):
        NCSLSVIConfig(k_prime=np.int64(-1))
    with pytest.raises(HyperparameterError, match="k_prime"):
        NCSLSVIConfig(k_prime=np.bool_(True))
    a = train("Merge-v0", "ncs-lsvi", np.int64(3), seed=np.int64(2), k_prime=np.int64(2),
              lam=np.float64(0.05), beta_2_form="logdet", beta_1_scale=np.float32(0.02))
    b = train("Merge-v0", "ncs-lsvi", 3, seed=2, k_prime=2, lam=0.05, beta_2_form="logdet",
              beta_1_scale=float(np.float32(0.02)))
    assert np.array_equal(a["regret"], b["regret"])
    assert a.config["k_prime"] == 2 and type(a.config["k_prime"]) is int


def test_train_takes_a_config_object():
    cfg = NCSLSVIConfig(k_prime=2, **FAST)
    a = train("Merge-v0", "ncs-lsvi", 4, seed=5, config=cfg)
    b = train("Merge-v0", "ncs-lsvi", 4, seed=5, k_prime=2, **FAST)
    assert np.array_equal(a["regret"], b["regret"])
    assert a.config["episodes"] == 4 and cfg.episodes is None  # the caller's config unchanged
    with pytest.raises(TypeError, match="LSVIUCBConfig"):
        train("Merge-v0", "lsvi-ucb", 2, config=cfg)


# --------------------------------------------------------------------------------- seeds
def _phase1(record):
    """The true constraint values of the phase-1 actions: a function of the draws alone
    (Merge-v0's transitions are deterministic, so the noise does not move them)."""
    return record["step_constraint_values"][record["phase"] == 1]


FORMS = {
    "name": lambda: ("ncs-lsvi", {"k_prime": 3, **FAST}),
    "class": lambda: (NCSLSVI, {"k_prime": 3, **FAST}),
    "config": lambda: ("ncs-lsvi", {"config": NCSLSVIConfig(k_prime=3, **FAST)}),
    "instance": lambda: (NCSLSVI(MergeEnv(), NCSLSVIConfig(k_prime=3, **FAST)), {}),
    "instance-own-rng": lambda: (NCSLSVI(MergeEnv(), NCSLSVIConfig(k_prime=3, **FAST),
                                         rng=np.random.default_rng(123)), {}),
    "baseline-instance": lambda: (SafeBaseline(MergeEnv(), policy="exploration"), {}),
}


@pytest.mark.parametrize("form", list(FORMS))
def test_the_seed_governs_every_form_of_algorithm(form):
    def run(seed):
        algorithm, kwargs = FORMS[form]()  # a fresh agent each time
        env = algorithm.problem if isinstance(algorithm, (NCSLSVI, SafeBaseline)) else MergeEnv()
        return train(env, algorithm, 5, seed=seed, **kwargs)

    a, b, c = run(7), run(7), run(8)
    for col in a.columns:
        if col != "wall_time_s":
            assert np.array_equal(a[col], b[col], equal_nan=True), col
    assert _phase1(a).size and not np.array_equal(_phase1(a), _phase1(c))
    assert a.config["episodes"] == 5 and len(a) == 5


def test_the_record_states_the_episodes_run_and_the_planned_k():
    # an instance built without K plans for the episodes train gives it, as a name does
    by_name = train("Merge-v0", "ncs-lsvi", 4, seed=1, k_prime=2, **FAST)
    inst = train(MergeEnv(), NCSLSVI(MergeEnv(), k_prime=2, **FAST), 4, seed=1)
    for rec in (by_name, inst):
        assert rec.config["episodes"] == 4 and rec.config["planned_episodes"] == 4
    assert inst.config["beta_1"] == by_name.config["beta_1"]
    # an instance configured with its own K keeps it for the radii; the record says both
    planned = train(MergeEnv(), NCSLSVI(MergeEnv(), k_prime=2, episodes=50, **FAST), 4, seed=1)
    assert planned.config["episodes"] == 4 and planned.config["planned_episodes"] == 50
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        lsvi = train(MergeEnv(), LSVIUCB(MergeEnv()), 3, seed=0)
    assert lsvi.config["episodes"] == 3 and lsvi.config["planned_episodes"] == 3
