"""The fused Numba twin of :func:`safelsvi.kernels.next_state_values` (compiled, cached).

Imported by :mod:`safelsvi.kernels` the first time a run has done enough work to gain from
it (``kernels.NUMBA_AFTER_PAIRS``): importing numba and loading these compiled functions
from numba's cache costs about a second, which a short run would not win back.  The
contract, the arguments and the NumPy twin are in :mod:`safelsvi.kernels`; the slow,
obvious reference is ``tests/agents/reference.py``.
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["set_num_threads", "values"]

_ROW_BLOCK = 64  # stored next states per parallel task


@numba.njit(cache=True, fastmath=True, nogil=True, inline="always")
def _downdate(q, z, m, acc):  # pragma: no cover - compiled
    """In place, per candidate a: q[a] = max(q[a] - z[:, a]^T M z[:, a], 0)."""
    n = q.shape[0]
    acc[:] = 0.0
    for j in range(z.shape[0]):
        for l in range(z.shape[0]):
            mjl = m[j, l]
            for a in range(n):
                acc[a] += z[j, a] * mjl * z[l, a]
    for a in range(n):
        q[a] = max(q[a] - acc[a], 0.0)


@numba.njit(cache=True, fastmath=True, nogil=True)
def _values_rows(phi, valid, upper, lower, qq, qg, w, gamma, vq, mq, vg, mg, beta_1,
                 beta_2, nu, horizon, safe, lo, hi, out):  # pragma: no cover - compiled
    """Rows [lo, hi): projections of each row's (d, n) features, then a branch-free max."""
    d, n = phi.shape[1], phi.shape[2]
    m = gamma.shape[1]
    jq, jg = vq.shape[1], vg.shape[1]
    lin = np.empty(n)
    zq = np.empty((jq, n))
    zg = np.empty((jg, n))
    pred = np.empty((m, n))
    acc = np.empty(n)
    q = np.empty(n)
    width = np.empty(n)
    ok = np.empty(n, dtype=np.bool_)
    for r in range(lo, hi):
        lin[:] = 0.0
        zq[:, :] = 0.0
        zg[:, :] = 0.0
        pred[:, :] = 0.0
        # lin = phi.w, z = phi.V, pred = phi.gamma: the inner loops run contiguously
        # over the candidates and vectorise
        for i in range(d):
            wi = w[i]
            for a in range(n):
                lin[a] += phi[r, i, a] * wi
            for j in range(jq):
                vij = vq[i, j]
                for a in range(n):
                    zq[j, a] += phi[r, i, a] * vij
            if safe:
                for j in range(jg):
                    vij = vg[i, j]
                    for a in range(n):
                        zg[j, a] += phi[r, i, a] * vij
                for c in range(m):
                    gic = gamma[i, c]
                    for a in range(n):
                        pred[c, a] += phi[r, i, a] * gic
        # Woodbury updates of the cached squared norms (x = phi - phi(a0) for qg)
        if jq > 0:
            _downdate(qq[r], zq, mq, acc)
        if safe and jg > 0:
            for j in range(jg):
                z0 = zg[j, 0]
                for a in range(n):
                    zg[j, a] -= z0
            _downdate(qg[r], zg, mg, acc)
        for a in range(n):
            q[a] = lin[a] + beta_1 * np.sqrt(qq[r, a])
            ok[a] = valid[r, a]
        if safe:
            nu_r = nu[r]
            for a in range(n):
                width[a] = beta_2 * np.sqrt(qg[r, a])
                q[a] += nu_r * horizon * width[a]
            for c in range(m):
                p0, up, low = pred[c, 0], upper[r, c], lower[r, c]
                for a in range(n):
                    x = pred[c, a] - p0
                    ok[a] = ok[a] & (x + width[a] <= up) & (x - width[a] >= low)
        ok[0] = True  # a0 is always admissible
        best = -np.inf
        for a in range(n):
            v = q[a] if ok[a] else -np.inf
            best = v if v > best else best
        out[r] = best if best < horizon else horizon


@numba.njit(cache=True, parallel=True, nogil=True)
def _values_numba(phi, valid, upper, lower, qq, qg, w, gamma, vq, mq, vg, mg, beta_1,
                  beta_2, nu, horizon, safe):  # pragma: no cover - compiled
    # Rows are independent, so the result does not depend on the number of threads.
    k = phi.shape[0]
    out = np.empty(k)
    blocks = (k + _ROW_BLOCK - 1) // _ROW_BLOCK
    for b in numba.prange(blocks):
        lo = b * _ROW_BLOCK
        hi = min(k, lo + _ROW_BLOCK)
        _values_rows(phi, valid, upper, lower, qq, qg, w, gamma, vq, mq, vg, mg, beta_1,
                     beta_2, nu, horizon, safe, lo, hi, out)
    return out


def values(*args):
    """V^k_{h+1} at every stored next state (the arguments of ``kernels._values_numpy``)."""
    return _values_numba(*args)


def set_num_threads(n: int) -> None:
    """Threads of the parallel loop over blocks of stored next states."""
    numba.set_num_threads(max(1, min(int(n), numba.config.NUMBA_NUM_THREADS)))
