"""Tests of the experiment runner: specs, tables, summary, backends, resume, crash safety."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from safelsvi.agents import train
from safelsvi.analysis.schema import (
    BASE_COLUMNS,
    CONFIG_FILE,
    NONDETERMINISTIC_COLUMNS,
    RUNS_DIR,
    SUMMARY_FILE,
    SUMMARY_KEYS,
    TABLE_FILE,
)
from safelsvi.running import (
    ExperimentSpec,
    ResultsDirError,
    RunSpec,
    SpecError,
    load_sweep,
    parse_seeds,
    run_experiment,
    spec_from_dict,
)
from safelsvi.running.results import read_table, tables_equal

EXAMPLES = Path(__file__).resolve().parents[2] / "examples" / "sweeps"
STEP_COLUMNS = ([f"safe_set_size_h{h}" for h in range(3)]
                + [f"constraint_value_h{h}" for h in range(3)]
                + [f"margin_h{h}" for h in range(3)])


def table(out: Path) -> pa.Table:
    return read_table(out / TABLE_FILE)


def assert_same_table(a: pa.Table, b: pa.Table) -> None:
    assert a.column_names == b.column_names
    assert a.schema.equals(b.schema)
    assert tables_equal(a, b), "tables differ outside " + ", ".join(NONDETERMINISTIC_COLUMNS)


# ------------------------------------------------------------------------------- specs
def test_parse_seeds():
    assert parse_seeds("0-4") == (0, 1, 2, 3, 4)
    assert parse_seeds("0,3,5") == (0, 3, 5)
    assert parse_seeds([2, 1]) == (2, 1)
    assert parse_seeds(3) == (3,)
    for bad in ("4-0", "a", "", "0,,1", "-1", [0, 0], [1.5], [True], "1-x"):
        with pytest.raises(SpecError):
            parse_seeds(bad)


def test_spec_settings_fingerprint_and_seeding(tiny_spec, tiny_data):
    spec = tiny_spec()
    assert len(spec.runs) == 8
    # the preset is each problem's default: practical on Merge-v0, linear on LinearMDP-v0
    assert spec.swept_hyperparameters == ["k_prime", "lam", "preset"]
    assert spec.settings == (["k_prime=1,lam=0.5,preset=practical"] * 2
                             + ["k_prime=5,lam=0.5,preset=practical"] * 2
                             + ["lam=0.05,preset=linear-expansion"] * 2 + ["default"] * 2)
    again = spec_from_dict(json.loads(json.dumps(tiny_data)), "again")
    assert again.fingerprint == spec.fingerprint == ExperimentSpec.from_dict(
        spec.to_dict()).fingerprint
    assert tiny_spec(root_seed=8).fingerprint != spec.fingerprint
    assert len(set(spec.run_ids)) == 8
    run = spec.runs[0]
    seq = run.seed_sequence(spec.root_seed)
    assert seq.entropy == 7 and seq.spawn_key == (run.seed,)
    # normalisation: full ids and case are accepted, stored short and canonical
    same = RunSpec("safelsvi/Merge-v0", {}, "NCS-LSVI", run.hyperparameters, run.seed,
                   run.episodes, (10, 0, 10))
    assert same == run and same.run_id == run.run_id


def test_example_sweeps():
    small = load_sweep(EXAMPLES / "merge_kprime.toml")
    assert {r.hyperparameters["k_prime"] for r in small.runs} == {1, 30}
    paper = load_sweep(EXAMPLES / "paper.toml")
    groups = {(r.env, r.algorithm, s): r.episodes for r, s in zip(paper.runs, paper.settings,
                                                                  strict=True)}
    assert groups == {
        ("Merge-v0", "ncs-lsvi", "k_prime=1"): 1001,
        ("Merge-v0", "ncs-lsvi", "k_prime=300"): 1300,
        ("Merge-v0", "ncs-lsvi", "k_prime=2000"): 3000,
        ("MergeStarConvex-v0", "slucb-qvi", "k_prime=0"): 1000,
        ("Merge-v0", "lsvi-ucb", "default"): 1000,
        ("Merge-v0", "safe-baseline", "default"): 1000,
    }
    assert {r.seed for r in paper.runs} == set(range(5))
    # the example is the "guaranteed" configuration of `safelsvi reproduce`
    from safelsvi.studies.paper import CONFIGURATIONS

    guaranteed = {k: v for k, v in CONFIGURATIONS["guaranteed"].items() if k != "beta_2_scale"}
    for r in paper.runs:
        if r.algorithm in ("ncs-lsvi", "slucb-qvi"):
            assert r.hyperparameters | {"k_prime": 0} == {**guaranteed, "k_prime": 0}


@pytest.mark.parametrize("change, match", [
    ({"grid": [{"env": "Merge-v1", "algorithm": "ncs-lsvi"}]}, "did you mean 'Merge-v0'"),
    ({"grid": [{"env": "Merge-v0", "algorithm": "ncs-lsv"}]}, "did you mean 'ncs-lsvi'"),
    ({"grid": [{"env": "Merge-v0", "algorithm": "ncs-lsvi",
                "hyperparameters": {"kprime": [1]}}]}, "did you mean 'k_prime'"),
    ({"grid": [{"env": "Merge-v0", "algorithm": "ncs-lsvi",
                "hyperparameters": {"lam": [0.1, -1]}}]}, "lam must be"),
    ({"grid": [{"env": "Merge-v0", "algorithm": "ncs-lsvi",
                "hyperparameters": {"k_prime": ["3"]}}]}, "k_prime must be"),
    ({"grid": [{"env": "Merge-v0", "algorithm": "lsvi-ucb",
                "env_kwargs": {"colav": True}}]}, "did you mean 'collav'"),
    ({"grid": [{"env": "Merge-v0", "algorithm": "lsvi-ucb",
                "env_kwargs": {"horizon": 0}}]}, "horizon"),
    ({"grid": [{"env": "Merge-v0", "algorithm": "slucb-qvi",
                "hyperparameters": {"k_prime": 3}}]}, "k_prime must be 0"),
    ({"grid": [{"env": "Merge-v0", "algorithm": "ncs-lsvi", "episode": 3}]},
     "did you mean 'episodes'"),
    ({"seeds": "0-"}, "malformed"),
    ({"episodes": 0}, "episodes must be"),
    ({"episodes": 2.5}, "episodes must be"),
    ({"snapshot_episodes": [20]}, "snapshot episode"),
    ({"grid": []}, "grid"),
    ({"grid": [{"env": "Merge-v0", "algorithm": "ncs-lsvi"},
               {"env": "Merge-v0", "algorithm": "ncs-lsvi"}]}, "identical"),
    ({"grid": [{"env": "Merge-v0", "algorithm": "lsvi-ucb"},
               {"env": "Merge-v0", "algorithm": "lsvi-ucb", "episodes": 30, "seeds": "2"}]},
     "different episodes"),
])
def test_spec_errors(change, match):
    base = {"name": "bad", "episodes": 20, "seeds": "0-1",
            "grid": [{"env": "Merge-v0", "algorithm": "ncs-lsvi"}]}
    with pytest.raises(SpecError, match=match) as info:
        spec_from_dict({**base, **change})
    assert "\n" not in str(info.value)


def test_malformed_toml(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text('name = "x"\n[[grid]\nenv = 1\n')
    with pytest.raises(SpecError, match="malformed TOML") as info:
        load_sweep(path)
    assert "\n" not in str(info.value)


# ------------------------------------------------------------------------------ tables
def test_table_columns_dtypes_and_rows(reference_dir, tiny_spec):
    spec = tiny_spec()
    t = table(reference_dir)
    assert t.column_names == [*BASE_COLUMNS, *STEP_COLUMNS, "k_prime", "lam", "preset"]
    kinds = {str(f.type) for f in t.schema}
    assert kinds <= {"int64", "double", "string"}
    for name in ("env", "algorithm", "setting", "preset"):
        assert t.schema.field(name).type == pa.string()
    for name in ("seed", "episode", "phase", "violations", "unsafe_in_safe_set",
                 "safe_set_size", "k_prime", *STEP_COLUMNS[:3]):
        assert t.schema.field(name).type == pa.int64(), name
    assert t.schema.field("lam").type == pa.float64()
    assert t.num_rows == sum(r.episodes for r in spec.runs) == 200
    data = t.to_pydict()
    # merged in run order; each run's rows are its episodes in order
    start = 0
    for run, setting in zip(spec.runs, spec.settings, strict=True):
        rows = slice(start, start + run.episodes)
        start += run.episodes
        assert set(data["env"][rows]) == {run.env}
        assert set(data["algorithm"][rows]) == {run.algorithm}
        assert set(data["setting"][rows]) == {setting}
        assert set(data["seed"][rows]) == {run.seed}
        assert data["episode"][rows] == list(range(run.episodes))
        np.testing.assert_allclose(np.cumsum(data["regret"][rows]),
                                   data["cumulative_regret"][rows], rtol=0, atol=1e-12)
        assert data["safe_set_size"][rows] == data["safe_set_size_h0"][rows]
        k_prime = data["k_prime"][rows]
        assert set(k_prime) == ({run.hyperparameters["k_prime"]} if run.algorithm == "ncs-lsvi"
                                else {None})
        lam = set(data["lam"][rows])
        assert lam == {None} if run.algorithm == "safe-baseline" else lam <= {0.5, 0.05}
        # the run files
        run_dir = reference_dir / RUNS_DIR
        own = pq.read_table(run_dir / f"{run.run_id}.parquet")
        assert own.num_rows == run.episodes
        config = json.loads((run_dir / f"{run.run_id}.json").read_text())
        assert config["run_id"] == run.run_id and config["run_seed"] == run.seed
        assert config["algorithm"] == run.algorithm and config["setting"] == setting
        with np.load(run_dir / f"{run.run_id}.npz") as snaps:
            assert list(snaps["episodes"]) == [0, 10]
            for k in (0, 10):
                n = len(snaps[f"ep{k}_actions"])
                for part in ("estimated", "masked", "truly_safe"):
                    assert snaps[f"ep{k}_{part}"].shape == (n,)
    # the seeding: a run equals train() with SeedSequence(root_seed, spawn_key=(seed,))
    run = spec.runs[1]
    record = train(run.env, run.algorithm, run.episodes,
                   seed=np.random.SeedSequence(spec.root_seed, spawn_key=(run.seed,)),
                   **run.hyperparameters)
    np.testing.assert_array_equal(record["regret"], data["regret"][20:40])
    config = json.loads((reference_dir / CONFIG_FILE).read_text())
    assert config["fingerprint"] == spec.fingerprint
    assert config["run_ids"] == spec.run_ids


def test_summary_recomputed(reference_dir):
    t = table(reference_dir).to_pydict()
    cols = {k: np.asarray(v, dtype=object if k in ("env", "algorithm", "setting", "k_prime",
                                                   "lam", "preset") else None)
            for k, v in t.items()}
    summary = json.loads((reference_dir / SUMMARY_FILE).read_text())
    assert [(e["env"], e["algorithm"], e["setting"]) for e in summary] == [
        ("Merge-v0", "ncs-lsvi", "k_prime=1,lam=0.5,preset=practical"),
        ("Merge-v0", "ncs-lsvi", "k_prime=5,lam=0.5,preset=practical"),
        ("LinearMDP-v0", "lsvi-ucb", "lam=0.05,preset=linear-expansion"),
        ("LinearMDP-v0", "safe-baseline", "default")]
    configs = [json.loads(p.read_text()) for p in (reference_dir / RUNS_DIR).glob("*.json")]
    for entry in summary:
        assert tuple(entry) == SUMMARY_KEYS
        sel = ((cols["env"] == entry["env"]) & (cols["algorithm"] == entry["algorithm"])
               & (cols["setting"] == entry["setting"]))
        seeds = sorted(set(cols["seed"][sel]))
        assert entry["n_seeds"] == len(seeds) == 2
        finals, curves, violating = [], [], 0
        for seed in seeds:
            rows = sel & (cols["seed"] == seed)
            finals.append(cols["cumulative_regret"][rows][-1])
            curves.append(np.cumsum(cols["regret"][rows & (cols["phase"] == 2)]))
            violating += int(cols["violations"][rows].sum() > 0)
        finals = np.array(finals, dtype=float)
        assert entry["final_cumulative_regret_mean"] == pytest.approx(finals.mean(), abs=1e-12)
        rng = np.random.default_rng(entry["bootstrap_seed"])
        assert entry["bootstrap_seed"] == 12345 and entry["bootstrap_resamples"] == 10000
        means = finals[rng.integers(0, len(finals), size=(10000, len(finals)))].mean(axis=1)
        np.testing.assert_allclose(entry["final_cumulative_regret_ci95"],
                                   np.percentile(means, [2.5, 97.5]), rtol=1e-12)
        assert entry["total_violations"] == int(cols["violations"][sel].sum())
        assert entry["seeds_with_violation"] == violating
        mean_curve = np.mean(curves, axis=0)
        x = np.arange(1, len(mean_curve) + 1)
        keep = mean_curve > 0
        if keep.sum() >= 2:
            slope = np.polyfit(np.log(x[keep]), np.log(mean_curve[keep]), 1)[0]
            assert entry["loglog_slope_phase2"] == pytest.approx(slope, rel=1e-9)
        else:
            assert np.isnan(entry["loglog_slope_phase2"])
        own = [c for c in configs if c["setting"] == entry["setting"]
               and c["algorithm"] == entry["algorithm"]]
        assert entry["k_prime"] == own[0].get("k_prime")
        assert entry["optimal_value"] == pytest.approx(own[0]["optimal_value"])
        assert entry["guarantee_void"] == any(c["guarantee_void"] for c in own)
        assert entry["episodes"] == (20 if entry["env"] == "Merge-v0" else 30)
    lsvi = next(e for e in summary if e["algorithm"] == "lsvi-ucb")
    assert lsvi["guarantee_void"] and lsvi["guarantee_notes"]


# ---------------------------------------------------------------------------- backends
def test_local_backend_identical_to_serial(reference_dir, tmp_path, tiny_spec):
    for workers in (2, 1):
        out = tmp_path / f"local{workers}"
        run_experiment(tiny_spec(), out, backend="local", workers=workers, quiet=True)
        assert_same_table(table(out), table(reference_dir))
        assert (out / SUMMARY_FILE).read_bytes() == (reference_dir / SUMMARY_FILE).read_bytes()


def test_ray_backend_identical_to_serial(reference_dir, tmp_path, tiny_spec):
    pytest.importorskip("ray", reason="ray is not installed (pip install safelsvi[ray])")
    import ray

    assert not ray.is_initialized()
    out = tmp_path / "ray"
    run_experiment(tiny_spec(), out, backend="ray", workers=2, quiet=True)
    assert not ray.is_initialized()  # the local Ray it started is shut down
    assert_same_table(table(out), table(reference_dir))
    assert (out / SUMMARY_FILE).read_bytes() == (reference_dir / SUMMARY_FILE).read_bytes()


# ------------------------------------------------------------------------------ resume
def test_resume_after_deleted_and_truncated_runs(reference_dir, reference_copy, capfd,
                                                 tiny_spec):
    spec = tiny_spec()
    runs = reference_copy / RUNS_DIR
    deleted, truncated, kept = spec.run_ids[1], spec.run_ids[4], spec.run_ids[6]
    (runs / f"{deleted}.parquet").unlink()
    data = (runs / f"{truncated}.parquet").read_bytes()
    (runs / f"{truncated}.parquet").write_bytes(data[: len(data) // 2])
    (runs / f".{kept}.parquet.123.abcd.tmp").write_bytes(b"partial")
    kept_bytes = (runs / f"{kept}.parquet").read_bytes()
    run_experiment(spec, reference_copy, backend="serial")
    err = capfd.readouterr().err
    assert f"run {truncated}: unreadable parquet" in err and "running it again" in err
    assert "resuming, 6 of 8 runs already complete" in err
    assert (runs / f"{kept}.parquet").read_bytes() == kept_bytes  # not re-run
    assert not list(runs.glob(".*.tmp"))
    assert_same_table(table(reference_copy), table(reference_dir))


def test_resume_nothing_to_do_is_idempotent(reference_copy, tiny_spec, snapshot_tree):
    before = snapshot_tree(reference_copy / RUNS_DIR)
    run_experiment(tiny_spec(), reference_copy, backend="serial", quiet=True)
    assert snapshot_tree(reference_copy / RUNS_DIR) == before


def test_refusals_leave_everything_unchanged(reference_copy, tmp_path, tiny_spec,
                                             snapshot_tree):
    before = snapshot_tree(reference_copy)
    with pytest.raises(ResultsDirError, match="another experiment"):
        run_experiment(tiny_spec(root_seed=8), reference_copy, backend="serial", quiet=True)
    assert snapshot_tree(reference_copy) == before
    stranger = tmp_path / "stranger"
    stranger.mkdir()
    (stranger / "notes.txt").write_text("mine")
    with pytest.raises(ResultsDirError, match="not empty"):
        run_experiment(tiny_spec(), stranger, backend="serial", quiet=True)
    assert snapshot_tree(stranger) == {"notes.txt": b"mine"}
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(ResultsDirError, match="not a directory"):
        run_experiment(tiny_spec(), blocker / "out", backend="serial", quiet=True)
    with pytest.raises(ResultsDirError, match="not writable"):
        run_experiment(tiny_spec(), "/proc/safelsvi-test/out", backend="serial", quiet=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["copy", "file", "stranger"]


# ------------------------------------------------------------------------ crash safety
def _readable_parquets(runs: Path) -> int:
    n = 0
    for path in runs.glob("*.parquet"):
        try:
            pq.read_table(path)  # raises on a partial file
        except FileNotFoundError:  # replaced or deleted between glob and read
            continue
        n += 1
    return n


def _kill_after_progress(cmd: list[str], runs: Path, at_least: int, rng: random.Random,
                         env: dict[str, str]) -> tuple[int, bytes]:
    """Start ``cmd``; once ``at_least`` runs are complete wait a random 0-0.4 s, then
    SIGKILL its whole process group.  Every parquet seen meanwhile must be readable."""
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, env=env)
    deadline = time.monotonic() + 60
    while proc.poll() is None and time.monotonic() < deadline:
        if runs.exists() and _readable_parquets(runs) >= at_least:
            break
        time.sleep(0.02)
    time.sleep(rng.uniform(0.0, 0.4))
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:  # it had finished
        pass
    _, err = proc.communicate(timeout=30)
    return (_readable_parquets(runs) if runs.exists() else 0), err


def test_sigkill_then_resume_equals_uninterrupted(tmp_path):
    from safelsvi.cli import main

    args = ["run", "Merge-v0", "ncs-lsvi", "--episodes", "30", "--k-prime", "5",
            "--seeds", "0-7", "--set", "beta_2_form=logdet", "--quiet"]
    reference = tmp_path / "reference"
    assert main([*args, "--out", str(reference), "--backend", "serial"]) == 0
    out = tmp_path / "killed"
    runs = out / RUNS_DIR
    cmd = [sys.executable, "-m", "safelsvi", *args, "--out", str(out), "--workers", "2"]
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    rng = random.Random()
    complete = 0
    for _ in range(2):  # killed twice, the second time while resuming
        complete, err = _kill_after_progress(cmd, runs, complete + 1, rng, env)
        assert b"Traceback" not in err, err.decode()
    assert main([*args, "--out", str(out), "--backend", "serial"]) == 0
    assert _readable_parquets(runs) == 8
    assert not list(runs.glob(".*.tmp"))
    assert_same_table(table(out), table(reference))
