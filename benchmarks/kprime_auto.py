"""``python -m benchmarks.kprime_auto``: k_prime="auto" beside fixed K' in {1, 300, 2000}.

On Merge-v0, MergeStarConvex-v0 and LinearMDP-v0 (geometry="local-point"), each setting
runs K' pure-exploration episodes followed by ``--phase2`` phase-2 episodes (the
reproduction's reading of the paper's "K' then K"), for ``--seeds`` seeds 0..n-1
(``safelsvi.agents.spawn_streams(seed)``, as ``safelsvi.train`` does), with the
``guaranteed`` radii of the paper reproduction (log-determinant beta_2 at guarantee level,
lambda = 0.05, beta_1 scaled by 0.01, which touches regret only) and the 2^k update
schedule.  It writes, under ``--out`` (default ``benchmarks/results``):

* ``kprime_auto.md``: per environment and setting, the K' used (for auto: its distribution
  over seeds and why phase 1 ended), total regret including phase 1, phase-2 regret,
  violations, the estimated safe set at s1 when phase 2 starts, and the certificate
  against its threshold at that moment; then where the certificate would cross.
* ``kprime_auto.png``: the certificate (the largest over the steps h, the one that decides)
  over the phase-1 episodes of the auto runs, median and 10-90% band over seeds, against
  its threshold iota / 4.
* ``kprime_auto.json``: the per-run numbers behind the table (without the curves).
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import os
import platform
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

ENVS = (("Merge-v0", {}), ("MergeStarConvex-v0", {}),
        ("LinearMDP-v0", {"geometry": "local-point"}))
SETTINGS = ("auto", 1, 300, 2000)
#: the ``guaranteed`` radii of safelsvi.studies.paper (beta_2 never scaled), with the
#: practical preset's nu (the default of every problem when the table was measured)
RADII = {"preset": "practical", "beta_2_form": "logdet", "lam": 0.05, "beta_1_scale": 0.01,
         "beta_2_scale": 1.0, "update_schedule": "doubling"}


def run_one(task: dict[str, Any]) -> dict[str, Any]:
    """One run: play K' (or auto) then ``phase2`` episodes; the numbers of the table."""
    from safelsvi import theory
    from safelsvi.agents import make_agent, safe_set_snapshot, spawn_streams
    from safelsvi.envs import make

    env = make(task["env"], **task["env_kwargs"])
    env_seed, rng = spawn_streams(task["seed"])
    hyper = {**RADII, "k_prime": task["k_prime"], **({"k_prime_cap": task["cap"]}
                                                      if task["k_prime"] == "auto" else
                                                      {"record_certificate": True})}
    cap = task["cap"] if task["k_prime"] == "auto" else task["k_prime"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a GuaranteeWarning would void the study
        agent = make_agent(env, "ncs-lsvi", episodes=cap + task["phase2"], rng=rng, **hyper)
    env.reset(seed=env_seed)
    start = time.process_time()
    rows, snap = [], None
    while True:
        if snap is None and agent.k >= 1 and agent.k >= agent.k_prime:
            snap = safe_set_snapshot(agent, env)  # s1 when phase 2 starts
            end = agent.k
        if snap is not None and agent.k >= end + task["phase2"]:
            break
        rows.append(agent.run_episode(env))
    cfg = agent.resolved_config()
    regret = np.array([r["regret"] for r in rows])
    phase = np.array([r["phase"] for r in rows])
    cert = np.array([r["certificate"] for r in rows])
    # Theorem 5.4's K' for the same iota, eps and the beta_2 reached (largest over h)
    bound = theory.k_prime_lower_bound(agent.d, agent.H, agent.epsilon, agent.iota,
                                       max(cfg["beta_2_final"]), agent.config.delta,
                                       agent.config.lam)
    return {
        **{k: task[k] for k in ("env", "seed", "k_prime")},
        "phase1_end": cfg["phase1_end"], "phase1_end_reason": cfg["phase1_end_reason"],
        "episodes": len(rows),
        "total_regret": float(regret.sum()),
        "phase1_regret": float(regret[phase == 1].sum()),
        "phase2_regret": float(regret[phase == 2].sum()),
        "phase2_regret_per_episode": float(regret[phase == 2].mean()),
        "violations": int(sum(r["violations"] for r in rows)),
        "unsafe_in_safe_set": int(sum(r["unsafe_in_safe_set"] for r in rows)),
        "safe_set_s1": int(snap["estimated"].sum()),
        "truly_safe_s1": int((snap["truly_safe"] & ~snap["masked"]).sum()),
        "certificate_at_phase2": float(cert[end - 1].max()),
        "certificate_phase1": cert[:end].max(axis=1).tolist(),
        "threshold": float(cfg["certificate_threshold"]),
        "iota": float(cfg["iota"]), "tau": float(cfg["tau"]),
        "theorem_5_4_k_prime": int(bound),
        "cpu_s": time.process_time() - start,
    }


def _ci(values: np.ndarray, rng: np.random.Generator, n_boot: int = 2000) -> tuple[float, ...]:
    """Mean and its 95% percentile bootstrap interval over seeds."""
    means = rng.choice(values, size=(n_boot, len(values)), replace=True).mean(axis=1)
    return float(values.mean()), float(np.quantile(means, 0.025)), float(np.quantile(means, 0.975))


def _crossing(curve: np.ndarray, threshold: float) -> tuple[float, float]:
    """Log-log slope of the certificate over the second half of phase 1, and the episode at
    which that line reaches the threshold (an extrapolation, not a measurement)."""
    k = np.arange(1, len(curve) + 1)
    half = slice(len(curve) // 2, None)
    slope, icpt = np.polyfit(np.log(k[half]), np.log(curve[half]), 1)
    if slope >= 0:
        return float(slope), math.inf
    return float(slope), float(math.exp((math.log(threshold) - icpt) / slope))


def write_table(results: list[dict[str, Any]], meta: dict[str, Any], path: Path) -> None:
    rng = np.random.default_rng(meta["bootstrap_seed"])
    lines = [
        "# k_prime=\"auto\" beside fixed K'",
        "",
        f"Generated by `{meta['command']}` ({meta['seeds']} seeds 0..{meta['seeds'] - 1}, "
        f"{meta['phase2']} phase-2 episodes after phase 1, auto capped at "
        f"{meta['cap']}; radii: log-determinant beta_2 at guarantee level, lambda = 0.05, "
        f"beta_1 x 0.01, 2^k updates; iota = tau / 10, the default). "
        f"{meta['runs']} runs, {meta['cpu_s']:.0f} s of CPU, {meta['wall_s']:.0f} s wall on "
        f"{meta['workers']} workers, {meta['date']}.",
        "",
        "Regret: mean over seeds [95% bootstrap CI]. Total regret includes phase 1. "
        "Safe set at s1: candidates of the action grid in the estimated safe set A^k_1(s1) "
        "when phase 2 starts (median over seeds [min, max]), out of the truly safe ones. "
        "Certificate: max over h of beta_2 max_x ||x||_{(Lambda^gamma_h)^-1} at that moment "
        "(median), against the threshold iota / 4.",
        "",
    ]
    for env_id, _ in ENVS:
        rs = [r for r in results if r["env"] == env_id]
        if not rs:
            continue
        lines += [f"## {env_id}", "",
                  "| K' | phase 1 ended | total regret | phase-2 regret | phase-2 regret / "
                  "episode | violations | safe set at s1 (truly safe) | certificate / "
                  "threshold |",
                  "|---|---|---|---|---|---|---|---|"]
        for setting in dict.fromkeys(r["k_prime"] for r in rs):
            g = [r for r in rs if r["k_prime"] == setting]
            if not g:
                continue
            ends = np.array([r["phase1_end"] for r in g])
            reasons = sorted({r["phase1_end_reason"] for r in g})
            why = ", ".join(f"{sum(r['phase1_end_reason'] == x for r in g)} {x}" for x in reasons)
            kp = (f"auto: {int(np.median(ends))} [{ends.min()}, {ends.max()}]"
                  if setting == "auto" else str(setting))
            cells = []
            for key in ("total_regret", "phase2_regret", "phase2_regret_per_episode"):
                m, lo, hi = _ci(np.array([r[key] for r in g]), rng)
                cells.append(f"{m:.4g} [{lo:.4g}, {hi:.4g}]")
            sizes = np.array([r["safe_set_s1"] for r in g])
            truly = int(np.median([r["truly_safe_s1"] for r in g]))
            cert = float(np.median([r["certificate_at_phase2"] for r in g]))
            lines.append(
                f"| {kp} | {why} | {' | '.join(cells)} | "
                f"{sum(r['violations'] for r in g)} | {int(np.median(sizes))} "
                f"[{sizes.min()}, {sizes.max()}] ({truly}) | "
                f"{cert:.3g} / {g[0]['threshold']:.3g} |")
        lines.append("")
    lines += ["## Where the certificate would cross its threshold", "",
              "Log-log slope of the median certificate over the second half of the auto "
              "runs' phase 1, the episode at which that line would reach iota / 4 "
              "(an extrapolation, not a measurement), and Theorem 5.4's K' for the same "
              "iota, epsilon and beta_2 (`safelsvi.theory.k_prime_lower_bound`, median).", "",
              "| environment | tau | iota | threshold | certificate at the cap | slope | "
              "extrapolated crossing | Theorem 5.4's K' |", "|---|---|---|---|---|---|---|---|"]
    for env_id, _ in ENVS:
        g = [r for r in results if r["env"] == env_id and r["k_prime"] == "auto"]
        if not g:
            continue
        n = min(len(r["certificate_phase1"]) for r in g)
        curve = np.median(np.array([r["certificate_phase1"][:n] for r in g]), axis=0)
        slope, cross = _crossing(curve, g[0]["threshold"])
        bound = int(np.median([r["theorem_5_4_k_prime"] for r in g]))
        lines.append(f"| {env_id} | {g[0]['tau']:.4g} | {g[0]['iota']:.4g} | "
                     f"{g[0]['threshold']:.4g} | {curve[-1]:.4g} | {slope:.3f} | "
                     f"{cross:.3g} | {bound:.3g} |")
    lines.append("")
    path.write_text("\n".join(lines))


def write_plot(results: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(ENVS), figsize=(4.2 * len(ENVS), 3.4), sharey=False)
    for ax, (env_id, _) in zip(np.atleast_1d(axes), ENVS, strict=True):
        g = [r for r in results if r["env"] == env_id and r["k_prime"] == "auto"]
        if not g:
            continue
        n = min(len(r["certificate_phase1"]) for r in g)
        curves = np.array([r["certificate_phase1"][:n] for r in g])
        k = np.arange(1, n + 1)
        lo, med, hi = np.quantile(curves, [0.1, 0.5, 0.9], axis=0)
        ax.fill_between(k, lo, hi, alpha=0.3, label="10-90% over seeds")
        ax.plot(k, med, label="median certificate")
        ax.axhline(g[0]["threshold"], color="k", ls="--", label="threshold iota / 4")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_title(f"{env_id} ({len(g)} seeds)")
        ax.set_xlabel("phase-1 episode")
    np.atleast_1d(axes)[0].set_ylabel("max_h beta_2 max_x ||x||_(Lambda^gamma_h)^-1")
    np.atleast_1d(axes)[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.kprime_auto",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--phase2", type=int, default=500, help="phase-2 episodes per run")
    parser.add_argument("--cap", type=int, default=None,
                        help="k_prime_cap of the auto runs (default: the config's)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    parser.add_argument("--smoke", action="store_true",
                        help="2 seeds, K' in {auto capped at 20, 1, 10}, 10 phase-2 episodes")
    args = parser.parse_args(argv)
    from safelsvi.agents import NCSLSVIConfig

    cap = args.cap if args.cap is not None else NCSLSVIConfig().k_prime_cap
    settings: tuple[Any, ...] = SETTINGS
    if args.smoke:
        args.seeds, args.phase2, cap, settings = 2, 10, 20, ("auto", 1, 10)
    tasks = [{"env": e, "env_kwargs": kw, "k_prime": s, "seed": seed, "cap": cap,
              "phase2": args.phase2}
             for e, kw in ENVS for s in settings for seed in range(args.seeds)]
    os.environ.pop("SAFELSVI_DEBUG_SAFETY", None)
    wall = time.time()
    if args.workers > 1:
        with multiprocessing.get_context("fork").Pool(args.workers) as pool:
            results = pool.map(run_one, tasks, chunksize=1)
    else:
        results = [run_one(t) for t in tasks]
    command = "python -m benchmarks.kprime_auto" + (" --smoke" if args.smoke else "") + (
        f" --seeds {args.seeds} --phase2 {args.phase2}" if not args.smoke else "")
    meta = {"command": command, "seeds": args.seeds, "phase2": args.phase2, "cap": cap,
            "runs": len(results), "cpu_s": sum(r["cpu_s"] for r in results),
            "wall_s": time.time() - wall, "workers": args.workers, "bootstrap_seed": 0,
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "python": platform.python_version()}
    args.out.mkdir(parents=True, exist_ok=True)
    stem = "kprime_auto_smoke" if args.smoke else "kprime_auto"
    scalars = [{k: v for k, v in r.items() if k != "certificate_phase1"} for r in results]
    (args.out / f"{stem}.json").write_text(json.dumps({"meta": meta, "runs": scalars}, indent=0))
    write_table(results, meta, args.out / f"{stem}.md")
    write_plot(results, args.out / f"{stem}.png")
    print(f"wrote {args.out / stem}.md, .png, .json ({meta['cpu_s']:.0f} s CPU)")


if __name__ == "__main__":
    main()
