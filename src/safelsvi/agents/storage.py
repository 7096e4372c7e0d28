"""What the LSVI agents store per step h, and the sync of its cached quadratic forms.

Algorithm 1 uses all data of both phases: step h keeps the regressions Lambda^{k,Q}_h and
Lambda^{k,gamma}_h (with gamma^k_h), the rows (phi, x, r) that enter w^k_h, and, for the
backward induction, the candidate features at every stored next state s'_tau.  The
backward induction needs two quadratic forms per (stored transition, candidate) pair under
step h+1's Gram matrices, ||phi'||^2 in (Lambda^Q_{h+1})^-1 and ||x'||^2 in
(Lambda^gamma_{h+1})^-1.  They are cached per pair: a sync (:meth:`StepData.begin_sync`)
computes the forms of rows stored since the last one exactly and the Woodbury terms of
the samples added since, which the kernel applies in place to the older rows (see
:mod:`safelsvi.kernels`); :meth:`StepData.end_sync` records the state the cache is then
current with.  An exact recomputation every ``EXACT_EVERY`` syncs bounds the drift.

Two layouts hold the next-state candidate features:

* per pair (default): one (d, n_max) array per stored transition, as the kernel reads it;
* shared blocks (:class:`SharedCandidates`, under the 2^k schedule): a candidate set is
  split into the coordinates that are the same for every candidate (kept per transition:
  the state's part on Merge-v0, where phi(s, a) = [psi(s), chi(a)]) and the others, kept
  once per distinct block (the action grid on Merge-v0, one block per state on a finite
  problem); the kernel's batches are rebuilt from them bit for bit.  Memory is then linear
  in the transitions, not in the pairs.

Under the 2^k schedule the syncs become exact once the gap between two plans exceeds d
samples; the agent then drops the per-pair caches (:meth:`StepData.drop_cache`) and every
later backward induction computes the forms batch by batch without keeping them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from safelsvi import kernels
from safelsvi.estimators import RidgeRegression

try:  # np.einsum without optimize calls this, after its own Python-level argument handling
    from numpy._core.multiarray import c_einsum as _c_einsum
except ImportError:  # NumPy < 2
    try:
        from numpy.core.multiarray import c_einsum as _c_einsum
    except ImportError:
        _c_einsum = np.einsum

__all__ = ["CHUNK_PAIRS", "EXACT_EVERY", "Grow", "NormCache", "NormSync", "SharedCandidates",
           "StepData", "quad", "woodbury_terms"]

#: (transition, candidate) pairs evaluated per batch
CHUNK_PAIRS = 1 << 18
#: syncs of the cached quadratic forms between two exact recomputations (drift control)
EXACT_EVERY = 32


class Grow:
    """An append-only array with capacity doubling (memory linear in the rows stored)."""

    def __init__(self, row_shape: tuple[int, ...], dtype: Any = float, fill: Any = 0.0):
        self.row_shape, self.dtype, self.fill = row_shape, dtype, fill
        self.data = np.full((16, *row_shape), fill, dtype=dtype)
        self.n = 0

    def append(self, row: Any) -> None:
        if self.n == self.data.shape[0]:
            bigger = np.full((2 * self.n, *self.row_shape), self.fill, dtype=self.dtype)
            bigger[: self.n] = self.data
            self.data = bigger
        self.data[self.n] = row
        self.n += 1

    def widen(self, axis_len: int) -> None:
        """Pad the last axis (the candidate axis) of the rows to ``axis_len``."""
        pad = axis_len - self.row_shape[-1]
        if pad <= 0:
            return
        widths = [(0, 0)] * len(self.row_shape) + [(0, pad)]
        self.data = np.pad(self.data, widths, constant_values=self.fill)
        self.row_shape = (*self.row_shape[:-1], axis_len)

    @property
    def view(self) -> np.ndarray:
        return self.data[: self.n]


def woodbury_terms(inverse: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """V = L^-1 U^T and M = (I + U L^-1 U^T)^-1 for new samples U (j, d) (Woodbury)."""
    v = inverse @ u.T
    return v, np.linalg.inv(np.eye(u.shape[0]) + u @ v)


def quad(x: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Row-wise x^T A x over the last axis, clipped at 0 (rounding)."""
    return np.maximum(_c_einsum("...i,...i->...", x @ a, x), 0.0)


class SharedCandidates:
    """Next-state candidate sets as shared blocks plus per-transition coordinates.

    A candidate set phi (n + 1, d), a0 first, is stored as: a0's row; the coordinates j
    whose value is bit-for-bit the same for all n candidates (one number each, per
    transition); and the other coordinates, kept once per distinct (n, coordinates,
    values) block.  :meth:`chunk` rebuilds the kernel's (rows, d, n_max) batch exactly.
    """

    def __init__(self, d: int, remember: bool = False) -> None:
        self.d = d
        self.remember = remember  # the same candidate arrays come again (a finite problem)
        self.blocks: list[np.ndarray] = []  # (d, n_g): varying coordinates, 0 elsewhere
        self.masks: list[np.ndarray] = []  # (d,) the coordinates shared by the candidates
        self._index: dict[tuple[int, bytes, bytes], int] = {}
        # arrays already split (finite problems pass their cached candidate sets again):
        # id -> (the array, its block); the candidate sets are never written to
        self._seen: dict[int, tuple[np.ndarray, int]] = {}
        self.gid = Grow((), dtype=np.int64)
        self.a0 = Grow((d,))
        self.const = Grow((d,))
        self.n_max = 1

    def add(self, phi: np.ndarray) -> None:
        known = self._seen.get(id(phi))
        if known is not None and known[0] is phi:  # the same array again (a cached set)
            g = known[1]
            self.gid.append(g)
            self.a0.append(phi[0])
            self.const.append(phi[1] if phi.shape[0] > 1 else np.zeros(self.d))
            return
        cands = phi[1:]
        n = cands.shape[0]
        bits = cands.view(np.int64)  # bit equality: -0.0 and 0.0 are not merged
        shared = (np.all(bits == bits[:1], axis=0) if n else np.ones(self.d, dtype=bool))
        vary = np.ascontiguousarray(cands[:, ~shared])
        key = (n, shared.tobytes(), vary.tobytes())
        g = self._index.get(key)
        if g is None:
            block = np.zeros((self.d, n))
            block[~shared] = vary.T
            g = self._index[key] = len(self.blocks)
            self.blocks.append(block)
            self.masks.append(shared)
        self.gid.append(g)
        self.a0.append(phi[0])
        self.const.append(cands[0] if n else np.zeros(self.d))
        self.n_max = max(self.n_max, n + 1)
        if self.remember and len(self._seen) < 4096:
            self._seen[id(phi)] = (phi, g)  # the array is kept alive with its id

    def chunk(self, lo: int, hi: int, n_max: int) -> tuple[np.ndarray, np.ndarray]:
        """Rows [lo, hi) as the per-pair layout stores them: (rows, d, n_max) features
        (transposed, a0 in column 0, zeros on padding) and the (rows, n_max) valid mask."""
        rows = hi - lo
        phi = np.zeros((rows, self.d, n_max))
        valid = np.zeros((rows, n_max), dtype=bool)
        phi[:, :, 0] = self.a0.view[lo:hi]
        valid[:, 0] = True
        gid, const = self.gid.view[lo:hi], self.const.view[lo:hi]
        groups = np.unique(gid)
        for g in groups:
            sel = slice(None) if len(groups) == 1 else np.flatnonzero(gid == g)
            block, shared = self.blocks[g], self.masks[g]
            n = block.shape[1]
            part = np.repeat(block[None], rows if len(groups) == 1 else len(sel), axis=0)
            part[:, shared, :] = const[sel][:, shared, None]
            phi[sel, :, 1:n + 1] = part
            valid[sel, 1:n + 1] = True
        return phi, valid


class NormCache:
    """Sync state of the cached quadratic forms of step h's stored next-state candidates.

    The forms are taken under step h+1's Gram matrices; see :mod:`safelsvi.kernels`.
    """

    def __init__(self) -> None:
        self.rows = 0  # stored rows whose cached forms are current as of the last sync
        self.n_q = 0  # samples in Lambda^Q_{h+1} at the last sync
        self.n_g = 0  # samples in Lambda^gamma_{h+1} at the last sync
        self.inv_q: np.ndarray | None = None  # (Lambda^Q_{h+1})^-1 at the last sync
        self.inv_g: np.ndarray | None = None
        self.syncs = 0  # incremental syncs since the last exact recomputation


@dataclass
class NormSync:
    """One sync under way: rows [0, old) take the Woodbury ``terms``, [old, n) are exact."""

    old: int
    n: int
    chunk: int  # stored rows per batch
    exact: bool  # an exact recomputation of every row
    terms: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]  # vq, mq, vg, mg
    none: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]  # the same, no sample

    def blocks(self) -> tuple[tuple[int, int, tuple], tuple[int, int, tuple]]:
        """(start, stop, Woodbury terms) of the two row ranges, as the kernel takes them."""
        return (0, self.old, self.terms), (self.old, self.n, self.none)


class StepData:
    """Everything stored for step h, from both phases (Algorithm 1: all data is used)."""

    def __init__(self, d: int, m: int, lam: float, refactor_every: int, store_next: bool,
                 shared: bool = False, cached_candidates: bool = False):
        self.q_reg = RidgeRegression(d, lam, 0, refactor_every)  # Lambda^{k,Q}_h
        self.g_reg = RidgeRegression(d, lam, m, refactor_every)  # Lambda^{k,gamma}_h, gamma^k_h
        self.phi = Grow((d,))
        self.x = Grow((d,))
        self.reward = Grow(())
        self.store_next = store_next
        self.n_max = 1
        # candidate features at s'_tau, transposed (d, n) per row so that kernels run
        # contiguously over the candidates; padded with zeros up to n_max candidates
        self.next_phi = Grow((d, 1))
        self.next_valid = Grow((1,), dtype=bool, fill=False)
        self.next_upper = Grow((m,))
        self.next_lower = Grow((m,))
        # the shared-block layout (the per-pair arrays above then stay empty)
        self.shared = SharedCandidates(d, remember=cached_candidates) if shared else None
        # cached forms; None once dropped (every later sync is then exact and transient)
        self.qq: Grow | None = Grow((1,))  # cached ||phi'||^2 in (Lambda^Q_{h+1})^-1
        self.qg: Grow | None = Grow((1,))  # cached ||x'||^2 in (Lambda^gamma_{h+1})^-1
        self.cache = NormCache()

    @property
    def chunk_rows(self) -> int:
        """Stored rows per batch of the kernel (about ``CHUNK_PAIRS`` pairs)."""
        return max(1, CHUNK_PAIRS // max(1, self.n_max))

    def next_chunk(self, lo: int, hi: int) -> tuple[np.ndarray, np.ndarray]:
        """The next-state candidate features (rows, d, n_max) and valid mask of rows
        [lo, hi), in the per-pair layout (views of it, or rebuilt from shared blocks)."""
        if self.shared is not None:
            return self.shared.chunk(lo, hi, self.n_max)
        return self.next_phi.view[lo:hi], self.next_valid.view[lo:hi]

    def drop_cache(self) -> None:
        """Forget the cached forms: every later sync computes them exactly, batch by batch,
        without keeping them (for when the next sync would be exact anyway)."""
        self.qq = self.qg = None
        self.cache = NormCache()

    def add(self, phi: np.ndarray, x: np.ndarray, reward: float, cost_target: np.ndarray,
            nxt: Any) -> None:
        """One transition; ``nxt`` is the next state's candidate set (its ``phi``, a0 first,
        and translated thresholds ``upper``, ``lower``) or None at the last step."""
        self.q_reg.update(phi)
        self.g_reg.update(x, cost_target)
        self.phi.append(phi)
        self.x.append(x)
        self.reward.append(reward)
        if self.store_next and nxt is not None:
            n = nxt.phi.shape[0]
            if n > self.n_max:
                grown = [self.qq, self.qg] if self.qq is not None else []
                if self.shared is None:
                    grown += [self.next_phi, self.next_valid]
                for buf in grown:
                    buf.widen(n)
                self.n_max = n
            if self.shared is not None:
                self.shared.add(nxt.phi)
            else:
                row = np.zeros((nxt.phi.shape[1], self.n_max))
                row[:, :n] = nxt.phi.T
                valid = np.zeros(self.n_max, dtype=bool)
                valid[:n] = True
                self.next_phi.append(row)
                self.next_valid.append(valid)
            self.next_upper.append(nxt.upper)
            self.next_lower.append(nxt.lower)
            if self.qq is not None and self.qg is not None:
                self.qq.append(0.0)  # computed exactly at the next sync
                self.qg.append(0.0)

    def begin_sync(self, step: StepData, safe: bool) -> NormSync:
        """Bring the cached forms toward ``step`` (step h+1)'s Gram matrices: the rows
        without a current cache get exact forms now, the others the returned Woodbury terms
        of the samples added to step h+1's regressions since the last sync.  ``safe``: the
        safety forms ||x'||^2 are kept too (not for LSVI-UCB)."""
        reg_q, reg_g, cache = step.q_reg, step.g_reg, self.cache
        n, d = self.phi.n, self.phi.row_shape[0]
        assert self.qq is not None and self.qg is not None, "the cached forms were dropped"
        qq, qg = self.qq.view, self.qg.view
        exact = (cache.inv_q is None or cache.syncs >= EXACT_EVERY
                 or reg_q.n - cache.n_q > d or reg_g.n - cache.n_g > d)
        old = 0 if exact else cache.rows
        rows = self.chunk_rows
        for lo in range(old, n, rows):  # rows without a current cache: exact forms
            sl = slice(lo, min(n, lo + rows))
            phi, _ = self.next_chunk(lo, sl.stop)
            qq[sl] = kernels.exact_quadratic_forms(phi, reg_q.inverse, centred=False)
            if safe:
                qg[sl] = kernels.exact_quadratic_forms(phi, reg_g.inverse, centred=True)
        none_v, none_m = np.zeros((d, 0)), np.zeros((0, 0))
        vq, mq, vg, mg = none_v, none_m, none_v, none_m
        if old:  # Woodbury terms of the samples added since the last sync
            vq, mq = woodbury_terms(cache.inv_q, step.phi.view[cache.n_q:reg_q.n])
            if safe:
                vg, mg = woodbury_terms(cache.inv_g, step.x.view[cache.n_g:reg_g.n])
        return NormSync(old, n, rows, exact, (vq, mq, vg, mg), (none_v, none_m, none_v, none_m))

    def end_sync(self, step: StepData, sync: NormSync) -> None:
        """The cached forms are now current with step h+1's regressions."""
        reg_q, reg_g, cache = step.q_reg, step.g_reg, self.cache
        cache.rows, cache.n_q, cache.n_g = sync.n, reg_q.n, reg_g.n
        cache.inv_q, cache.inv_g = reg_q.inverse.copy(), reg_g.inverse.copy()
        cache.syncs = 0 if sync.exact else cache.syncs + 1
