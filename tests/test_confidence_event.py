"""The confidence event of the safety lemma, measured directly over seeds and episodes.

Every safety claim of NCS-LSVI rests on one event per step h (Section 4, the safety lemma
of Appendix D; Abbasi-Yadkori et al. 2011, Theorem 2):

    E_h = { for all k:  ||gamma^k_h - gamma*_h||_{Lambda^{k,gamma}_h} <= beta_2 },

with P(E_h) >= 1 - delta.  The regression sees only the differences x = phi(s, a) -
phi(s, a0); on Merge-v0 only the action part of phi moves, on LinearMDP-v0 only the part
orthogonal to the all-ones vector.  The ridge estimate lies in the span U of the x's, and
<x, gamma*_h> = <x, P_U gamma*_h>, so the event is measured against the projection
P_U gamma*_h (the smallest parameter that explains the data; its norm is what the
environments declare as ``gamma_norm``).

The test (one per configuration): n independent seeds, each running K episodes of the
agent's phase 1 (pure exploration; beta_2 does not steer phase 1, so scaling the radius
only scales the threshold of the event).  For each step h, X_h counts the seeds on which
the event fails for some k <= K.  A one-sided binomial test of H0: P(not E_h) <= delta
rejects when P(Binomial(n, delta) >= X_h) < alpha / H (alpha = 0.01, Bonferroni over the H
steps).  It must not reject at the radius beta_2, and must reject at 0.5 beta_2.

Power (which radius error the default size detects with probability 0.95): from the
distribution of the per-seed sup_k ||.|| / beta_2 measured by the slow test (400 seeds, the
default K), power(c) = P(Binomial(n, p(c)) >= x_crit), with p(c) the fraction of seeds
whose ratio exceeds c and x_crit the smallest count the test rejects at n seeds;
:func:`detectable_fraction` gives the largest c (on a 0.01 grid) with power >= 0.95.  At
the default sizes below (Merge-v0 20 seeds x 30 episodes, LinearMDP-v0 60 seeds x 40
episodes), every step h detects a radius c beta_2 with probability >= 0.95 for

* Merge-v0, guaranteed radii (log-det, lambda = 0.05, S = sqrt(d)): c <= 0.50.  This one
  is decided at k = 0, where the error is exactly sqrt(lambda) ||P gamma*|| = 0.5005 beta_2
  on every seed; after data the largest ratio seen in 400 seeds is 0.555;
* LinearMDP-v0 (local-point), guaranteed radii: c <= 0.55 (0.64 at h = 0, 0.63 at h = 1);
* LinearMDP-v0 (local-point), tightest valid radii (lambda = 1e-3, S = ||P gamma*||): c <=
  0.60, decided by the noise (the k = 0 error is 0.28 beta_2 there).

So a radius too small by a factor 2 is caught with probability >= 0.95 in each
configuration, by a factor 1.67 in the last.  At beta_2 itself no seed of the 400 breaks
the event (largest ratio 0.94), within delta = 0.05 as the lemma says.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from scipy import stats

from safelsvi.agents import NCSLSVI, spawn_streams
from safelsvi.envs.linear_mdp import LinearMDPEnv
from safelsvi.envs.merge import MergeEnv

DELTA = 0.05
ALPHA = 0.01


def true_gamma(env: Any, h: int) -> np.ndarray:
    """gamma*_h of the environment (Merge-v0: c = y + v^y + alpha_2 u^y, Appendix A.1)."""
    if isinstance(env, MergeEnv):
        return np.array([0.0, 1.0, 0.0, 1.0, 0.0, env.alpha[1]]) / env.feature_scale
    return env.gamma(h)


def _span(x: np.ndarray) -> np.ndarray:
    """Orthonormal basis (d, r) of the row span of x."""
    _, s, vt = np.linalg.svd(x, full_matrices=False)
    return vt[s > 1e-9 * s[0]].T


def sup_ratios(make_env, seed: int, episodes: int, **config: Any) -> np.ndarray:
    """sup_{k <= K} ||gamma^k_h - P gamma*_h||_{Lambda^k_h} / beta_2(k, h) per step h.

    k runs over the states of the regression after each episode, and k = 0 (no data).
    """
    env = make_env()
    env_seed, rng = spawn_streams(seed)
    agent = NCSLSVI(env, k_prime=episodes, episodes=episodes, rng=rng, **config)
    env.reset(seed=env_seed)
    snaps = []
    for k in range(episodes + 1):
        if k:
            agent.run_episode(env)
        else:
            agent._resolve(env.state)
        snaps.append([(s.g_reg.estimate()[:, 0].copy(), s.g_reg.gram.copy(), agent._beta_2(h))
                      for h, s in enumerate(agent.steps)])
    out = np.empty(agent.H)
    for h, step in enumerate(agent.steps):
        u = _span(step.x.view)
        target = u @ (u.T @ true_gamma(env, h))
        out[h] = max(math.sqrt(max((g - target) @ gram @ (g - target), 0.0)) / b
                     for g, gram, b in (snap[h] for snap in snaps))
    return out


def rejects(failures: int, n: int, horizon: int) -> bool:
    """One-sided binomial test of P(failure) <= delta at level alpha / H."""
    return stats.binomtest(failures, n, DELTA, alternative="greater").pvalue < ALPHA / horizon


def critical_count(n: int, horizon: int) -> int:
    """The smallest failure count that :func:`rejects`."""
    return next(x for x in range(n + 1) if rejects(x, n, horizon))


def detectable_fraction(ratios: np.ndarray, n: int, horizon: int, power: float = 0.95
                        ) -> float:
    """The largest c whose radius c beta_2 a test of n seeds rejects with prob >= power."""
    x_crit = critical_count(n, horizon)
    best = 0.0
    for c in np.linspace(0.05, 1.0, 96):
        p = float(np.mean(ratios > c))
        if stats.binom.sf(x_crit - 1, n, p) >= power:
            best = max(best, float(c))
    return best


def _linear_mdp():
    return LinearMDPEnv(geometry="local-point", seed=12)


GUARANTEED = {"beta_2_form": "logdet", "lam": 0.05}
CONFIGS = {
    "merge-guaranteed": (MergeEnv, GUARANTEED, 20, 30),
    "linear-guaranteed": (_linear_mdp, GUARANTEED, 60, 40),
    "linear-tightest": (_linear_mdp, {"beta_2_form": "logdet", "lam": 1e-3,
                                      "gamma_norm_bound": "declared"}, 60, 40),
}


def _config(make_env, config):
    config = dict(config)
    if config.get("gamma_norm_bound") == "declared":
        config["gamma_norm_bound"] = make_env().constraints[0].gamma_norm
    return config


def _measure(name: str, seeds: int, episodes: int) -> np.ndarray:
    make_env, config, _, _ = CONFIGS[name]
    config = _config(make_env, config)
    return np.array([sup_ratios(make_env, seed, episodes, **config) for seed in range(seeds)])


def test_true_gamma_reproduces_the_noise_free_constraint_values():
    rng = np.random.default_rng(0)
    env = MergeEnv()
    for _ in range(5):
        s = rng.uniform(-1, 1, 4)
        a = rng.uniform(-1, 1, (7, 2))
        assert np.allclose(env.features(s, a, 0) @ true_gamma(env, 0),
                           env.true_constraint_values(s, a, 0)[:, 0], atol=1e-12)
    env = _linear_mdp()
    for h in range(env.horizon):
        for s in range(env.n_states):
            a = env.candidate_actions(s, h)
            assert np.allclose(env.features(s, a, h) @ true_gamma(env, h),
                               env.true_constraint_values(s, a, h)[:, 0], atol=1e-12)


def test_binomial_test_and_power_helpers_on_closed_forms():
    # P(Bin(20, 0.05) >= 4) = 0.0159 > 0.01/3, P(>= 5) = 0.00257 < 0.01/3
    assert critical_count(20, 3) == 5
    assert not rejects(4, 20, 3) and rejects(5, 20, 3)
    # every seed above c = 0.5, none above 0.6: c = 0.5 is detected, 0.6 is not
    ratios = np.full((20,), 0.55)
    assert 0.5 <= detectable_fraction(ratios, 20, 3) < 0.55
    assert detectable_fraction(np.zeros(20), 20, 3) == 0.0


@pytest.mark.parametrize("name", list(CONFIGS))
def test_confidence_event_holds_within_delta_and_half_radius_is_rejected(name):
    make_env, _, seeds, episodes = CONFIGS[name]
    horizon = make_env().horizon
    ratios = _measure(name, seeds, episodes)  # (seeds, H)
    for h in range(horizon):
        # the radius of the theory: the event fails on few enough seeds
        assert not rejects(int(np.sum(ratios[:, h] > 1.0)), seeds, horizon), (name, h)
        # half the radius: the same test sees it fail too often
        assert rejects(int(np.sum(ratios[:, h] > 0.5)), seeds, horizon), (name, h)


@pytest.mark.slow
@pytest.mark.parametrize("name", list(CONFIGS))
def test_confidence_event_full_size_and_power(name):
    """400 seeds of the default K per configuration: 12,000 Merge-v0 episodes (494 s
    measured on a shared 2-core machine at load average 8), 16,000 LinearMDP-v0 episodes
    per LinearMDP case (56 s and 54 s there).  Checks the event at beta_2 over 400 seeds and
    that the default size detects the radius fractions stated in the module docstring."""
    make_env, _, seeds, episodes = CONFIGS[name]
    horizon = make_env().horizon
    ratios = _measure(name, 400, episodes)
    stated = {"merge-guaranteed": 0.50, "linear-guaranteed": 0.55, "linear-tightest": 0.60}
    for h in range(horizon):
        assert not rejects(int(np.sum(ratios[:, h] > 1.0)), 400, horizon), (name, h)
        c95 = detectable_fraction(ratios[:, h], seeds, horizon)
        print(f"{name} h={h}: max ratio {ratios[:, h].max():.3f}, detects c <= {c95:.2f}")
        assert c95 >= stated[name] - 1e-9, (name, h, c95)
