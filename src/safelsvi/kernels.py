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
(always available) and a fused single-pass Numba one (:mod:`safelsvi.kernels_numba`, when
numba is installed).  ``SAFELSVI_KERNEL`` picks one (``numpy``, ``numba``) or lets each
run start on NumPy and move to Numba once its work pays for Numba's import (``auto``, the
default; :func:`kernel_for`).  The slow, obvious twin of both is
``tests/agents/reference.py``.
"""

from __future__ import annotations

import importlib.util
import os
import warnings
from typing import Any

import numpy as np

__all__ = ["KERNEL", "NUMBA_AFTER_PAIRS", "NUMBA_AVAILABLE", "exact_quadratic_forms",
           "kernel_for", "next_state_values", "set_num_threads"]

#: Whether numba is installed (the ``fast`` extra); it is imported only when first used.
NUMBA_AVAILABLE = importlib.util.find_spec("numba") is not None

#: Pairs (stored next state x candidate) a run evaluates with the NumPy kernel before
#: ``auto`` moves it to the Numba one.  Numba's import and the load of the compiled
#: kernel from its cache cost about one second, which the NumPy kernel spends on about
#: 10^7 pairs (50 to 130 ns a pair against 10 to 20 ns); a run that stays below this never
#: pays it, and a longer one pays it once it has done that much work.
NUMBA_AFTER_PAIRS = 10_000_000


def _choose_kernel() -> str:
    wanted = os.environ.get("SAFELSVI_KERNEL", "auto").strip().lower()
    if wanted not in ("auto", "numpy", "numba"):
        raise ValueError(f"SAFELSVI_KERNEL must be auto, numpy or numba, got {wanted!r}")
    if wanted == "numba" and not NUMBA_AVAILABLE:
        raise ImportError("SAFELSVI_KERNEL=numba but numba is not installed "
                          "(pip install safelsvi[fast])")
    if wanted == "auto" and not NUMBA_AVAILABLE:
        return "numpy"
    return wanted


#: The kernel setting: "numpy", "numba", or "auto" (NumPy for a run's first
#: ``NUMBA_AFTER_PAIRS`` pairs, Numba after; "numpy" when numba is not installed).
KERNEL = _choose_kernel()

_compiled: Any = None  # safelsvi.kernels_numba once imported
_threads: int | None = None  # set_num_threads before the import
_numba_broken: str | None = None  # why numba, installed, failed to import (auto only)


def kernel_for(pairs_done: int) -> str:
    """The kernel of a call made after a run has evaluated ``pairs_done`` pairs.

    The rule depends on the run's own work only, so a run's results do not depend on what
    ran before it in the same process (unless numba, installed, fails to import: then
    ``auto`` stays on NumPy, with a warning)."""
    if KERNEL != "auto":
        return KERNEL
    return ("numba" if pairs_done >= NUMBA_AFTER_PAIRS and _numba_broken is None
            else "numpy")


def _numba_kernel() -> Any:
    """:mod:`safelsvi.kernels_numba`, imported at the first call that uses it; None under
    ``auto`` when numba is installed but does not import (a warning says why, once)."""
    global _compiled, _numba_broken
    if _compiled is None:
        if _numba_broken is not None:
            return None
        try:
            # numba's import and the cached compiled code load only when a run gains
            from safelsvi import kernels_numba
        except ImportError as exc:
            if KERNEL == "numba":
                raise ImportError(f"SAFELSVI_KERNEL=numba but numba does not import: "
                                  f"{exc}") from exc
            _numba_broken = str(exc)
            warnings.warn(f"numba is installed but does not import ({exc}); the NumPy "
                          "kernel runs instead (SAFELSVI_KERNEL=numpy silences this)",
                          RuntimeWarning, stacklevel=3)
            return None
        if _threads is not None:
            kernels_numba.set_num_threads(_threads)
        _compiled = kernels_numba
    return _compiled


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


def set_num_threads(n: int) -> None:
    """Threads of the Numba kernel (worker processes of a pool use 1), now or at its
    import."""
    global _threads
    _threads = int(n)
    if _compiled is not None:
        _compiled.set_num_threads(_threads)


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
        kernel: "numpy" or "numba"; by default ``KERNEL`` ("numba" under ``auto``: a
            caller that counts its work passes :func:`kernel_for` of it).  "numba" runs
            the NumPy kernel under ``auto`` when numba does not import (with a warning).

    Returns:
        (k,) values min(max over A^k_{h+1}(s') ∪ {a0} of Q^k_{h+1}(s', a), H).
    """
    use = kernel or ("numba" if KERNEL == "auto" else KERNEL)
    nu_rows = np.ascontiguousarray(np.broadcast_to(np.asarray(nu, dtype=float),
                                                   (phi.shape[0],)))
    args = (phi, valid, upper, lower, qq, qg, w, gamma, vq, mq, vg, mg, float(beta_1),
            float(beta_2), nu_rows, float(horizon), bool(safe))
    if use == "numba":
        compiled = _numba_kernel()
        if compiled is not None:
            return compiled.values(*args)
    return _values_numpy(*args)
