"""The per-state nu(s) = nu_scale 2 / tau(s) of Remark 2.4 (nu_form='per-state')."""

from __future__ import annotations

import numpy as np
import pytest

from safelsvi import kernels
from safelsvi.agents import NCSLSVI
from safelsvi.agents.config import HyperparameterError, NCSLSVIConfig
from safelsvi.envs.merge import MergeEnv


@pytest.mark.parametrize("kernel", ["numpy", "numba"])
def test_a_per_row_nu_equals_one_call_per_row_with_its_own_nu(kernel):
    if kernel == "numba" and not kernels.NUMBA_AVAILABLE:
        pytest.skip("numba not installed")
    rng = np.random.default_rng(0)
    k, d, n, m = 7, 4, 5, 1
    phi = rng.normal(size=(k, d, n))
    valid = np.ones((k, n), dtype=bool)
    upper, lower = np.full((k, m), 5.0), np.full((k, m), -5.0)  # every candidate admissible
    a = rng.normal(size=(d, d))
    inv = a @ a.T + np.eye(d)
    qq = kernels.exact_quadratic_forms(phi, inv, centred=False)
    qg = kernels.exact_quadratic_forms(phi, inv, centred=True)
    w, gamma = rng.normal(size=d) * 0.1, rng.normal(size=(d, m)) * 0.01
    none_v, none_m = np.zeros((d, 0)), np.zeros((0, 0))
    nu = rng.uniform(0.0, 3.0, size=k)
    args = (phi, valid, upper, lower)
    rest = (w, gamma, none_v, none_m, none_v, none_m, 0.1, 0.2)
    together = kernels.next_state_values(*args, qq.copy(), qg.copy(), *rest, nu, 50.0, True,
                                         kernel=kernel)
    for r in range(k):
        alone = kernels.next_state_values(phi[r:r + 1], valid[r:r + 1], upper[r:r + 1],
                                          lower[r:r + 1], qq[r:r + 1].copy(),
                                          qg[r:r + 1].copy(), *rest, float(nu[r]), 50.0, True,
                                          kernel=kernel)
        assert together[r] == pytest.approx(alone[0], rel=1e-12)
    # and it is the closed form max_a <phi, w> + beta_1 ||phi|| + nu_r beta_2 ||x|| H
    q = (np.einsum("kdn,d->kn", phi, w) + 0.1 * np.sqrt(qq)
         + nu[:, None] * 50.0 * 0.2 * np.sqrt(qg))
    assert np.allclose(together, np.minimum(q.max(axis=1), 50.0), rtol=1e-12)


def test_nu_at_a_state_scales_with_the_inverse_of_its_threshold():
    env = MergeEnv()
    env.reset(seed=0)
    agent = NCSLSVI(env, k_prime=2, episodes=10, nu_form="per-state",
                    rng=np.random.default_rng(0))
    agent.run_episode(env)
    s1 = agent._candidates(env.start_state, 0)
    assert agent._nu_at(s1.upper, s1.lower) == pytest.approx(agent.nu)  # tau(s1) = tau
    half = agent._nu_at(s1.upper / 2, s1.lower / 2)
    assert half == pytest.approx(2 * agent.nu)
    fixed = NCSLSVI(env, k_prime=2, episodes=10, rng=np.random.default_rng(0))
    fixed.run_episode(env)
    assert fixed._nu_at(s1.upper / 2, s1.lower / 2) == fixed.nu
    with pytest.raises(HyperparameterError, match="nu_form"):
        NCSLSVIConfig(nu_form="everywhere")
