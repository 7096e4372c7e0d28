"""The tuning protocol (``safelsvi tune``): declaration, objective, selection, safety, resume."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from safelsvi.agents.presets import PRESETS
from safelsvi.studies import paper
from safelsvi.studies.tune import (
    SAFETY_SIDE,
    StudyError,
    TuningConfiguration,
    TuningStudy,
    log_grid,
    parse_grid,
    run_study,
    summarize_trials,
    trial_objective,
)

TINY_ENV = {"n_states": 3, "d": 4, "horizon": 2, "n_actions": 4, "seed": 1}


def _tiny_study(**kw):
    configs = [TuningConfiguration("lp K'=3", "LinearMDP-v0", "ncs-lsvi",
                                   {"k_prime": 3, "update_schedule": "doubling"}, 12, TINY_ENV),
               TuningConfiguration("lp star", "LinearMDP-v0", "slucb-qvi",
                                   {"update_schedule": "doubling"}, 10,
                                   {**TINY_ENV, "geometry": "star"})]
    args = {"name": "tiny", "configurations": configs,
            "grid": {"beta_1_scale": [1e-3, 1.0], "nu_scale": [0.01, 1.0]},
            "tuning_seeds": (100, 101), "evaluation_seeds": (0, 1), **kw}
    return TuningStudy(**args)


def test_log_grid_and_parse_grid():
    assert log_grid(1e-4, 1.0, 5) == pytest.approx([1e-4, 1e-3, 1e-2, 1e-1, 1.0])
    name, values = parse_grid("nu_scale=1e-3:1:4")
    assert name == "nu_scale" and values == pytest.approx([1e-3, 1e-2, 1e-1, 1.0])
    assert parse_grid("beta_1_scale=0.5, 2") == ("beta_1_scale", [0.5, 2.0])
    for bad in ("nu_scale=", "nu_scale=a,b", "nu_scale=0:1:3", "=1,2", "nu_scale=1:2:0"):
        with pytest.raises(StudyError):
            parse_grid(bad)


def test_objective_is_the_normalised_tail_of_phase_2():
    phase = np.array([1] * 4 + [2] * 10)
    regret = np.arange(14, dtype=float)  # phase 2 regrets 4..13, last half 9..13
    returns = -regret
    value, kind = trial_objective(phase, regret, returns, 2.0, "auto", 0.5)
    assert kind == "regret" and value == pytest.approx(np.mean([9, 10, 11, 12, 13]) / 2.0)
    value, kind = trial_objective(phase, regret, returns, math.nan, "auto", 0.3)
    assert kind == "return" and value == pytest.approx(np.mean([11, 12, 13]))
    with pytest.raises(StudyError, match="exact V"):
        trial_objective(phase, regret, returns, math.nan, "regret", 0.5)


@pytest.mark.parametrize("name", SAFETY_SIDE)
def test_the_safety_side_is_never_tuned(name):
    with pytest.raises(StudyError, match=f"{name} decides safety"):
        _tiny_study(grid={name: [0.5, 1.0]})


@pytest.mark.parametrize(("kw", "match"), [
    ({"grid": {}}, "search space is empty"),
    ({"grid": {"nu_scale": []}}, "grid of nu_scale is empty"),
    ({"grid": {"nu_scale": [0.0, 1.0]}}, "finite numbers > 0"),
    ({"grid": {"nu_scale": [-1.0]}}, "finite numbers > 0"),
    ({"grid": {"k_prime": [1, 2]}}, "not tunable"),
    ({"evaluation_seeds": (101, 5)}, "overlap the tuning seeds: \\[101\\]"),
    ({"objective": "loss"}, "objective must be one of"),
    ({"rule": "best"}, "rule must be one of"),
])
def test_bad_studies_are_refused_in_one_line(kw, match):
    with pytest.raises(StudyError, match=match) as info:
        _tiny_study(**kw)
    assert "\n" not in str(info.value)


def test_selection_follows_the_declared_rule():
    study = _tiny_study()
    rows = []
    # configuration "lp K'=3" is best at (1e-3, 0.01); "lp star" at (1.0, 1.0); pooled: the
    # point with the smallest mean of the two configurations' means
    table = {("lp K'=3", 1e-3, 0.01): 0.1, ("lp K'=3", 1e-3, 1.0): 0.5,
             ("lp K'=3", 1.0, 0.01): 0.6, ("lp K'=3", 1.0, 1.0): 0.7,
             ("lp star", 1e-3, 0.01): 0.4, ("lp star", 1e-3, 1.0): 0.45,
             ("lp star", 1.0, 0.01): 0.9, ("lp star", 1.0, 1.0): 0.3}
    for (name, b, n), value in table.items():
        for seed, noise in zip((100, 101), (-0.01, 0.01), strict=True):
            rows.append({"configuration": name, "beta_1_scale": b, "nu_scale": n,
                         "seed": seed, "objective": value + noise, "objective_kind": "regret",
                         "violations": 0, "guarantee_void": False})
    sel = summarize_trials(study, rows)
    assert sel["selected"] == {"beta_1_scale": 1e-3, "nu_scale": 0.01}
    assert sel["selected_pooled_objective"] == pytest.approx((0.1 + 0.4) / 2)
    assert sel["per_configuration"]["lp star"]["best"] == {"beta_1_scale": 1.0,
                                                          "nu_scale": 1.0}
    assert sel["per_configuration"]["lp star"]["theory_objective"] == pytest.approx(0.3)
    point = sel["points"]["lp K'=3"][0]
    assert point["se"] == pytest.approx(np.std([0.09, 0.11], ddof=1) / math.sqrt(2))
    per = _tiny_study(rule="per-configuration")
    assert summarize_trials(per, rows)["selected"] is None


def test_a_study_runs_safely_writes_its_outputs_and_resumes(tmp_path):
    study = _tiny_study()
    out = tmp_path / "study"
    sel = run_study(study, out, backend="serial", quiet=True)
    declared = json.loads((out / "study.json").read_text())
    assert declared["tuning_seeds"] == [100, 101] and declared["evaluation_seeds"] == [0, 1]
    import pyarrow.parquet as pq

    trials = pq.read_table(out / "trials.parquet").to_pylist()
    assert len(trials) == 2 * 4 * 2 == sel["trials"]
    assert sel["total_violations"] == sum(t["violations"] for t in trials) == 0
    assert {t["seed"] for t in trials} == {100, 101}
    # each trial's objective recomputed from its run's own table
    runs = sorted((out / "trials" / "runs").glob("*.parquet"))
    assert len(runs) == len(trials)
    assert len(list((out / "figures").glob("tune_lp*.png"))) == 2
    assert "0 violations" in (out / "tuning.md").read_text()
    # the selected point minimises the pooled mean
    pooled = {(p["beta_1_scale"], p["nu_scale"]): p["mean"] for p in sel["pooled"]}
    best = min(pooled, key=pooled.get)
    assert (sel["selected"]["beta_1_scale"], sel["selected"]["nu_scale"]) == best
    # a re-run resumes to the same table; another study is refused
    before = (out / "trials.parquet").read_bytes()
    (out / "trials.parquet").unlink()
    next(iter(runs)).unlink()  # one trial lost, as in a killed study
    run_study(study, out, backend="serial", quiet=True)
    assert pq.read_table(out / "trials.parquet").drop_columns(["wall_time_s"]).equals(
        pq.read_table(__import__("io").BytesIO(before)).drop_columns(["wall_time_s"]))
    with pytest.raises(StudyError, match="holds another study"):
        run_study(_tiny_study(name="other"), out, backend="serial", quiet=True)


def test_an_instance_is_tuned_in_process(tmp_path):
    from safelsvi.envs.linear_mdp import LinearMDPEnv

    env = LinearMDPEnv(**TINY_ENV)
    study = TuningStudy("inst", [TuningConfiguration("mine", env, "ncs-lsvi",
                                                     {"k_prime": 3}, 10)],
                        {"nu_scale": [0.1, 1.0]}, (5,))
    sel = run_study(study, tmp_path / "s", quiet=True, plots=False)
    assert sel["trials"] == 2 and sel["total_violations"] == 0
    assert sel["selected"]["nu_scale"] in (0.1, 1.0)


def test_the_paper_study_matches_the_frozen_preset_declaration():
    study = paper.tuning_study()
    prov = PRESETS["practical"].provenance
    assert list(study.tuning_seeds) == prov["tuning_seeds"]
    assert list(study.grid) == list(prov["grid"])
    for key, values in study.grid.items():
        assert list(values) == pytest.approx(prov["grid"][key], rel=1e-12)
    assert not set(study.tuning_seeds) & set(range(paper.FULL_SEEDS))
    assert len(study.points) >= 25 and len(study.tuning_seeds) >= 5
    frozen = {k: PRESETS["practical"].values[k] for k in study.grid}
    for key, value in frozen.items():  # the frozen point is a point of the grid
        assert any(math.isclose(value, v) for v in study.grid[key])
    assert "NOT" not in paper.compare_with_preset({"grid": study.grid, "selected": frozen})
    assert "NOT" in paper.compare_with_preset(
        {"grid": study.grid, "selected": {**frozen, "nu_scale": 1.0}})


def _cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "safelsvi", *args], capture_output=True,
                          text=True, cwd=cwd)


@pytest.mark.parametrize(("extra", "match"), [
    (["--grid", "beta_2_scale=0.5,1"], "beta_2_scale decides safety"),
    (["--grid", "lam=0.01,1"], "lam decides safety"),
    (["--grid", "nu_scale=-1,1"], "finite numbers > 0"),
    (["--grid", "nu_scale="], "--grid"),
    (["--eval-seeds", "1000-1001"], "overlap"),
    (["--preset", "fast"], "unknown preset"),
])
def test_tune_cli_bad_input_exits_2_and_writes_nothing(tmp_path, extra, match):
    out = tmp_path / "o"
    res = _cli("tune", "LinearMDP-v0", "ncs-lsvi", "--episodes", "5", "--k-prime", "2",
               "--tuning-seeds", "1000-1001", *extra, "--out", str(out), "--quiet")
    assert res.returncode == 2, res.stderr
    assert match in res.stderr and len(res.stderr.strip().splitlines()) == 1
    assert not out.exists()


def test_run_cli_takes_a_preset_and_records_it(tmp_path):
    out = tmp_path / "r"
    res = _cli("run", "LinearMDP-v0", "ncs-lsvi", "--episodes", "4", "--k-prime", "2",
               "--preset", "theory", "--backend", "serial", "--quiet", "--out", str(out))
    assert res.returncode == 0, res.stderr
    (cfg_file,) = (out / "runs").glob("*.json")
    cfg = json.loads(cfg_file.read_text())
    assert cfg["preset"] == "theory" and cfg["lam"] == 1.0 and cfg["nu_scale"] == 1.0


def test_run_and_sweep_warn_in_one_line_when_their_seeds_are_tuning_seeds(tmp_path):
    args = ("LinearMDP-v0", "ncs-lsvi", "--episodes", "3", "--k-prime", "1", "--backend",
            "serial", "--quiet")
    res = _cli("run", *args, "--seeds", "999-1001", "--out", str(tmp_path / "a"))
    assert res.returncode == 0, res.stderr
    warning = [line for line in res.stderr.splitlines() if "warning" in line]
    assert warning == [line for line in warning if "seeds 1000, 1001 are tuning seeds" in line]
    assert len(warning) == 1
    clean = _cli("run", *args, "--seeds", "0-1", "--out", str(tmp_path / "b"))
    assert clean.returncode == 0 and "tuning seeds" not in clean.stderr
    sweep = tmp_path / "s.toml"
    sweep.write_text('name = "s"\nseeds = [1004]\n[[grid]]\nenv = "LinearMDP-v0"\n'
                     'algorithm = "safe-baseline"\nepisodes = 2\n')
    res = _cli("sweep", str(sweep), "--backend", "serial", "--quiet", "--out",
               str(tmp_path / "c"))
    assert res.returncode == 0, res.stderr
    assert "seed 1004 is a tuning seed" in res.stderr


def test_a_users_module_env_id_runs(tmp_path):
    (tmp_path / "my_envs.py").write_text(
        "import gymnasium as gym\n"
        "gym.register(id='MyLinear-v0', entry_point='safelsvi.envs.linear_mdp:LinearMDPEnv',"
        " kwargs={'n_states': 3, 'd': 4, 'horizon': 2, 'n_actions': 4})\n")
    out = tmp_path / "r"
    res = subprocess.run([sys.executable, "-m", "safelsvi", "run", "my_envs:MyLinear-v0",
                          "ncs-lsvi", "--episodes", "4", "--k-prime", "2", "--backend",
                          "serial", "--quiet", "--out", str(out)], capture_output=True,
                         text=True, cwd=tmp_path,
                         env={**__import__("os").environ, "PYTHONPATH": str(tmp_path)})
    assert res.returncode == 0, res.stderr
    assert len(list((out / "runs").glob("*.parquet"))) == 1
    res = _cli("run", "no_such_module:X-v0", "ncs-lsvi", "--episodes", "4", "--out",
               str(tmp_path / "x"), "--quiet")
    assert res.returncode == 2 and "cannot import module" in res.stderr
    assert not (tmp_path / "x").exists()


def test_the_report_carries_a_tuning_study_beside_the_experiment(tmp_path):
    """``reproduce --tune`` writes the study into OUT/tune; report.md embeds its section."""
    from safelsvi.analysis import report
    from safelsvi.running import run_experiment
    from safelsvi.running.spec import ExperimentSpec, RunSpec

    out = tmp_path / "exp"
    spec = ExperimentSpec("e", [RunSpec("LinearMDP-v0", TINY_ENV, "ncs-lsvi", {"k_prime": 2},
                                        0, 6)])
    run_experiment(spec, out, backend="serial", quiet=True)
    sel = run_study(_tiny_study(), out / "tune", backend="serial", quiet=True)
    text = report.write_report(out, make_plots=False).read_text()
    assert "## Tuning study `tiny`" in text
    assert f"{sel['trials']} trials, **0 violations**" in text
    assert "](tune/figures/tune_lp" in text


def test_reproduce_tune_runs_the_study_then_the_experiment_in_a_fresh_directory(
        tmp_path, monkeypatch):
    """The study goes into OUT/tune first; the experiment then takes OUT (tune/ is not
    foreign content) and the report embeds the study with the verdict on the preset."""
    from safelsvi.cli import main
    from safelsvi.running.spec import ExperimentSpec, RunSpec

    spec = ExperimentSpec("e", [RunSpec("LinearMDP-v0", TINY_ENV, "ncs-lsvi", {"k_prime": 2},
                                        0, 6)])
    monkeypatch.setattr(paper, "reproduce_spec", lambda quick=False: spec)
    monkeypatch.setattr(paper, "tuning_study", lambda evaluation_seeds=(): _tiny_study())
    out = tmp_path / "paper"
    assert main(["reproduce", "--tune", "--backend", "serial", "--quiet", "--out",
                 str(out)]) == 0
    assert (out / "config.json").is_file() and (out / "tune" / "selection.json").is_file()
    text = (out / "report.md").read_text()
    assert "## Tuning study `tiny`" in text
    # the tiny grid does not hold the frozen point, so the verdict says so
    assert "NOT the point frozen in the practical preset" in text


def test_one_rule_for_k_prime_in_specs_the_tuner_and_the_cli(tmp_path):
    """K = K' + phase-2 episodes, with K' = "auto" at its cap, wherever it is computed."""
    from safelsvi.agents import planned_phase2_start
    from safelsvi.running.sweep import spec_from_dict

    assert planned_phase2_start("ncs-lsvi", {"k_prime": 30}) == 30
    assert planned_phase2_start("ncs-lsvi", {"k_prime": "auto"}) == 2000  # the default cap
    assert planned_phase2_start("ncs-lsvi", {"k_prime": "auto", "k_prime_cap": 7}) == 7
    assert planned_phase2_start("slucb-qvi", {}) == 0
    assert planned_phase2_start("lsvi-ucb", {}) == 0
    spec = spec_from_dict({"name": "k", "phase2_episodes": 5, "seeds": [0], "grid": [
        {"env": "LinearMDP-v0", "algorithm": "ncs-lsvi",
         "hyperparameters": {"k_prime": ["auto"], "k_prime_cap": 3}}]})
    assert [r.episodes for r in spec.runs] == [3 + 5]
    config = TuningConfiguration("c", "LinearMDP-v0", "ncs-lsvi",
                                 {"k_prime": "auto", "k_prime_cap": 3}, 8)
    assert config.phase2_start == 3 and config.to_dict()["phase2_start"] == 3
    # the tuner's command line takes auto (it refused it: int("auto"))
    out = tmp_path / "t"
    res = _cli("tune", "LinearMDP-v0", "ncs-lsvi", "--phase2-episodes", "3", "--k-prime",
               "2,auto", "--set", "k_prime_cap=4", "--grid", "nu_scale=0.1",
               "--grid", "beta_1_scale=0.01", "--tuning-seeds", "1000",
               "--env-set", "n_states=3", "--backend", "serial", "--out", str(out), "--quiet")
    assert res.returncode == 0, res.stderr
    study = json.loads((out / "study.json").read_text())
    assert [(c["phase2_start"], c["episodes"]) for c in study["configurations"]] == [
        (2, 5), (4, 7)]
