"""Fast kernels of the backward induction (Algorithm 1, lines 9-12), behind small functions.

The backward induction evaluates, at every stored next state s'_tau and for every candidate
action a (a0 first), the optimistic Q^k_{h+1}(s', a) and whether a lies in A^k_{h+1}(s'),
and reduces to V^k_{h+1}(s') = min(max_{admissible} Q, H).  The expensive parts are the
two quadratic forms per pair, ||phi||^2 in (Lambda^Q)^-1 and ||x||^2 in (Lambda^gamma)^-1.
They are cached per pair and brought up to date with the samples added since the last
sync by the Woodbury identity,

    ||v||^2_{(L + U U^T)^-1} = ||v||^2_{L^-1} - z^T (I + U^T L^-1 U)^-1 z,  z = U^T L^-1 v,

which costs d j flops per pair for j new samples (j = 1 with every-episode updates)
instead of d^2; a periodic exact recomputation bounds the drift.

:func:`next_state_values` has two implementations with the same contract: a NumPy one
(always available) and a fused single-pass Numba one (used when numba is installed and
``SAFELSVI_KERNEL`` is not ``numpy``).  The slow, obvious twin of both is
``tests/agents/reference.py``.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

__all__ = ["KERNEL", "exact_quadratic_forms", "next_state_values", "set_num_threads"]

try:  # pragma: no cover - exercised when numba is installed
    import numba as _numba
except ImportError:  # pragma: no cover
    _numba = None


def _choose_kernel() -> str:
    wanted = os.environ.get("SAFELSVI_KERNEL", "auto").strip().lower()
    if wanted not in ("auto", "numpy", "numba"):
        raise ValueError(f"SAFELSVI_KERNEL must be auto, numpy or numba, got {wanted!r}")
    if wanted == "numba" and _numba is None:
        raise ImportError("SAFELSVI_KERNEL=numba but numba is not installed "
                          "(pip install safelsvi[fast])")
    if wanted == "auto":
        return "numba" if _numba is not None else "numpy"
    return wanted


#: The kernel in use: "numba" or "numpy".
KERNEL = _choose_kernel()


def exact_quadratic_forms(phi: np.ndarray, a: np.ndarray, centred: bool) -> np.ndarray:
    """x^T A x for every pair: x = phi (centred=False) or phi - phi(a0) (centred=True).

    phi: (k, d, n), candidates on the last axis with a0 first; returns (k, n).
    """
    x = phi - phi[:, :, :1] if centred else phi
    return np.maximum(np.sum(np.matmul(a, x) * x, axis=1), 0.0)


def _project(phi: np.ndarray, v: np.ndarray) -> np.ndarray:
    """phi^T v per pair: (k, d, n) x (d, c) -> (k, n, c)."""
    return np.einsum("kdn,dc->knc", phi, v, optimize=True)


def _woodbury_numpy(q: np.ndarray, phi: np.ndarray, v: np.ndarray, m: np.ndarray,
                    centred: bool) -> None:
    """In place: q -= z^T M z with z = V^T x per pair (x = phi or phi - phi(a0))."""
    z = _project(phi, v)  # (k, n, j)
    if centred:
        z = z - z[:, :1, :]
    q -= np.einsum("knj,knj->kn", z @ m, z)
    np.maximum(q, 0.0, out=q)


def _values_numpy(phi, valid, upper, lower, qq, qg, w, gamma, vq, mq, vg, mg, beta_1, beta_2,
                  nu, horizon, safe):
    if vq.shape[1]:
        _woodbury_numpy(qq, phi, vq, mq, centred=False)
    if safe and vg.shape[1]:
        _woodbury_numpy(qg, phi, vg, mg, centred=True)
    q = _project(phi, w[:, None])[..., 0] + beta_1 * np.sqrt(qq)
    if safe:
        width = beta_2 * np.sqrt(qg)
        q += nu[:, None] * horizon * width
        pred = _project(phi, gamma)
        pred -= pred[:, :1, :]
        wd = width[..., None]
        ok = (pred + wd <= upper[:, None, :]) & (pred - wd >= lower[:, None, :])
        admissible = valid & np.all(ok, axis=-1)
        admissible[:, 0] = True
    else:
        admissible = valid
    return np.minimum(np.max(np.where(admissible, q, -np.inf), axis=1), horizon)


_ROW_BLOCK = 64  # stored next states per parallel task


if _numba is not None:  # pragma: no branch

    @_numba.njit(cache=True, fastmath=True, nogil=True, inline="always")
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

    @_numba.njit(cache=True, fastmath=True, nogil=True)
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

    @_numba.njit(cache=True, parallel=True, nogil=True)
    def _values_numba(phi, valid, upper, lower, qq, qg, w, gamma, vq, mq, vg, mg, beta_1,
                      beta_2, nu, horizon, safe):  # pragma: no cover - compiled
        # Rows are independent, so the result does not depend on the number of threads.
        k = phi.shape[0]
        out = np.empty(k)
        blocks = (k + _ROW_BLOCK - 1) // _ROW_BLOCK
        for b in _numba.prange(blocks):
            lo = b * _ROW_BLOCK
            hi = min(k, lo + _ROW_BLOCK)
            _values_rows(phi, valid, upper, lower, qq, qg, w, gamma, vq, mq, vg, mg, beta_1,
                         beta_2, nu, horizon, safe, lo, hi, out)
        return out


def set_num_threads(n: int) -> None:
    """Threads of the Numba kernel (worker processes of a pool use 1)."""
    if _numba is not None:
        _numba.set_num_threads(max(1, min(int(n), _numba.config.NUMBA_NUM_THREADS)))


def next_state_values(phi: np.ndarray, valid: np.ndarray, upper: np.ndarray,
                      lower: np.ndarray, qq: np.ndarray, qg: np.ndarray, w: np.ndarray,
                      gamma: np.ndarray, vq: np.ndarray, mq: np.ndarray, vg: np.ndarray,
                      mg: np.ndarray, beta_1: float, beta_2: float, nu: Any, horizon: float,
                      safe: bool, kernel: str | None = None) -> np.ndarray:
    """V^k_{h+1}(s'_tau) for every stored next state, updating the cached norms in place.

    Args:
        phi: (k, d, n) candidate features at the next states (transposed), a0 in column 0.
        valid: (k, n) real candidates (False on padding).
        upper, lower: (k, m) translated thresholds at the next states (Remark 2.4).
        qq, qg: (k, n) cached ||phi||^2_{(Lambda^Q)^-1} and ||x||^2_{(Lambda^gamma)^-1},
            brought up to date in place by the Woodbury terms (vq, mq), (vg, mg).
        w: (d,) w^k_{h+1};  gamma: (d, m) gamma^k_{h+1}.
        vq, mq: (d, j) = L^-1 U and (j, j) = (I + U^T L^-1 U)^-1 for the Q Gram matrix
            (j = 0: no update); vg, mg the same for the safety Gram matrix.
        beta_1, beta_2, horizon: the radii and H.
        nu: the weight of the safety bonus, one number or one per stored next state (k,)
            (per-state nu(s) = 2/tau(s) of Remark 2.4).
        safe: False for LSVI-UCB (no safe set, no g bonus).

    Returns:
        (k,) values min(max over A^k_{h+1}(s') ∪ {a0} of Q^k_{h+1}(s', a), H).
    """
    use = kernel or KERNEL
    nu_rows = np.ascontiguousarray(np.broadcast_to(np.asarray(nu, dtype=float),
                                                   (phi.shape[0],)))
    args = (phi, valid, upper, lower, qq, qg, w, gamma, vq, mq, vg, mg, float(beta_1),
            float(beta_2), nu_rows, float(horizon), bool(safe))
    if use == "numba":
        return _values_numba(*args)
    return _values_numpy(*args)
