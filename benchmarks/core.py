"""The benchmark driver: sizes, one subprocess per configuration, tables, JSON, targets.

Every measurement runs in a fresh subprocess (``python -m benchmarks.worker``): the kernel
(``SAFELSVI_KERNEL``) is read when :mod:`safelsvi.kernels` is imported, and peak memory
(``ru_maxrss``) is per process.  The debug safety assertion (``SAFELSVI_DEBUG_SAFETY``) is
switched off in the workers.  The JSON is rewritten after every section, so a failure
late in the run keeps what was measured before it.
"""

from __future__ import annotations

import datetime
import itertools
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from benchmarks import peer_rlberry
from benchmarks.plan import (
    finite_positive,
    fit_power,
    floor_bytes_per_pair,
    floor_ns_per_pair,
)

ROOT = Path(__file__).resolve().parent.parent
SCHEDULES = ("every", "doubling", "det-doubling")
LINEAR_MDP = {"n_states": 20, "horizon": 3, "n_actions": 289, "seed": 0}

#: the sizes of a full run and of the smoke run (--smoke)
SIZES: dict[str, dict[str, Any]] = {
    "full": {
        "bandwidth_bytes": 1 << 30,
        "plan_envs": [("Merge-v0", {})] + [("LinearMDP-v0", {**LINEAR_MDP, "d": d})
                                           for d in (6, 16, 64)],
        "plan_ks": [100, 250, 500, 1000, 2000, 3000],
        "plan_reps": {"numba": 21, "numpy": 7},
        "reference_ks": [100, 250],
        "peer_envs": [{**LINEAR_MDP, "d": d} for d in (6, 16, 64)],
        "peer_ks": [50, 250], "peer_reps": 3,
        "k_primes": [1, 300, 2000], "phase2_episodes": 1000,
        "scaling_ks": [250, 500, 1000, 2000], "scaling_k_prime": 1,
        "memory": [("Merge-v0", {}), ("LinearMDP-v0", {**LINEAR_MDP, "d": 64})],
        "memory_ks": [256, 512, 1024, 2048, 4096],
        "throughput": {"runs": 8, "episodes": 300, "k_prime": 100},
        "backends": [("serial", None), ("local", 1), ("local", 2), ("ray", 2)],
        "create_peer_venv": True,
    },
    "smoke": {
        "bandwidth_bytes": 1 << 26,
        "plan_envs": [("Merge-v0", {}), ("LinearMDP-v0", {**LINEAR_MDP, "n_states": 5,
                                                          "n_actions": 20, "d": 6})],
        "plan_ks": [20, 40],
        "plan_reps": {"numba": 3, "numpy": 3},
        "reference_ks": [20],
        "peer_envs": [{**LINEAR_MDP, "n_states": 5, "n_actions": 20, "d": 6}],
        "peer_ks": [20], "peer_reps": 1,
        "k_primes": [2], "phase2_episodes": 10,
        "scaling_ks": [10, 20, 40], "scaling_k_prime": 1,
        "memory": [("Merge-v0", {})],
        "memory_ks": [16, 32, 64],
        "throughput": {"runs": 2, "episodes": 10, "k_prime": 5},
        "backends": [("serial", None), ("local", 1), ("local", 2), ("ray", 2)],
        "create_peer_venv": False,
    },
}


# ----------------------------------------------------------------------------- workers
def _worker_env(kernel: str | None = None) -> dict[str, str]:
    env = dict(os.environ)
    env.pop("SAFELSVI_DEBUG_SAFETY", None)
    env["PYTHONPATH"] = os.pathsep.join(
        [str(ROOT)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    if kernel is not None:
        env["SAFELSVI_KERNEL"] = kernel
    else:
        env.pop("SAFELSVI_KERNEL", None)
    return env


def run_worker(task: dict[str, Any], kernel: str | None = None, timeout: float = 7200
               ) -> dict[str, Any]:
    """Run one task in a fresh interpreter; its JSON result or ``{"error": ...}``."""
    with tempfile.TemporaryDirectory(prefix="safelsvi-bench-") as tmp:
        task_file, out_file = Path(tmp) / "task.json", Path(tmp) / "out.json"
        task_file.write_text(json.dumps(task))
        cmd = [sys.executable, "-m", "benchmarks.worker", str(task_file), str(out_file)]
        load_before = _loadavg()
        cpu_before = _children_cpu()
        start = time.perf_counter()
        try:
            proc = subprocess.run(cmd, cwd=str(ROOT), env=_worker_env(kernel),
                                  capture_output=True, text=True, timeout=timeout)
        except subprocess.TimeoutExpired:
            return {"error": f"timed out after {timeout} s", "task": task}
        wall = time.perf_counter() - start
        cpu = _children_cpu() - cpu_before
        if proc.returncode != 0 or not out_file.exists():
            tail = "\n".join(proc.stderr.strip().splitlines()[-12:])
            return {"error": f"worker exited {proc.returncode}: {tail}", "task": task}
        result = json.loads(out_file.read_text())
        # contention check: a single-threaded worker that had a core to itself has
        # cpu/wall close to 1; other processes on the machine show in the load average
        result["process"] = {"wall_seconds": wall, "cpu_seconds": cpu,
                             "cpu_over_wall": cpu / wall if wall > 0 else None,
                             "loadavg_1min_before": load_before,
                             "loadavg_1min_after": _loadavg()}
        return result


def _children_cpu() -> float:
    import resource

    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _loadavg() -> float | None:
    try:
        return os.getloadavg()[0]
    except (OSError, AttributeError):
        return None


def _log(text: str) -> None:
    print(text, flush=True)


# ----------------------------------------------------------------------------- machine
def machine_info() -> dict[str, Any]:
    import numpy as np

    info: dict[str, Any] = {"python": platform.python_version(), "numpy": np.__version__,
                            "platform": platform.platform(), "cpu_count": os.cpu_count()}
    try:
        import numba

        info["numba"] = numba.__version__
    except ImportError:
        info["numba"] = None
    try:
        import ray

        info["ray"] = ray.__version__
    except ImportError:
        info["ray"] = None
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=30).stdout
        for line in out.splitlines():
            key, _, value = line.partition(":")
            if key.strip() in ("Model name", "CPU(s)", "Thread(s) per core", "L2 cache",
                               "L3 cache", "Architecture"):
                info["lscpu " + key.strip()] = value.strip()
    except (OSError, subprocess.TimeoutExpired):
        pass
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                info["memory_bytes"] = int(line.split()[1]) * 1024
    except OSError:
        pass
    return info


# ----------------------------------------------------------------------------- sections
def section_plan(size: dict[str, Any]) -> list[dict[str, Any]]:
    import importlib.util

    out = []
    kernels = ("numba", "numpy") if importlib.util.find_spec("numba") else ("numpy",)
    for kernel in kernels:
        for env_id, kwargs in size["plan_envs"]:
            task = {"kind": "plan", "env": env_id, "env_kwargs": kwargs,
                    "ks": size["plan_ks"], "reps": size["plan_reps"][kernel],
                    "reference_ks": size["reference_ks"] if kernel == "numba" else [],
                    "algorithms": ["ncs-lsvi", "lsvi-ucb"]}
            _log(f"  plan: {env_id} {kwargs.get('d', '')} kernel={kernel}")
            out.append(run_worker(task, kernel=kernel))
    return out


def section_peer(size: dict[str, Any], venv: str | None, work: Path) -> dict[str, Any]:
    create = size["create_peer_venv"] or venv is not None
    if venv is None and not size["create_peer_venv"]:
        return {"status": "skipped", "reason": "smoke run without --rlberry-venv"}
    _log("  rlberry-scool: preparing its venv" + (f" {venv}" if venv else ""))
    v = peer_rlberry.ensure_venv(venv, create=create)
    if not v["ok"]:
        return {"status": "failed", "stage": "install", "error": v["error"],
                "venv": v.get("venv")}
    results = []
    for kwargs in size["peer_envs"]:
        d = kwargs["d"]
        npz = work / f"linear_mdp_d{d}.npz"
        sizes = peer_rlberry.export_mdp(kwargs, npz)
        _log(f"  rlberry-scool: LinearMDP-v0 d={d}")
        res = peer_rlberry.run_peer(v["python"], npz, size["peer_ks"], size["peer_reps"])
        results.append({"env_kwargs": kwargs, **sizes, **res})
    failed = [r for r in results if "error" in r]
    return {"status": "failed" if failed else "ok", "stage": "run" if failed else None,
            "venv": v["venv"], "python": v["python"], "version": v["version"],
            "venv_created_now": v.get("created", False), "runs": results}


def section_training(size: dict[str, Any]) -> list[dict[str, Any]]:
    out = []
    for k_prime in size["k_primes"]:
        for schedule in SCHEDULES:
            task = {"kind": "train", "env": "Merge-v0", "algorithm": "ncs-lsvi",
                    "episodes": k_prime + size["phase2_episodes"],
                    "hyperparameters": {"k_prime": k_prime, "update_schedule": schedule}}
            _log(f"  train: K'={k_prime} schedule={schedule}")
            out.append({"k_prime": k_prime, "schedule": schedule, **run_worker(task)})
    return out


def section_scaling(size: dict[str, Any]) -> dict[str, Any]:
    points = []
    for K in size["scaling_ks"]:
        task = {"kind": "train", "env": "Merge-v0", "algorithm": "ncs-lsvi", "episodes": K,
                "hyperparameters": {"k_prime": size["scaling_k_prime"],
                                    "update_schedule": "every"}}
        _log(f"  scaling: K={K}")
        points.append({"K": K, **run_worker(task)})
    good = [p for p in points if "error" not in p]
    out: dict[str, Any] = {"k_prime": size["scaling_k_prime"], "schedule": "every",
                           "points": points}
    if len(good) >= 2:
        xs = [p["K"] for p in good]
        out["wall_exponent"] = fit_power(xs, [p["wall_seconds"] for p in good])
        out["phase2_exponent"] = fit_power(xs, [p["phase2_seconds"] for p in good])
        out["local_exponents"] = [
            {"from_K": a["K"], "to_K": b["K"],
             "exponent": math.log(b["wall_seconds"] / a["wall_seconds"]) / math.log(
                 b["K"] / a["K"])} for a, b in itertools.pairwise(good)]
        out["maxrss_vs_stored_pairs_bytes_per_pair"] = _slope(
            [p["stored_pairs_at_end"] for p in good], [p["maxrss_bytes"] for p in good])
    return out


def _slope(xs, ys) -> float:
    import numpy as np

    return float(np.polyfit(np.asarray(xs, float), np.asarray(ys, float), 1)[0])


def section_memory(size: dict[str, Any]) -> list[dict[str, Any]]:
    out = []
    for env_id, kwargs in size["memory"]:
        task = {"kind": "memory", "env": env_id, "env_kwargs": kwargs,
                "algorithm": "ncs-lsvi", "ks": size["memory_ks"]}
        _log(f"  memory: {env_id} {kwargs.get('d', '')}")
        res = run_worker(task)
        res.setdefault("env_kwargs", kwargs)
        out.append(res)
    return out


def section_throughput(size: dict[str, Any]) -> dict[str, Any]:
    t = size["throughput"]
    rows = []
    for backend, workers in size["backends"]:
        task = {"kind": "throughput", "env": "Merge-v0", "algorithm": "ncs-lsvi",
                "hyperparameters": {"k_prime": t["k_prime"]}, "runs": t["runs"],
                "episodes": t["episodes"], "backend": backend, "workers": workers}
        _log(f"  throughput: {backend} workers={workers}")
        rows.append(run_worker(task))
    serial = next((r for r in rows if r.get("backend") == "serial" and "error" not in r), None)
    for r in rows:
        if serial is None or "error" in r:
            continue
        par = min(r["workers"] or 1, t["runs"])
        r["speedup_vs_serial"] = serial["wall_seconds"] / r["wall_seconds"]
        r["overhead_vs_serial_seconds"] = r["wall_seconds"] - serial["wall_seconds"] / par
        r["overhead_vs_serial_fraction"] = r["overhead_vs_serial_seconds"] / (
            serial["wall_seconds"] / par)
    return {**t, "algorithm": "ncs-lsvi", "env": "Merge-v0", "backends": rows}


# ----------------------------------------------------------------------------- derived
def _plan_rows(plan: list[dict[str, Any]], gbps: float) -> list[dict[str, Any]]:
    """Flatten the plan section into one row per (env, d, algorithm, kernel, k)."""
    rows = []
    for block in plan:
        if "error" in block:
            continue
        label = block["env"] if block["env"] == "Merge-v0" else f"LinearMDP d={block['d']}"
        for r in block["results"]:
            safe = r["algorithm"] != "lsvi-ucb"
            floor = floor_ns_per_pair(block["d"], safe, gbps)
            row = {"env": label, "d": block["d"], "algorithm": r["algorithm"],
                   "kernel": block["kernel"], "k": r["k"], "pairs": r["pairs"],
                   "n_candidates": r["n_candidates"], "ns_per_pair": r["ns_per_pair"],
                   "ns_per_pair_min": r["ns_per_pair_min"],
                   "exact_ns_per_pair": r["exact_ns_per_pair"],
                   "amortized_ns_per_pair": r["amortized_ns_per_pair"],
                   "floor_bytes_per_pair": floor_bytes_per_pair(block["d"], safe),
                   "floor_ns_per_pair": floor, "x_floor": r["ns_per_pair"] / floor,
                   "amortized_x_floor": r["amortized_ns_per_pair"] / floor}
            if "reference" in r:
                ref = r["reference"]
                row["reference"] = {**ref, "x_floor": ref["ns_per_pair"] / floor}
            rows.append(row)
    return rows


def _find(rows, **match) -> dict[str, Any] | None:
    for r in rows:
        if all(r.get(k) == v for k, v in match.items()):
            return r
    return None


def derive(results: dict[str, Any], size: dict[str, Any]) -> None:
    # the floor is a lower bound on time: use the best (highest) bandwidth measured
    gbps = results["bandwidth"].get("best_read_gb_per_s", float("nan"))
    rows = _plan_rows(results["plan"], gbps)
    results["plan_table"] = rows
    kmax = max(size["plan_ks"])
    ref_k = max(size["reference_ks"])

    # ours vs the plain reference, each from one process
    ratios = []
    for r in rows:
        if "reference" in r:
            ref = r["reference"]
            big = _find(rows, env=r["env"], algorithm=r["algorithm"], kernel="numba", k=kmax)
            ratios.append({"env": r["env"], "algorithm": r["algorithm"], "k": r["k"],
                           "reference_ns_per_pair": ref["ns_per_pair"],
                           "ours_ns_per_pair_same_data": ref["ours_ns_per_pair"],
                           "speedup_same_data": ref["ns_per_pair"] / ref["ours_ns_per_pair"],
                           "reference_x_floor": ref["ns_per_pair"] / r["floor_ns_per_pair"],
                           "speedup_vs_ours_at_kmax": (ref["ns_per_pair"] / big["ns_per_pair"]
                                                       if big else None),
                           "max_abs_w_difference": ref["max_abs_w_difference"],
                           "max_relative_cached_norm_error":
                               ref.get("max_relative_cached_norm_error"),
                           "share_of_next_values_capped_at_H":
                               ref.get("share_of_next_values_capped_at_H")})
    results["reference_ratios"] = ratios

    # ours vs rlberry-scool, from the same benchmark run
    peer = results["rlberry"]
    peer_ratios = []
    if peer.get("status") == "ok":
        for run in peer["runs"]:
            floor_lsvi = floor_ns_per_pair(run["d"], False, gbps)
            for pr in run["results"]:
                pr["x_floor_lsvi"] = pr["ns_per_pair"] / floor_lsvi
            label = f"LinearMDP d={run['d']}"
            for pr in run["results"]:
                entry = {"env": label, "d": run["d"], "k": pr["k"],
                         "rlberry_ns_per_pair": pr["ns_per_pair"],
                         "rlberry_x_floor": pr["x_floor_lsvi"]}
                for algorithm in ("lsvi-ucb", "ncs-lsvi"):
                    same = _find(rows, env=label, algorithm=algorithm, kernel="numba",
                                 k=pr["k"])
                    big = _find(rows, env=label, algorithm=algorithm, kernel="numba", k=kmax)
                    if same:
                        entry[f"speedup_{algorithm}_same_k"] = (
                            pr["ns_per_pair"] / same["ns_per_pair"])
                    if big:
                        entry[f"speedup_{algorithm}_at_kmax"] = (
                            pr["ns_per_pair"] / big["ns_per_pair"])
                peer_ratios.append(entry)
    results["rlberry_ratios"] = peer_ratios

    # targets of the issue
    targets = []
    merge = _find(rows, env="Merge-v0", algorithm="ncs-lsvi", kernel="numba", k=kmax)
    if merge:
        targets.append({"target": f"<= 10 ns/pair at k = {kmax} on Merge-v0 (NCS-LSVI)",
                        "measured": merge["ns_per_pair"], "unit": "ns/pair",
                        "met": merge["ns_per_pair"] <= 10.0,
                        "note": f"every-episode Woodbury path, median; amortized with the "
                                f"exact recomputation every 33 calls: "
                                f"{merge['amortized_ns_per_pair']:.2f} ns/pair"})
    ref = next((q for q in ratios if q["env"] == "Merge-v0" and q["algorithm"] == "ncs-lsvi"
                and q["k"] == ref_k), None)
    if ref:
        targets.append({"target": ">= 100x faster than the plain reference per pair",
                        "measured": ref["speedup_same_data"], "unit": "x",
                        "met": ref["speedup_same_data"] >= 100,
                        "note": f"Merge-v0 NCS-LSVI, same data, same process, k = {ref_k}; "
                                f"vs ours at k = {kmax}: {ref['speedup_vs_ours_at_kmax']:.0f}x"})
    peer_k = max(size["peer_ks"])
    same_k = [q for q in peer_ratios if q["k"] == peer_k and "speedup_lsvi-ucb_same_k" in q]
    if same_k:
        worst = min(same_k, key=lambda q: q["speedup_lsvi-ucb_same_k"])
        at_max = [q.get("speedup_lsvi-ucb_at_kmax") for q in same_k]
        targets.append({"target": ">= 200x faster than rlberry-scool per pair",
                        "measured": worst["speedup_lsvi-ucb_same_k"], "unit": "x",
                        "met": worst["speedup_lsvi-ucb_same_k"] >= 200,
                        "note": f"LSVI-UCB vs rlberry-scool's LSVIUCBAgent, worst over d, "
                                f"both at k = {peer_k}; per d at k = {peer_k}: " + ", ".join(
                                    f"d={q['d']}: {q['speedup_lsvi-ucb_same_k']:.0f}x"
                                    for q in same_k) + f"; ours at k = {kmax}: " + ", ".join(
                                    f"{v:.0f}x" for v in at_max if v)})
    elif peer.get("status") != "ok":
        targets.append({"target": ">= 200x faster than rlberry-scool per pair",
                        "measured": None, "met": None,
                        "note": f"rlberry-scool {peer.get('status')}: "
                                f"{peer.get('error') or peer.get('reason', '')}"[:500]})
    kp = max(size["k_primes"])
    for schedule, limit in (("every", 60.0), ("doubling", 5.0)):
        tr = next((t for t in results["training"] if t["k_prime"] == kp
                   and t["schedule"] == schedule and "error" not in t), None)
        if tr:
            targets.append({"target": f"K'={kp} then K={size['phase2_episodes']}, "
                                      f"schedule '{schedule}' under {limit:g} s",
                            "measured": tr["wall_seconds"], "unit": "s",
                            "met": tr["wall_seconds"] < limit})
    for mem in results["memory"]:
        if "error" in mem:
            continue
        linear = mem["r2"] > 0.999 and abs(mem["log_log_exponent"] - 1) < 0.05
        label = mem["env"] + (f" d={mem['env_kwargs']['d']}" if "d" in mem["env_kwargs"]
                              else "")
        targets.append({"target": f"memory linear in stored pairs ({label})",
                        "measured": mem["bytes_per_stored_pair"], "unit": "bytes/pair",
                        "met": linear,
                        "note": f"R^2 = {mem['r2']:.6f}, log-log exponent "
                                f"{mem['log_log_exponent']:.3f}"})
    results["targets"] = targets

    # contention: workers' cpu/wall and the load average around them
    procs = [b["process"] for b in results["plan"] if "process" in b]
    procs += [t["process"] for t in results["training"] if "process" in t]
    procs += [p["process"] for p in results["scaling"].get("points", []) if "process" in p]
    if procs:
        loads = [p[k] for p in procs for k in ("loadavg_1min_before", "loadavg_1min_after")
                 if p.get(k) is not None]
        results["contention"] = {
            "min_cpu_over_wall": min(p["cpu_over_wall"] for p in procs),
            "max_loadavg_1min": max(loads) if loads else None,
            "note": "single-threaded workers with a core to themselves show cpu/wall near "
                    "1; a 1-minute load average above 1 means other processes shared the "
                    "2 cores"}


# ----------------------------------------------------------------------------- printing
def _table(headers: list[str], rows: list[list[Any]]) -> str:
    def fmt(v: Any) -> str:
        if isinstance(v, float):
            if not math.isfinite(v):
                return str(v)
            return f"{v:,.0f}" if abs(v) >= 1000 else (f"{v:.1f}" if abs(v) >= 10 else
                                                       f"{v:.2f}")
        return "" if v is None else str(v)

    cells = [[fmt(v) for v in row] for row in rows]
    left = [bool(rows) and all(isinstance(row[i], str) or row[i] is None for row in rows)
            for i in range(len(headers))]
    widths = [max(len(h), *(len(c[i]) for c in cells)) if cells else len(h)
              for i, h in enumerate(headers)]
    line = "| " + " | ".join(h.ljust(w) for h, w in zip(headers, widths, strict=True)) + " |"
    sep = "|" + "|".join("-" * (w + 2) for w in widths) + "|"
    body = ["| " + " | ".join(c.ljust(w) if lf else c.rjust(w)
                              for c, w, lf in zip(row, widths, left, strict=True)) + " |"
            for row in cells]
    return "\n".join([line, sep, *body])


def _sci(v: Any) -> str:
    return "" if v is None else f"{v:.1e}"


def _pct(v: Any) -> str:
    return "" if v is None else f"{100 * v:.0f}%"


def report(results: dict[str, Any]) -> str:
    out = []
    bw = results["bandwidth"]
    out.append(f"read bandwidth: best {bw.get('best_read_gb_per_s', float('nan')):.2f} GB/s, "
               f"median {bw.get('read_gb_per_s', float('nan')):.2f} GB/s (NumPy sum over "
               f"{bw.get('array_bytes', 0) / 2**20:.0f} MiB, {bw.get('reps')} reps); the "
               f"floors use the best")
    rows = results.get("plan_table", [])
    out.append("\n1/5. ns per (stored transition, candidate) pair, one backward induction "
               "(_plan), every-episode updates")
    out.append(_table(["env", "algorithm", "kernel", "k", "pairs", "ns/pair", "min", "x floor",
                       "exact ns/pair", "amortized", "floor ns"],
                      [[r["env"], r["algorithm"], r["kernel"], r["k"], r["pairs"],
                        r["ns_per_pair"], r["ns_per_pair_min"], r["x_floor"],
                        r["exact_ns_per_pair"],
                        r["amortized_ns_per_pair"], r["floor_ns_per_pair"]] for r in rows]))
    out.append("\n2a. plain reference (same data, same process)")
    out.append(_table(["env", "algorithm", "k", "reference ns/pair", "x floor",
                       "ours ns/pair", "speedup", "vs ours at k max", "max abs w diff",
                       "norm rel err", "V capped"],
                      [[q["env"], q["algorithm"], q["k"], q["reference_ns_per_pair"],
                        q.get("reference_x_floor"), q["ours_ns_per_pair_same_data"],
                        q["speedup_same_data"], q["speedup_vs_ours_at_kmax"],
                        f"{q['max_abs_w_difference']:.1e}",
                        _sci(q.get("max_relative_cached_norm_error")),
                        _pct(q.get("share_of_next_values_capped_at_H"))]
                       for q in results.get("reference_ratios", [])]))
    peer = results["rlberry"]
    out.append(f"\n2b. rlberry-scool ({peer.get('status')}"
               + (f", {peer.get('version')}" if peer.get("version") else "") + ")")
    if peer.get("status") == "ok":
        out.append(_table(["env", "k", "rlberry ns/pair", "x floor", "LSVI-UCB speedup same k",
                           "LSVI-UCB speedup at k max", "NCS-LSVI speedup same k"],
                          [[q["env"], q["k"], q["rlberry_ns_per_pair"], q.get("rlberry_x_floor"),
                            q.get("speedup_lsvi-ucb_same_k"), q.get("speedup_lsvi-ucb_at_kmax"),
                            q.get("speedup_ncs-lsvi_same_k")]
                           for q in results.get("rlberry_ratios", [])]))
    else:
        out.append(str(peer.get("error") or peer.get("reason")))
    phase2 = results["meta"]["sizes"]["phase2_episodes"]
    out.append(f"\n3. training runs (Merge-v0, NCS-LSVI, K'+{phase2} episodes)")
    out.append(_table(["K'", "schedule", "episodes", "wall s", "phase 2 s", "maxrss MiB"],
                      [[t["k_prime"], t["schedule"], t.get("episodes"), t.get("wall_seconds"),
                        t.get("phase2_seconds"), (t.get("maxrss_bytes") or 0) / 2**20]
                       for t in results["training"]]))
    sc = results["scaling"]
    out.append(f"\n3. wall time vs K (K'={sc['k_prime']}, every-episode): exponent "
               f"{sc.get('wall_exponent', float('nan')):.2f} (phase 2 alone "
               f"{sc.get('phase2_exponent', float('nan')):.2f})")
    out.append(_table(["K", "wall s", "phase 2 s", "maxrss MiB"],
                      [[p["K"], p.get("wall_seconds"), p.get("phase2_seconds"),
                        (p.get("maxrss_bytes") or 0) / 2**20] for p in sc["points"]]))
    for mem in results["memory"]:
        if "error" in mem:
            out.append(f"memory: {mem['error']}")
            continue
        out.append(f"\n3. memory vs stored pairs, {mem['env']} {mem['env_kwargs'].get('d', '')}"
                   f": {mem['bytes_per_stored_pair']:.1f} bytes/pair, R^2 {mem['r2']:.6f}")
        out.append(_table(["episodes", "stored pairs", "bytes held", "bytes/pair",
                           "peak during plan"],
                          [[p["episodes"], p["stored_pairs"], p["bytes_after_plan"],
                            p["bytes_after_plan"] / p["stored_pairs"],
                            p["peak_bytes_during_plan"]] for p in mem["points"]]))
    tp = results["throughput"]
    out.append(f"\n4. throughput: {tp['runs']} runs x {tp['episodes']} episodes "
               f"(K'={tp['k_prime']})")
    out.append(_table(["backend", "workers", "wall s", "runs/min", "speedup", "overhead s",
                       "start-up s", "runs/min after start-up"],
                      [[r.get("backend"), r.get("workers"), r.get("wall_seconds"),
                        r.get("runs_per_minute"), r.get("speedup_vs_serial"),
                        r.get("overhead_vs_serial_seconds"), r.get("startup_seconds"),
                        r.get("runs_per_minute_after_startup")] for r in tp["backends"]]))
    c = results.get("contention")
    if c:
        out.append(f"\ncontention: min worker cpu/wall {c['min_cpu_over_wall']:.2f}, max "
                   f"1-min load average {c['max_loadavg_1min']}")
    out.append("\ntargets")
    out.append(_table(["target", "measured", "met", "note"],
                      [[t["target"], t["measured"], t["met"], t.get("note", "")]
                       for t in results["targets"]]))
    return "\n".join(out)


# ----------------------------------------------------------------------------- main
def run(smoke: bool, out: Path, rlberry_venv: str | None) -> dict[str, Any]:
    size = SIZES["smoke" if smoke else "full"]
    started = time.perf_counter()
    command = "python -m benchmarks" + (" --smoke" if smoke else "") + (
        f" --out {out}" if out else "") + (f" --rlberry-venv {rlberry_venv}"
                                           if rlberry_venv else "")
    results: dict[str, Any] = {
        "meta": {"command": command, "smoke": smoke,
                 "started_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(
                     timespec="seconds"),
                 "machine": machine_info(), "sizes": size},
        "bandwidth": {}, "plan": [], "rlberry": {}, "training": [], "scaling": {},
        "memory": [], "throughput": {}, "targets": []}
    out.parent.mkdir(parents=True, exist_ok=True)

    def save() -> None:
        out.write_text(json.dumps(results, indent=1, default=str))

    with tempfile.TemporaryDirectory(prefix="safelsvi-bench-") as tmp:
        _log("5. read bandwidth")
        results["bandwidth"] = run_worker({"kind": "bandwidth", "reps": 11,
                                           "bytes": size["bandwidth_bytes"]})
        save()
        _log("1/2a. backward induction per pair (and the plain reference)")
        results["plan"] = section_plan(size)
        save()
        _log("2b. rlberry-scool")
        results["rlberry"] = section_peer(size, rlberry_venv, Path(tmp))
        save()
        _log("3. training runs")
        results["training"] = section_training(size)
        results["scaling"] = section_scaling(size)
        results["memory"] = section_memory(size)
        save()
        _log("4. throughput")
        results["throughput"] = section_throughput(size)
    derive(results, size)
    results["meta"]["duration_seconds"] = time.perf_counter() - started
    save()
    print()
    print(report(results))
    print(f"\nwrote {out} in {results['meta']['duration_seconds']:.0f} s")
    return results


__all__ = ["SIZES", "derive", "finite_positive", "machine_info", "report", "run", "run_worker"]
