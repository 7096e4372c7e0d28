"""The command line's hyperparameter flags are generated from the config dataclasses."""

from __future__ import annotations

import argparse
import dataclasses
import json

import pytest

from safelsvi.agents import ALGORITHMS
from safelsvi.cli import _run_spec, build_parser, main

BASE = ["run", "LinearMDP-v0", "ncs-lsvi", "--episodes", "5", "--out", "unused"]


def _run_parser():
    parser = build_parser()
    return next(a for a in parser._actions if a.dest == "command").choices["run"]


def _spec(*argv):
    return _run_spec(build_parser().parse_args([*BASE, *argv]))


def test_every_hyperparameter_has_a_flag_with_the_dataclass_help_and_default():
    actions = {a.option_strings[0]: a for a in _run_parser()._actions if a.option_strings}
    first_help: dict[str, str] = {}
    for name, cls in ALGORITHMS.items():
        for f in dataclasses.fields(cls.Config):
            if f.name == "episodes":  # --episodes is the run's K
                continue
            action = actions[f"--{f.name.replace('_', '-')}"]
            if not action.dest.startswith("hp_"):  # a hand-written flag (--preset)
                continue
            assert action.default is argparse.SUPPRESS  # not given: the dataclass default
            text = " ".join(action.help.split())
            help_text = first_help.setdefault(f.name, " ".join(f.metadata["help"].split()))
            assert text.startswith(help_text)
            default = text[text.rindex("[default "):]
            assert json.dumps(f.default) in default
            assert name in default or len(ALGORITHMS) == sum(
                f.name in cfg.Config.names() for cfg in ALGORITHMS.values())


def test_a_flag_is_the_same_as_set():
    by_flags = _spec("--lam", "0.5", "--beta-2-form", "logdet", "--k-prime", "3",
                     "--beta-1", "null")
    by_set = _spec("--set", "lam=0.5", "--set", "beta_2_form=logdet", "--set", "k_prime=3",
                   "--set", "beta_1=null")
    assert by_flags.fingerprint == by_set.fingerprint
    run = by_flags.runs[0]
    # LinearMDP-v0's default preset (linear, not practical) is part of the run's identity
    assert run.hyperparameters == {"lam": 0.5, "beta_2_form": "logdet", "k_prime": 3,
                                   "beta_1": None, "preset": "linear-expansion"}
    assert run.config.lam == 0.5 and run.config.k_prime == 3
    # flags not given leave the hyperparameters (and so the fingerprint) as before
    assert _spec().runs[0].hyperparameters == {"preset": "linear-expansion"}


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--lam", "0.5", "--set", "lam=0.1"], "--lam and --set lam= disagree"),
        (["--k-prime", "-2"], "k_prime must be an integer >= 0 or 'auto', got -2"),
        # the flag hands the config whatever it is given: the config decides
        (["--k-prime", "many"], "k_prime must be an integer >= 0 or 'auto', got 'many'"),
        (["--lam", "0"], "lam must be a finite number > 0"),
    ],
)
def test_bad_flags_give_one_line_and_exit_2(argv, message, capsys, tmp_path):
    code = main([*BASE[:-1], str(tmp_path / "out"), *argv])
    err = capsys.readouterr().err
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_a_flag_of_another_algorithm_is_refused(capsys, tmp_path):
    code = main(["run", "Merge-v0", "lsvi-ucb", "--episodes", "3", "--k-prime", "3",
                 "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2 and "unknown hyperparameter 'k_prime' for LSVIUCBConfig" in err
