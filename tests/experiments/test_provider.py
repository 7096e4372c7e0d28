"""The generic readers with and without the paper's provider, and the one bootstrap."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from safelsvi.analysis import provider, report, schema, statistics
from safelsvi.analysis.data import load_results
from safelsvi.envs import make
from safelsvi.studies.paper_report import PROVIDER

ENTRY = {"env": "Merge-v0", "algorithm": "lsvi-ucb", "setting": "default", "n_seeds": 3,
         "episodes": 10, "k_prime": None, "final_cumulative_regret_mean": 4.0,
         "final_cumulative_regret_ci95": [3.0, 5.0], "total_violations": 7,
         "seeds_with_violation": 2, "loglog_slope_phase2": float("nan"),
         "guarantee_void": True, "guarantee_notes": ["unconstrained"]}


def _summary_only(out: Path) -> Path:
    out.mkdir()
    (out / schema.SUMMARY_FILE).write_text(json.dumps([ENTRY]))
    return out


def test_no_import_sets_the_default_provider_and_the_command_line_does() -> None:
    code = ("import safelsvi, safelsvi.analysis.report, safelsvi.analysis.plots, "
            "safelsvi.studies.paper_report, safelsvi.running, safelsvi.cli\n"
            "from safelsvi.analysis import provider\n"
            "before = provider.default().name\n"
            "safelsvi.cli.main(['envs'])\n"
            "print(before, provider.default().name)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split()
    assert out[-2:] == ["none", PROVIDER.name]


def test_default_provider_is_the_papers_and_none_reads_only_the_files(tmp_path: Path) -> None:
    assert provider.resolve() is PROVIDER
    assert provider.default() is PROVIDER  # set by the command line (and the suite's conftest)
    assert provider.resolve("safelsvi.studies.paper_report:PROVIDER") is PROVIDER
    out = _summary_only(tmp_path / "s")
    assert [c.id for c in report.evaluate_claims(out)] == list("abcde")
    assert report.evaluate_claims(out, provider="none") == []
    text = report.write_report(out, make_plots=False, provider="none").read_text()
    assert "## Key numbers" in text and "claims hold" not in text and "K′ = 2000" not in text
    with pytest.raises(ValueError, match="cannot be loaded"):
        provider.resolve("safelsvi.studies.paper_report:NOPE")
    with pytest.raises(ValueError, match="entry point"):
        provider.resolve("no-colon")


def test_environments_carry_the_figure_metadata(tmp_path: Path) -> None:
    merge = make("Merge-v0").unwrapped
    assert merge.metadata["lane"] and merge.metadata["mask"][0] == "Collav-masked"
    assert "3.1" in make("MergeStarConvex-v0").unwrapped.declared_assumptions
    linear = make("LinearMDP-v0").unwrapped
    assert "lane" not in linear.metadata and len(linear.metadata["action_axes"]) == 3
    data = load_results(_summary_only(tmp_path / "s"))
    assert not data.is_star_convex("Merge-v0")


def test_the_band_is_the_summary_interval_bit_for_bit() -> None:
    rng = np.random.default_rng(3)
    for n in (2, 5, 12, 20):  # below and above numpy's pairwise-summation block
        values = rng.gamma(2.0, 3.0, size=(n, 7)).cumsum(axis=1)
        _, low, high = statistics.bootstrap_mean_ci(values)
        for j in range(values.shape[1]):
            assert (low[j], high[j]) == statistics.bootstrap_ci(values[:, j])


def test_safelsvi_plot_takes_a_provider_and_refuses_a_bad_one_before_writing(
        reference_copy: Path, capsys) -> None:
    from safelsvi.cli import main

    assert main(["plot", str(reference_copy), "--provider", "nowhere:X"]) == 2
    assert "cannot be loaded" in capsys.readouterr().err
    assert not (reference_copy / "report.md").exists()
    assert main(["plot", str(reference_copy), "--provider", "none", "--quiet"]) == 0
    text = (reference_copy / "report.md").read_text()
    assert "## Key numbers" in text and "claims hold" not in text
    assert main(["plot", str(reference_copy), "--quiet"]) == 0  # the default: the paper's
    assert "claims hold" in (reference_copy / "report.md").read_text()
