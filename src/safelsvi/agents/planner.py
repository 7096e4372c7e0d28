"""The backward induction of Algorithm 1 (lines 9-12), with or without the safe set.

One :class:`Planner` serves all three learners.  NCS-LSVI and SLUCB-QVI give it a
:class:`SafeSet` (beta_2 and nu): then Q^k_h = <phi, w> + beta_1 ||phi||_{(Lambda^Q)^-1}
+ nu beta_2 ||x||_{(Lambda^gamma)^-1} H and the max defining V^k_{h+1} runs over the
estimated safe set A^k_{h+1}(s') ∪ {a0}.  LSVI-UCB (Jin et al. 2020) gives it none: the
same regression and the same bonus beta_1 ||phi||, with the max over every candidate.

The values at the stored next states are batched over all (transition, candidate) pairs
by :func:`safelsvi.kernels.next_state_values`, on quadratic forms cached per pair
(:mod:`safelsvi.agents.storage`); :func:`evaluate` is the same computation at batches of
candidate sets (the greedy action, line 13, at one state).  The slow, obvious twin of
both lives in ``tests/agents/reference.py``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from safelsvi import kernels
from safelsvi.agents.storage import StepData, quad

__all__ = ["Params", "Planner", "Reach", "SafeSet", "choose", "evaluate", "expansion_targets",
           "q_base", "q_bonus", "reachable", "safety_bonus", "safety_width", "sphere_probe"]


@dataclass
class Params:
    """What Q^k_h and A^k_h(s) need at step h (Algorithm 1, lines 10-12)."""

    w: np.ndarray  # w^k_h, (d,); or (M, d) perturbed fits, Q the max over them (LSVI-PHE)
    q_inverse: np.ndarray  # (Lambda^{k,Q}_h)^-1 frozen at the last update
    gamma: np.ndarray  # gamma^k_h, (d, m)
    g_inverse: np.ndarray  # (Lambda^{k,gamma}_h)^-1
    beta_2: float


@dataclass(frozen=True, eq=False)
class Reach:
    """What ``expansion_target="reachable"`` asks of a target: the probes left to admit it,
    ``remaining`` = K - k at the last plan (every remaining episode one probe at its state),
    one number or one per state (``expansion_reach="visits"``: the visits expected there),
    and, with ``expansion_step="sphere"``, the radius r(s) of D^eps(s) per state (None:
    probes through admitted candidates only)."""

    remaining: Any
    radius: np.ndarray | None = None


def q_bonus(phi: np.ndarray, p: Params, beta_1: float) -> np.ndarray:
    """b^k_h = beta_1 ||phi||_{(Lambda^{k,Q}_h)^-1} (line 12), shape (...)."""
    return beta_1 * np.sqrt(quad(phi, p.q_inverse))


def safety_width(x: np.ndarray, p: Params) -> np.ndarray:
    """beta_2 ||x||_{(Lambda^{k,gamma}_h)^-1}, x = phi(s, a) - phi(s, a0): the half-width of
    the confidence interval of <x, gamma*> (line 11), shape (...)."""
    return p.beta_2 * np.sqrt(quad(x, p.g_inverse))


def safety_bonus(width: np.ndarray, nu: Any, horizon: int) -> np.ndarray:
    """g^k_{h,nu} = nu beta_2 ||x||_{(Lambda^gamma)^-1} H (Eq. bonus_term_non_Convex) from
    ``width`` = beta_2 ||x||; ``nu`` is one number or one per state (the leading axes)."""
    return np.asarray(nu, dtype=float)[..., None] * width * horizon


def q_base(phi: np.ndarray, p: Params, beta_1: float) -> np.ndarray:
    """<phi, w^k_h> + b^k_h (line 12 without the safety bonus; with M perturbed fits the max
    over them of <phi, w_m>): what of Q changes only when w is recomputed, shape (...)."""
    lin = phi @ p.w if p.w.ndim == 1 else np.max(phi @ p.w.T, axis=-1)
    return lin + q_bonus(phi, p, beta_1)


def evaluate(phi: np.ndarray, valid: np.ndarray, upper: np.ndarray, lower: np.ndarray,
             p: Params, beta_1: float, nu: Any, horizon: int, with_safe_set: bool,
             base: np.ndarray | None = None, x: np.ndarray | None = None,
             one_sided: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Q^k_h and the admissibility of A^k_h(s) ∪ {a0} for batches of candidate sets.

    Args:
        phi: (..., n, d) features, a0 at index 0 of the candidate axis.
        valid: (..., n) which entries are real candidates (padding is False).
        upper, lower: (..., m) thresholds translated by a0's value.
        with_safe_set: False for the planner without a safe set (LSVI-UCB): Q has the
            bonus beta_1 ||phi|| alone and every valid candidate is admissible (the
            kernel's ``safe``).
        base: :func:`q_base` of these features and parameters, if already computed.
        x: ``phi - phi[..., :1, :]``, if already computed.
        one_sided: every entry of ``lower`` is -inf (the lower side is then not tested).

    Returns:
        Q of shape (..., n) and admissible of shape (..., n).
    """
    # Q^k_h(s,a) = <phi, w> + beta_1 ||phi||_{(Lambda^Q)^-1} + g   (line 12, bonus b^k_h);
    # with M perturbed fits (LSVI-PHE) the max over them of <phi, w_m>, and beta_1 = 0
    q = q_base(phi, p, beta_1) if base is None else base
    if not with_safe_set:
        return q, valid
    if x is None:
        x = phi - phi[..., :1, :]  # x = phi(s,a) - phi(s,a0)
    width = safety_width(x, p)
    q = q + safety_bonus(width, nu, horizon)
    pred = x @ p.gamma  # <x, gamma^k_h>, (..., n, m)
    w = width[..., None]
    # A^k_h(s): <x, gamma> + beta_2 ||x|| <= tau - tau0 (and the lower side when two-sided)
    ok = pred + w <= upper[..., None, :]
    if not one_sided:  # every lower bound -inf: pred - w >= -inf wherever pred + w <= upper
        ok = ok & (pred - w >= lower[..., None, :])
    admissible = valid & (ok[..., 0] if ok.shape[-1] == 1 else ok.all(axis=-1))
    admissible[..., 0] = True  # a0 is always admissible
    return q, admissible


def expansion_targets(q: np.ndarray, admissible: np.ndarray, phi: np.ndarray,
                      valid: np.ndarray, upper: np.ndarray, lower: np.ndarray, p: Params,
                      estimated: bool = False, reach: Reach | None = None
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Expansion's target t at each state, shared by :func:`choose` and
    :func:`sphere_probe`: the plausibly safe candidate outside A^k_h(s) of largest Q (with
    ``estimated``, ``expansion_target="estimated"``: only those whose point estimate
    <x, gamma^k> is within the bounds, the ones the data could admit; with ``reach``,
    ``expansion_target="reachable"``: of those, only the ones :func:`reachable` within the
    run's remaining episodes).

    Returns (gain (...,): t's Q beats every admitted one; x_t (..., d); info (..., N): each
    candidate's Sherman-Morrison reduction (x_a^T Lambda^-1 x_t)^2 / (1 + x_a^T Lambda^-1
    x_a) of t's width, over every candidate)."""
    x = phi - phi[..., :1, :]
    w = safety_width(x, p)[..., None]
    pred = x @ p.gamma
    plausible = (valid & ~admissible & np.all((pred - w <= upper[..., None, :])
                                              & (pred + w >= lower[..., None, :]), axis=-1))
    if estimated or reach is not None:
        plausible &= np.all((pred <= upper[..., None, :]) & (pred >= lower[..., None, :]),
                            axis=-1)
    xg = x @ p.g_inverse  # rows x_a^T Lambda^-1, shared with reachable
    if reach is not None:
        plausible &= _reachable_where(plausible, x, pred, admissible, upper, lower, p, reach,
                                      xg)
    q_target = np.where(plausible, q, -np.inf)
    target = np.argmax(q_target, axis=-1)
    gain = (np.take_along_axis(q_target, target[..., None], axis=-1)[..., 0]
            > np.max(np.where(admissible, q, -np.inf), axis=-1))
    x_t = np.take_along_axis(x, target[..., None, None], axis=-2)[..., 0, :]  # (..., d)
    info = np.sum(xg * x_t[..., None, :], axis=-1) ** 2 / (1.0 + np.sum(xg * x, axis=-1))
    return gain, x_t, info


def _reachable_where(plausible: np.ndarray, x: np.ndarray, pred: np.ndarray,
                     admissible: np.ndarray, upper: np.ndarray, lower: np.ndarray, p: Params,
                     reach: Reach, xg: np.ndarray) -> np.ndarray:
    """:func:`reachable`, computed only at the states (leading positions) with a plausible
    target, False elsewhere: only there can it change ``plausible``.  Each state's numbers
    are those of the whole batch (every operation is per state)."""
    rows = np.any(plausible, axis=-1)
    out = np.zeros(plausible.shape, dtype=bool)
    if not rows.any():
        return out
    if plausible.ndim == 1:  # one state, no leading axes
        return reachable(x, pred, admissible, upper, lower, p, reach, xg)

    def at(value: Any) -> Any:  # one number, or one per state
        return value if value is None or np.ndim(value) == 0 else np.asarray(value)[rows]

    out[rows] = reachable(x[rows], pred[rows], admissible[rows], upper[rows], lower[rows], p,
                          Reach(at(reach.remaining), at(reach.radius)), xg[rows])
    return out


def reachable(x: np.ndarray, pred: np.ndarray, admissible: np.ndarray, upper: np.ndarray,
              lower: np.ndarray, p: Params, reach: Reach,
              xg: np.ndarray | None = None) -> np.ndarray:
    """Whether each candidate could enter A^k_h(s) within ``reach.remaining`` = m probes,
    shape (..., N): its width after m repeats of the one row that shrinks it most is within
    its margin, beta_2^2 (||x_t||^2 - red_m) <= margin^2 with margin = min over the bounds
    of tau - tau0 - <x_t, gamma^k> (and <x_t, gamma^k> minus the lower bound), the test of
    A^k_h(s) at the current estimate.  m repeats of a row y enter Lambda^gamma_h as m y y^T,
    so by Sherman-Morrison red_m = m (y^T Lambda^-1 x_t)^2 / (1 + m y^T Lambda^-1 y); y runs
    over the admitted candidates' x_a and, with ``reach.radius``, every point of norm r(s),
    the best of them along (Lambda + m r^2 I)^-1 x_t (:func:`sphere_probe`'s argument with
    sqrt(m) r in place of r); m is one number or one per state (the leading axes).  A
    projection, not a bound: it counts m probes at this state (every remaining episode, or
    with ``expansion_reach="visits"`` the visits expected there), but not a mix of rows
    (which can shrink a width faster than any one repeated), nor the rows other states add
    at step h, nor the estimate's drift, so it may drop a target that a run of this length
    would admit.  It reads the estimates only: A^k_h(s) and safety are untouched."""
    if np.ndim(reach.remaining) == 0:
        m: Any = float(max(reach.remaining, 0))
        m_n, m_nn = m, m
    else:  # one count per state (the leading axes)
        m = np.maximum(np.asarray(reach.remaining, dtype=float), 0.0)
        m_n, m_nn = m[..., None], m[..., None, None]
    g = p.g_inverse
    xg = x @ g if xg is None else xg  # rows x_a^T Lambda^-1, (..., N, d)
    norm2 = np.sum(xg * x, axis=-1)  # ||x||^2_{Lambda^-1}, (..., N)
    cross = xg @ np.swapaxes(x, -1, -2)  # x_a^T Lambda^-1 x_t, (..., N_a, N_t)
    reduction = m_nn * cross ** 2 / (1.0 + m_nn * norm2[..., :, None])
    best = np.max(np.where(admissible[..., :, None], reduction, 0.0), axis=-2)
    if reach.radius is not None:
        r = np.asarray(reach.radius, dtype=float)
        shift = np.eye(g.shape[-1]) + m_nn * r[..., None, None] ** 2 * g
        u = np.swapaxes(np.linalg.solve(shift, np.swapaxes(xg, -1, -2)), -1, -2)  # (..., N, d)
        norm = np.sqrt(np.sum(u * u, axis=-1))
        y = r[..., None, None] * u / np.where(norm > 0, norm, 1.0)[..., None]
        yg = y @ g
        sphere = m_n * np.sum(yg * x, axis=-1) ** 2 / (1.0 + m_n * np.sum(yg * y, axis=-1))
        best = np.maximum(best, np.where((norm > 0) & (r[..., None] > 0), sphere, 0.0))
    left = p.beta_2 ** 2 * np.maximum(norm2 - best, 0.0)  # the width^2 after m probes
    with np.errstate(invalid="ignore"):  # inf - inf cannot occur: pred is finite
        margin = np.min(np.minimum(upper[..., None, :] - pred, pred - lower[..., None, :]),
                        axis=-1)
    return (margin >= 0.0) & (left <= margin ** 2)


def choose(q: np.ndarray, admissible: np.ndarray, phi: np.ndarray, valid: np.ndarray,
           upper: np.ndarray, lower: np.ndarray, p: Params, expansion: bool,
           estimated: bool = False, reach: Reach | None = None,
           target: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Line 13: the index of argmax over A^k_h(s) ∪ {a0} of Q^k_h(s, .), shape (...).

    With ``expansion`` (``safe_set_expansion=True``), where the best *plausibly safe*
    candidate outside A^k_h(s) (its lower confidence bound within the bounds,
    <x, gamma> - beta_2 ||x|| <= tau - tau0, but not admitted) has a larger Q than every
    admitted one, the index is instead the admitted action whose difference x_a most
    shrinks that target's width: argmax over A^k_h(s) of the Sherman-Morrison reduction
    (x_a^T Lambda^-1 x_t)^2 / (1 + x_a^T Lambda^-1 x_a) of ||x_t||^2_{(Lambda^gamma_h)^-1}.
    The played action is still in A^k_h(s) ∪ {a0}, so the safety argument is untouched;
    the values V^k_{h+1} of the backward induction are the paper's.  Expansion stops at
    a state once its best plausible candidate is admitted, shown unsafe (its lower bound
    above tau - tau0) or no better than the admitted ones.  With ``estimated``
    (``expansion_target="estimated"``) the target must also have its point estimate
    <x, gamma^k> within the bounds, and with ``reach`` (``expansion_target="reachable"``)
    :func:`reachable` too (:func:`expansion_targets`).  ``target``: that function's
    result for these arguments, where the caller computed it already (it is shared with
    :func:`sphere_probe`).
    """
    best = np.argmax(np.where(admissible, q, -np.inf), axis=-1)
    if not expansion:
        return best
    gain, _, info = (expansion_targets(q, admissible, phi, valid, upper, lower, p, estimated,
                                       reach) if target is None else target)
    info = np.where(admissible, info, -np.inf)
    expander = np.argmax(info, axis=-1)
    useful = np.take_along_axis(info, expander[..., None], axis=-1)[..., 0] > 0.0
    return np.where(gain & useful, expander, best)


def sphere_probe(q: np.ndarray, admissible: np.ndarray, phi: np.ndarray, valid: np.ndarray,
                 upper: np.ndarray, lower: np.ndarray, p: Params,
                 radius: np.ndarray, estimated: bool = False, reach: Reach | None = None,
                 target: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Where the expansion of :func:`choose` should step on D^eps(s) instead
    (``expansion_step="sphere"``), and the direction, batched over states.

    The target t is :func:`choose`'s: the plausibly safe candidate outside A^k_h(s) of
    largest Q (with ``estimated``, among those whose point estimate is within the bounds;
    with ``reach``, of those the ones :func:`reachable` in the run's remaining episodes),
    where it beats every admitted one.  Its width shrinks by the
    Sherman-Morrison reduction (y^T Lambda^-1 x_t)^2 / (1 + y^T Lambda^-1 y) when the row y
    enters Lambda^gamma_h.  Among the points of D^eps(s), of norm ``radius`` (r(s) =
    min(eps, threshold(s) / S)), the largest reduction is along u = (Lambda + r^2 I)^-1 x_t
    (on ||y|| = r the reduction is the Rayleigh quotient (y^T a)^2 / y^T (I / r^2 +
    Lambda^-1) y with a = Lambda^-1 x_t, largest at y parallel to (I / r^2 +
    Lambda^-1)^-1 a); the step is taken where it beats the best admitted candidate's.
    Returns (probe (...,), direction (..., d)).  Every such step has ||x|| <= r(s), so it
    is safe by phase 1's argument (Cauchy-Schwarz, Section 4), whatever its direction.
    ``target``: :func:`expansion_targets`'s result for these arguments, as in
    :func:`choose`.
    """
    gain, x_t, info = (expansion_targets(q, admissible, phi, valid, upper, lower, p,
                                         estimated, reach) if target is None else target)
    helper = np.max(np.where(admissible, info, -np.inf), axis=-1)
    g = p.g_inverse
    a = x_t @ g  # Lambda^-1 x_t (symmetric inverse)
    # u = (Lambda + r^2 I)^-1 x_t = (I + r^2 Lambda^-1)^-1 Lambda^-1 x_t
    shift = np.eye(g.shape[0]) + radius[..., None, None] ** 2 * g
    u = np.linalg.solve(shift, a[..., None])[..., 0]
    norm = np.sqrt(np.sum(u * u, axis=-1))
    y = radius[..., None] * u / np.where(norm > 0, norm, 1.0)[..., None]
    yg = y @ g
    sphere = np.sum(yg * x_t, axis=-1) ** 2 / (1.0 + np.sum(yg * y, axis=-1))
    probe = gain & (norm > 0) & (radius > 0) & (sphere > helper)
    return probe, u


@dataclass
class SafeSet:
    """What the estimated safe set A^k_h(s) adds to the planner (lines 11-12).

    ``beta_2(h)`` is the radius at step h; ``nu_at(upper, lower)`` the weight nu of the
    safety bonus g^k_{h,nu} at states with these translated thresholds (one number, or
    one per state).  gamma^k_h and Lambda^gamma_h come from the stored data.
    """

    beta_2: Callable[[int], float]
    nu_at: Callable[[np.ndarray, np.ndarray], Any]


class Planner:
    """w^k_h for h = H..1 from the stored data of ``steps``, and Q^k_h / A^k_h at a state.

    ``w``, ``q_inverse`` and ``planned_logdet`` are frozen at the last :meth:`plan`.
    """

    def __init__(self, steps: list[StepData], horizon: int, dim: int, lam: float,
                 safe_set: SafeSet | None) -> None:
        self.steps, self.H, self.d = steps, horizon, dim
        self.safe_set = safe_set
        self.w: list[np.ndarray] = [np.zeros(dim) for _ in range(horizon)]
        self.q_inverse: list[np.ndarray] = [np.eye(dim) / lam for _ in range(horizon)]
        self.planned_logdet = [-math.inf] * horizon
        #: (stored next state, candidate, draw) triples evaluated by the kernel so far:
        #: what ``kernels.kernel_for`` decides this run's kernel from
        self.pairs_evaluated = 0

    @property
    def with_safe_set(self) -> bool:
        return self.safe_set is not None

    def params(self, h: int) -> Params:
        """w^k_h, (Lambda^Q_h)^-1, gamma^k_h, (Lambda^gamma_h)^-1 and beta_2 at step h."""
        g = self.steps[h].g_reg
        beta_2 = self.safe_set.beta_2(h) if self.safe_set is not None else 0.0
        return Params(self.w[h], self.q_inverse[h], g.estimate(), g.inverse, beta_2)

    def nu_at(self, upper: np.ndarray, lower: np.ndarray) -> Any:
        """nu of the safety bonus at states with these thresholds (0 without a safe set)."""
        return self.safe_set.nu_at(upper, lower) if self.safe_set is not None else 0.0

    def plan(self, beta_1: float, keep_cache: bool = True,
             perturbation: Callable[[int, np.ndarray], np.ndarray] | None = None) -> None:
        """Lines 9-11: backward over h = H..1, regress w^k_h on r + V^k_{h+1}(s').

        ``keep_cache=False``: the next plan's syncs will be exact (more than d samples
        apart), so the per-pair caches are dropped after this one
        (:meth:`~.storage.StepData.drop_cache`).  ``perturbation(h, inverse)``: LSVI-PHE's
        (M, d) offsets of the fit at step h, given (Lambda^Q_h)^-1; w^k_h is then the
        (M, d) array w_hat + offsets, and Q the max over its rows."""
        for h in reversed(range(self.H)):
            data = self.steps[h]
            y = data.reward.view.copy()
            if h + 1 < self.H and data.phi.n:
                y += self.next_values(h, beta_1)
                if not keep_cache:
                    data.drop_cache()
            # w^k_h = (Lambda^{k,Q}_h)^-1 sum_tau phi_tau y_tau   (Eq. Alg_Est_Lambda_1)
            self.w[h] = data.q_reg.solve(data.phi.view.T @ y) if data.phi.n else np.zeros(self.d)
            self.q_inverse[h] = data.q_reg.inverse.copy()
            self.planned_logdet[h] = data.q_reg.logdet
            if perturbation is not None:
                self.w[h] = self.w[h][None, :] + perturbation(h, self.q_inverse[h])

    def next_values(self, h: int, beta_1: float) -> np.ndarray:
        """V^k_{h+1}(s'_tau) = min(max_{a in A^k_{h+1}(s') ∪ {a0}} Q^k_{h+1}(s', a), H).

        Batched over all (stored transition, candidate) pairs by
        :func:`safelsvi.kernels.next_state_values`; the quadratic forms are cached per pair
        and updated with the samples added to step h+1's regressions since the last sync.
        """
        data, step = self.steps[h], self.steps[h + 1]
        safe = self.with_safe_set
        upper, lower = data.next_upper.view, data.next_lower.view
        p = self.params(h + 1)
        if data.qq is None or data.qg is None:  # caches dropped: exact forms, not kept
            return self._transient_next_values(h, beta_1, p)
        sync = data.begin_sync(step, safe)
        qq, qg = data.qq.view, data.qg.view
        out = np.empty(sync.n)
        # rows [0, old) apply the Woodbury terms, rows [old, n) are already exact
        for start, stop, terms in sync.blocks():
            for lo in range(start, stop, sync.chunk):
                sl = slice(lo, min(stop, lo + sync.chunk))
                phi, valid = data.next_chunk(lo, sl.stop)
                use = self._kernel(phi, p.w)
                out[sl] = self._over_draws(
                    p.w, terms, sync.none,
                    lambda w, t, phi=phi, valid=valid, sl=sl, use=use: kernels.next_state_values(
                        phi, valid, upper[sl], lower[sl], qq[sl], qg[sl], w, p.gamma, *t,
                        beta_1, p.beta_2, self.nu_at(upper[sl], lower[sl]), self.H, safe,
                        kernel=use))
        data.end_sync(step, sync)
        return out

    def _kernel(self, phi: np.ndarray, w: np.ndarray) -> str:
        """The kernel of the next chunk of ``phi`` ((k, d, n)), by :func:`kernels.kernel_for`
        of this run's work so far, which then counts the chunk's pairs (times the draws)."""
        use = kernels.kernel_for(self.pairs_evaluated)
        self.pairs_evaluated += phi.shape[0] * phi.shape[2] * (1 if w.ndim == 1 else len(w))
        return use

    @staticmethod
    def _over_draws(w: np.ndarray, terms: tuple, none: tuple,
                    values: Callable[[np.ndarray, tuple], np.ndarray]) -> np.ndarray:
        """``values(w, terms)`` for one fit; the max over the rows of an (M, d) ``w``
        (max_a max_m = max_m max_a, and min(., H) commutes with the max).  The Woodbury
        ``terms`` update the cached forms in place: the first draw applies them, the
        others find the forms current."""
        if w.ndim == 1:
            return values(w, terms)
        out = values(np.ascontiguousarray(w[0]), terms)
        for row in w[1:]:
            np.maximum(out, values(np.ascontiguousarray(row), none), out=out)
        return out

    def _transient_next_values(self, h: int, beta_1: float, p: Params) -> np.ndarray:
        """:meth:`next_values` with exact forms computed batch by batch and not kept."""
        data, step = self.steps[h], self.steps[h + 1]
        safe = self.with_safe_set
        upper, lower = data.next_upper.view, data.next_lower.view
        n, rows = data.phi.n, data.chunk_rows
        none_v, none_m = np.zeros((self.d, 0)), np.zeros((0, 0))
        out = np.empty(n)
        for lo in range(0, n, rows):
            sl = slice(lo, min(n, lo + rows))
            phi, valid = data.next_chunk(lo, sl.stop)
            qq = kernels.exact_quadratic_forms(phi, step.q_reg.inverse, centred=False)
            qg = (kernels.exact_quadratic_forms(phi, step.g_reg.inverse, centred=True)
                  if safe else np.zeros_like(qq))
            none = (none_v, none_m, none_v, none_m)
            use = self._kernel(phi, p.w)
            out[sl] = self._over_draws(
                p.w, none, none,
                lambda w, t, phi=phi, valid=valid, sl=sl, qq=qq, qg=qg, use=use:
                kernels.next_state_values(phi, valid, upper[sl], lower[sl], qq, qg, w,
                                          p.gamma, *t, beta_1, p.beta_2,
                                          self.nu_at(upper[sl], lower[sl]), self.H, safe,
                                          kernel=use))
        return out

    def exact_next_values(self, h: int, beta_1: float) -> np.ndarray:
        """V^k_{h+1}(s'_tau) as :meth:`next_values` gives it, from exact quadratic forms
        and without touching the caches (for diagnostics; not the fast path)."""
        data, step = self.steps[h], self.steps[h + 1]
        phi, valid = data.next_chunk(0, data.phi.n)
        qq = kernels.exact_quadratic_forms(phi, step.q_reg.inverse, centred=False)
        qg = kernels.exact_quadratic_forms(phi, step.g_reg.inverse, centred=True)
        p = self.params(h + 1)
        none_v, none_m = np.zeros((self.d, 0)), np.zeros((0, 0))
        upper, lower = data.next_upper.view, data.next_lower.view
        none = (none_v, none_m, none_v, none_m)
        # a diagnostic pass: its pairs are not counted, so asking for it does not move
        # the run's switch to the Numba kernel (kernel_for reads the plans' work only)
        return self._over_draws(
            p.w, none, none,
            lambda w, t: kernels.next_state_values(phi, valid, upper, lower, qq, qg, w,
                                                   p.gamma, *t, beta_1, p.beta_2,
                                                   self.nu_at(upper, lower), self.H,
                                                   self.with_safe_set,
                                                   kernel=kernels.kernel_for(
                                                       self.pairs_evaluated)))

    def q_and_admissible(self, phi: np.ndarray, upper: np.ndarray, lower: np.ndarray,
                         h: int, beta_1: float, nu: Any) -> tuple[np.ndarray, np.ndarray]:
        """Q^k_h(s, .) and the membership of A^k_h(s) ∪ {a0} over features ``phi`` (a0
        first) at one state with translated thresholds ``upper``, ``lower``."""
        valid = np.ones(phi.shape[0], dtype=bool)
        return evaluate(phi, valid, upper, lower, self.params(h), beta_1, nu, self.H,
                        self.with_safe_set)
