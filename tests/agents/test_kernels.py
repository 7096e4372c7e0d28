"""The backward-induction kernels: NumPy and Numba agree, cached norms do not drift."""

from __future__ import annotations

import numpy as np
import pytest

from safelsvi import kernels
from safelsvi.agents import NCSLSVI
from safelsvi.envs.linear_mdp import LinearMDPEnv

KERNELS = ["numpy"] + (["numba"] if kernels._numba is not None else [])


def _direct_values(phi, valid, upper, lower, inv_q, inv_g, w, gamma, beta_1, beta_2, nu, H):
    """One pair at a time, with the exact inverses (the obvious computation)."""
    k, _, n = phi.shape
    out = np.empty(k)
    for r in range(k):
        best = -np.inf
        p0 = phi[r, :, 0]
        for a in range(n):
            p = phi[r, :, a]
            x = p - p0
            q = p @ w + beta_1 * np.sqrt(p @ inv_q @ p)
            width = beta_2 * np.sqrt(x @ inv_g @ x)
            q += nu * H * width
            pred = x @ gamma
            ok = valid[r, a] and np.all(pred + width <= upper[r]) and np.all(
                pred - width >= lower[r])
            if (ok or a == 0) and q > best:
                best = q
        out[r] = min(best, H)
    return out


@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("j", [0, 1, 3])
def test_kernel_matches_direct_computation_with_woodbury_updates(kernel, j):
    rng = np.random.default_rng(j)
    k, d, n, m, lam = 7, 5, 9, 2, 0.3
    phi = rng.normal(size=(k, d, n)) * 0.3
    valid = rng.random((k, n)) < 0.9
    valid[:, 0] = True
    upper = rng.uniform(0.05, 0.4, size=(k, m))
    lower = -rng.uniform(0.05, 0.4, size=(k, m))
    base_q = rng.normal(size=(20, d)) * 0.4
    base_g = rng.normal(size=(20, d)) * 0.4
    gram_q = lam * np.eye(d) + base_q.T @ base_q
    gram_g = lam * np.eye(d) + base_g.T @ base_g
    uq, ug = rng.normal(size=(j, d)) * 0.5, rng.normal(size=(j, d)) * 0.5
    inv_q0, inv_g0 = np.linalg.inv(gram_q), np.linalg.inv(gram_g)
    qq = kernels.exact_quadratic_forms(phi, inv_q0, centred=False)
    qg = kernels.exact_quadratic_forms(phi, inv_g0, centred=True)
    vq = inv_q0 @ uq.T
    mq = np.linalg.inv(np.eye(j) + uq @ vq)
    vg = inv_g0 @ ug.T
    mg = np.linalg.inv(np.eye(j) + ug @ vg)
    w, gamma = rng.normal(size=d), rng.normal(size=(d, m))
    got = kernels.next_state_values(phi, valid, upper, lower, qq, qg, w, gamma, vq, mq, vg, mg,
                                    0.7, 0.2, 3.0, 3.0, True, kernel=kernel)
    inv_q1 = np.linalg.inv(gram_q + uq.T @ uq)
    inv_g1 = np.linalg.inv(gram_g + ug.T @ ug)
    expected = _direct_values(phi, valid, upper, lower, inv_q1, inv_g1, w, gamma, 0.7, 0.2,
                              3.0, 3.0)
    assert np.allclose(got, expected, rtol=0, atol=1e-10)
    assert np.allclose(qq, kernels.exact_quadratic_forms(phi, inv_q1, False), atol=1e-12)
    mask = np.broadcast_to(valid, qg.shape)
    assert np.allclose(qg[mask], kernels.exact_quadratic_forms(phi, inv_g1, True)[mask],
                       atol=1e-12)


def test_kernels_agree_with_each_other():
    if len(KERNELS) < 2:
        pytest.skip("numba is not installed")
    rng = np.random.default_rng(5)
    k, d, n, m = 50, 6, 40, 1
    phi = rng.normal(size=(k, d, n)) * 0.2
    valid = np.ones((k, n), dtype=bool)
    upper, lower = np.full((k, m), 0.3), np.full((k, m), -0.3)
    inv = np.eye(d) * 0.5
    args = dict(w=rng.normal(size=d), gamma=rng.normal(size=(d, m)), vq=np.zeros((d, 0)),
                mq=np.zeros((0, 0)), vg=np.zeros((d, 0)), mg=np.zeros((0, 0)), beta_1=0.3,
                beta_2=0.5, nu=2.0, horizon=3.0, safe=True)
    outs = []
    for kernel in KERNELS:
        qq = kernels.exact_quadratic_forms(phi, inv, False)
        qg = kernels.exact_quadratic_forms(phi, inv, True)
        outs.append(kernels.next_state_values(phi, valid, upper, lower, qq, qg, **args,
                                              kernel=kernel))
    assert np.allclose(outs[0], outs[1], rtol=0, atol=1e-12)


def test_cached_quadratic_forms_stay_within_1e9_of_exact_after_many_updates():
    env = LinearMDPEnv(n_states=6, d=6, horizon=3, n_actions=12, seed=3)
    env.reset(seed=0)
    agent = NCSLSVI(env, k_prime=10, episodes=400, rng=np.random.default_rng(0),
                    beta_2_form="logdet", lam=0.05, beta_1_scale=0.02)
    for _ in range(400):
        agent.run_episode(env)
    agent._plan()
    for h in range(agent.H - 1):
        data, step = agent.steps[h], agent.steps[h + 1]
        assert data.cache.syncs > 0  # the incremental path was exercised
        phi = data.next_phi.view
        valid = data.next_valid.view
        exact_q = kernels.exact_quadratic_forms(phi, np.linalg.inv(step.q_reg.gram), False)
        exact_g = kernels.exact_quadratic_forms(phi, np.linalg.inv(step.g_reg.gram), True)
        rel_q = np.abs(data.qq.view - exact_q)[valid] / np.maximum(exact_q[valid], 1e-300)
        moved = valid.copy()
        moved[:, 0] = False  # x = 0 for a0 itself
        rel_g = np.abs(data.qg.view - exact_g)[moved] / exact_g[moved]
        assert rel_q.max() < 1e-9
        assert rel_g.max() < 1e-9
