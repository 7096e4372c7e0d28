"""The backward-induction kernels: NumPy and Numba agree, cached norms do not drift."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from safelsvi import kernels
from safelsvi.agents import NCSLSVI
from safelsvi.envs.linear_mdp import LinearMDPEnv

KERNELS = ["numpy"] + (["numba"] if kernels.NUMBA_AVAILABLE else [])


def _direct_values(phi, valid, upper, lower, inv_q, inv_g, w, gamma, beta_1, beta_2, nu, H):
    """One pair at a time, with the exact inverses (the obvious computation).

    Returns the values and the admissibility of each pair (a0 always admissible).
    """
    k, _, n = phi.shape
    out = np.empty(k)
    admissible = np.zeros((k, n), dtype=bool)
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
            admissible[r, a] = ok or a == 0
            if (ok or a == 0) and q > best:
                best = q
        out[r] = min(best, H)
    return out, admissible


def _quantile_thresholds(phi, inv_g, gamma, beta_2, rng):
    """Per-row thresholds at random quantiles of the data's confidence bounds, so that each
    row's admissible set is neither empty nor full (both sides of each constraint act)."""
    x = phi - phi[:, :, :1]
    pred = np.einsum("kdn,dc->knc", x, gamma)
    width = beta_2 * np.sqrt(np.maximum(np.einsum("kdn,de,ken->kn", x, inv_g, x), 0))
    hi, lo = pred + width[..., None], pred - width[..., None]
    k, _, m = pred.shape
    upper, lower = np.empty((k, m)), np.empty((k, m))
    for r in range(k):
        for c in range(m):
            upper[r, c] = np.quantile(hi[r, 1:, c], rng.uniform(0.75, 0.95))
            lower[r, c] = np.quantile(lo[r, 1:, c], rng.uniform(0.05, 0.25))
    return upper, lower


@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("j", [0, 1, 3])
def test_kernel_matches_direct_computation_with_woodbury_updates(kernel, j):
    rng = np.random.default_rng(j)
    k, d, n, m, lam = 12, 5, 15, 2, 0.3
    beta_1, beta_2, nu, H = 0.05, 0.3, 1.5, 5.0
    phi = rng.normal(size=(k, d, n)) * 0.3
    valid = rng.random((k, n)) < 0.9
    valid[:, 0] = True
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
    w, gamma = rng.normal(size=d) * 0.5, rng.normal(size=(d, m))
    inv_q1 = np.linalg.inv(gram_q + uq.T @ uq)
    inv_g1 = np.linalg.inv(gram_g + ug.T @ ug)
    upper, lower = _quantile_thresholds(phi, inv_g1, gamma, beta_2, rng)
    got = kernels.next_state_values(phi, valid, upper, lower, qq, qg, w, gamma, vq, mq, vg, mg,
                                    beta_1, beta_2, nu, H, True, kernel=kernel)
    expected, admissible = _direct_values(phi, valid, upper, lower, inv_q1, inv_g1, w, gamma,
                                          beta_1, beta_2, nu, H)
    # the case exercises what it checks: every row's admissible set is a proper subset of its
    # valid candidates with more than a0, the safety bonus decides most maxima, the min(., H)
    # clips few of them
    real = valid.copy()
    real[:, 0] = False
    assert np.all((admissible & real).sum(axis=1) >= 1)
    assert np.all((~admissible & real).sum(axis=1) >= 1)
    no_bonus, _ = _direct_values(phi, valid, upper, lower, inv_q1, inv_g1, w, gamma, beta_1,
                                 beta_2, 0.0, H)
    assert np.sum(np.abs(no_bonus - expected) > 1e-3) >= k // 2
    assert np.sum(expected < H) >= 3 * k // 4
    assert np.allclose(got, expected, rtol=0, atol=1e-10)
    assert np.allclose(qq, kernels.exact_quadratic_forms(phi, inv_q1, False), atol=1e-12)
    mask = np.broadcast_to(valid, qg.shape)
    assert np.allclose(qg[mask], kernels.exact_quadratic_forms(phi, inv_g1, True)[mask],
                       atol=1e-12)


@pytest.mark.parametrize("kernel", KERNELS)
def test_kernel_admissibility_decides_the_maximum(kernel):
    """One row, closed form: three candidates beside a0 (phi(a0) = 0, so Q(a0) = 0)."""
    d = 2
    phi = np.zeros((1, d, 4))
    phi[0, :, 1] = [1.0, 0.0]  # pred 0.5, Q 1.0
    phi[0, :, 2] = [0.0, 1.0]  # pred 0.25, Q 2.0 (+ nu H width when ||x||^2 > 0)
    phi[0, :, 3] = [0.5, 0.5]  # pred 0.375, Q 1.5
    w, gamma = np.array([1.0, 2.0]), np.array([[0.5], [0.25]])
    valid = np.ones((1, 4), dtype=bool)
    none_v, none_m = np.zeros((d, 0)), np.zeros((0, 0))
    cases = [  # (upper, lower, ||x_2||^2, V); dyadic numbers, so the bounds are exact
        (0.5, -1.0, 0.0, 2.0), (0.5, 0.25 + 1e-9, 0.0, 1.5), (0.375, 0.3, 0.0, 1.5),
        (0.375 - 1e-9, 0.3, 0.0, 0.0), (0.5, 0.4, 0.0, 1.0), (0.25, -1.0, 0.0, 2.0),
        # width 0.25 at candidate 2: bounds [0, 0.5] and Q = 2 + nu H 0.25 = 3
        (0.5, -1.0, 0.0625, 3.0), (0.5 - 1e-9, -1.0, 0.0625, 1.5), (0.5, 0.0, 0.0625, 3.0),
        (0.5, 1e-9, 0.0625, 1.5),
    ]
    for upper, lower, x2, value in cases:
        qg = np.zeros((1, 4))
        qg[0, 2] = x2
        out = kernels.next_state_values(phi, valid, np.array([[upper]]), np.array([[lower]]),
                                        np.zeros((1, 4)), qg, w, gamma, none_v, none_m,
                                        none_v, none_m, 0.0, 1.0, 1.0, 4.0, True, kernel=kernel)
        assert out[0] == pytest.approx(value, abs=1e-12), (upper, lower)
    # V = min(max Q, H): with H = 1.5 the best admissible Q (2) is clipped, and a0's 0 is not
    for upper, lower, value in [(0.5, -1.0, 1.5), (0.375 - 1e-9, 0.3, 0.0)]:
        out = kernels.next_state_values(phi, valid, np.array([[upper]]), np.array([[lower]]),
                                        np.zeros((1, 4)), np.zeros((1, 4)), w, gamma, none_v,
                                        none_m, none_v, none_m, 0.0, 1.0, 1.0, 1.5, True,
                                        kernel=kernel)
        assert out[0] == pytest.approx(value, abs=1e-12), upper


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


@pytest.mark.parametrize("kernel", KERNELS)
def test_downdated_forms_below_zero_are_clipped_at_zero(kernel):
    """Cached forms that a downdate takes below zero (rounding drift) count as 0, so the
    bonuses and widths vanish instead of turning into NaN."""
    rng = np.random.default_rng(7)
    k, d, n, m, j = 4, 3, 5, 1, 2
    phi = rng.normal(size=(k, d, n))
    valid = np.ones((k, n), dtype=bool)
    upper, lower = np.full((k, m), 10.0), np.full((k, m), -10.0)
    w, gamma = rng.normal(size=d), rng.normal(size=(d, m))
    u = rng.normal(size=(j, d))
    v = u.T.copy()  # L^-1 = I
    mm = np.linalg.inv(np.eye(j) + u @ v)
    qq, qg = np.zeros((k, n)), np.zeros((k, n))  # stale caches: every downdate goes negative
    got = kernels.next_state_values(phi, valid, upper, lower, qq, qg, w, gamma, v, mm, v, mm,
                                    0.5, 0.5, 2.0, 100.0, True, kernel=kernel)
    assert np.all(qq == 0.0) and np.all(qg == 0.0)
    # with zero forms: Q = <phi, w>, every candidate admissible (|pred| < 10)
    assert np.allclose(got, np.max(np.einsum("kdn,d->kn", phi, w), axis=1), rtol=0, atol=1e-12)


def test_auto_starts_on_numpy_and_moves_to_numba_at_the_threshold(monkeypatch):
    monkeypatch.setattr(kernels, "KERNEL", "auto")
    monkeypatch.setattr(kernels, "NUMBA_AFTER_PAIRS", 1000)
    assert kernels.kernel_for(0) == "numpy"
    assert kernels.kernel_for(999) == "numpy"
    assert kernels.kernel_for(1000) == "numba"
    monkeypatch.setattr(kernels, "KERNEL", "numpy")
    assert kernels.kernel_for(10**12) == "numpy"


def _regret_curve(monkeypatch, kernel: str, after: int) -> tuple[np.ndarray, int]:
    monkeypatch.setattr(kernels, "KERNEL", kernel)
    monkeypatch.setattr(kernels, "NUMBA_AFTER_PAIRS", after)
    env = LinearMDPEnv(n_states=6, d=6, horizon=3, n_actions=12, seed=3)
    env.reset(seed=0)
    agent = NCSLSVI(env, k_prime=10, episodes=120, rng=np.random.default_rng(0),
                    beta_2_form="logdet", lam=0.05, beta_1_scale=0.02)
    rows = [agent.run_episode(env) for _ in range(120)]
    return np.array([r["regret"] for r in rows]), agent.planner.pairs_evaluated


def test_a_run_that_moves_to_numba_midway_keeps_the_numpy_run_to_1e12(monkeypatch):
    if not kernels.NUMBA_AVAILABLE:
        pytest.skip("numba is not installed")
    numpy_only, pairs = _regret_curve(monkeypatch, "numpy", 0)
    assert pairs > 0
    real, calls = kernels._numba_kernel, []

    def spy():
        calls.append(1)
        return real()

    monkeypatch.setattr(kernels, "_numba_kernel", spy)
    moved, moved_pairs = _regret_curve(monkeypatch, "auto", pairs // 2)
    assert calls  # the second half ran on Numba
    assert moved_pairs == pairs  # the same work, half of it on each kernel
    assert np.max(np.abs(moved - numpy_only)) < 1e-12


def test_auto_falls_back_to_numpy_with_a_warning_when_numba_does_not_import(monkeypatch):
    """numba installed but broken (for example built for another NumPy): ``auto`` warns once
    and stays on NumPy; an explicit SAFELSVI_KERNEL=numba is an error."""
    import safelsvi

    monkeypatch.setitem(sys.modules, "numba", None)  # ``import numba`` raises ImportError
    monkeypatch.delitem(sys.modules, "safelsvi.kernels_numba", raising=False)
    monkeypatch.delattr(safelsvi, "kernels_numba", raising=False)
    monkeypatch.setattr(kernels, "_compiled", None)
    monkeypatch.setattr(kernels, "_numba_broken", None)
    monkeypatch.setattr(kernels, "KERNEL", "auto")
    monkeypatch.setattr(kernels, "NUMBA_AFTER_PAIRS", 10)
    rng = np.random.default_rng(4)
    k, d, n = 5, 4, 6
    phi = rng.normal(size=(k, d, n))
    args = (phi, np.ones((k, n), dtype=bool), np.full((k, 1), 0.5), np.full((k, 1), -np.inf),
            np.abs(rng.normal(size=(k, n))), np.abs(rng.normal(size=(k, n))),
            rng.normal(size=d), rng.normal(size=(d, 1)), np.zeros((d, 0)), np.zeros((0, 0)),
            np.zeros((d, 0)), np.zeros((0, 0)), 0.5, 0.7, 0.1, 3.0, True)
    expected = kernels.next_state_values(*args, kernel="numpy")
    assert kernels.kernel_for(100) == "numba"
    with pytest.warns(RuntimeWarning, match="numba is installed but does not import"):
        got = kernels.next_state_values(*args, kernel="numba")
    np.testing.assert_array_equal(got, expected)
    assert kernels.kernel_for(100) == "numpy"  # from then on, without a second warning
    monkeypatch.setattr(kernels, "_numba_broken", None)
    monkeypatch.setattr(kernels, "KERNEL", "numba")
    with pytest.raises(ImportError, match="SAFELSVI_KERNEL=numba but numba does not import"):
        kernels.next_state_values(*args, kernel="numba")


def test_importing_the_package_and_a_short_run_leave_numba_unimported():
    code = ("import sys, safelsvi\n"
            "assert 'numba' not in sys.modules, 'import'\n"
            "safelsvi.train(safelsvi.make('LinearMDP-v0'), 'ncs-lsvi', episodes=30, seed=0,"
            " k_prime=5)\n"
            "assert 'numba' not in sys.modules, 'run'\n")
    env = {k: v for k, v in os.environ.items() if k != "SAFELSVI_KERNEL"}
    env["PYTHONPATH"] = str(Path(kernels.__file__).resolve().parents[1])  # this tree
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=env)
    assert done.returncode == 0, done.stderr[-2000:]
