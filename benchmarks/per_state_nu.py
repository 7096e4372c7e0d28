"""nu_form='per-state' against 's1' under the practical preset (3 evaluation seeds each).

``python -m benchmarks.per_state_nu benchmarks/results/per_state_nu/results.json``: the
mean regret per episode over the last 100 episodes, per seed, and the violations.
"""

from __future__ import annotations

import json
import sys

import numpy as np

import safelsvi

CASES = [("Merge-v0", "ncs-lsvi", {"k_prime": 300}, 1300),
         ("MergeStarConvex-v0", "slucb-qvi", {}, 1000)]


def main(path: str) -> None:
    out = {}
    for env, algorithm, kw, episodes in CASES:
        for form in ("s1", "per-state"):
            tails, violations = [], 0
            for seed in range(3):
                record = safelsvi.train(env, algorithm, episodes=episodes, seed=seed,
                                        update_schedule="doubling", nu_form=form, **kw)
                tails.append(float(np.mean(record["regret"][-100:])))
                violations += record.total_violations
            out[f"{env} {algorithm} {form}"] = {"last100_regret_per_seed": tails,
                                                "mean": float(np.mean(tails)),
                                                "violations": violations}
            print(env, algorithm, form, np.round(tails, 3), violations, flush=True)
    with open(path, "w") as f:
        json.dump(out, f, indent=1)


if __name__ == "__main__":
    main(sys.argv[1])
