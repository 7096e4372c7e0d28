"""Tests of the `safelsvi` command line: listings, end-to-end runs, and bad input."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import types
from pathlib import Path

import pytest

from safelsvi.agents import ALGORITHMS
from safelsvi.analysis.schema import CONFIG_FILE, SUMMARY_FILE, TABLE_FILE
from safelsvi.cli import main
from safelsvi.envs import ENVIRONMENTS
from safelsvi.running.results import read_table

TINY_RUN = ["run", "LinearMDP-v0", "ncs-lsvi", "--episodes", "12", "--k-prime", "3",
            "--backend", "serial", "--quiet"]


def run_cli(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


# ---------------------------------------------------------------------------- listings
def test_envs_lists_every_environment_with_defaults(capsys):
    code, out, _ = run_cli(capsys, "envs")
    assert code == 0
    lines = out.strip().splitlines()
    assert len(lines) == len(ENVIRONMENTS)
    assert [line.split()[0] for line in lines] == list(ENVIRONMENTS)
    merge = lines[list(ENVIRONMENTS).index("Merge-v0")]
    for text in ("collav=true", "horizon=3", "cost_noise=0.05", "epsilon=0.1"):
        assert text in merge
    assert "geometry=local-point" in lines[list(ENVIRONMENTS).index("LinearMDP-v0")]


def test_algos_lists_every_algorithm_with_defaults(capsys):
    code, out, _ = run_cli(capsys, "algos")
    assert code == 0
    lines = out.strip().splitlines()
    assert [line.split()[0] for line in lines] == list(ALGORITHMS)
    for line, cls in zip(lines, ALGORITHMS.values(), strict=True):
        for f in dataclasses.fields(cls.Config):
            if f.name == "episodes":
                continue
            default = f.default
            shown = default if isinstance(default, str) else json.dumps(default)
            assert f" {f.name}={shown}" in line or f"[{f.name}={shown}" in line, (f.name, line)
    assert "k_prime=300" in lines[0] and "k_prime=0" in lines[1]
    code, verbose, _ = run_cli(capsys, "algos", "--verbose")
    assert code == 0 and "ridge regulariser" in verbose


# --------------------------------------------------------------------------- end to end
def test_run_end_to_end_and_resume(capsys, tmp_path):
    out = tmp_path / "out"
    argv = ["run", "LinearMDP-v0", "ncs-lsvi", "--episodes", "15", "--k-prime", "4",
            "--seeds", "0,2", "--set", "beta_2_form=logdet", "--set", "lam=0.5",
            "--env-set", "n_states=5", "--root-seed", "3", "--out", str(out),
            "--backend", "serial"]
    code, _, err = run_cli(capsys, *argv)
    assert code == 0, err
    assert "[2/2]" in err and "results in" in err
    table = read_table(out / TABLE_FILE).to_pydict()
    assert table["seed"] == [0] * 15 + [2] * 15 and set(table["setting"]) == {"default"}
    config = json.loads((out / CONFIG_FILE).read_text())
    assert config["root_seed"] == 3
    run = config["runs"][0]
    # LinearMDP-v0's default preset is recorded with the run: it is part of its identity
    assert run["hyperparameters"] == {"beta_2_form": "logdet", "lam": 0.5, "k_prime": 4,
                                      "preset": "linear-expansion"}
    assert run["env_kwargs"] == {"n_states": 5} and run["episodes"] == 15
    (entry,) = json.loads((out / SUMMARY_FILE).read_text())
    assert entry["k_prime"] == 4 and entry["n_seeds"] == 2 and entry["episodes"] == 15
    before = (out / TABLE_FILE).read_bytes()
    code, _, err = run_cli(capsys, *argv, "--quiet")
    assert code == 0 and err == ""
    assert (out / TABLE_FILE).read_bytes() == before


def test_sweep_end_to_end(capsys, tmp_path):
    spec = tmp_path / "s.toml"
    spec.write_text('name = "cli-sweep"\nepisodes = 12\nseeds = [1, 4]\n'
                    '[[grid]]\nenv = "LinearMDP-v0"\nalgorithm = ["ncs-lsvi", "lsvi-ucb"]\n'
                    '[grid.hyperparameters]\nlam = [0.05, 1.0]\n')
    out = tmp_path / "out"
    code, _, err = run_cli(capsys, "sweep", str(spec), "--out", str(out), "--workers", "2",
                           "--quiet")
    assert code == 0, err
    table = read_table(out / TABLE_FILE)
    assert table.num_rows == 2 * 2 * 2 * 12
    assert set(table.column("setting").to_pylist()) == {"lam=0.05", "lam=1.0"}
    assert table.column_names[-1] == "lam"


def _fake_module(monkeypatch, name: str, function: str, calls: list) -> None:
    module = types.ModuleType(name)
    setattr(module, function, lambda out_dir: calls.append((function, Path(out_dir))))
    monkeypatch.setitem(sys.modules, name, module)


def test_plot_and_reproduce_call_figures_then_report(capsys, monkeypatch, tmp_path,
                                                     reference_copy, tiny_spec):
    calls: list = []
    _fake_module(monkeypatch, "safelsvi.analysis.plots", "make_figures", calls)
    _fake_module(monkeypatch, "safelsvi.analysis.report", "write_report", calls)
    code, _, err = run_cli(capsys, "plot", str(reference_copy))
    assert code == 0, err
    assert calls == [("make_figures", reference_copy), ("write_report", reference_copy)]

    import safelsvi.studies.paper as paper

    asked = []
    monkeypatch.setattr(paper, "reproduce_spec",
                        lambda quick=False: asked.append(quick) or tiny_spec(
                            episodes=12, grid=[{"env": "LinearMDP-v0",
                                                "algorithm": "safe-baseline"}]))
    calls.clear()
    out = tmp_path / "repro"
    code, _, err = run_cli(capsys, "reproduce", "--quick", "--out", str(out), "--backend",
                           "serial", "--quiet")
    assert code == 0, err
    assert asked == [True] and (out / TABLE_FILE).exists()
    assert calls == [("make_figures", out), ("write_report", out)]

    # absent modules are skipped with a message
    monkeypatch.setitem(sys.modules, "safelsvi.analysis.report", None)
    calls.clear()
    code, _, err = run_cli(capsys, "plot", str(reference_copy))
    assert code == 0 and calls == [("make_figures", reference_copy)]
    assert "skipping write_report" in err


# ---------------------------------------------------------------------------- bad input
def _bad_cases(tmp: Path) -> dict[str, tuple[list[str], str]]:
    malformed = tmp / "malformed.toml"
    malformed.write_text('name = "x"\n[[grid]\nenv = "Merge-v0"\n')
    typo = tmp / "typo.toml"
    typo.write_text('name = "x"\nepisodes = 5\n[[grid]]\nenv = "Merge-v0"\n'
                    'algorithm = "ncs-lsvi"\n[grid.hyperparameters]\nbeta_2_fom = ["logdet"]\n')
    out_of_range = tmp / "range.toml"
    out_of_range.write_text('name = "x"\nepisodes = 5\n[[grid]]\nenv = "Merge-v0"\n'
                            'algorithm = "ncs-lsvi"\n[grid.hyperparameters]\n'
                            'delta = [0.5, 1.5]\n')
    wrong_type = tmp / "type.toml"
    wrong_type.write_text('name = "x"\nepisodes = "many"\n[[grid]]\nenv = "Merge-v0"\n'
                          'algorithm = "ncs-lsvi"\n')
    blocker = tmp / "a-file"
    blocker.write_text("x")
    stranger = tmp / "stranger"
    stranger.mkdir()
    (stranger / "thesis.tex").write_text("mine")
    out = str(tmp / "out")
    run = ["run", "Merge-v0", "ncs-lsvi", "--episodes", "5"]
    return {
        "unknown env": (["run", "Merge-v9", "ncs-lsvi", "--episodes", "5", "--out", out],
                        "did you mean 'Merge-v0'"),
        "unknown algorithm": (["run", "Merge-v0", "ncs_lsvi", "--episodes", "5", "--out", out],
                              "did you mean 'ncs-lsvi'"),
        "unknown hyperparameter": ([*run, "--set", "kprime=3", "--out", out],
                                   "did you mean 'k_prime'"),
        "unknown env argument": ([*run, "--env-set", "cost_nois=0.1", "--out", out],
                                 "did you mean 'cost_noise'"),
        "out-of-range value": ([*run, "--set", "lam=-1", "--out", out], "lam must be"),
        "wrong-type value": ([*run, "--set", "beta_2_form=3", "--out", out], "beta_2_form"),
        "bad k-prime": ([*run, "--k-prime", "-2", "--out", out], "k_prime must be"),
        "bad episodes": (["run", "Merge-v0", "ncs-lsvi", "--episodes", "0", "--out", out],
                         "episodes must be"),
        "malformed seeds": ([*run, "--seeds", "0-x", "--out", out], "malformed --seeds"),
        "reversed seeds": ([*run, "--seeds", "5-1", "--out", out], "malformed --seeds"),
        "malformed set": ([*run, "--set", "lam", "--out", out], "name=value"),
        "missing --out": (run, "--out"),
        "unknown backend": ([*run, "--out", out, "--backend", "slurm"], "invalid choice"),
        "bad workers": ([*run, "--out", out, "--workers", "0"], "--workers"),
        "malformed TOML": (["sweep", str(malformed), "--out", out], "malformed TOML"),
        "TOML typo": (["sweep", str(typo), "--out", out], "did you mean 'beta_2_form'"),
        "TOML out of range": (["sweep", str(out_of_range), "--out", out], "delta must be"),
        "TOML wrong type": (["sweep", str(wrong_type), "--out", out], "episodes must be"),
        "missing sweep file": (["sweep", str(tmp / "nope.toml"), "--out", out],
                               "cannot read"),
        "out under a file": ([*run, "--out", str(blocker / "out")], "not a directory"),
        "unwritable out": ([*run, "--out", "/proc/safelsvi-cli-test/out"], "not writable"),
        "out is a file": ([*run, "--out", str(blocker)], "not a directory"),
        "non-empty foreign out": ([*run, "--out", str(stranger)], "not empty"),
        "plot of a non-results dir": (["plot", str(stranger)], "not a finished results"),
        "unknown command": (["frobnicate"], "invalid choice"),
    }


BAD_CASES = [
    "unknown env", "unknown algorithm", "unknown hyperparameter", "unknown env argument",
    "out-of-range value", "wrong-type value", "bad k-prime", "bad episodes",
    "malformed seeds", "reversed seeds", "malformed set", "missing --out", "unknown backend",
    "bad workers", "malformed TOML", "TOML typo", "TOML out of range", "TOML wrong type",
    "missing sweep file", "out under a file", "unwritable out", "out is a file",
    "non-empty foreign out", "plot of a non-results dir", "unknown command",
]


@pytest.mark.parametrize("case", BAD_CASES)
def test_bad_input_one_line_exit_2_nothing_written(case, capsys, tmp_path, snapshot_tree):
    cases = _bad_cases(tmp_path)
    assert sorted(cases) == sorted(BAD_CASES)
    argv, expected = cases[case]
    before = snapshot_tree(tmp_path)
    code, out, err = run_cli(capsys, *argv)
    assert code == 2, (case, err)
    assert err.endswith("\n") and err.count("\n") == 1, err
    assert err.startswith("safelsvi: error: ") and expected in err, err
    assert "Traceback" not in err and out == ""
    assert snapshot_tree(tmp_path) == before


def test_foreign_results_refused(capsys, tmp_path, snapshot_tree):
    out = tmp_path / "out"
    code, _, err = run_cli(capsys, *TINY_RUN, "--out", str(out))
    assert code == 0, err
    before = snapshot_tree(tmp_path)
    code, _, err = run_cli(capsys, *TINY_RUN, "--root-seed", "1", "--out", str(out))
    assert code == 2 and err.count("\n") == 1 and "another experiment" in err
    assert snapshot_tree(tmp_path) == before


@pytest.mark.parametrize("argv, expected", [
    (["run", "Merge-v0", "ncs-lsvi", "--episodes", "5", "--set", "kprime=1"],
     "did you mean 'k_prime'"),
    (["sweep", "MISSING.toml"], "cannot read"),
])
def test_bad_input_as_a_process(argv, expected, tmp_path, snapshot_tree):
    before = snapshot_tree(tmp_path)
    proc = subprocess.run([sys.executable, "-m", "safelsvi", *argv, "--out",
                           str(tmp_path / "out")], capture_output=True, text=True,
                          cwd=tmp_path, timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and expected in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr and proc.stdout == ""
    assert snapshot_tree(tmp_path) == before


def test_missing_ray_is_a_clear_error(capsys, monkeypatch, tmp_path, snapshot_tree):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ModuleNotFoundError
    before = snapshot_tree(tmp_path)
    code, _, err = run_cli(capsys, *TINY_RUN, "--out", str(tmp_path / "out"), "--backend",
                           "ray")
    assert code == 2 and err.count("\n") == 1 and "pip install safelsvi[ray]" in err, err
    assert snapshot_tree(tmp_path) == before


def test_failing_figures_exit_1_with_one_line(capsys, monkeypatch, reference_copy):
    module = types.ModuleType("safelsvi.analysis.plots")

    def make_figures(out_dir):
        raise RuntimeError("no fonts\nat all")

    module.make_figures = make_figures
    monkeypatch.setitem(sys.modules, "safelsvi.analysis.plots", module)
    code, _, err = run_cli(capsys, "plot", str(reference_copy))
    assert code == 1 and err.count("\n") == 1 and "make_figures failed" in err, err
