"""Items 1 and 2a: ns per (stored transition, candidate) pair of one backward induction.

How the data is made: a phase-1 NCS-LSVI agent (``k_prime`` larger than the episodes it
plays) explores the environment, and its ``_store`` calls -- ``(h, candidates, action,
reward, observed cost, next-state candidates)``, exactly what Algorithm 1 keeps -- are
recorded instead of stored.  Every agent under test is then filled by replaying the same
recorded calls into its own ``_store``; so NCS-LSVI, LSVI-UCB and the plain reference all
see the same transitions.

What is timed: ``agent._plan()`` only (lines 9-11 of Algorithm 1 over h = H..1), in the
every-episode regime.  After filling k episodes, one un-timed ``_plan()`` makes the
per-pair cache exact (its time is reported as ``exact_ns_per_pair``), one more (after one
new episode) warms the Woodbury path; then each of ``reps`` timed calls is preceded by
storing one more episode, so each timed call brings the cached quadratic forms up to date
with one new sample per step (the Woodbury path, j = 1).  The exact recomputation that the
agent does every ``EXACT_EVERY`` syncs is reported separately and folded into
``amortized_ns_per_pair``.

pairs = sum over h < H-1 of (rows stored at step h) * n_max_h, where n_max_h is the number of
candidate columns of step h's stored next states (the candidates plus a0, padded to the
largest candidate set): the pairs the kernel actually evaluates.
"""

from __future__ import annotations

import gc
import math
import time
import warnings
from typing import Any

import numpy as np

from benchmarks import reference

__all__ = ["collect", "fill", "pairs_of", "run_plan_task"]


def collect(env_id: str, env_kwargs: dict[str, Any], n_episodes: int, seed: int = 0):
    """(env, s1, episodes): the recorded ``_store`` calls of ``n_episodes`` phase-1 episodes."""
    from safelsvi.agents import make_agent
    from safelsvi.envs import make

    env = make(env_id, **env_kwargs)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        filler = make_agent(env, "ncs-lsvi", episodes=n_episodes + 1,
                            k_prime=n_episodes + 1, rng=np.random.default_rng(seed))
    log: list[tuple] = []
    # record instead of storing: (h, cands, a, r, cost, nxt); phase 1 chooses no index
    filler._store = lambda *call: log.append(call[:6])
    s1, _ = env.reset(seed=seed)
    for _ in range(n_episodes):
        filler.run_episode(env)
    H = filler.H
    episodes = [log[i * H:(i + 1) * H] for i in range(n_episodes)]
    return env, s1, episodes


def new_agent(env: Any, algorithm: str, s1: Any, episodes: int) -> Any:
    from safelsvi.agents import make_agent

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        kwargs = {"k_prime": 0} if algorithm == "ncs-lsvi" else {}
        agent = make_agent(env, algorithm, episodes=episodes, **kwargs)
        agent._resolve(s1)
    return agent


def fill(agent: Any, episodes: list, start: int, stop: int) -> None:
    """Replay recorded episodes [start, stop) into the agent's store path."""
    for episode in episodes[start:stop]:
        for call in episode:
            agent._store(*call)


def pairs_of(agent: Any) -> int:
    """sum over h < H-1 of rows(h) * n_max(h): the pairs one backward induction evaluates."""
    return int(sum(agent.steps[h].phi.n * agent.steps[h].n_max for h in range(agent.H - 1)))


def _timed_plan(agent: Any) -> float:
    gc.collect()
    gc.disable()
    try:
        start = time.perf_counter()
        agent._plan()
        return time.perf_counter() - start
    finally:
        gc.enable()


def time_plan(agent: Any, episodes: list, k: int, reps: int) -> dict[str, Any]:
    """Fill k episodes, then the every-episode timing protocol (module docstring)."""
    from safelsvi.agents.storage import EXACT_EVERY

    fill(agent, episodes, 0, k)
    pairs0 = pairs_of(agent)
    exact = _timed_plan(agent) / pairs0  # empty cache: exact forms for every pair
    n = k
    fill(agent, episodes, n, n + 1)
    n += 1
    agent._plan()  # warm the Woodbury path
    per_pair, exact_calls = [], 0
    for _ in range(reps):
        fill(agent, episodes, n, n + 1)
        n += 1
        dt = _timed_plan(agent)
        if agent.steps[0].cache.syncs == 0:  # this call was an exact recomputation
            exact_calls += 1
        per_pair.append(dt / pairs_of(agent))
    med = float(np.median(per_pair)) * 1e9
    exact_ns = exact * 1e9
    return {
        "k": k, "rows_at_last_timed_call": n, "pairs": pairs_of(agent),
        "n_candidates": int(agent.steps[0].n_max), "reps": reps,
        "ns_per_pair": med,
        "ns_per_pair_min": float(np.min(per_pair)) * 1e9,
        "ns_per_pair_all": [round(v * 1e9, 3) for v in per_pair],
        "exact_ns_per_pair": exact_ns,
        "amortized_ns_per_pair": (exact_ns + EXACT_EVERY * med) / (EXACT_EVERY + 1),
        "timed_calls_that_were_exact": exact_calls,
        "plan_ms": med * pairs_of(agent) / 1e6,
    }


def reference_run(agent: Any, env: Any, episodes: list, n: int) -> dict[str, Any]:
    """Time the plain reference on the agent's current data (its first n episodes)."""
    steps = reference.stored_steps(env.unwrapped, episodes[:n], agent.H)
    beta_2 = [agent._beta_2(h) for h in range(agent.H)]
    pairs = pairs_of(agent)
    gc.collect()
    start = time.perf_counter()
    w_ref = reference.plan(steps, agent._lam, agent.beta_1, beta_2,
                           float(getattr(agent, "_nu_eff", agent.nu)), agent.safe)
    seconds = time.perf_counter() - start
    diff = max(float(np.max(np.abs(w_ref[h] - agent._w[h]))) for h in range(agent.H))
    scale = max(float(np.max(np.abs(agent._w[h]))) for h in range(agent.H))
    return {"rows": n, "pairs": pairs, "seconds": seconds, "ns_per_pair": seconds / pairs * 1e9,
            "max_abs_w_difference": diff, "max_abs_w": scale,
            "share_of_next_values_capped_at_H": _capped_share(agent),
            "max_relative_cached_norm_error": cached_norm_error(agent)}


def _capped_share(agent: Any) -> float:
    """Share of stored next states whose V = min(max Q, H) is H (then w does not see Q)."""
    from safelsvi import kernels

    capped, total = 0, 0
    for h in range(agent.H - 1):
        data, nxt = agent.steps[h], agent.steps[h + 1]
        g = nxt.g_reg
        v = kernels.next_state_values(
            data.next_phi.view, data.next_valid.view, data.next_upper.view,
            data.next_lower.view, data.qq.view.copy(), data.qg.view.copy(), agent._w[h + 1],
            g.estimate(), np.zeros((agent.d, 0)), np.zeros((0, 0)), np.zeros((agent.d, 0)),
            np.zeros((0, 0)), agent.beta_1, agent._beta_2(h + 1), agent.nu, agent.H, agent.safe)
        capped += int(np.sum(v >= agent.H))
        total += v.size
    return capped / max(total, 1)


def cached_norm_error(agent: Any, sample: int = 64) -> float:
    """Largest relative error of the agent's cached per-pair quadratic forms (maintained by
    Woodbury updates) against x^T Lambda^-1 x computed directly, on a sample of rows.

    The check that matters when V is capped at H: the per-pair work itself agrees.
    """
    worst = 0.0
    for h in range(agent.H - 1):
        data, nxt = agent.steps[h], agent.steps[h + 1]
        rows = np.unique(np.linspace(0, data.phi.n - 1, min(sample, data.phi.n)).astype(int))
        phi = data.next_phi.view[rows]  # (r, d, n)
        valid = data.next_valid.view[rows]
        forms = [(data.qq.view[rows], phi, nxt.q_reg.inverse)]
        if agent.safe:
            forms.append((data.qg.view[rows], phi - phi[:, :, :1], nxt.g_reg.inverse))
        for cached, x, inv in forms:
            direct = np.einsum("rdn,de,ren->rn", x, inv, x)
            err = np.abs(cached - direct)[valid] / max(float(np.max(np.abs(direct))), 1e-300)
            worst = max(worst, float(np.max(err)))
    return worst


def run_plan_task(task: dict[str, Any]) -> dict[str, Any]:
    """One environment configuration, one kernel, both algorithms, every k."""
    from safelsvi import kernels

    ks, reps = list(task["ks"]), int(task["reps"])
    ref_ks = set(task.get("reference_ks", []))
    n_needed = max(ks) + reps + 2
    start = time.perf_counter()
    env, s1, episodes = collect(task["env"], task["env_kwargs"], n_needed, seed=0)
    collect_s = time.perf_counter() - start
    warm = new_agent(env, task["algorithms"][0], s1, n_needed)  # load/compile the kernel
    fill(warm, episodes, 0, 3)
    warm._plan()
    fill(warm, episodes, 3, 4)
    warm._plan()
    del warm
    out: dict[str, Any] = {"env": task["env"], "env_kwargs": task["env_kwargs"],
                           "kernel": kernels.KERNEL, "collect_seconds": collect_s,
                           "d": int(env.unwrapped.feature_dim), "results": []}
    for algorithm in task["algorithms"]:
        for k in ks:
            agent = new_agent(env, algorithm, s1, n_needed)
            row = {"algorithm": algorithm, **time_plan(agent, episodes, k, reps)}
            if k in ref_ks:
                ref = reference_run(agent, env, episodes, row["rows_at_last_timed_call"])
                # ours in the same process: the median of the timed calls (the reference
                # ran on the data of the last one, which had at most reps + 1 more rows)
                ref["ours_ns_per_pair"] = row["ns_per_pair"]
                ref["ours_ns_per_pair_last_call"] = row["ns_per_pair_all"][-1]
                ref["speedup"] = ref["ns_per_pair"] / row["ns_per_pair"]
                row["reference"] = ref
            out["results"].append(row)
            del agent
            gc.collect()
    return out


def bandwidth(n_bytes: int, reps: int = 7) -> dict[str, Any]:
    """Single-thread read bandwidth: a NumPy sum over an array of ``n_bytes`` (float64)."""
    a = np.ones(n_bytes // 8)
    a.sum()
    times = []
    for _ in range(reps):
        start = time.perf_counter()
        a.sum()
        times.append(time.perf_counter() - start)
    med = float(np.median(times))
    return {"array_bytes": int(a.nbytes), "reps": reps, "median_seconds": med,
            "read_gb_per_s": a.nbytes / med / 1e9,
            "best_read_gb_per_s": a.nbytes / min(times) / 1e9}


def floor_bytes_per_pair(d: int, safe: bool) -> int:
    """Bytes one pair must move at minimum: its stored candidate feature (d doubles) and its
    cached quadratic forms read and written (2 forms for NCS-LSVI, 1 for LSVI-UCB)."""
    forms = 2 if safe else 1
    return 8 * d + 2 * 8 * forms


def floor_ns_per_pair(d: int, safe: bool, gb_per_s: float) -> float:
    return floor_bytes_per_pair(d, safe) / gb_per_s  # bytes / (bytes per ns)


def fit_power(xs, ys) -> float:
    """Exponent b of y = a x^b by least squares in log-log."""
    return float(np.polyfit(np.log(np.asarray(xs, float)), np.log(np.asarray(ys, float)), 1)[0])


def finite_positive(value: Any) -> bool:
    return isinstance(value, (int, float)) and math.isfinite(value) and value > 0
