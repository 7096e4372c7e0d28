"""The exact linear-MDP benchmark: its split, its runs and its table."""

from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq
import pytest

from safelsvi.agents.presets import TUNING_SEEDS
from safelsvi.analysis import statistics
from safelsvi.running.runner import run_experiment
from safelsvi.studies import linear_benchmark as lb


def test_the_split_keeps_evaluation_problems_and_seeds_apart():
    tuning, evaluation = lb.instances("tuning"), lb.instances("evaluation")
    assert {i.seed for i in tuning}.isdisjoint({i.seed for i in evaluation})
    assert 0 not in {i.seed for i in tuning + evaluation}  # LinearMDP-v0's default instance
    assert len(evaluation) == 2 * 3 * 2 * 3 and len(tuning) == 2 * 3 * 2 * 2
    assert set(lb.EVALUATION_SEEDS).isdisjoint(TUNING_SEEDS)
    quick = lb.instances("evaluation", quick=True)
    assert {(i.d, i.horizon) for i in quick} == {(6, 3), (10, 3)}
    spec = lb.benchmark_spec("evaluation")
    per_geometry = {g: {r.algorithm for r in spec.runs if r.env_kwargs["geometry"] == g}
                    for g in lb.GEOMETRIES}
    assert per_geometry == {"local-point": {"ncs-lsvi"}, "star": {"ncs-lsvi", "slucb-qvi"}}
    assert {r.seed for r in spec.runs} == set(lb.EVALUATION_SEEDS)
    assert all(r.episodes == lb.EPISODES for r in spec.runs)


def test_the_table_reads_the_runs(tmp_path):
    out = tmp_path / "bench"
    spec = lb.benchmark_spec("tuning", quick=True, episodes=130, seeds=[0, 1])
    run_experiment(spec, out, backend="serial", quiet=True)
    text = lb.write_benchmark(out).read_text()
    rows = lb._rows(out)
    assert len(rows) == 6 and all(int(r["violations"].sum()) == 0 for r in rows)
    table = pq.read_table(out / "episodes.parquet").to_pydict()
    for r in rows:
        tail = statistics.tail_length(r["regret"].shape[1] - r["phase2_start"])
        want = 100 * r["regret"][:, -tail:].mean() / r["v_star"]
        assert f"| {r['instance']} | {r['algorithm']} | {r['v_star']:.3f} | {want:.2f} [" in text
        assert r["tail_class"] in statistics.TAIL_CLASSES
    assert np.isclose(sum(table["violations"]), 0)
    assert (out / "figures" / "benchmark_regret.png").exists()
    # nothing set but K' and the schedule: the default of these linear MDPs, linear-expansion
    assert {r["config"]["preset"] for r in rows} == {"linear-expansion"}
    assert "the library's defaults, here the `linear-expansion` preset" in text
    assert spec.fingerprint == lb.benchmark_spec("tuning", quick=True, episodes=130, seeds=[0, 1],
                                                 preset="linear-expansion").fingerprint
    assert spec.fingerprint != lb.benchmark_spec("tuning", quick=True, episodes=130,
                                                 seeds=[0, 1], preset="practical").fingerprint


def test_a_geometry_selects_its_instances_and_keeps_the_whole_benchmark_apart():
    local = lb.benchmark_spec("evaluation", geometries=("local-point",))
    assert {r.env_kwargs["geometry"] for r in local.runs} == {"local-point"}
    assert len(local.runs) == 3 * 2 * 3 * len(lb.EVALUATION_SEEDS)  # d, H, instance, seed
    whole = lb.benchmark_spec("evaluation")
    star = lb.benchmark_spec("evaluation", geometries=("star",))
    assert len(local.runs) + len(star.runs) == len(whole.runs)
    assert {r.run_id for r in local.runs} | {r.run_id for r in star.runs} == {
        r.run_id for r in whole.runs}
    # a part is another experiment: it cannot resume into the whole benchmark's directory
    assert local.fingerprint != whole.fingerprint and local.name.endswith("-local-point")
    with pytest.raises(ValueError, match="geometries must be among"):
        lb.instances("evaluation", geometries=("convex",))
