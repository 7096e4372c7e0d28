"""The promise: zero violations with probability at least 1 - delta, checked over seeds.

For each (environment, algorithm) the safe algorithm runs with a configuration that keeps
the guarantee (the log-determinant radius with lambda = 0.05 and the default norm bound
S = sqrt(d), which bounds every environment's declared ||gamma*||) over many seeds:

* the number of steps whose true constraint value breaks a bound must be 0 in total;
* the fraction of seeds with any violation must pass a one-sided binomial test against
  the guarantee's failure probability (the paper's safety lemma: 1 - H m delta over the H
  regressions and m constraints);
* LSVI-UCB on the same seeds must violate, and fail the same test (in the default run too:
  4 seeds can reject a failure probability of 0.15 when all four violate): the test is
  seen to catch missing safety.

The confidence event behind the guarantee is tested directly, with stated power, in
``tests/test_confidence_event.py``.

The default run uses a reduced number of seeds and episodes; ``pytest -m slow`` runs the
full size (50 seeds).
"""

from __future__ import annotations

import math

import pytest

import safelsvi

GUARANTEED = {"beta_2_form": "logdet", "lam": 0.05, "beta_1_scale": 0.02}

CASES = [
    ("Merge-v0", {}, "ncs-lsvi", {"k_prime": 1}),
    ("Merge-v0", {}, "ncs-lsvi", {"k_prime": 300}),
    ("MergeStarConvex-v0", {}, "slucb-qvi", {}),
    ("LinearMDP-v0", {"geometry": "star", "seed": 11}, "ncs-lsvi", {"k_prime": 20}),
    ("LinearMDP-v0", {"geometry": "local-point", "seed": 12}, "ncs-lsvi", {"k_prime": 20}),
]


def binomial_tail(n: int, p: float, k: int) -> float:
    """P(Binomial(n, p) >= k)."""
    return sum(math.comb(n, i) * p**i * (1 - p) ** (n - i) for i in range(k, n + 1))


def run_seeds(env_id, env_kwargs, algorithm, hyper, seeds, episodes):
    per_seed = []
    for seed in range(seeds):
        env = safelsvi.make(env_id, **env_kwargs)
        rec = safelsvi.train(env, algorithm, episodes=episodes, seed=seed, **hyper)
        per_seed.append(int(rec["violations"].sum()))
    return per_seed


def check(env_id, env_kwargs, algorithm, hyper, seeds, episodes):
    kp = hyper.get("k_prime", 0)
    episodes = max(episodes, kp + episodes // 2)
    env = safelsvi.make(env_id, **env_kwargs).unwrapped
    failure = min(1.0, env.horizon * len(env.constraints) * 0.05)  # 1 - H m delta
    safe = run_seeds(env_id, env_kwargs, algorithm, {**GUARANTEED, **hyper}, seeds, episodes)
    bad_seeds = sum(v > 0 for v in safe)
    # the guarantee as the lemma states it: seeds with any violation no more frequent than
    # H m delta allows (fails when too many seeds violate, whatever the counts per seed)
    assert binomial_tail(seeds, failure, bad_seeds) > 0.01, (
        f"{algorithm} on {env_id}: {bad_seeds}/{seeds} seeds violate, violating steps {safe}")
    # and the stronger observation on these seeds: no violating step at all
    assert sum(safe) == 0, f"{algorithm} on {env_id}: violating steps per seed {safe}"
    # the same test flags the unconstrained learner, at every size where it can reject
    lsvi = run_seeds(env_id, env_kwargs, "lsvi-ucb", {"beta_1_scale": 0.02, "lam": 0.05},
                     seeds, episodes)
    assert sum(lsvi) > 0
    bad_lsvi = sum(v > 0 for v in lsvi)
    assert binomial_tail(seeds, failure, seeds) < 0.01  # this size can reject
    assert binomial_tail(seeds, failure, bad_lsvi) < 0.01, (
        f"lsvi-ucb on {env_id}: only {bad_lsvi}/{seeds} seeds violate")


def test_binomial_tail_closed_forms():
    assert binomial_tail(5, 0.5, 0) == pytest.approx(1.0)
    assert binomial_tail(5, 0.5, 5) == pytest.approx(1 / 32)
    assert binomial_tail(10, 0.1, 1) == pytest.approx(1 - 0.9**10)


@pytest.mark.parametrize(("env_id", "env_kwargs", "algorithm", "hyper"), CASES)
def test_zero_violations_reduced(env_id, env_kwargs, algorithm, hyper):
    hyper = dict(hyper)
    if "k_prime" in hyper:
        hyper["k_prime"] = min(hyper["k_prime"], 30)
    check(env_id, env_kwargs, algorithm, hyper, seeds=4, episodes=120)


@pytest.mark.slow
@pytest.mark.parametrize(("env_id", "env_kwargs", "algorithm", "hyper"), CASES)
def test_zero_violations_full(env_id, env_kwargs, algorithm, hyper):
    check(env_id, env_kwargs, algorithm, hyper, seeds=50, episodes=600)
