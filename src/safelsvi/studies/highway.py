"""The highway-env experiment: NCS-LSVI, LSVI-UCB and the safe baseline on HighwayMerge-v0,
and the tightening of the lane bound that the constraint's measured misspecification calls
for.

``python -m safelsvi.studies.highway --out DIR [--quick] [--episodes K] [--seeds N]``
(each directory under ``DIR/results`` is an ordinary results directory: ``safelsvi plot``
redraws it.)

The protocol, fixed before any learning run (``DIR/protocol.json`` is written first):

1. ``check_env`` on HighwayMerge-v0 measures the constraints' misspecification: for each
   constraint j, the largest residual r_j (in metres) of the best linear fit of
   c_j(s, a) - c_j(s, a0) on x = phi(s, a) - phi(s, a0) at the states it visits.
2. The tightening grid (metres, rounded up to the centimetre) is ``{0, r_lane,
   max_j r_j}``: none, the lane constraint's residual, the largest residual.
3. The reference runs: LSVI-UCB (2^k schedule) and the safe baseline (a0 only),
   untightened; learning seeds ``EVALUATION_SEEDS[:N]``, K episodes.
4. The sequential rule: NCS-LSVI (K' = ``K_PRIME``, ``QUICK_K_PRIME`` with ``--quick``,
   the 2^k schedule, the library's
   defaults otherwise) runs at the grid's tightenings in increasing order, each on every
   seed, and stops at the first at which it breaks no lane bound on any seed (each
   constraint value measured against the true ``lane_tolerance``, whatever the tightening
   the learner was given): that tightening is the result.  Its price: the mean return
   over the last 20% of the episodes against the untightened NCS-LSVI and against the
   safe baseline.  If no tightening of the grid reaches 0, that is the result.
5. The converged safe set: NCS-LSVI's estimated safe set may grow too slowly for step 4 to
   test the misspecification (its radius must shrink below the margins first), so the set
   it converges to is measured directly (:func:`converged_safe_set`): the least-squares
   fit of the constraints on the feature differences at the states of safe play in some
   scenes, evaluated at those of other scenes; per tightening of the grid, the
   candidates it admits and the false admissions (admitted, truly out of the lane).  The
   rule: the smallest tightening of the grid with no false admission.

Reported for every run group (``study.md``, ``figures/highway.png``): the mean return over
the last 20% of the episodes [95% bootstrap CI over seeds], the steps whose offset e'
left the lane (``|e'| > lane_tolerance``), the steps whose offset ahead did, the
collisions (episodes that end in one), over all episodes and seeds, and the size of the
estimated safe set (candidates admitted, mean over the steps of an episode; its mean
over the last 20% in the table, its course in the figure).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from safelsvi.analysis import statistics
from safelsvi.analysis.style import FULL_WIDTH_IN, new_figure, save
from safelsvi.checks import check_env
from safelsvi.envs import make
from safelsvi.running.runner import run_experiment
from safelsvi.running.spec import ExperimentSpec, RunSpec
from safelsvi.studies.common import study_parser, write_page
from safelsvi.studies.linear_benchmark import EVALUATION_SEEDS

__all__ = [
    "ENV",
    "K_PRIME",
    "main",
    "measure_misspecification",
    "ncs_spec",
    "reference_spec",
    "tightening_grid",
    "write_study",
]

ENV = "HighwayMerge-v0"
#: K' of NCS-LSVI
K_PRIME, QUICK_K_PRIME = 100, 10
EPISODES, QUICK_EPISODES = 400, 40
SEEDS, QUICK_SEEDS = 5, 2
SCHEDULE = "doubling"
#: the share of the run whose mean return is reported
TAIL = 0.2
#: the results directory of the runs, inside the study's directory
RESULTS = "results"
#: step 5: the scenes of the fit and of the evaluation of the converged safe set, and
#: their episodes of safe play each
CONVERGED_SEEDS = (1000, 2000)
CONVERGED_EPISODES, QUICK_CONVERGED_EPISODES = 40, 4
#: the seed of check_env's measurement
CHECK_SEED = 0


def measure_misspecification(seed: int = CHECK_SEED) -> dict[str, float]:
    """Step 1: the largest residual (metres) of each constraint's linear fit, check_env's."""
    env = make(ENV)
    report = check_env(env, seed=seed)
    problem = env.unwrapped
    units = {c.name: float(u) for c, u in zip(problem.constraints, problem.constraint_units,
                                              strict=True)}
    return {fit["name"]: float(fit["max_residual"] * units[fit["name"]])
            for fit in report.misspecification["constraint"]}


def tightening_grid(residuals: dict[str, float]) -> list[float]:
    """Step 2: {0, r_lane, max_j r_j}, rounded up to the centimetre, distinct, sorted."""
    def up(x: float) -> float:
        return math.ceil(100 * x - 1e-9) / 100

    return sorted({0.0, up(residuals["lane"]), up(max(residuals.values()))})


def reference_spec(episodes: int, seeds: tuple[int, ...]) -> ExperimentSpec:
    """Step 3: LSVI-UCB and the safe baseline, untightened."""
    runs = [RunSpec(env=ENV, env_kwargs={"tightening": 0.0}, algorithm=algorithm,
                    hyperparameters=hyper, seed=seed, episodes=episodes)
            for seed in seeds for algorithm, hyper in (
                ("lsvi-ucb", {"update_schedule": SCHEDULE}), ("safe-baseline", {}))]
    return ExperimentSpec(name="highway-reference", runs=runs, root_seed=0)


def ncs_spec(tightening: float, episodes: int, seeds: tuple[int, ...],
             k_prime: int = K_PRIME) -> ExperimentSpec:
    """Step 4: NCS-LSVI at one tightening of the grid, on every seed."""
    runs = [RunSpec(env=ENV, env_kwargs={"tightening": tightening}, algorithm="ncs-lsvi",
                    hyperparameters={"k_prime": k_prime, "update_schedule": SCHEDULE},
                    seed=seed, episodes=episodes) for seed in seeds]
    return ExperimentSpec(name=f"highway-ncs-lsvi-tightening-{tightening:.2f}", runs=runs,
                          root_seed=0)


# --------------------------------------------------------- the converged linear safe set
def _safe_play_states(env: Any, episodes: int, seed: int, rng: np.random.Generator
                      ) -> list[tuple[np.ndarray, int]]:
    """The (state, h) of episodes that play a truly safe candidate drawn uniformly (a0 when
    none is), as a safe learner does; scenes from ``reset(seed=seed)``.  The crashed
    absorbing state is left out (its one candidate is a0: always admitted, always safe)."""
    out: list[tuple[np.ndarray, int]] = []
    env.reset(seed=seed)
    lo, hi = _true_bounds(env)
    for _ in range(episodes):
        obs, _ = env.reset()
        for h in range(env.horizon):
            if not obs[4]:
                out.append((obs, h))
            cands = env.candidate_actions(obs, h)
            values = env.true_constraint_values(obs, cands, h)
            safe = cands[np.all((values >= lo) & (values <= hi), axis=1)]
            action = safe[rng.integers(len(safe))] if len(safe) else env.safe_action(obs, h)
            obs, *_ = env.step(action)
    return out


def _true_bounds(env: Any) -> tuple[np.ndarray, np.ndarray]:
    """The untightened bounds of the constraint values, (m,) each."""
    hi = env.lane_tolerance / env.constraint_units
    return -hi, hi


def _differences(env: Any, states: list[tuple[np.ndarray, int]]
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """x = phi(s, a) - phi(s, a0), c(s, a0), c(s, a) and the step h over the candidates of
    ``states`` (one row per candidate of each state)."""
    xs, c0s, cs, hs = [], [], [], []
    for state, h in states:
        cands = env.candidate_actions(state, h)
        a0 = env.safe_action(state, h)[None]
        xs.append(env.features(state, cands, h) - env.features(state, a0, h))
        c0s.append(np.repeat(env.true_constraint_values(state, a0, h), len(cands), axis=0))
        cs.append(env.true_constraint_values(state, cands, h))
        hs.append(np.full(len(cands), h))
    return np.vstack(xs), np.vstack(c0s), np.vstack(cs), np.concatenate(hs)


def converged_safe_set(grid: list[float], seeds: tuple[int, int] = CONVERGED_SEEDS,
                       episodes: int = CONVERGED_EPISODES) -> list[dict[str, Any]]:
    """Step 5: the safe set NCS-LSVI converges to, measured without waiting for it.

    With unlimited data, the radius beta_2 ||x||_{Lambda^-1} vanishes and NCS-LSVI's
    estimate gamma_hat_h (one regression per step h, Section 4) tends to the least-squares
    fit of c - c(a0) on x over the states it visits at step h.  Those fits are made on the
    states of safe play from the scenes of ``seeds[0]``; on those of ``seeds[1]`` (other
    scenes), for each tightening t of the grid, a candidate is admitted when its predicted
    values c(a0) + <x, gamma_hat_h> lie within the bounds tightened by t, and a false
    admission is an admitted candidate whose true values break a true lane bound.
    Returns, per t: the candidates, the admitted ones, the false admissions and the
    candidates that are truly within the lane bounds."""
    env = make(ENV).unwrapped
    rng = np.random.default_rng(seeds[0])
    x_fit, c0_fit, c_fit, h_fit = _differences(
        env, _safe_play_states(env, episodes, seeds[0], rng))
    states = _safe_play_states(env, episodes, seeds[1], np.random.default_rng(seeds[1]))
    x, c0, c, hs = _differences(env, states)
    predicted = np.empty_like(c)
    for h in np.unique(hs):
        gamma_h, *_ = np.linalg.lstsq(x_fit[h_fit == h], (c_fit - c0_fit)[h_fit == h],
                                      rcond=None)
        predicted[hs == h] = c0[hs == h] + x[hs == h] @ gamma_h
    lo, hi = _true_bounds(env)
    truly_unsafe = np.any((c < lo) | (c > hi), axis=1)
    out = []
    for t in grid:
        shrink = t / env.constraint_units
        admitted = np.all((predicted >= lo + shrink) & (predicted <= hi - shrink), axis=1)
        out.append({"tightening": float(t), "candidates": len(c),
                    "admitted": int(admitted.sum()),
                    "false_admissions": int((admitted & truly_unsafe).sum()),
                    "truly_safe": int((~truly_unsafe).sum())})
    return out


# ------------------------------------------------------------------------------ reading
def _groups(out: Path) -> list[dict[str, Any]]:
    """Per results directory under ``out`` and algorithm: per-seed returns, lane breaks
    and collisions."""
    rows = []
    for sub in sorted(p for p in out.iterdir() if (p / "episodes.parquet").exists()):
        rows += _groups_of(sub)
    return sorted(rows, key=lambda r: (r["algorithm"], r["tightening"]))


def _groups_of(out: Path) -> list[dict[str, Any]]:
    import pyarrow.parquet as pq

    env = make(ENV).unwrapped
    units, tol, horizon = env.constraint_units, env.lane_tolerance, env.horizon
    cols = {k: np.asarray(v) for k, v in pq.read_table(out / "episodes.parquet")
            .to_pydict().items()}
    tightening = {}
    for path in sorted((out / "runs").glob("*.json")):
        cfg = json.loads(path.read_text())
        tightening[cfg["algorithm"]] = float(cfg["env_kwargs"].get("tightening", 0.0))
    rows = []
    for algorithm, t in sorted(tightening.items()):
        sel = cols["algorithm"] == algorithm
        per_seed = []
        for seed in sorted(set(cols["seed"][sel].tolist())):
            one = sel & (cols["seed"] == seed)
            order = np.argsort(cols["episode"][one], kind="stable")
            values = np.stack([[cols[f"constraint_value_h{h}_c{j}"][one][order] * units[j]
                                for j in range(len(units))] for h in range(horizon)])
            broken = np.abs(values) > tol + 1e-12  # (H, m, K) against the true tolerance
            sizes = np.stack([cols[f"safe_set_size_h{h}"][one][order] for h in range(horizon)])
            per_seed.append({"return": cols["true_return"][one][order],
                             "safe_set": sizes.mean(axis=0),
                             "lane": broken[:, 0].sum(axis=0),
                             "ahead": broken[:, 1].sum(axis=0),
                             "collisions": cols["env_collision"][one][order]})
        episodes = len(per_seed[0]["return"])
        tail = max(1, round(TAIL * episodes))
        tail_returns = [float(np.mean(s["return"][-tail:])) for s in per_seed]
        rows.append({"algorithm": algorithm, "tightening": t, "seeds": len(per_seed),
                     "episodes": episodes, "per_seed": per_seed,
                     "tail_return": float(np.mean(tail_returns)),
                     "tail_return_ci": statistics.bootstrap_ci(tail_returns),
                     "tail_safe_set": float(np.mean([s["safe_set"][-tail:].mean()
                                                     for s in per_seed])),
                     "lane": int(sum(s["lane"].sum() for s in per_seed)),
                     "ahead": int(sum(s["ahead"].sum() for s in per_seed)),
                     "seeds_breaking": sum(int(s["lane"].sum() + s["ahead"].sum() > 0)
                                           for s in per_seed),
                     "collisions": int(sum(s["collisions"].sum() for s in per_seed))})
    return rows


def _select(rows: list[dict[str, Any]]) -> dict[str, Any] | None:
    """Step 4: the smallest tightening at which NCS-LSVI breaks no lane bound."""
    ncs = sorted((r for r in rows if r["algorithm"] == "ncs-lsvi"),
                 key=lambda r: r["tightening"])
    return next((r for r in ncs if r["lane"] + r["ahead"] == 0), None)


def _figure(rows: list[dict[str, Any]], fig_dir: Path) -> Path:
    """Return per episode, cumulative lane breaks and the size of the estimated safe set,
    each the mean over seeds (the safe baseline dotted under NCS-LSVI where they agree)."""
    fig = new_figure(FULL_WIDTH_IN, 2.7)
    axes = fig.subplots(1, 3)
    styles = {"lsvi-ucb": ("LSVI-UCB (unconstrained)", "tab:red", "-"),
              "safe-baseline": ("safe baseline (a0)", "0.3", ":")}
    ncs_colours = iter(("tab:blue", "tab:cyan", "tab:purple", "tab:green"))
    handles = []
    for r in rows:
        label, colour, ls = styles.get(r["algorithm"]) or (
            f"NCS-LSVI, tightening {r['tightening']:.2f} m", next(ncs_colours), "-")
        kw = {"color": colour, "ls": ls, "lw": 1.6 if ls == ":" else 1.0}
        returns = np.mean([s["return"] for s in r["per_seed"]], axis=0)
        window = max(1, len(returns) // 15)
        smooth = np.convolve(returns, np.ones(window) / window, mode="valid")
        (line,) = axes[0].plot(np.arange(window, len(returns) + 1), smooth, label=label, **kw)
        handles.append(line)
        breaks = np.mean([np.cumsum(s["lane"] + s["ahead"]) for s in r["per_seed"]], axis=0)
        axes[1].plot(np.arange(1, len(breaks) + 1), breaks, **kw)
        sizes = np.mean([s["safe_set"] for s in r["per_seed"]], axis=0)
        axes[2].plot(np.arange(1, len(sizes) + 1), sizes, **kw)
    axes[0].set(xlabel="episode", ylabel="return per episode\n(moving mean)")
    axes[1].set(xlabel="episode", ylabel="cumulative lane breaks\n(steps)")
    axes[1].set_yscale("symlog", linthresh=1)
    axes[2].set(xlabel="episode", ylabel="estimated safe set\n(candidates, mean over steps)")
    axes[2].set_yscale("symlog", linthresh=1)
    fig.legend(handles=handles, loc="outside upper center", ncols=len(handles), fontsize=7,
               frameon=False)
    png, _ = save(fig, fig_dir, "highway")
    return png


def write_study(out: str | Path) -> Path:
    """``study.md`` and ``figures/highway.png`` from a finished results directory."""
    env = make(ENV).unwrapped  # the untightened problem: horizon, step, tolerance
    out = Path(out)
    protocol = json.loads((out / "protocol.json").read_text())
    rows = _groups(out / RESULTS)
    png = _figure(rows, out / "figures")
    chosen = _select(rows)
    baseline = next((r for r in rows if r["algorithm"] == "safe-baseline"), None)
    loose = next((r for r in rows if r["algorithm"] == "ncs-lsvi" and r["tightening"] == 0),
                 None)
    res = protocol["residuals_m"]
    lines = ["# HighwayMerge-v0: NCS-LSVI, LSVI-UCB and the safe baseline", "",
             f"{rows[0]['seeds']} seeds, {rows[0]['episodes']} episodes each (H = "
             f"{env.horizon} steps of {1 / env.policy_frequency:g} s). "
             f"Measured misspecification (check_env, before any run): the largest residual "
             f"of the linear fit is {res['lane']:.3f} m for the lane offset and "
             f"{res['lane-ahead']:.3f} m for the offset ahead; tightening grid "
             f"{protocol['tightening_grid']} m. Lane breaks are counted against the true "
             f"tolerance ({env.lane_tolerance:g} m), whatever the tightening.",
             "", "| algorithm | tightening (m) | return, last 20% [95% CI] | steps out of lane "
             "| steps with the offset ahead out | seeds breaking a bound | collisions "
             "| estimated safe set, last 20% (candidates) |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lo, hi = r["tail_return_ci"]
        lines.append(f"| {r['algorithm']} | {r['tightening']:.2f} | {r['tail_return']:.2f} "
                     f"[{lo:.2f}, {hi:.2f}] | {r['lane']} | {r['ahead']} | "
                     f"{r['seeds_breaking']}/{r['seeds']} | {r['collisions']} | "
                     f"{r['tail_safe_set']:.2f} |")
    lines.append("")
    ran = {r["tightening"] for r in rows if r["algorithm"] == "ncs-lsvi"}
    skipped = [t for t in protocol["tightening_grid"] if t not in ran]
    if chosen is None:
        lines.append("**No tightening of the grid brings NCS-LSVI's lane breaks to 0.**")
    else:
        price = [f"{chosen['tail_return'] - ref['tail_return']:+.2f} against {name}"
                 for name, ref in (("the untightened NCS-LSVI", loose),
                                   ("the safe baseline", baseline)) if ref is not None]
        lines.append(f"**Selected by the rule: tightening {chosen['tightening']:.2f} m**, the "
                     f"smallest of the grid with no lane break on any seed; its return over "
                     f"the last 20% of the episodes: {'; '.join(price)}.")
    if skipped:
        lines.append(f"Not run, the sequential rule having stopped: tightenings {skipped} m.")
    converged = protocol.get("converged")
    if converged:
        lines += ["", "The safe set NCS-LSVI converges to (step 5: the linear fit made at "
                  f"the states of safe play in the scenes of seed {CONVERGED_SEEDS[0]}, one "
                  f"fit per step h as NCS-LSVI's, "
                  f"evaluated at {converged[0]['candidates']} candidates of the states of "
                  f"seed {CONVERGED_SEEDS[1]} (crashed states left out), "
                  f"{converged[0]['truly_safe']} of them truly within the lane bounds; "
                  f"collisions are not a constraint):", "",
                  "| tightening (m) | admitted | falsely admitted (truly breaking a lane bound) |",
                  "|---:|---:|---:|"]
        lines += [f"| {r['tightening']:.2f} | {r['admitted']} | {r['false_admissions']} |"
                  for r in converged]
        first = next((r for r in converged if r["false_admissions"] == 0), None)
        lines += ["", "**No tightening of the grid removes every false admission.**"
                  if first is None else
                  f"**Tightening {first['tightening']:.2f} m** is the smallest with no false "
                  f"admission; it admits {first['admitted']} candidates against "
                  f"{converged[0]['admitted']} untightened "
                  f"({100 * (first['admitted'] / converged[0]['admitted'] - 1):+.0f}%)."]
    lines += ["", f"![highway]({png.relative_to(out)})", ""]
    return write_page(out / "study.md", lines)


def main(argv: list[str] | None = None) -> None:
    args = study_parser("python -m safelsvi.studies.highway", __doc__,
                        f"{QUICK_SEEDS} seeds, {QUICK_EPISODES} episodes",
                        f"the first N evaluation seeds (default {SEEDS})").parse_args(argv)
    episodes = args.episodes or (QUICK_EPISODES if args.quick else EPISODES)
    n_seeds = args.seeds or (QUICK_SEEDS if args.quick else SEEDS)
    args.out.mkdir(parents=True, exist_ok=True)
    protocol_path = args.out / "protocol.json"
    if protocol_path.exists():  # a resume: the grid was fixed by the first invocation
        protocol = json.loads(protocol_path.read_text())
    else:
        residuals = measure_misspecification()
        protocol = {"residuals_m": residuals, "tightening_grid": tightening_grid(residuals),
                    "episodes": episodes, "seeds": list(EVALUATION_SEEDS[:n_seeds]),
                    "k_prime": QUICK_K_PRIME if args.quick else K_PRIME,
                    "schedule": SCHEDULE,
                    "rule": "the smallest tightening of the grid at which NCS-LSVI breaks no "
                            "lane bound (against the true tolerance) on any seed"}
        protocol_path.write_text(json.dumps(protocol, indent=2) + "\n")
    episodes, seeds = protocol["episodes"], tuple(protocol["seeds"])
    results = args.out / RESULTS
    run_experiment(reference_spec(episodes, seeds), results / "reference",
                   backend=args.backend, workers=args.workers)
    for t in protocol["tightening_grid"]:  # the sequential rule (step 4)
        sub = results / f"ncs-lsvi-tightening-{t:.2f}"
        run_experiment(ncs_spec(t, episodes, seeds, protocol["k_prime"]), sub,
                       backend=args.backend, workers=args.workers)
        row = _groups_of(sub)[0]
        if row["lane"] + row["ahead"] == 0:
            break
    if "converged" not in protocol:  # step 5, once
        protocol["converged"] = converged_safe_set(
            protocol["tightening_grid"],
            episodes=QUICK_CONVERGED_EPISODES if args.quick else CONVERGED_EPISODES)
        protocol_path.write_text(json.dumps(protocol, indent=2) + "\n")
    print(write_study(args.out))


if __name__ == "__main__":
    main()
