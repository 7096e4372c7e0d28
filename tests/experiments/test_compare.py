"""``compare_results``: what it calls identical, and that it names each kind of difference."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from safelsvi.analysis.compare import compare_results


def _run_table(root: Path) -> Path:
    return sorted((root / "runs").glob("*.parquet"))[0]


def test_a_copy_and_a_rerun_are_identical(reference_dir, reference_copy, tiny_spec, tmp_path):
    from safelsvi.running import run_experiment

    assert compare_results(reference_dir, reference_copy) == []
    rerun = tmp_path / "rerun"
    run_experiment(tiny_spec(), rerun, backend="serial", quiet=True)
    assert compare_results(reference_dir, rerun) == []


def test_wall_time_is_ignored_but_one_ulp_of_regret_is_not(reference_dir, reference_copy):
    path = _run_table(reference_copy)
    table = pq.read_table(path)
    wall = table.column("wall_time_s").to_numpy() + 1.0
    table = table.set_column(table.column_names.index("wall_time_s"), "wall_time_s",
                             pa.array(wall))
    pq.write_table(table, path)
    assert compare_results(reference_dir, reference_copy) == []

    regret = table.column("regret").to_numpy().copy()
    regret[-1] = np.nextafter(regret[-1], np.inf)
    table = table.set_column(table.column_names.index("regret"), "regret", pa.array(regret))
    pq.write_table(table, path)
    diffs = compare_results(reference_dir, reference_copy)
    assert diffs == [f"runs/{path.name}: column 'regret' differs"]


def test_json_values_missing_files_and_arrays_are_named(reference_dir, reference_copy):
    summary = reference_copy / "summary.json"
    entries = json.loads(summary.read_text())
    entries[1]["total_violations"] += 1
    summary.write_text(json.dumps(entries))
    npz = sorted(reference_copy.rglob("*.npz"))[0]
    with np.load(npz) as z:
        arrays = {k: z[k] for k in z.files}
    first = sorted(arrays)[0]
    arrays[first] = np.logical_not(arrays[first]) if arrays[first].dtype == bool \
        else arrays[first] + 1
    np.savez(npz, **arrays)
    removed = _run_table(reference_copy)
    removed.unlink()
    diffs = compare_results(reference_dir, reference_copy)
    rel_npz = npz.relative_to(reference_copy).as_posix()
    assert f"runs/{removed.name}: only in {reference_dir}" in diffs
    before = json.loads((reference_dir / "summary.json").read_text())[1]["total_violations"]
    assert f"summary.json: [1].total_violations: {before} vs {before + 1}" in diffs
    assert f"{rel_npz}: array {first!r} differs" in diffs
    assert len(diffs) == 3


def test_a_missing_directory_is_one_clear_error(reference_dir, tmp_path):
    with pytest.raises(FileNotFoundError, match="not a results directory"):
        compare_results(reference_dir, tmp_path / "nowhere")


def test_the_compare_command_exits_0_when_identical_and_1_with_each_difference(
        reference_dir, reference_copy, capsys, tmp_path):
    from safelsvi.cli import main

    assert main(["compare", str(reference_dir), str(reference_copy)]) == 0
    assert capsys.readouterr().out.startswith("identical:")
    (reference_copy / "summary.json").unlink()
    assert main(["compare", str(reference_dir), str(reference_copy)]) == 1
    assert capsys.readouterr().out.splitlines() == [f"summary.json: only in {reference_dir}"]
    assert main(["compare", str(reference_dir), str(tmp_path / "nowhere")]) == 2
    assert "is not a directory" in capsys.readouterr().err


def test_nan_written_in_both_json_files_is_not_a_difference(reference_dir, reference_copy,
                                                            tmp_path):
    """An environment without V* writes NaN (json's NaN) in summary.json and the run
    configs; the same NaN on both sides is identical, a number against NaN is not."""
    import shutil

    other = tmp_path / "other"
    shutil.copytree(reference_dir, other)
    for root in (other, reference_copy):
        path = root / "summary.json"
        entries = json.loads(path.read_text())
        entries[0]["optimal_value"] = float("nan")
        path.write_text(json.dumps(entries))
    assert compare_results(other, reference_copy) == []
    path = reference_copy / "summary.json"
    entries = json.loads(path.read_text())
    entries[0]["optimal_value"] = 1.0
    path.write_text(json.dumps(entries))
    assert compare_results(other, reference_copy) == [
        "summary.json: [0].optimal_value: nan vs 1.0"]
