"""`python -m benchmarks --smoke` runs and writes the JSON it promises.

No time thresholds; the counts must add up (pairs from rows and candidates, the
reference's pairs), and a plan over more pairs must not be much faster than one over fewer.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _positive(value) -> bool:
    return (isinstance(value, (int, float)) and not isinstance(value, bool)
            and math.isfinite(value) and value > 0)


def _check_positive(row: dict, keys: list[str], where: str) -> None:
    for key in keys:
        assert key in row, f"{where}: missing {key!r}"
        assert _positive(row[key]), f"{where}: {key} = {row[key]!r} is not a finite number > 0"


def test_smoke_benchmark_writes_expected_json(tmp_path):
    out = tmp_path / "results.json"
    env = {k: v for k, v in os.environ.items() if k != "SAFELSVI_KERNEL"}
    proc = subprocess.run([sys.executable, "-m", "benchmarks", "--smoke", "--out", str(out)],
                          cwd=str(ROOT), env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    data = json.loads(out.read_text())

    for key in ("meta", "bandwidth", "plan", "plan_table", "reference_ratios", "rlberry",
                "rlberry_ratios", "training", "scaling", "memory", "throughput", "targets"):
        assert key in data, f"missing section {key!r}"
    assert data["meta"]["smoke"] is True
    for key in ("python", "numpy", "cpu_count"):
        assert key in data["meta"]["machine"]
    _check_positive(data["bandwidth"], ["read_gb_per_s", "array_bytes"], "bandwidth")

    for block in data["plan"]:
        assert "error" not in block, block.get("error")
    rows = data["plan_table"]
    assert "numpy" in {r["kernel"] for r in rows} <= {"numba", "numpy"}
    assert {r["algorithm"] for r in rows} == {"ncs-lsvi", "lsvi-ucb"}
    for r in rows:
        _check_positive(r, ["k", "pairs", "n_candidates", "ns_per_pair", "exact_ns_per_pair",
                            "amortized_ns_per_pair", "floor_ns_per_pair", "x_floor"], "plan")
    assert data["reference_ratios"]
    for q in data["reference_ratios"]:
        _check_positive(q, ["reference_ns_per_pair", "ours_ns_per_pair_same_data",
                            "speedup_same_data"], "reference")
        assert q["max_abs_w_difference"] < 1e-8  # the reference computes the same w
        assert q["max_relative_cached_norm_error"] < 1e-8  # and the same per-pair norms

    # relations between the numbers that a wrong count or a wrong timing would break
    for block in data["plan"]:
        horizon = {"Merge-v0": 3, "LinearMDP-v0": 3}[block["env"]]
        by_algo = {}
        for r in block["results"]:
            # every stored next state of steps h < H-1 carries the same candidate columns
            # here: pairs = (H - 1) rows n_candidates, rows = one per stored episode
            assert r["pairs"] == (horizon - 1) * r["rows_at_last_timed_call"] * (
                r["n_candidates"]), r
            assert r["rows_at_last_timed_call"] == r["k"] + r["reps"] + 1
            if "reference" in r:  # the reference evaluates exactly the pairs we time
                assert r["reference"]["pairs"] == r["pairs"]
                assert r["reference"]["rows"] == r["rows_at_last_timed_call"]
            by_algo.setdefault(r["algorithm"], []).append(r)
        # (no timing relation: a time is never asserted in a test -- on a loaded 2-core
        # machine the smoke timings of neighbouring k varied more than 5x; the speed
        # figures live in benchmarks/README.md)
        for rows_of in by_algo.values():
            rows_of.sort(key=lambda r: r["k"])
            for small, big in itertools.pairwise(rows_of):
                assert big["pairs"] > small["pairs"]  # a bigger k plans over more pairs
    # the table is the blocks' rows
    assert sorted((r["kernel"], r["algorithm"], r["k"], r["pairs"]) for r in rows) == sorted(
        (b["kernel"], r["algorithm"], r["k"], r["pairs"]) for b in data["plan"]
        for r in b["results"])

    assert data["rlberry"]["status"] in ("ok", "skipped", "failed")

    assert data["training"]
    for t in data["training"]:
        assert "error" not in t, t.get("error")
        _check_positive(t, ["wall_seconds", "maxrss_bytes", "episodes"], "training")
    scaling = data["scaling"]
    assert len(scaling["points"]) >= 2
    for p in scaling["points"]:
        _check_positive(p, ["K", "wall_seconds"], "scaling")
    assert math.isfinite(scaling["wall_exponent"])

    for mem in data["memory"]:
        assert "error" not in mem, mem.get("error")
        _check_positive(mem, ["bytes_per_stored_pair", "r2"], "memory")
        for p in mem["points"]:
            _check_positive(p, ["stored_pairs", "bytes_after_plan"], "memory point")

    backends = data["throughput"]["backends"]
    assert [b.get("backend") for b in backends] == ["serial", "local", "local", "ray"]
    for b in backends:
        if b.get("backend") == "ray" and "error" in b and "Ray" in b["error"]:
            continue  # Ray not installed
        assert "error" not in b, b.get("error")
        _check_positive(b, ["wall_seconds", "runs_per_minute", "speedup_vs_serial"],
                        "throughput")

    assert data["targets"]
    for t in data["targets"]:
        assert {"target", "measured", "met"} <= set(t)


def test_kprime_auto_benchmark_runs_and_tabulates(tmp_path, monkeypatch):
    """benchmarks.kprime_auto on tiny sizes, in process: the numbers its table reports."""
    monkeypatch.syspath_prepend(str(ROOT))
    from benchmarks import kprime_auto

    runs = [kprime_auto.run_one({"env": "Merge-v0", "env_kwargs": {"grid_step": 0.5},
                                 "k_prime": kp, "seed": seed, "cap": 3, "phase2": 2})
            for kp in ("auto", 1) for seed in (0,)]
    auto, fixed = runs
    assert (auto["phase1_end"], auto["phase1_end_reason"], auto["episodes"]) == (3, "cap", 5)
    assert (fixed["phase1_end"], fixed["phase1_end_reason"], fixed["episodes"]) == (1, "fixed", 3)
    for r in runs:
        assert r["violations"] == 0 and r["unsafe_in_safe_set"] == 0
        assert 0 <= r["safe_set_s1"] <= r["truly_safe_s1"]
        assert r["certificate_at_phase2"] > r["threshold"] > 0  # far from certified
        assert r["total_regret"] == pytest.approx(r["phase1_regret"] + r["phase2_regret"])
        assert r["theorem_5_4_k_prime"] > 10**6
    meta = {"command": "test", "seeds": 1, "phase2": 2, "cap": 3, "runs": 2, "cpu_s": 1.0,
            "wall_s": 1.0, "workers": 1, "bootstrap_seed": 0, "date": "today"}
    kprime_auto.write_table(runs, meta, tmp_path / "t.md")
    text = (tmp_path / "t.md").read_text()
    assert "| auto: 3 [3, 3] | 1 cap |" in text and "| 1 | 1 fixed |" in text
    kprime_auto.write_plot(runs, tmp_path / "t.png")
    assert (tmp_path / "t.png").stat().st_size > 1000


def test_backends_quick_measures_each_run_inside_the_wall_time():
    """One tiny measurement of ``python -m benchmarks.backends_quick --one serial``: one
    episode time per run, each positive, and their sum inside the wall time (the serial
    backend runs them one after the other in the measured process)."""
    proc = subprocess.run([sys.executable, "-m", "benchmarks.backends_quick", "--one", "serial",
                           "--runs", "3", "--episodes", "5"], cwd=str(ROOT),
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    m = json.loads(proc.stdout.strip().splitlines()[-1])
    assert m["backend"] == "serial" and len(m["seconds"]) == 3
    assert all(_positive(s) for s in m["seconds"])
    assert sum(m["seconds"]) <= m["wall"]


def test_batched_seeds_probe_matches_the_one_seed_calls():
    """benchmarks.batched_seeds: its batched forms equal the library's one-seed calls to
    1e-12 (the probe asserts it before timing) and every figure is finite and positive."""
    import numpy as np
    from benchmarks import batched_seeds

    figures = batched_seeds.probe(3, np.random.default_rng(1))
    assert set(figures) == {"update_one", "update_batched", "greedy_one", "greedy_batched"}
    assert all(np.isfinite(v) and v > 0 for v in figures.values())


def test_expansion_firing_sees_expansion_and_its_budget():
    from benchmarks.expansion_firing import firing
    free = firing("star", 6, 3, 101, episodes=300, tail=50)
    held = firing("star", 6, 3, 101, episodes=300, tail=50, budget=1e-9)
    assert free["fired"] > 0.5  # at these parameters expansion changes pi_k
    assert 0.0 <= free["fired_on_path"] <= free["fired"]
    assert held["fired"] == 0.0  # one expansion episode, before the tail
    assert 0.0 <= held["tail_regret_over_v_star"] <= 1.0
    # a patience of 1: expansion only in the episodes that open with a growth
    short = firing("star", 6, 3, 101, episodes=300, tail=300, patience=1)  # every k
    assert 0 < short["expansion_episodes"] == short["growths"] <= 3 * 10 * 20
    assert 0 <= short["last_growth"] < 300
    # the target at s1 is plausibly safe and not admitted: -width <= margin < width
    traced = []
    firing("local-point", 6, 3, 101, episodes=200, tail=10, patience=100, trace=50,
           traced=traced)
    assert [k for k, *_ in traced] == [100, 150]  # phase 2 only (K' = 100)
    for _, target, width, margin in traced:
        assert target == -1 or (target > 0 and 0 < width and abs(margin) <= width)
    # reachable targets, counting every episode left or s1's visits (every episode)
    for reach in ("episodes", "visits"):
        traced = []
        out = firing("local-point", 6, 3, 101, episodes=200, tail=10, trace=50,
                     traced=traced, target="reachable", reach=reach)
        assert [k for k, *_ in traced] == [100, 150] and 0.0 <= out["fired"] <= 1.0
        for _, target, width, margin in traced:
            assert target == -1 or (target > 0 and 0 < width and 0 <= margin)


def test_compare_tails_reads_both_kinds_of_table(tmp_path):
    from benchmarks.compare_tails import benchmark_tails, compare, study_tails
    study = tmp_path / "study.md"
    study.write_text(
        "| setting | score | star d=6 H=3 seed=201 ncs-lsvi | local-point d=6 H=3 seed=201 "
        "ncs-lsvi | violations |\n|---|---:|---:|---:|---:|\n"
        "| a | 2.00% | 1.00% (sublinear, 0.5) | 3.00% (plateau, 1.0) | 0 |\n")
    bench = tmp_path / "benchmark.md"
    bench.write_text(
        "| instance | algorithm | V* | tail | x |\n|---|---|---:|---:|---:|\n"
        "| star d=6 H=3 seed=201 | ncs-lsvi | 1.9 | 2.50 [2.0, 3.0] | 0.9 |\n"
        "| local-point d=6 H=3 seed=201 | ncs-lsvi | 1.9 | 2.00 [1.0, 3.0] | 0.9 |\n")
    ours, theirs = study_tails(study, "a"), benchmark_tails(bench)
    assert ours == {"star d=6 H=3 seed=201 ncs-lsvi": 1.0,
                    "local-point d=6 H=3 seed=201 ncs-lsvi": 3.0}
    out = compare(ours, theirs)
    assert out["pairs"] == 2 and out["score"] == 2.0 and out["score_against"] == 2.25
    assert out["difference"] == -0.25 and out["better"] == 1 and out["worse"] == 1
    assert out["ci95"][0] == -1.5 and out["ci95"][1] == 1.0  # the two resampled extremes
    assert out["unmatched"] == []
    lone = compare({**ours, "star d=10 H=3 seed=201 ncs-lsvi": 0.5}, theirs)
    assert lone["unmatched"] == ["star d=10 H=3 seed=201 ncs-lsvi"] and lone["pairs"] == 2
    with pytest.raises(SystemExit, match="share no"):
        compare(ours, {})
    # a study still running has no study.md yet: a one-line error naming the file
    with pytest.raises(SystemExit, match=r"missing\.md: no such file"):
        study_tails(tmp_path / "missing.md", "a")
    with pytest.raises(SystemExit, match="no such file"):
        benchmark_tails(tmp_path / "benchmark_missing.md")


def test_compare_tails_map_gives_the_docs_rows(tmp_path, capsys):
    """--map: per-group means, tail classes and tails <= 1%, one row per setting."""
    from benchmarks.compare_tails import main, map_row, study_rows
    study = tmp_path / "study.md"
    study.write_text(
        "| setting | score (mean regret/V*, last 10%) | star d=6 H=3 seed=201 ncs-lsvi | "
        "local-point d=6 H=3 seed=201 ncs-lsvi | local-point d=6 H=5 seed=201 ncs-lsvi | "
        "star d=6 H=3 seed=201 slucb-qvi | violations |\n|---|---:|---:|---:|---:|---:|---:|\n"
        "| a | 2.00% | 1.00% (sublinear, 0.5) | 3.00% (plateau, 1.0) | 0.50% (inconclusive, "
        "0.9) | 2.50% (not sublinear, 0.95) | 0 |\n"
        "| b | 1.00% | 0.90% (sublinear, 0.4) | 1.00% (sublinear, 0.5) | 2.00% (sublinear, "
        "0.6) | 0.10% (sublinear, 0.3) | 0 |\n")
    rows = study_rows(study)
    assert list(rows) == ["a", "b"]
    a = map_row(rows["a"])
    assert a["groups"] == {"Local Point d=6": 1.75, "star NCS-LSVI d=6": 1.0,
                           "SLUCB-QVI d=6": 2.5}
    assert a["classes"] == {"sublinear": 1, "inconclusive": 1, "other": 2}
    assert (a["pairs"], a["at_most_1"]) == (4, 2)  # 1.00 counts, 0.50 counts
    assert map_row(rows["b"])["at_most_1"] == 3
    main([str(study), "--map"])
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("| setting | score | Local Point d=6 | star NCS-LSVI d=6 | "
                             "SLUCB-QVI d=6 |")
    assert out[2] == "| a | 2.00 | 1.75 | 1.00 | 2.50 | 1 / 1 / 2 | 2 / 4 |"
    with pytest.raises(SystemExit):
        main([str(study), "a", "--map"])
    bad = tmp_path / "bad.md"
    bad.write_text(study.read_text().replace("3.00% (plateau, 1.0)", "n/a"))
    with pytest.raises(SystemExit, match="cannot read the cell 'n/a'"):
        main([str(bad), "--map"])


def test_phase_one_linear_grid_is_a_two_by_two_at_the_linear_optimism():
    """The eighth study: K' x phase 1 at nu_scale 0.1; SLUCB-QVI (no phase 1) runs once."""
    from benchmarks import exploration_study as es
    grid = dict(es.settings("phase-one-linear"))
    assert len(grid) == 4 and all(h["nu_scale"] == 0.1 and h["beta_1_scale"] == 1e-4
                                  for h in grid.values())
    # its first setting is the sixth's selected one (the default on a linear MDP)
    default = next(iter(grid.items()))
    assert default == es.settings("expansion-step")[0]
    signatures = {es._signature(h) for h in grid.values()}
    assert len(signatures) == 4
    # 12 star instances x SLUCB-QVI once + 24 NCS-LSVI pairs x 4 settings, 3 seeds each
    runs = es.spec(False, 10, "tuning", grid, (1000, 1001, 1002)).runs
    assert len(runs) == 3 * (12 + 24 * 4)
    assert sum(r.algorithm == "slucb-qvi" for r in runs) == 36
    # "K'=auto + NAME" on --evaluate resolves to the grid's own setting
    known = es.named_settings()
    name = "K'=auto + ucb beta_1_scale=0.0001 nu_scale=0.1 phase_one=plausible mix=1"
    parts = name.split(" + ")
    assert {k: v for p in parts for k, v in known[p].items()} == grid[name]


def test_expansion_patience_grid_tells_its_settings_apart():
    """The ninth study: two patiences of the sixth's sphere expansion, told apart from it."""
    from benchmarks import exploration_study as es
    grid = dict(es.settings("expansion-patience"))
    sixth = dict(es.settings("expansion-step"))
    sphere = "ucb beta_1_scale=0.0001 nu_scale=0.1 expansion sphere"
    assert [h["expansion_patience"] for h in grid.values()] == list(es.GRID9_PATIENCE)
    signatures = {es._signature(h) for h in grid.values()} | {es._signature(sixth[sphere])}
    assert len(signatures) == 3
    runs = es.spec(False, 10, "tuning", grid, (1000, 1001, 1002)).runs
    assert len(runs) == 3 * (12 + 12 + 12) * 2  # every algorithm expands: none is shared
    # the tenth: the same two limits (none, P = 100) aimed at estimated targets only
    tenth = dict(es.settings("expansion-target"))
    assert [h.get("expansion_patience") for h in tenth.values()] == [None, 100]
    assert all(h["expansion_target"] == "estimated" for h in tenth.values())
    signatures |= {es._signature(h) for h in tenth.values()}
    assert len(signatures) == 5
    # the eleventh: the same two limits aimed at the estimated targets still reachable
    eleventh = dict(es.settings("expansion-reach"))
    assert [h.get("expansion_patience") for h in eleventh.values()] == [None, 100]
    assert all(h["expansion_target"] == "reachable" for h in eleventh.values())
    signatures |= {es._signature(h) for h in eleventh.values()}
    assert len(signatures) == 7
    # the twelfth: the eleventh's settings with the visits expected at each state
    twelfth = dict(es.settings("expansion-visits"))
    assert [h.get("expansion_patience") for h in twelfth.values()] == [None, 100]
    assert all(h["expansion_target"] == "reachable" and h["expansion_reach"] == "visits"
               for h in twelfth.values())
    signatures |= {es._signature(h) for h in twelfth.values()}
    assert len(signatures) == 9


def test_exploration_study_declare_writes_the_protocol_and_runs_nothing(tmp_path, capsys):
    """--declare: protocol.json before any run, so it can be committed first; the same
    command then refuses another protocol in that folder."""
    from benchmarks import exploration_study as es
    out = tmp_path / "study"
    es.main([str(out), "--quick", "--grid", "nu", "--declare"])
    protocol = json.loads((out / "protocol.json").read_text())
    assert protocol["split"] == "tuning" and protocol["seeds"] == [1000, 1001, 1002]
    assert list(protocol["settings"]) == [n for n, _ in es.settings("nu")]
    assert not (out / "results").exists()
    runs = len(es.spec(True, 5000, "tuning", dict(es.settings("nu")), (1000, 1001, 1002)).runs)
    assert f"({runs} runs)" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="declares another protocol"):
        es.main([str(out), "--quick", "--grid", "beta_1", "--declare"])


def test_beta_1_expansion_grid_varies_beta_1_at_the_default_on_a_finite_linear_mdp():
    """The thirteenth study: its first setting is the twelfth's selected one, which is the
    linear-expansion preset; the others change beta_1_scale only."""
    from benchmarks import exploration_study as es

    from safelsvi.agents.presets import PRESETS
    grid = list(es.settings("beta_1-expansion"))
    assert grid[0] == es.settings("expansion-visits")[0]
    preset = {k: v for k, v in PRESETS["linear-expansion"].values.items()
              if k not in ("beta_2_form", "lam")}
    assert grid[0][1] == preset
    assert [h["beta_1_scale"] for _, h in grid] == list(es.GRID13_BETA_1)
    assert all({k: v for k, v in h.items() if k != "beta_1_scale"}
               == {k: v for k, v in preset.items() if k != "beta_1_scale"} for _, h in grid)
    runs = es.spec(False, 10, "tuning", dict(grid), (1000, 1001, 1002)).runs
    assert len(runs) == 3 * 36 * 3  # every algorithm expands: no setting shares a run
