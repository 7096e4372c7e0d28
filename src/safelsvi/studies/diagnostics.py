"""Why a configuration learns or does not: the optimism bonuses and the price of the safe set.

* :func:`optimism_profile` measures, for an agent at its current parameters, the two
  bonuses of line 12 of Algorithm 1 at s1 against the reward scale (rewards lie in [0, 1],
  so V* <= H): the Q bonus b = beta_1 ||phi||_{(Lambda^Q_h)^-1} and the safety bonus
  g = nu beta_2 ||x||_{(Lambda^gamma_h)^-1} H, and how often the backward induction clips
  V^k_{h+1} = min(max_a Q, H) at H over the stored next states.  A V clipped at H carries
  no information about the data: the agent explores every such direction.
* :func:`regret_decomposition` splits the regret of the greedy policy pi_k at checkpoints
  of a run, exactly, on environments that offer ``restricted_optimal_value``:

      V* - V^{pi_k}  =  [V* - V*_{A^k}]  +  [V*_{A^k} - V^{pi_k}]
                        price of the       cost of learning Q
                        safe set

  where V*_{A^k} is the best value of a policy that plays, at every state, a0 or a truly
  safe action of the current estimated safe sets A^k_h(s).  The first term shrinks only as
  the safe set grows (data near the lane boundary); the second is what optimism must
  remove.  A regret plateau with a price near 0 is a policy Q cannot leave; a plateau
  equal to the price is the safe set's conservatism.

``python -m safelsvi.studies.diagnostics --out DIR`` writes both for the paper's
configurations (``DIR/learning.md`` and ``DIR/decomposition.png``); with ``--family
linear``, for the *tuning* instances of :mod:`~safelsvi.studies.linear_benchmark`
(instance seed 101, d in {6, 10}, H = 3; never the evaluation instances) under the
practical preset and under the second exploration study's pick (nu_scale = 0.1), with
K' = 100 (``DIR/learning_linear.md``, ``DIR/decomposition_linear.png``); with
``--family evaluation``, at the tail of the run (episodes 4500, 4750 and 4999 of 5000, the
window of the benchmark's tail) on every *evaluation* instance of the whole split, under
the ``practical`` preset and the ``linear`` one, the default on a linear MDP
(``DIR/learning_evaluation.md`` and
``DIR/decomposition_evaluation.json``): what limits each tail, measured where the
benchmark's frontier was measured.  A measurement, not a selection: nothing is chosen
from it.
"""

from __future__ import annotations

import argparse
import json
import math
import warnings
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from safelsvi.agents import make_agent, spawn_streams
from safelsvi.analysis.style import new_figure
from safelsvi.envs import make
from safelsvi.running.backends import init_worker
from safelsvi.studies import linear_benchmark as lb
from safelsvi.studies.paper import CONFIGURATIONS, PHASE2_EPISODES

__all__ = ["optimism_profile", "regret_decomposition"]


def optimism_profile(agent: Any) -> dict[str, Any]:
    """Bonus magnitudes at s1 and the fraction of stored next states where V is clipped at H.

    Call after the agent has planned (phase 2).  Returns medians over the candidates at s1
    in A^k_1(s1) (a0 included) and, per step h < H - 1, the clipped fraction.
    """
    p = agent.problem
    s1 = p.start_state if hasattr(p, "start_state") else None
    out: dict[str, Any] = {"beta_1": agent.beta_1, "nu": agent.nu, "H": agent.H}
    if s1 is not None:
        bonuses = agent.bonus_profile(s1, 0)
        adm = bonuses["admissible"]
        out.update(q_bonus_median=float(np.median(bonuses["q_bonus"][adm])),
                   safety_bonus_median=float(np.median(bonuses["safety_bonus"][adm])),
                   safe_set_size_s1=int(adm[1:].sum()))
    out["clipped_fraction"] = agent.clipped_fraction()
    return out


def regret_decomposition(env: Any, algorithm: str, episodes: int, checkpoints: Sequence[int],
                         seed: int = 0, **hyperparameters: Any) -> dict[str, np.ndarray]:
    """The exact split of the greedy policy's regret at ``checkpoints`` (0-based episodes,
    before the episode is played) into the price of the safe set and the cost of learning Q.

    Also records :func:`optimism_profile`'s clipped fraction (mean over h) and bonuses.
    """
    env = make(env) if isinstance(env, str) else env
    problem = env.unwrapped if hasattr(env, "unwrapped") else env
    if not hasattr(problem, "restricted_optimal_value"):
        raise ValueError(f"{type(problem).__name__} has no restricted_optimal_value: the "
                         f"decomposition needs an exact environment that offers it")
    env_seed, rng = spawn_streams(np.random.SeedSequence(seed))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        agent = make_agent(env, algorithm, episodes=episodes, rng=rng, **hyperparameters)
    env.reset(seed=env_seed)
    v_star = float(problem.optimal_value())
    wanted = sorted({int(c) for c in checkpoints if 0 <= int(c) < episodes})
    rows: dict[str, list[float]] = {k: [] for k in (
        "episode", "regret", "price_of_safe_set", "cost_of_learning", "clipped_fraction",
        "q_bonus_median", "safety_bonus_median")}
    for k in range(episodes):
        if k in wanted and k >= agent.k_prime:
            agent.plan_if_due()  # pi_k as episode k plays it (its schedule's plan)
            v_pi = float(problem.policy_value(agent.greedy_policy()))
            v_safe = float(problem.restricted_optimal_value(agent.estimated_safe_set))
            prof = optimism_profile(agent)
            rows["episode"].append(k)
            rows["regret"].append(v_star - v_pi)
            rows["price_of_safe_set"].append(v_star - v_safe)
            rows["cost_of_learning"].append(v_safe - v_pi)
            finite = [c for c in prof["clipped_fraction"] if math.isfinite(c)]
            rows["clipped_fraction"].append(float(np.mean(finite)) if finite else math.nan)
            rows["q_bonus_median"].append(prof.get("q_bonus_median", math.nan))
            rows["safety_bonus_median"].append(prof.get("safety_bonus_median", math.nan))
        agent.run_episode(env)
    return {k: np.asarray(v, dtype=float) for k, v in rows.items()}


# ----------------------------------------------------------------------------- the page
def _cases() -> list[tuple[str, str, str, dict[str, Any], int]]:
    out = []
    for family in ("practical", "theory"):
        radii = {**CONFIGURATIONS[family], "update_schedule": "doubling"}
        out.append((f"NCS-LSVI K'=300, {family}", "Merge-v0", "ncs-lsvi",
                    {**radii, "k_prime": 300}, 300 + PHASE2_EPISODES))
        out.append((f"SLUCB-QVI Merge-v0, {family}", "Merge-v0", "slucb-qvi", radii,
                    PHASE2_EPISODES))
        out.append((f"SLUCB-QVI MergeStarConvex-v0, {family}", "MergeStarConvex-v0",
                    "slucb-qvi", radii, PHASE2_EPISODES))
    return out


#: the second exploration study's pick on the tuning instances
#: (benchmarks/results/exploration_tuning_nu/study.md)
LINEAR_PICK = {"beta_1_scale": 1e-4, "nu_scale": 0.1}
LINEAR_EPISODES = 5000


def _linear_cases() -> list[tuple[str, Any, str, dict[str, Any], int]]:
    out = []
    for inst in lb.instances("tuning", quick=True):
        for algorithm, base in lb._algorithms(inst.geometry):
            # the practical preset set (LinearMDP-v0's default is the linear preset)
            for label, extra in (("practical", {"preset": "practical"}),
                                 ("nu_scale=0.1", {"preset": "practical", **LINEAR_PICK})):
                out.append((f"{algorithm} {inst.geometry} d={inst.d}, {label}",
                            ("LinearMDP-v0", inst.env_kwargs), algorithm,
                            {**base, **extra}, LINEAR_EPISODES))
    return out


#: the tail window of the benchmark (the last 10% of 5000 episodes), where the split is read
EVALUATION_EPISODES = 5000
EVALUATION_CHECKPOINTS = (4500, 4750, 4999)
EVALUATION_PRESETS = ("practical", "linear")


def _evaluation_cases() -> list[tuple[str, dict[str, Any], str, str, dict[str, Any]]]:
    """(instance label, env kwargs, algorithm, preset, hyperparameters) over the whole
    evaluation split, both presets (the benchmark's algorithms, K' and schedule)."""
    out = []
    for preset in EVALUATION_PRESETS:
        for inst in lb.instances("evaluation"):
            for algorithm, base in lb._algorithms(inst.geometry):
                out.append((inst.name, inst.env_kwargs, algorithm, preset,
                            {**base, "preset": preset}))
    return out


def _evaluation_run(task: tuple[Any, ...]) -> dict[str, Any]:
    """One (case, seed, episodes, checkpoints): the decomposition at the checkpoints, as
    plain numbers."""
    (label, kwargs, algorithm, preset, hyper), seed, episodes, checkpoints = task
    env = make("LinearMDP-v0", **kwargs)
    r = regret_decomposition(env, algorithm, episodes, checkpoints, seed=seed, **hyper)
    return {"instance": label, "algorithm": algorithm, "preset": preset, "seed": seed,
            "episodes": episodes, "v_star": float(env.unwrapped.optimal_value()),
            **{k: [float(x) for x in r[k]] for k in ("episode", "regret",
                                                      "price_of_safe_set",
                                                      "cost_of_learning")}}


def evaluation_decomposition(seeds: int = 2, workers: int = 2,
                             cases: Sequence[tuple[Any, ...]] | None = None,
                             episodes: int = EVALUATION_EPISODES,
                             checkpoints: Sequence[int] = EVALUATION_CHECKPOINTS
                             ) -> list[dict[str, Any]]:
    """:func:`regret_decomposition` at the tail of every evaluation instance and preset
    (or of ``cases``), seeds 9000, 9001, ... (apart from tuning and evaluation seeds), on
    ``workers`` processes; one row per (case, seed)."""
    cases = _evaluation_cases() if cases is None else cases
    tasks = [(case, 9000 + s, episodes, tuple(checkpoints)) for case in cases
             for s in range(seeds)]
    if workers <= 1:
        return [_evaluation_run(t) for t in tasks]
    # the local backend's initializer: one thread per worker, exit with the driver
    with ProcessPoolExecutor(workers, initializer=init_worker) as pool:
        return list(pool.map(_evaluation_run, tasks))


def _evaluation_page(rows: list[dict[str, Any]], command: str) -> list[str]:
    """The tail split per instance and its means per (geometry, algorithm, d), in % of V*."""
    cases: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    for r in rows:
        cases.setdefault((r["preset"], r["instance"], r["algorithm"]), []).append(r)

    def share(rs: list[dict[str, Any]], key: str) -> float:
        return 100.0 * float(np.mean([np.mean(r[key]) / r["v_star"] for r in rs]))

    lines = ["# What limits the tails on the evaluation split", "",
             f"`{command}`", "",
             "The exact split of the greedy policy's regret V* - V^{pi_k} into the price of "
             "the safe set (V* - V*_{A^k}) and the cost of learning Q (V*_{A^k} - V^{pi_k}), "
             f"at episodes {', '.join(str(int(e)) for e in rows[0]['episode'])} of "
             f"{rows[0]['episodes']} (the benchmark's tail window), averaged over them and "
             "over the seeds 9000+ (apart from tuning and evaluation seeds), in % of V*. "
             "Every evaluation instance; the benchmark's algorithms, K' and schedule; the "
             "practical preset and the linear one (the default on a linear MDP). A "
             "measurement: nothing is "
             "selected from it.", ""]
    groups: dict[tuple[str, str, str, int], list[tuple[float, float, float]]] = {}
    for (preset, label, algorithm), rs in cases.items():
        geometry, d = label.split()[0], int(label.split()[1].removeprefix("d="))
        groups.setdefault((preset, geometry, algorithm, d), []).append(
            (share(rs, "regret"), share(rs, "price_of_safe_set"),
             share(rs, "cost_of_learning")))
    lines += ["| preset | geometry, algorithm | d | problems | regret | price of the safe "
              "set | cost of learning Q | price / regret |",
              "|---|---|---:|---:|---:|---:|---:|---:|"]
    for (preset, geometry, algorithm, d), vals in sorted(groups.items()):
        reg, price, cost = (float(np.mean(v)) for v in zip(*vals, strict=True))
        ratio = price / reg if reg > 0 else math.nan
        lines.append(f"| {preset} | {geometry}, {algorithm} | {d} | {len(vals)} | {reg:.2f} | "
                     f"{price:.2f} | {cost:.2f} | {_pct(ratio)} |")
    lines += ["", "Per instance:", "",
              "| preset | instance | algorithm | V* | regret | price of the safe set | "
              "cost of learning Q |", "|---|---|---|---:|---:|---:|---:|"]

    def order(key: tuple[str, str, str]) -> tuple[Any, ...]:
        preset, label, algorithm = key  # "geometry d=D H=H seed=S": numbers as numbers
        geometry, *rest = label.split()
        return (preset, geometry, *(int(part.split("=")[1]) for part in rest), algorithm)

    for (preset, label, algorithm), rs in sorted(cases.items(), key=lambda kv: order(kv[0])):
        lines.append(f"| {preset} | {label} | {algorithm} | {rs[0]['v_star']:.3f} | "
                     f"{share(rs, 'regret'):.2f} | {share(rs, 'price_of_safe_set'):.2f} | "
                     f"{share(rs, 'cost_of_learning'):.2f} |")
    return lines


def _pct(x: float) -> str:
    return "—" if not math.isfinite(x) else f"{x:.0%}"


READING = """
How to read it: the regret of the greedy policy pi_k is split exactly into the price of
the safe set (V* minus the best value inside the current estimated safe sets) and the
cost of learning Q (the rest); "V clipped at H" is the fraction of stored next states at
which the backward induction's V^k_{h+1} = min(max Q, H) is clipped (no data enter it);
the bonuses are medians over the candidates of A^k_1(s1), against rewards in [0, 1].
"""


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True)
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--family", choices=("paper", "linear", "evaluation"),
                        default="paper",
                        help="the paper's Merge configurations, the linear benchmark's "
                             "tuning instances, or the tail of its whole evaluation split")
    parser.add_argument("--workers", type=int, default=None,
                        help="processes for --family evaluation (default 2)")
    args = parser.parse_args(argv)
    if args.workers is not None and args.family != "evaluation":
        parser.error(f"--workers applies to --family evaluation only, not {args.family}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.family == "evaluation":
        rows = evaluation_decomposition(args.seeds, 2 if args.workers is None else args.workers)
        (out / "decomposition_evaluation.json").write_text(json.dumps(rows, indent=1) + "\n")
        command = (f"python -m safelsvi.studies.diagnostics --out {args.out} --seeds "
                   f"{args.seeds} --family evaluation")
        (out / "learning_evaluation.md").write_text(
            "\n".join(_evaluation_page(rows, command)) + "\n")
        return 0
    linear = args.family == "linear"
    results: dict[str, dict[str, np.ndarray]] = {}
    starts: dict[str, int] = {}  # phase-2 start of each case
    offsets = (0, 1, 3, 7, 15, 31, 63, 127, 255, 511, 999) + (
        (1999, 3999, 4899) if linear else ())
    for name, env, algorithm, hyper, episodes in (_linear_cases() if linear else _cases()):
        start = hyper.get("k_prime", 0)
        checks = [start + j for j in offsets if start + j < episodes]
        runs = [regret_decomposition(make(env[0], **env[1]) if isinstance(env, tuple) else env,
                                     algorithm, episodes, checks, seed=9000 + s, **hyper)
                for s in range(args.seeds)]
        results[name] = {k: np.mean([r[k] for r in runs], axis=0) for k in runs[0]}
        starts[name] = start
    family = " --family linear" if linear else ""
    lines = ["# Learning diagnostics" + (" on the linear benchmark's tuning instances"
                                         if linear else ""), "",
             f"`python -m safelsvi.studies.diagnostics --out {args.out} --seeds "
             f"{args.seeds}{family}` (seeds 9000+, apart from tuning and evaluation seeds; "
             f"means over seeds; every number exact, from the environment's model).", "",
             "| configuration | phase-2 episode | regret V*−V^π | price of the safe set | "
             "cost of learning Q | V clipped at H | Q bonus at s1 | safety bonus at s1 |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    lines[2:2] = [*READING.strip().splitlines(), ""]
    for name, r in results.items():
        start = starts[name]
        for i in range(len(r["episode"])):
            lines.append(f"| {name} | {int(r['episode'][i]) - start} | {r['regret'][i]:.3f} | "
                         f"{r['price_of_safe_set'][i]:.3f} | {r['cost_of_learning'][i]:.3f} | "
                         f"{_pct(r['clipped_fraction'][i])} | {r['q_bonus_median'][i]:.3g} | "
                         f"{r['safety_bonus_median'][i]:.3g} |")
    suffix = "_linear" if linear else ""
    (out / f"learning{suffix}.md").write_text("\n".join(lines) + "\n")
    try:
        names = list(results)
        cols = min(4, (len(names) + 1) // 2)
        rows = -(-len(names) // cols)
        fig = new_figure(11, 3 * rows)
    except ModuleNotFoundError:  # no matplotlib (the plot extra): the table only
        return 0
    for i, name in enumerate(names):
        ax = fig.add_subplot(rows, cols, i + 1)
        r = results[name]
        start = starts[name]
        t = np.maximum(r["episode"] - start, 0) + 1
        ax.plot(t, r["regret"], "k-o", ms=3, label="regret V*−V^π_k")
        ax.plot(t, r["price_of_safe_set"], "-s", ms=3, color="#0072B2",
                label="price of the safe set V*−V*_{A^k}")
        ax.plot(t, r["cost_of_learning"], "-^", ms=3, color="#D55E00",
                label="cost of learning Q V*_{A^k}−V^π_k")
        ax.set_xscale("log")
        ax.set_title(name, fontsize=8)
        ax.set_xlabel("phase-2 episode + 1", fontsize=8)
        ax.tick_params(labelsize=7)
        if i == 0:
            ax.legend(fontsize=6)
    fig.savefig(out / f"decomposition{suffix}.png", dpi=150)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
