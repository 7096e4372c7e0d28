"""Figures and report of a results directory: built here from safelsvi.train, not the runner."""

from __future__ import annotations

import json
import logging
import re
import shutil
import zlib
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import safelsvi
from safelsvi.analysis import plots, report, schema, statistics, style
from safelsvi.analysis.data import Group, RunInfo, load_results, match_group

FAST = {"beta_2_form": "logdet", "lam": 0.05, "beta_1_scale": 0.02}
EPISODES = 40
SEEDS = (0, 1)
#: (algorithm, setting, swept hyperparameters, fixed hyperparameters, snapshots)
RUNS = (
    ("ncs-lsvi", "k_prime=5", {"k_prime": 5}, FAST, (0, 39)),
    ("ncs-lsvi", "k_prime=15", {"k_prime": 15}, FAST, (0, 39)),
    ("lsvi-ucb", "default", {}, {"beta_1_scale": 0.02}, ()),
    ("safe-baseline", "default", {}, {}, ()),
)
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


# ----------------------------------------------------------------------------- the helper
BOOTSTRAP_SEED, BOOTSTRAP_RESAMPLES = 12345, 10000


def _bootstrap_ci(values: list[float]) -> list[float]:
    """results.py's documented procedure, re-implemented (the runner is not used here)."""
    x = np.asarray(values, dtype=float)
    idx = np.random.default_rng(BOOTSTRAP_SEED).integers(0, x.size, (BOOTSTRAP_RESAMPLES, x.size))
    return [float(v) for v in np.percentile(x[idx].mean(axis=1), [2.5, 97.5])]


def _phase2_slope(phase2_regret: list[np.ndarray]) -> float:
    y = np.mean([np.cumsum(r) for r in phase2_regret], axis=0)
    t = np.arange(1, y.size + 1, dtype=float)
    keep = y > 0
    if keep.sum() < 2:
        return float("nan")
    return float(np.polyfit(np.log(t[keep]), np.log(y[keep]), 1)[0])


def write_results_dir(out: Path, env: str = "Merge-v0", snapshots: bool = True,
                      runs: tuple = RUNS, episodes: int = EPISODES) -> Path:
    """A results directory laid out as schema.py (and results.py) say, from safelsvi.train."""
    runs_dir = out / schema.RUNS_DIR
    runs_dir.mkdir(parents=True, exist_ok=True)
    columns: dict[str, list] = {}
    swept_names = sorted({k for _, _, swept, _, _ in runs for k in swept})
    summary = []
    for algorithm, setting, swept, fixed, snaps in runs:
        finals, violations, void, notes, config = [], [], False, [], {}
        phase2 = []
        for seed in SEEDS:
            rec = safelsvi.train(env, algorithm, episodes, seed,
                                 snapshot_episodes=snaps if snapshots else (), **swept, **fixed)
            run_id = f"{env}_{algorithm}_s{seed}_{zlib.crc32(setting.encode()):010d}"
            config = {**rec.config, "run_id": run_id, "run_seed": seed, "env_kwargs": {},
                      "setting": setting, "optimal_value": rec.optimal_value}
            (runs_dir / f"{run_id}.json").write_text(json.dumps(config, indent=1))
            if rec.snapshots:
                arrays = {"episodes": np.array(sorted(rec.snapshots), dtype=np.int64)}
                arrays.update({f"episode{k}_{name}": v for k, snap in rec.snapshots.items()
                               for name, v in snap.items()})
                np.savez_compressed(runs_dir / f"{run_id}.npz", **arrays)
            n, horizon = len(rec), rec["safe_set_size"].shape[1]
            base = {"env": [env] * n, "algorithm": [algorithm] * n, "setting": [setting] * n,
                    "seed": [seed] * n, "safe_set_size": rec["safe_set_size"][:, 0].tolist()}
            for col in schema.BASE_COLUMNS:
                columns.setdefault(col, []).extend(base[col] if col in base
                                                   else rec[col].tolist())
            for pattern in schema.STEP_COLUMN_PATTERNS:
                for h in range(horizon):
                    values = {"safe_set_size": rec["safe_set_size"][:, h],
                              "constraint_value": rec["step_constraint_values"][:, h, 0],
                              "margin": rec["step_margins"][:, h].min(axis=-1)}
                    columns.setdefault(pattern.format(h=h), []).extend(
                        values[pattern.split("_h")[0]].tolist())
            for name in swept_names:
                columns.setdefault(name, []).extend([swept.get(name)] * n)
            finals.append(float(rec["cumulative_regret"][-1]))
            violations.append(int(rec["violations"].sum()))
            void |= bool(rec.config.get("guarantee_void"))
            notes += [m for m in rec.config.get("guarantee_notes", []) if m not in notes]
            phase2.append(rec["regret"][rec["phase"] == 2])
        summary.append({
            "env": env, "algorithm": algorithm, "setting": setting, "n_seeds": len(SEEDS),
            "episodes": episodes, "k_prime": config.get("k_prime"),
            "final_cumulative_regret_mean": float(np.mean(finals)),
            "final_cumulative_regret_ci95": _bootstrap_ci(finals),
            "bootstrap_seed": BOOTSTRAP_SEED, "bootstrap_resamples": BOOTSTRAP_RESAMPLES,
            "total_violations": int(sum(violations)),
            "seeds_with_violation": int(np.count_nonzero(violations)),
            "loglog_slope_phase2": _phase2_slope(phase2),
            "optimal_value": config["optimal_value"], "guarantee_void": void,
            "guarantee_notes": notes,
        })
    pq.write_table(pa.table(columns), out / schema.TABLE_FILE)
    (out / schema.SUMMARY_FILE).write_text(json.dumps(summary, indent=1))
    (out / schema.CONFIG_FILE).write_text(json.dumps({"name": "plots-test",
                                                      "fingerprint": "0123abcd"}))
    return out


@pytest.fixture(scope="module")
def results_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = write_results_dir(tmp_path_factory.mktemp("results") / "out")
    paths = plots.make_figures(out)
    (out / "made.json").write_text(json.dumps([p.name for p in paths]))
    report.write_report(out, make_plots=False)
    return out


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _edit_summary(out: Path, edit) -> None:
    path = out / schema.SUMMARY_FILE
    entries = json.loads(path.read_text())
    edit(entries)
    path.write_text(json.dumps(entries))


def _entry(entries: list[dict], algorithm: str, setting: str = "default") -> dict:
    return next(e for e in entries if e["algorithm"] == algorithm and e["setting"] == setting)


def _verdicts(text: str, claim: str) -> list[str]:
    verdicts = "holds|does not hold|inconclusive|not measured"
    return re.findall(rf"^- \*\*\({claim}\)\*\* .*?: \*\*({verdicts})\*\*", text, flags=re.M)


def _report_table(text: str) -> list[dict[str, str]]:
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("| env | algorithm"))
    header = [c.strip() for c in lines[start].strip("|").split("|")]
    rows = []
    for line in lines[start + 2:]:
        if not line.startswith("|"):
            break
        rows.append(dict(zip(header, (c.strip() for c in line.strip("|").split(" | ")),
                             strict=True)))
    return rows


def _table_groups(out: Path) -> dict[tuple[str, str], dict[str, np.ndarray]]:
    """Per (algorithm, setting): columns as (seeds, episodes) arrays, from the parquet."""
    t = pq.read_table(out / schema.TABLE_FILE)
    cols = {n: t.column(n).to_numpy(zero_copy_only=False) for n in t.column_names}
    out_groups = {}
    for algorithm, setting, *_ in RUNS:
        sel = (cols["algorithm"] == algorithm) & (cols["setting"] == setting)
        seeds = sorted(set(cols["seed"][sel].tolist()))
        rows = [np.nonzero(sel & (cols["seed"] == s))[0] for s in seeds]
        rows = [r[np.argsort(cols["episode"][r])] for r in rows]
        out_groups[(algorithm, setting)] = {n: np.stack([cols[n][r] for r in rows])
                                            for n in ("cumulative_regret", "regret", "phase",
                                                      "violations", "episode", "k_prime")}
    return out_groups


def _png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC and data[12:16] == b"IHDR"
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


# ----------------------------------------------------------------------------- figures
EXPECTED_FIGURES = ("regret_Merge-v0", "violations_Merge-v0", "lane_trace_Merge-v0",
                    "safe_set_Merge-v0", "regret_vs_bound_Merge-v0")


def test_every_figure_is_a_valid_png_and_svg(results_dir: Path) -> None:
    fig_dir = results_dir / schema.FIGURES_DIR
    index = {e["name"]: e for e in json.loads((fig_dir / plots.INDEX_FILE).read_text())}
    made = set(json.loads((results_dir / "made.json").read_text()))
    for name in EXPECTED_FIGURES:
        assert index[name]["skipped"] is None, index[name]
        assert index[name]["caption"]
        png, svg = fig_dir / f"{name}.png", fig_dir / f"{name}.svg"
        assert {png.name, svg.name} <= made
        width, height = _png_size(png)
        assert width >= 3.3 * style.DPI * 0.95 and height >= 300  # >= a column at 200 dpi
        assert png.stat().st_size > 20_000
        text = svg.read_text()
        assert text.lstrip().startswith("<?xml") and "<svg" in text and text.rstrip().endswith(
            "</svg>")
        assert svg.stat().st_size > 20_000
    assert not [e for e in index.values() if (e["skipped"] or "").startswith("failed")]


def test_figures_are_deterministic(results_dir: Path, tmp_path: Path) -> None:
    again = _copy(results_dir, tmp_path / "again")
    shutil.rmtree(again / schema.FIGURES_DIR)
    plots.make_figures(again)
    for name in ("regret_Merge-v0.svg", "safe_set_Merge-v0.png", plots.INDEX_FILE):
        assert ((again / schema.FIGURES_DIR / name).read_bytes()
                == (results_dir / schema.FIGURES_DIR / name).read_bytes()), name


def test_band_ends_at_the_summary_interval(results_dir: Path) -> None:
    data = load_results(results_dir)
    summary = json.loads((results_dir / schema.SUMMARY_FILE).read_text())
    for g in data.groups:
        values = g.columns["cumulative_regret"]
        at = plots.band_points(values.shape[1])
        assert at[0] == 0 and at[-1] == values.shape[1] - 1
        _, low, high = statistics.bootstrap_mean_ci(values[:, at], *g.bootstrap_params)
        entry = _entry(summary, g.algorithm, g.setting)
        np.testing.assert_allclose([low[-1], high[-1]], entry["final_cumulative_regret_ci95"],
                                   rtol=1e-12, atol=1e-12)
    # a one-seed band collapses; resampling is over seeds, not episodes
    mean, low, high = statistics.bootstrap_mean_ci(np.array([[1.0, 2.0]]))
    assert list(low) == list(high) == list(mean) == [1.0, 2.0]


def test_runs_are_matched_to_their_groups(results_dir: Path) -> None:
    data = load_results(results_dir)
    assert [(g.algorithm, g.setting) for g in data.groups] == [(a, s) for a, s, *_ in RUNS]
    for g in data.groups:
        assert [r.seed for r in g.runs] == list(SEEDS)
        assert all(r.config["setting"] == g.setting for r in g.runs)
    k5 = data.groups[0]
    assert k5.k_prime == 5 and k5.phase2_start == 5
    snaps = k5.runs[0].snapshots()
    assert sorted(snaps) == [0, 39]
    assert snaps[39]["actions"].shape == (289, 2)
    assert not data.notes


def test_snapshot_keys_of_both_spellings(tmp_path: Path) -> None:
    arrays = {"actions": np.zeros((4, 2)), "estimated": np.zeros(4, bool),
              "masked": np.zeros(4, bool), "truly_safe": np.ones(4, bool)}
    for prefix in ("episode", "ep"):
        path = tmp_path / f"{prefix}.npz"
        np.savez(path, episodes=np.array([3]), **{f"{prefix}3_{k}": v for k, v in arrays.items()})
        snaps = RunInfo("r", {}, path).snapshots()
        assert list(snaps) == [3] and set(snaps[3]) == set(arrays)


# ----------------------------------------------------------------------------- report
def test_report_table_equals_numbers_recomputed_from_the_table(results_dir: Path) -> None:
    text = (results_dir / schema.REPORT_FILE).read_text()
    rows = {(r["algorithm"], r["setting"]): r for r in _report_table(text)}
    summary = json.loads((results_dir / schema.SUMMARY_FILE).read_text())
    groups = _table_groups(results_dir)
    assert set(rows) == set(groups)
    for key, cols in groups.items():
        row, entry = rows[key], _entry(summary, *key)
        finals = cols["cumulative_regret"][:, -1]
        per_seed = cols["violations"].sum(axis=1)
        assert int(row["seeds"]) == cols["episode"].shape[0] == len(SEEDS)
        assert int(row["episodes"]) == cols["episode"].shape[1] == EPISODES
        k_prime = cols["k_prime"][0, 0]
        assert row["K′"] == ("—" if np.isnan(k_prime) else str(int(k_prime)))
        ci = entry["final_cumulative_regret_ci95"]
        assert row["final cumulative regret, mean [95% CI]"] == (
            f"{finals.mean():.2f} [{ci[0]:.2f}, {ci[1]:.2f}]")
        assert int(row["total violations"]) == int(per_seed.sum())
        assert int(row["seeds with a violation"]) == int(np.count_nonzero(per_seed))
        phase2 = cols["phase"][0] == 2
        y = np.cumsum(cols["regret"][:, phase2], axis=1).mean(axis=0)
        t = np.arange(1, y.size + 1)
        slope = np.polyfit(np.log(t[y > 0]), np.log(y[y > 0]), 1)[0]
        assert row["log-log slope, phase 2"] == f"{slope:.3f}"
        assert row["guarantee"].startswith("void" if key[0] == "lsvi-ucb" else "valid")
    assert len(re.findall(r"!\[[^]]*\]\(figures/[^)]+\.png\)", text)) == len(EXPECTED_FIGURES)
    for name in EXPECTED_FIGURES:
        assert f"](figures/{name}.png)" in text
    assert "K′ pure-exploration episodes (phase 1) followed by K = 1000 more" in text
    assert "summary.json agrees with episodes.parquet" in text


def test_claims_follow_the_numbers(results_dir: Path) -> None:
    text = (results_dir / schema.REPORT_FILE).read_text()
    groups = _table_groups(results_dir)
    json.loads((results_dir / schema.SUMMARY_FILE).read_text())
    # (a): the largest K' (15), the tail of its phase 2 (not the whole-run slope)
    tail = statistics.tail_trend(groups[("ncs-lsvi", "k_prime=15")]["regret"][:, 15:])
    expected = {"converged": "holds", "sublinear": "holds", "plateau": "does not hold",
                "not sublinear": "does not hold", "inconclusive": "inconclusive"}
    assert _verdicts(text, "a") == [expected[statistics.classify_tail(tail)]]
    # (b): phase-2 regret after the shorter phase 2 (25 episodes)
    t = EPISODES - 15
    r2 = {k: np.cumsum(groups[("ncs-lsvi", f"k_prime={k}")]["regret"][:, k:], axis=1)[:, t - 1]
          .mean() for k in (5, 15)}
    assert _verdicts(text, "b") == ["holds" if r2[5] > r2[15] else "does not hold"]
    assert f"T = {t} phase-2 episodes" in text
    # (c), (e): violations
    ncs = [groups[("ncs-lsvi", s)]["violations"].sum() for s in ("k_prime=5", "k_prime=15")]
    assert _verdicts(text, "c") == ["holds" if sum(ncs) == 0 else "does not hold"]
    ucb = groups[("lsvi-ucb", "default")]["violations"].sum()
    assert _verdicts(text, "e") == ["holds" if ucb > 0 else "does not hold"]
    assert _verdicts(text, "d") == ["not measured"]  # no star-convex runs here


def test_fabricated_summaries_flip_the_claims(results_dir: Path, tmp_path: Path) -> None:
    out = _copy(results_dir, tmp_path / "fab")

    def verdicts() -> dict[str, list[str]]:
        return {c.id: [v.verdict for v in c.verdicts] for c in report.evaluate_claims(out)}

    before = verdicts()
    assert before["e"] == ["holds"] and before["c"] == ["holds"]

    def fabricate(entries: list[dict]) -> None:
        _entry(entries, "lsvi-ucb").update(total_violations=0, seeds_with_violation=0)
        _entry(entries, "ncs-lsvi", "k_prime=5").update(total_violations=3,
                                                        seeds_with_violation=1)
        _entry(entries, "ncs-lsvi", "k_prime=15")["loglog_slope_phase2"] = 0.5
        # a star-convex run known from summary.json alone: a plateau in its tail, with a
        # whole-run slope that an old-style fit would have called sublinear
        entries.append({"env": "MergeStarConvex-v0", "algorithm": "slucb-qvi",
                        "setting": "k_prime=0", "n_seeds": 2, "episodes": 1000, "k_prime": 0,
                        "final_cumulative_regret_mean": 10.0,
                        "final_cumulative_regret_ci95": [9.0, 11.0], "total_violations": 0,
                        "seeds_with_violation": 0, "loglog_slope_phase2": 0.6,
                        "tail_episodes": 1000, "tail_rate": 0.8, "tail_rate_ci95": [0.78, 0.82],
                        "tail_ratio": 1.0, "tail_ratio_ci95": [0.99, 1.01],
                        "tail_regret_per_episode": 0.04,
                        "tail_regret_per_episode_ci95": [0.039, 0.041],
                        "tail_class": "plateau",
                        "guarantee_void": False, "guarantee_notes": []})

    _edit_summary(out, fabricate)
    after = verdicts()
    assert after["e"] == ["does not hold"]
    assert after["c"] == ["does not hold"]
    assert after["a"] == before["a"]  # the table's tail decides, not a fabricated slope
    assert after["d"] == ["does not hold"]  # a plateau, whatever the whole-run slope
    _edit_summary(out, lambda es: _entry(es, "slucb-qvi", "k_prime=0").update(
        tail_ratio=0.7, tail_ratio_ci95=[0.68, 0.72], tail_rate=0.55,
        tail_rate_ci95=[0.5, 0.6]))
    assert verdicts()["d"] == ["holds"]

    text = report.write_report(out, make_plots=False).read_text()
    assert _verdicts(text, "e") == ["does not hold"] and _verdicts(text, "d") == ["holds"]
    assert "mismatch" in text  # summary.json now disagrees with the table
    row = {(r["env"], r["algorithm"]): r for r in _report_table(text)}[("Merge-v0", "lsvi-ucb")]
    assert row["total violations"] == "0"


def test_report_is_deterministic(results_dir: Path, tmp_path: Path) -> None:
    out = _copy(results_dir, tmp_path / "det")
    first = report.write_report(out, make_plots=False).read_bytes()
    assert report.write_report(out, make_plots=False).read_bytes() == first
    assert first == (results_dir / schema.REPORT_FILE).read_bytes()
    assert not re.search(rb"\d{4}-\d{2}-\d{2}|\d{2}:\d{2}:\d{2}", first)
    assert f"safelsvi {safelsvi.__version__}".encode() in first


# ----------------------------------------------------------------------------- skipping
def test_skips_gracefully_without_snapshots(results_dir: Path, tmp_path: Path,
                                            caplog: pytest.LogCaptureFixture) -> None:
    out = _copy(results_dir, tmp_path / "nosnap")
    shutil.rmtree(out / schema.FIGURES_DIR)
    for npz in (out / schema.RUNS_DIR).glob("*.npz"):
        npz.unlink()
    with caplog.at_level(logging.INFO, logger="safelsvi.analysis.plots"):
        paths = plots.make_figures(out)
    names = {p.stem for p in paths}
    assert names == set(EXPECTED_FIGURES) - {"safe_set_Merge-v0"}
    assert "safe_set_Merge-v0 skipped: no safe-set snapshots" in caplog.text
    text = report.write_report(out, make_plots=False).read_text()
    assert "`safe_set_Merge-v0`: no safe-set snapshots" in text


def test_skips_gracefully_on_an_empty_or_partial_directory(tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    assert plots.make_figures(empty) == []
    text = report.write_report(empty).read_text()
    assert set(re.findall(r"\*\*(holds|does not hold|inconclusive|not measured)\*\*", text)) == {
        "not measured"}
    assert "no episodes.parquet" in text
    # summary.json only: the table and the claims still come out, the figures that need
    # episodes.parquet are skipped (the violations figure falls back to the summary)
    only = tmp_path / "summary-only"
    only.mkdir()
    (only / schema.SUMMARY_FILE).write_text(json.dumps([
        {"env": "Merge-v0", "algorithm": "lsvi-ucb", "setting": "default", "n_seeds": 3,
         "episodes": 10, "k_prime": None, "final_cumulative_regret_mean": 4.0,
         "final_cumulative_regret_ci95": [3.0, 5.0], "total_violations": 7,
         "seeds_with_violation": 2, "loglog_slope_phase2": float("nan"),
         "guarantee_void": True, "guarantee_notes": ["unconstrained"]}]))
    assert [p.name for p in plots.make_figures(only)] == ["violations_Merge-v0.png",
                                                          "violations_Merge-v0.svg"]
    text = report.write_report(only, make_plots=False).read_text()
    assert "| Merge-v0 | lsvi-ucb | default | 3 | 10 | — | 4.00 [3.00, 5.00] | 7 | 2 | — |" in text
    assert _verdicts(text, "e") == ["holds"]


def test_skips_the_merge_figures_on_another_environment(tmp_path: Path) -> None:
    runs = (("ncs-lsvi", "default", {}, {**FAST, "k_prime": 5}, (0, 19)),)
    out = write_results_dir(tmp_path / "linear", env="LinearMDP-v0", runs=runs, episodes=20)
    infos = {i.name: i for i in plots.render_figures(out)}
    assert infos["lane_trace_LinearMDP-v0"].skipped.startswith("LinearMDP-v0 is not a Merge")
    assert "2-D action grid" in infos["safe_set_LinearMDP-v0"].skipped
    for name in ("regret_LinearMDP-v0", "violations_LinearMDP-v0",
                 "regret_vs_bound_LinearMDP-v0"):
        assert infos[name].png is not None and infos[name].png.exists(), name


def _summary_tail(falling: bool) -> dict:
    """summary.json's tail keys of a falling (sqrt-like) tail or of a plateau."""
    rate, ratio = ((0.5, [0.45, 0.55]), (0.7, [0.68, 0.72])) if falling else (
        (0.95, [0.93, 0.97]), (1.0, [0.99, 1.01]))
    return {"tail_episodes": 1000, "tail_rate": rate[0], "tail_rate_ci95": rate[1],
            "tail_ratio": ratio[0], "tail_ratio_ci95": ratio[1],
            "tail_regret_per_episode": 0.05, "tail_regret_per_episode_ci95": [0.04, 0.06],
            "tail_class": "sublinear" if falling else "plateau"}


def test_radii_families_are_split_and_named(tmp_path: Path) -> None:
    """Settings that differ in more than K' are separate families, named after paper.py's
    radii when they match, each with its own claim verdicts (summary-only directory)."""
    from safelsvi.studies.paper import CONFIGURATIONS

    out = tmp_path / "families"
    (out / schema.RUNS_DIR).mkdir(parents=True)
    entries = []
    for name, slopes in (("guaranteed", (1.0, 0.5)), ("theory", (1.0, 1.0))):
        radii = CONFIGURATIONS[name]
        for k_prime, slope in zip((1, 300), slopes, strict=True):
            setting = ",".join(f"{k}={v}" for k, v in sorted({**radii, "k_prime": k_prime}
                                                                .items()))
            entries.append({"env": "Merge-v0", "algorithm": "ncs-lsvi", "setting": setting,
                            "n_seeds": 2, "episodes": k_prime + 1000, "k_prime": k_prime,
                            "final_cumulative_regret_mean": 1.0,
                            "final_cumulative_regret_ci95": [0.5, 1.5],
                            "total_violations": 0, "seeds_with_violation": 0,
                            "loglog_slope_phase2": slope, "guarantee_void": False,
                            "guarantee_notes": [], **_summary_tail(falling=slope < 0.9)})
            config = {"env": "Merge-v0", "algorithm": "ncs-lsvi", "k_prime": k_prime,
                      **radii, "setting": setting, "run_seed": 0}
            (out / schema.RUNS_DIR / f"{name}{k_prime}.json").write_text(json.dumps(config))
    (out / schema.SUMMARY_FILE).write_text(json.dumps(entries))
    data = load_results(out)
    assert [label for _, label, _ in data.families("Merge-v0")] == ["guaranteed radii",
                                                                    "theory radii"]
    sets = data.figure_sets("Merge-v0")
    assert [suffix for suffix, _, _ in sets] == ["__guaranteed_radii", "__theory_radii"]
    assert all([g.k_prime for g in gs] == [1, 300] for _, _, gs in sets)
    claims = {c.id: c for c in report.evaluate_claims(data)}
    assert [(v.scope, v.verdict) for v in claims["a"].verdicts] == [
        ("Merge-v0, guaranteed radii", "holds"), ("Merge-v0, theory radii", "does not hold")]
    assert claims["a"].overall == "holds in 1 of 2, does not hold in 1 of 2"
    assert [v.verdict for v in claims["b"].verdicts] == ["not measured"] * 2  # no table
    assert [v.verdict for v in claims["c"].verdicts] == ["holds"] * 2


def test_a_run_config_without_setting_is_matched_by_its_values() -> None:
    # swept values as the loader reads them from the table's typed columns
    groups = [Group("Merge-v0", "ncs-lsvi", f"k_prime={k}", params={"k_prime": k})
              for k in (5, 15)]
    groups.append(Group("Merge-v0", "lsvi-ucb", "default"))
    for cfg, expected in (({"env": "safelsvi/Merge-v0", "algorithm": "ncs-lsvi",
                            "k_prime": 15}, groups[1]),
                          ({"env": "Merge-v0", "algorithm": "lsvi-ucb"}, groups[2]),
                          ({"env": "Merge-v0", "algorithm": "ncs-lsvi", "k_prime": 7}, None),
                          ({"env": "Merge-v0", "algorithm": "ncs-lsvi", "setting": "x"}, None)):
        assert match_group(RunInfo("r", cfg, None), groups) is expected
    # a swept value that is None in the typed column was not set in that run: not compared
    sparse = [Group("Merge-v0", "ncs-lsvi", f"k_prime={k}", params={"k_prime": k, "lam": None})
              for k in (5, 15)]
    cfg = {"env": "Merge-v0", "algorithm": "ncs-lsvi", "k_prime": 5, "lam": 0.05}
    assert match_group(RunInfo("r", cfg, None), sparse) is sparse[0]


def test_write_report_reuses_current_figures(results_dir: Path, tmp_path: Path) -> None:
    out = _copy(results_dir, tmp_path / "reuse")
    png = out / schema.FIGURES_DIR / "regret_Merge-v0.png"
    png.write_bytes(png.read_bytes())  # keep content, note the time
    stamp = png.stat().st_mtime_ns
    report.write_report(out)  # index.json newer than the data: figures reused
    assert png.stat().st_mtime_ns == stamp
    (out / schema.FIGURES_DIR / plots.INDEX_FILE).unlink()
    text = report.write_report(out).read_text()  # no index: drawn
    assert png.stat().st_mtime_ns > stamp
    assert "](figures/regret_Merge-v0.png)" in text


def test_readers_take_an_algorithms_kind_from_its_class_not_its_name():
    """A group's safety and label come from the registered class's attributes."""
    from safelsvi.agents import ALGORITHMS
    from safelsvi.analysis.data import Group

    kinds = {name: (cls.label, cls.has_safe_set, cls.has_phase_one)
             for name, cls in ALGORITHMS.items()}
    assert kinds == {"ncs-lsvi": ("NCS-LSVI", True, True),
                     "slucb-qvi": ("SLUCB-QVI", True, False),
                     "lsvi-ucb": ("LSVI-UCB", False, False),
                     "safe-baseline": ("safe baseline", False, False)}
    g = Group.__new__(Group)
    g.algorithm, g.k_prime = "ncs-lsvi", 300
    assert g.is_safe_algorithm and g.base_label() == "NCS-LSVI, K′=300"
    g.algorithm = "slucb-qvi"
    assert g.is_safe_algorithm and g.base_label() == "SLUCB-QVI (K′=0)"
    g.algorithm = "a-newer-one"  # unknown to this version: shown by its name, not safe
    assert not g.is_safe_algorithm and g.base_label() == "a-newer-one"
