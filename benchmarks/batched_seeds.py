"""What a seed axis would save: ``python -m benchmarks.batched_seeds [--seeds 1 2 5 10 20]``

Before a vectorised agent is built (many seeds of one configuration in one process, arrays
with a leading seed axis), this measures the ceiling of what it would batch, at the sizes of
LinearMDP-v0 (d = 6, 20 candidates + a0, 10 states, H = 3, one constraint):

* ``update``: :meth:`safelsvi.estimators.RidgeRegression.update` (Sherman-Morrison and the
  determinant lemma, two per stored transition), S one-seed calls against the same formulas
  on (S, d, d) arrays;
* ``greedy``: one step's greedy row of a finite problem as the agent computes it after each
  stored transition (``OptimisticLSVI._greedy_row``): :func:`safelsvi.agents.planner.evaluate`
  over every state's candidate set with <phi, w> + b^k_h kept from the last plan
  (``base=``), then line 13's argmax (:func:`~safelsvi.agents.planner.choose`); S one-seed
  calls against the same formulas with a leading seed axis.

Each batched form is checked against the one-seed calls to 1e-12 (indices exactly) before
it is timed.  Then the share of a one-seed run that these two operations take is measured
with cProfile (LinearMDP-v0, NCS-LSVI K' = 100, 2^k schedule, 2000 episodes: the
cumulative time of ``RidgeRegression.update`` and of ``_greedy_row``): the rest is
per-seed Python (the environment's step, the storage, the episode's record), which a seed
axis batches only if the environment and the record are vectorised too.
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import timeit
import warnings

import numpy as np

import safelsvi
from safelsvi.agents import planner
from safelsvi.estimators import RidgeRegression

D, N, STATES, TAU = 6, 21, 10, 0.5


def _params(rng: np.random.Generator) -> planner.Params:
    a = rng.normal(size=(D, D))
    inv = np.linalg.inv(a @ a.T + D * np.eye(D))
    return planner.Params(w=rng.normal(size=D), q_inverse=inv, gamma=rng.normal(size=(D, 1)),
                          g_inverse=inv.copy(), beta_2=1.5)


def _greedy_batched(phi, valid, upper, lower, base, gamma, g_inv, beta_2, nu, h):
    """planner.evaluate (with ``base``) and choose's argmax, with a leading seed axis
    (phi: (S, states, n, d), base: (S, states, n))."""
    x = phi - phi[..., :1, :]
    gf = np.einsum("...i,...i->...", x @ g_inv[:, None], x)
    width = beta_2[:, None, None] * np.sqrt(np.maximum(gf, 0.0))
    q = base + nu * width * h
    pred = x @ gamma[:, None]
    wd = width[..., None]
    ok = (pred + wd <= upper[..., None, :]) & (pred - wd >= lower[..., None, :])
    adm = valid & np.all(ok, axis=-1)
    adm[..., 0] = True
    return np.argmax(np.where(adm, q, -np.inf), axis=-1), adm


def _update_batched(gram, inv, logdet, x):
    gram += x[:, :, None] * x[:, None, :]
    ax = np.einsum("sij,sj->si", inv, x)
    denom = 1.0 + np.einsum("si,si->s", x, ax)
    inv -= ax[:, :, None] * ax[:, None, :] / denom[:, None, None]
    logdet += np.log(denom)


def _best(fn, number: int) -> float:
    return min(timeit.repeat(fn, number=number, repeat=5)) / number


def probe(seeds: int, rng: np.random.Generator) -> dict[str, float]:
    """Per-seed microseconds of both operations, one-seed calls and batched."""
    out: dict[str, float] = {}
    # update
    xs = rng.normal(size=(seeds, D)) / np.sqrt(D)
    regs = [RidgeRegression(D, 0.05) for _ in range(seeds)]
    gram = np.tile(0.05 * np.eye(D), (seeds, 1, 1))
    inv = np.tile(np.eye(D) / 0.05, (seeds, 1, 1))
    logdet = np.full(seeds, D * np.log(0.05))
    for r, x in zip(regs, xs, strict=True):
        r.update(x)
    _update_batched(gram, inv, logdet, xs)
    if not (np.allclose(inv, [r.inverse for r in regs], rtol=0, atol=1e-12)
            and np.allclose(logdet, [r.logdet for r in regs], rtol=0, atol=1e-12)):
        raise AssertionError("the batched update differs from the one-seed updates")
    pairs = list(zip(regs, xs, strict=True))
    out["update_one"] = _best(lambda: [r.update(x) for r, x in pairs], 200) / seeds
    out["update_batched"] = _best(lambda: _update_batched(gram, inv, logdet, xs), 200) / seeds
    # one step's greedy row: every state's candidate set
    phi = rng.normal(size=(seeds, STATES, N, D)) / np.sqrt(D)
    valid = np.ones((seeds, STATES, N), dtype=bool)
    upper = np.full((seeds, STATES, 1), TAU)
    lower = np.full((seeds, STATES, 1), -np.inf)
    ps = [_params(rng) for _ in range(seeds)]
    beta_1, nu, h = 1e-3, 0.1, 3
    bases = [planner.q_base(phi[i], ps[i], beta_1) for i in range(seeds)]  # kept from a plan

    def one() -> list:
        rows = []
        for i in range(seeds):
            q, adm = planner.evaluate(phi[i], valid[i], upper[i], lower[i], ps[i], beta_1, nu,
                                      h, True, base=bases[i])
            rows.append((planner.choose(q, adm, phi[i], valid[i], upper[i], lower[i], ps[i],
                                        False), adm))
        return rows

    stacked = (np.stack(bases), *(np.stack([getattr(p, k) for p in ps])
                                  for k in ("gamma", "g_inverse", "beta_2")))

    def batched() -> tuple:
        return _greedy_batched(phi, valid, upper, lower, *stacked, nu, h)

    best_b, adm_b = batched()
    for i, (best, adm) in enumerate(one()):
        if not (np.array_equal(best, best_b[i]) and np.array_equal(adm, adm_b[i])):
            raise AssertionError(f"the batched greedy row differs from seed {i}'s call")
    out["greedy_one"] = _best(one, 100) / seeds
    out["greedy_batched"] = _best(batched, 100) / seeds
    return {k: v * 1e6 for k, v in out.items()}


def share(episodes: int = 2000) -> dict[str, float]:
    """cProfile shares of a one-seed run: both operations' cumulative time over the run's."""
    prof = cProfile.Profile()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        prof.enable()
        safelsvi.train("LinearMDP-v0", "ncs-lsvi", episodes, seed=0, k_prime=100,
                       update_schedule="doubling", preset="practical")  # as measured
        prof.disable()
    stats = pstats.Stats(prof).stats  # type: ignore[attr-defined]
    total = sum(v[2] for v in stats.values())  # tottime over every function: the run

    def cum(file_end: str, name: str) -> float:
        return sum(v[3] for (f, _, n), v in stats.items() if f.endswith(file_end) and n == name)

    return {"update": cum("estimators.py", "update") / total,
            "greedy": cum("lsvi.py", "_greedy_row") / total}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.batched_seeds")
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 5, 10, 20])
    args = parser.parse_args(argv)
    rng = np.random.default_rng(0)
    print("seeds | update: one-seed calls, batched (us per seed) | greedy row: one-seed "
          "calls, batched (us per seed)")
    for s in args.seeds:
        r = probe(s, rng)
        print(f"{s:5d} | {r['update_one']:7.1f} {r['update_batched']:7.1f} "
              f"({r['update_one'] / r['update_batched']:.1f}x) | {r['greedy_one']:7.1f} "
              f"{r['greedy_batched']:7.1f} ({r['greedy_one'] / r['greedy_batched']:.1f}x)")
    sh = share()
    print(f"share of a one-seed run (cProfile): update {sh['update']:.1%}, greedy row "
          f"{sh['greedy']:.1%}")


if __name__ == "__main__":
    main()
