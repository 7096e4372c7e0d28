"""What runs inside each benchmark subprocess: ``python -m benchmarks.worker TASK OUT``.

TASK is a JSON file ``{"kind": ..., ...}``; the result is written to OUT as JSON.  One
configuration per process, so that peak memory (``ru_maxrss``) and the kernel choice
(``SAFELSVI_KERNEL``, read when :mod:`safelsvi.kernels` is imported) are per configuration.
"""

from __future__ import annotations

import gc
import json
import resource
import sys
import tempfile
import time
import tracemalloc
import warnings
from pathlib import Path
from typing import Any


def _maxrss_bytes() -> int:
    # Linux reports kilobytes (macOS bytes)
    scale = 1 if sys.platform == "darwin" else 1024
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * scale


def task_plan(task: dict[str, Any]) -> dict[str, Any]:
    from benchmarks.plan import run_plan_task

    out = run_plan_task(task)
    out["maxrss_bytes"] = _maxrss_bytes()
    return out


def task_bandwidth(task: dict[str, Any]) -> dict[str, Any]:
    from benchmarks.plan import bandwidth

    return bandwidth(int(task["bytes"]), int(task.get("reps", 7)))


def task_train(task: dict[str, Any]) -> dict[str, Any]:
    """Wall time and peak memory of one train() call (imports and env creation excluded)."""
    import numpy as np

    from safelsvi import kernels
    from safelsvi.agents import train
    from safelsvi.envs import make

    env = make(task["env"], **task.get("env_kwargs", {}))
    base = _maxrss_bytes()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        start = time.perf_counter()
        record = train(env, task["algorithm"], task["episodes"], seed=task.get("seed", 0),
                       **task.get("hyperparameters", {}))
        wall = time.perf_counter() - start
    peak = _maxrss_bytes()
    per_episode = np.asarray(record["wall_time_s"], dtype=float)
    phase = np.asarray(record["phase"])
    return {**{k: task[k] for k in ("env", "algorithm", "episodes")},
            "hyperparameters": task.get("hyperparameters", {}), "kernel": kernels.KERNEL,
            "wall_seconds": wall, "maxrss_bytes": peak, "maxrss_before_train_bytes": base,
            "maxrss_increase_bytes": peak - base,
            "phase1_seconds": float(per_episode[phase == 1].sum()),
            "phase2_seconds": float(per_episode[phase == 2].sum()),
            "stored_pairs_at_end": _stored_pairs(env, int(task["episodes"])),
            "total_violations": int(record.total_violations)}


def _stored_pairs(env: Any, episodes: int) -> int:
    """Pairs stored after ``episodes`` episodes: one row per episode at each h < H-1, times
    the candidate columns of the next state (its candidates plus a0)."""
    p = env.unwrapped
    s1 = p.start_state
    n_cols = len(getattr(p, "action_grid", p.candidate_actions(s1, 1))) + 1
    return int((p.horizon - 1) * episodes * n_cols)


def task_memory(task: dict[str, Any]) -> dict[str, Any]:
    """tracemalloc bytes held by an agent filled with K episodes, for several K.

    K are powers of two (>= 16), at which the agent's capacity-doubling buffers are exactly
    full, so the bytes are the bytes of the stored data (between powers of two the
    capacity is at most twice the rows stored).
    """
    import numpy as np

    from benchmarks.plan import collect, fill, new_agent, pairs_of

    ks = sorted(int(k) for k in task["ks"])
    points = []
    env, s1, episodes = collect(task["env"], task.get("env_kwargs", {}), max(ks), seed=0)
    warm = new_agent(env, task["algorithm"], s1, max(ks) + 1)  # one-time allocations
    fill(warm, episodes, 0, 4)
    warm._plan()
    fill(warm, episodes, 4, 5)
    warm._plan()
    del warm
    for k in ks:
        gc.collect()
        tracemalloc.start()
        before = tracemalloc.get_traced_memory()[0]
        agent = new_agent(env, task["algorithm"], s1, max(ks) + 1)
        fill(agent, episodes, 0, k)
        stored = tracemalloc.get_traced_memory()[0] - before
        tracemalloc.reset_peak()
        agent._plan()
        held, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        points.append({"episodes": k, "stored_pairs": pairs_of(agent),
                       "bytes_after_store": stored, "bytes_after_plan": held - before,
                       "peak_bytes_during_plan": peak - before})
        del agent
    x = np.array([p["stored_pairs"] for p in points], float)
    y = np.array([p["bytes_after_plan"] for p in points], float)
    slope, intercept = np.polyfit(x, y, 1)
    pred = slope * x + intercept
    r2 = 1.0 - float(np.sum((y - pred) ** 2) / np.sum((y - y.mean()) ** 2))
    return {"env": task["env"], "algorithm": task["algorithm"], "points": points,
            "bytes_per_stored_pair": float(slope), "intercept_bytes": float(intercept),
            "r2": r2, "max_relative_deviation": float(np.max(np.abs(y - pred) / y)),
            "log_log_exponent": float(np.polyfit(np.log(x), np.log(y), 1)[0])}


def task_throughput(task: dict[str, Any]) -> dict[str, Any]:
    """Wall time of run_experiment(spec) on one backend (each backend in its own process)."""
    import safelsvi.agents  # noqa: F401  (serial runs in this process: import outside timing)
    from safelsvi.running.runner import run_experiment
    from safelsvi.running.spec import ExperimentSpec, RunSpec

    runs = [RunSpec(task["env"], {}, task["algorithm"], dict(task["hyperparameters"]), seed,
                    int(task["episodes"])) for seed in range(int(task["runs"]))]
    spec = ExperimentSpec(f"benchmark-throughput-{task['backend']}", runs, root_seed=0)
    init = 0.0
    with tempfile.TemporaryDirectory(prefix="safelsvi-bench-") as tmp:
        start = time.perf_counter()
        if task["backend"] == "ray":  # start Ray here to time its start-up on its own
            import ray

            from safelsvi.running.backends import THREAD_ENV

            ray.init(num_cpus=task.get("workers") or 2, include_dashboard=False,
                     runtime_env={"env_vars": dict(THREAD_ENV)}, log_to_driver=False,
                     logging_level="ERROR")
            init = time.perf_counter() - start
        try:
            run_experiment(spec, Path(tmp) / "out", backend=task["backend"],
                           workers=task.get("workers"), quiet=True)
            wall = time.perf_counter() - start
        finally:
            if task["backend"] == "ray":
                ray.shutdown()
    runs = int(task["runs"])
    return {"backend": task["backend"], "workers": task.get("workers"), "runs": runs,
            "episodes": int(task["episodes"]), "wall_seconds": wall,
            "runs_per_minute": 60.0 * runs / wall, "startup_seconds": init,
            "runs_per_minute_after_startup": 60.0 * runs / (wall - init)}


TASKS = {"plan": task_plan, "bandwidth": task_bandwidth, "train": task_train,
         "memory": task_memory, "throughput": task_throughput}


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    task = json.loads(Path(argv[0]).read_text())
    result = TASKS[task["kind"]](task)
    Path(argv[1]).write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
