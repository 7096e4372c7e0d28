"""NCS-LSVI (Algorithm 1 of the paper) and its special case SLUCB-QVI (K' = 0).

Read beside the paper's Algorithm 1 (Section 4).  Notation in code:

=====================  ===================================================================
paper                  code
=====================  ===================================================================
h = 1..H               ``h = 0..H-1``
phi(s, a)              ``Phi`` (a batch: one row per candidate, a0 first)
x = phi(s,a)-phi(s,a0) ``X``
Lambda^{k,Q}_h         ``self.steps[h].q_reg`` (its inverse: ``.inverse``)
Lambda^{k,gamma}_h     ``self.steps[h].g_reg``
gamma^k_h              ``g_reg.estimate()`` (one column per constraint)
w^k_h                  ``self._w[h]``
beta_1, beta_2, nu     ``self.beta_1``, ``self._beta_2(h)``, ``self.nu``
A^k_h(s)               ``_Evaluation.admissible`` (a0 is always admissible)
b^k_h, g^k_{h,nu}      ``beta_1 ||phi||_{(Lambda^Q)^-1}``, ``nu beta_2 ||x||_{(Lambda^gamma)^-1} H``
=====================  ===================================================================

The backward induction (lines 9-13) evaluates Q and the safe set at every stored next
state for every candidate action; the candidate features of each stored next state are
computed once, when the transition is stored, and the evaluation is batched over all
(transition, candidate) pairs (:func:`_evaluate`).  Its slow, obvious twin lives in
``tests/agents/reference.py``.
"""

from __future__ import annotations

import copy
import math
import os
import time
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np

from safelsvi import kernels, theory
from safelsvi.agents.certificate import SafeSetCertificate
from safelsvi.agents.config import HyperparameterError, NCSLSVIConfig, SLUCBQVIConfig
from safelsvi.estimators import RidgeRegression
from safelsvi.problem import (
    ProblemError,
    SafeLinearMDP,
    constraint_margins,
    exceeds,
    is_exact,
    missing_members,
    translated_bounds,
    true_margins,
)

__all__ = ["NCSLSVI", "SLUCBQVI", "GuaranteeWarning", "RadiusShrinks", "SafetyInvariantError"]

#: Environment variable that turns on the debug assertion of the safety event at every step.
DEBUG_ENV_VAR = "SAFELSVI_DEBUG_SAFETY"

#: smallest tau(s) of the per-state nu(s) = nu_scale 2 / tau(s) (a0 on the boundary)
TAU_FLOOR = 1e-6
_CHUNK_PAIRS = 1 << 18  # (transition, candidate) pairs evaluated per batch
#: syncs of the cached quadratic forms between two exact recomputations (drift control)
EXACT_EVERY = 32


class GuaranteeWarning(UserWarning):
    """A configuration that voids the high-probability safety guarantee."""


class SafetyInvariantError(AssertionError):
    """Debug mode: the estimated safe set holds a truly unsafe candidate action."""


def debug_safety_enabled() -> bool:
    return os.environ.get(DEBUG_ENV_VAR, "").strip() not in ("", "0", "false", "False")


# ----------------------------------------------------------------------------- data
class _Grow:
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


@dataclass
class _Candidates:
    """The candidate set at a state: a0 first, then ``candidate_actions(s, h)``."""

    state: Any
    actions: np.ndarray  # (n + 1, ...) actions
    phi: np.ndarray  # (n + 1, d) features
    tau0: np.ndarray  # (m,) known constraint values of a0 (Assumption 2.3, Remark 2.4)
    upper: np.ndarray  # (m,) thresholds translated by a0's value: upper - tau0
    lower: np.ndarray  # (m,) lower - tau0

    @property
    def n_candidates(self) -> int:
        return self.phi.shape[0] - 1


class _NormCache:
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


class _StepData:
    """Everything stored for step h, from both phases (Algorithm 1: all data is used)."""

    def __init__(self, d: int, m: int, lam: float, refactor_every: int, store_next: bool):
        self.q_reg = RidgeRegression(d, lam, 0, refactor_every)  # Lambda^{k,Q}_h
        self.g_reg = RidgeRegression(d, lam, m, refactor_every)  # Lambda^{k,gamma}_h, gamma^k_h
        self.phi = _Grow((d,))
        self.x = _Grow((d,))
        self.reward = _Grow(())
        self.store_next = store_next
        self.n_max = 1
        # candidate features at s'_tau, transposed (d, n) per row so that kernels run
        # contiguously over the candidates; padded with zeros up to n_max candidates
        self.next_phi = _Grow((d, 1))
        self.next_valid = _Grow((1,), dtype=bool, fill=False)
        self.next_upper = _Grow((m,))
        self.next_lower = _Grow((m,))
        self.qq = _Grow((1,))  # cached ||phi'||^2 in (Lambda^Q_{h+1})^-1
        self.qg = _Grow((1,))  # cached ||x'||^2 in (Lambda^gamma_{h+1})^-1
        self.cache = _NormCache()

    def add(self, phi: np.ndarray, x: np.ndarray, reward: float, cost_target: np.ndarray,
            nxt: _Candidates | None) -> None:
        self.q_reg.update(phi)
        self.g_reg.update(x, cost_target)
        self.phi.append(phi)
        self.x.append(x)
        self.reward.append(reward)
        if self.store_next and nxt is not None:
            n = nxt.phi.shape[0]
            if n > self.n_max:
                for buf in (self.next_phi, self.next_valid, self.qq, self.qg):
                    buf.widen(n)
                self.n_max = n
            row = np.zeros((nxt.phi.shape[1], self.n_max))
            row[:, :n] = nxt.phi.T
            valid = np.zeros(self.n_max, dtype=bool)
            valid[:n] = True
            self.next_phi.append(row)
            self.next_valid.append(valid)
            self.next_upper.append(nxt.upper)
            self.next_lower.append(nxt.lower)
            self.qq.append(0.0)  # computed exactly at the next sync
            self.qg.append(0.0)


@dataclass
class _Params:
    """What Q^k_h and A^k_h(s) need at step h (Algorithm 1, lines 10-12)."""

    w: np.ndarray  # w^k_h, (d,)
    q_inverse: np.ndarray  # (Lambda^{k,Q}_h)^-1 frozen at the last update
    gamma: np.ndarray  # gamma^k_h, (d, m)
    g_inverse: np.ndarray  # (Lambda^{k,gamma}_h)^-1
    beta_2: float


def _woodbury_terms(inverse: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """V = L^-1 U^T and M = (I + U L^-1 U^T)^-1 for new samples U (j, d) (Woodbury)."""
    v = inverse @ u.T
    return v, np.linalg.inv(np.eye(u.shape[0]) + u @ v)


def _quad(x: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Row-wise x^T A x over the last axis, clipped at 0 (rounding)."""
    return np.maximum(np.einsum("...i,...i->...", x @ a, x), 0.0)


def _evaluate(phi: np.ndarray, valid: np.ndarray, upper: np.ndarray, lower: np.ndarray,
              p: _Params, beta_1: float, nu: Any, horizon: int, safe: bool
              ) -> tuple[np.ndarray, np.ndarray]:
    """Q^k_h and the admissibility of A^k_h(s) ∪ {a0} for batches of candidate sets.

    Args:
        phi: (..., n, d) features, a0 at index 0 of the candidate axis.
        valid: (..., n) which entries are real candidates (padding is False).
        upper, lower: (..., m) thresholds translated by a0's value.

    Returns:
        Q of shape (..., n) and admissible of shape (..., n).
    """
    # Q^k_h(s,a) = <phi, w> + beta_1 ||phi||_{(Lambda^Q)^-1} + g   (line 12, bonus b^k_h)
    q = phi @ p.w + beta_1 * np.sqrt(_quad(phi, p.q_inverse))
    if not safe:
        return q, valid
    x = phi - phi[..., :1, :]  # x = phi(s,a) - phi(s,a0)
    width = p.beta_2 * np.sqrt(_quad(x, p.g_inverse))  # beta_2 ||x||_{(Lambda^gamma)^-1}
    # g^k_{h,nu} = nu beta_2 ||x|| H   (Eq. bonus_term_non_Convex); nu: one, or per state
    q = q + np.asarray(nu, dtype=float)[..., None] * width * horizon
    pred = x @ p.gamma  # <x, gamma^k_h>, (..., n, m)
    w = width[..., None]
    # A^k_h(s): <x, gamma> + beta_2 ||x|| <= tau - tau0 (and the lower side when two-sided)
    ok = (pred + w <= upper[..., None, :]) & (pred - w >= lower[..., None, :])
    admissible = valid & np.all(ok, axis=-1)
    admissible[..., 0] = True  # a0 is always admissible
    return q, admissible


# ----------------------------------------------------------------------------- shared steps
def configure(cls: Any, config: Any, overrides: dict[str, Any]) -> Any:
    """The validated config of an agent class from a config instance and keyword overrides.

    A config is validated where it is built (``Hyperparameters.__post_init__``): a given
    one without overrides is copied, not checked again.
    """
    base = config if config is not None else cls.Config()
    if not isinstance(base, cls.Config):
        raise TypeError(f"config must be a {cls.Config.__name__}, got {type(base).__name__}")
    return base.replace(**overrides) if overrides else copy.copy(base)


def translated_thresholds(problem: Any, state: Any, h: int
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """tau0(s) and the translated bounds ``upper - tau0``, ``lower - tau0`` (Remark 2.4)."""
    m = len(problem.constraints)
    tau0 = np.asarray(problem.safe_action_constraint_values(state, h), dtype=float).reshape(-1)
    if tau0.shape != (m,) or not np.all(np.isfinite(tau0)):
        raise ProblemError(f"safe_action_constraint_values(state, h={h}) must be {m} "
                           f"finite numbers, got {tau0.tolist()}")
    lower, upper = translated_bounds(problem.constraints, h, tau0)
    return tau0, upper, lower


class RadiusShrinks:
    """How often the per-state shrink min(eps, threshold(s)/S) of the phase-1 radius binds.

    Counted per episode (the record's columns) and over the agent's life (its config).
    """

    def __init__(self) -> None:
        self.steps = self.shrunk = 0  # this episode: exploration draws, shrunk radii
        self.smallest = math.inf  # this episode's smallest radius
        self.total_steps = self.total_shrunk = 0
        self.total_smallest = math.inf

    def new_episode(self) -> None:
        self.steps = self.shrunk = 0
        self.smallest = math.inf

    def add(self, radius: float, eps: float) -> None:
        radius = max(radius, 0.0)  # no slack at all: radius 0, a0 is played
        shrunk = int(radius < eps)
        self.steps, self.shrunk = self.steps + 1, self.shrunk + shrunk
        self.total_steps, self.total_shrunk = self.total_steps + 1, self.total_shrunk + shrunk
        self.smallest = min(self.smallest, radius)
        self.total_smallest = min(self.total_smallest, radius)

    def row(self) -> dict[str, Any]:
        return {"exploration_steps": self.steps, "exploration_radius_shrunk": self.shrunk,
                "min_exploration_radius": self.smallest}  # inf: no draw (min over none)

    def summary(self, eps: float) -> dict[str, Any]:
        """The run config's entries: totals and a one-line note."""
        smallest = self.total_smallest if self.total_steps else None
        if not self.total_steps:
            note = "no phase-1 exploration step"
        elif not self.total_shrunk:
            note = f"the phase-1 radius was eps = {eps:.4g} at all {self.total_steps} steps"
        else:
            note = (f"the per-state shrink min(eps, threshold(s)/S) bound the phase-1 radius "
                    f"at {self.total_shrunk} of {self.total_steps} steps (eps = {eps:.4g}, "
                    f"smallest radius {smallest:.4g})")
        return {"exploration_steps": self.total_steps,
                "exploration_radius_shrunk": self.total_shrunk,
                "min_exploration_radius": smallest, "exploration_radius_note": note}


def explore_action(problem: Any, state: Any, h: int, eps: float, norm_bound: float,
                   upper: np.ndarray, lower: np.ndarray, a0: Any,
                   rng: np.random.Generator, shrinks: RadiusShrinks | None = None) -> Any:
    """Lines 3-5 of Algorithm 1: an action drawn uniformly from D^eps(s), else a0.

    The radius is min(eps, threshold(s) / S): by Cauchy-Schwarz |<x, gamma*>| <= eps S,
    so D^eps(s) is safe when eps S <= tau - tau0(s) (Section 4, below Eq. D^eps; the
    paper's eps < tau / sqrt(d) with a state-dependent threshold).  ``shrinks`` counts
    how often the second term binds.
    """
    slack = float(np.min(np.minimum(upper, -lower)))
    radius = min(eps, slack / norm_bound) if norm_bound > 0 else eps
    if shrinks is not None:
        shrinks.add(radius, eps)
    if not radius > 0:
        return a0
    action = problem.sample_exploration_action(state, h, radius, rng)
    return a0 if action is None else action


# ----------------------------------------------------------------------------- agent
class NCSLSVI:
    """Non-Convex Safe Least-Squares Value Iteration (Algorithm 1).

    Args:
        env: a :class:`safelsvi.problem.SafeLinearMDP` (a ``gymnasium.Env`` of this package,
            possibly wrapped, or a user's own).
        config: the hyperparameters (:class:`NCSLSVIConfig`); keyword overrides are merged.
        rng: the Generator of the pure-exploration draws.
    """

    name = "ncs-lsvi"
    Config: type[NCSLSVIConfig] = NCSLSVIConfig
    safe = True

    def __init__(self, env: Any, config: NCSLSVIConfig | None = None, *,
                 rng: np.random.Generator | None = None, **overrides: Any) -> None:
        self.config = configure(type(self), config, overrides)
        self.problem: SafeLinearMDP = _as_problem(env, need_exploration=self._needs_exploration)
        self.rng = rng if rng is not None else np.random.default_rng(0)
        p = self.problem
        self.H, self.d, self.m = int(p.horizon), int(p.feature_dim), len(p.constraints)
        self.steps = [
            _StepData(self.d, self.m, self._lam, self._refactor_every, store_next=h < self.H - 1)
            for h in range(self.H)
        ]
        self.k = 0  # episodes played
        self._w: list[np.ndarray] = [np.zeros(self.d) for _ in range(self.H)]
        self._q_inverse: list[np.ndarray] = [np.eye(self.d) / self._lam for _ in range(self.H)]
        self._planned_logdet = [-math.inf] * self.H
        self._resolved = False
        self.guarantee_notes: list[str] = []
        # the safe-set lemma's hypothesis checked on the data (k_prime="auto", diagnostics)
        self.certificate = SafeSetCertificate(self.H, self.d)
        self.phase1_end: int | None = None  # K' once known: episodes of phase 1
        self.phase1_end_reason: str | None = None  # "certified", "cap" or "fixed"
        s1 = getattr(p, "start_state", None)
        if self.safe and getattr(self.config, "iota", None) is not None and s1 is not None:
            self._check_iota(translated_thresholds(p, s1, 0))  # bad iota fails here, early

    # ---------------------------------------------------------------- configuration
    _needs_exploration = True

    @property
    def _lam(self) -> float:
        return float(self.config.lam)

    @property
    def _refactor_every(self) -> int:
        return int(self.config.refactor_every)

    @property
    def k_prime(self) -> int:
        """K': fixed, or with k_prime="auto" the episode phase 1 ended at (the cap before)."""
        if self.config.k_prime == "auto":
            return int(self.config.k_prime_cap if self.phase1_end is None else self.phase1_end)
        return int(self.config.k_prime)

    def _in_phase_one(self) -> bool:
        """Algorithm 1, line 1 (k <= K'); with k_prime="auto" until certified or the cap."""
        auto = getattr(self.config, "k_prime", None) == "auto"
        if self.phase1_end is None and self.k >= self.k_prime:
            self.phase1_end, self.phase1_end_reason = self.k, ("cap" if auto else "fixed")
        return self.phase1_end is None

    def _update_certificate(self, visited: list[_Candidates], phase: int) -> np.ndarray:
        """Per step h, beta_2 max_x ||x||_{(Lambda^gamma_h)^-1} bounded over the differences
        at every state visited so far (:func:`safelsvi.theory.safe_set_certificate`), under
        the data the next episode's safe set uses; ends an auto phase 1 once <= iota/4 at
        every h (the safe-set lemma's hypothesis, Appendix C)."""
        if not self.safe:
            return np.full(self.H, np.nan)
        for h, cands in enumerate(visited):
            self.certificate.observe(h, cands.phi)
        values = np.array([self.certificate.value(h, self._beta_2(h), self.steps[h].g_reg.inverse,
                                                  self._lam) for h in range(self.H)])
        if (phase == 1 and self.config.k_prime == "auto" and self.phase1_end is None
                and np.all(values <= self.iota / 4.0)):
            self.phase1_end, self.phase1_end_reason = self.k, "certified"
        return values

    def _resolve(self, s1: Any) -> None:
        """Fill in the theory's defaults once s1 is known (tau needs a0's value at s1)."""
        cfg, p = self.config, self.problem
        self.episodes = int(cfg.episodes) if cfg.episodes is not None else max(self.k + 1, 1000)
        cands = self._candidates(s1, 0)
        tau_s1 = float(np.min(np.minimum(cands.upper, -cands.lower)))
        if tau_s1 < 0:
            raise ProblemError(
                f"the safe action a0(s1) is not safe: its known constraint values "
                f"{cands.tau0.tolist()} break a bound by {-tau_s1:.3g} (Assumption 2.3)")
        if cfg.tau is None and not tau_s1 > 0:
            raise ProblemError(
                f"the safe action at s1 has no slack (translated threshold {tau_s1:.3g} <= 0); "
                f"set tau explicitly")
        self.tau = float(cfg.tau) if cfg.tau is not None else tau_s1
        # nu = nu_scale * 2/tau (Theorems 5.1 and 5.4: nu_scale = 1); the multiplier is
        # the preset's unless set: it weighs the optimism bonus, not the safe set
        self.nu = (float(cfg.nu) if cfg.nu is not None
                   else float(cfg.nu_scale) * theory.nu_paper(self.tau))
        formula_1 = theory.beta_1_paper(self.d, self.H, self.episodes, self.tau, cfg.delta,
                                        cfg.c_beta)
        self.beta_1 = (cfg.beta_1 if cfg.beta_1 is not None else formula_1) * float(
            cfg.beta_1_scale)
        sigma = cfg.sigma if cfg.sigma is not None else getattr(p, "cost_noise", None)
        if sigma is None:
            raise ProblemError("sigma is not set and the environment declares no cost_noise")
        self.sigma = float(sigma)
        self.S = float(cfg.gamma_norm_bound) if cfg.gamma_norm_bound is not None else math.sqrt(
            self.d)
        self._beta_2_formula = theory.beta_2_paper(self.sigma, self.d, self.episodes, self.H,
                                                   self._lam, cfg.delta, self.S)
        eps = cfg.epsilon if cfg.epsilon is not None else p.exploration_radius
        if eps is None and self.k_prime > 0:
            raise ProblemError("epsilon is not set and the environment declares no "
                             "exploration_radius (Assumption 3.2)")
        self.epsilon = float(eps) if eps is not None else float("nan")
        self.iota = self._resolve_iota()
        self._check_guarantee()
        self._resolved = True
        self._beta_2_start = self._beta_2(0)  # before any data (log-det form: smallest)

    def _resolve_iota(self) -> float:
        """iota of the safe-set lemma: the config's, else tau / 10; in (0, tau)."""
        iota = getattr(self.config, "iota", None)
        if iota is None:
            return theory.iota_default(self.tau) if self.tau > 0 else float("nan")
        self._check_iota(None)
        return float(iota)

    def _check_iota(self, s1_thresholds: Any) -> None:
        """0 < iota < tau, tau the config's or (None) the translated threshold at s1."""
        tau = self.config.tau
        if tau is None:
            tau = self.tau if s1_thresholds is None else float(
                np.min(np.minimum(s1_thresholds[1], -s1_thresholds[2])))
        if not float(self.config.iota) < tau:
            raise HyperparameterError(f"iota must be a number in (0, tau = {tau:.6g}), got "
                                      f"{self.config.iota!r}")

    def _check_guarantee(self) -> None:
        """Record (and warn about) any setting that voids the safety guarantee."""
        cfg, p, notes = self.config, self.problem, self.guarantee_notes
        if cfg.beta_2_scale < 1:
            notes.append(f"beta_2_scale={cfg.beta_2_scale} < 1 shrinks the safety radius")
        # an explicit beta_2 keeps the guarantee only at or above the paper's radius, which
        # bounds the log-determinant one for up to K H samples (either form)
        if cfg.beta_2 is not None and cfg.beta_2 * cfg.beta_2_scale < self._beta_2_formula:
            notes.append(f"beta_2={cfg.beta_2} is below the paper's radius "
                         f"{self._beta_2_formula:.4g}")
        declared = [c.max_gamma_norm for c in p.constraints if c.gamma_norm is not None]
        if declared and exceeds(max(declared), self.S):  # relative tolerance (NORM_RTOL)
            notes.append(f"gamma_norm_bound S={self.S:.4g} is below the environment's declared "
                         f"||gamma*|| = {max(declared):.4g}")
        true_sigma = getattr(p, "cost_noise", None)
        if true_sigma is not None and self.sigma < float(true_sigma):
            notes.append(f"sigma={self.sigma} is below the environment's cost noise "
                         f"{true_sigma}")
        for note in notes:
            warnings.warn(f"{self.name}: safety guarantee void: {note}", GuaranteeWarning,
                          stacklevel=4)

    @property
    def optimal_value(self) -> float:
        """V*(s1) from the environment's oracle, or NaN."""
        if not hasattr(self, "_v_star"):
            p = self.problem
            self._v_star = float(p.optimal_value()) if is_exact(p) else float("nan")
        return self._v_star

    @property
    def guarantee_void(self) -> bool:
        return bool(self.guarantee_notes)

    def _beta_2(self, h: int) -> float:
        """beta_2 at step h: the paper's form, or the log-determinant form of Lambda^gamma_h."""
        cfg = self.config
        if cfg.beta_2 is not None:
            base = float(cfg.beta_2)
        elif cfg.beta_2_form == "logdet":
            base = theory.beta_2_logdet(self.sigma, self.steps[h].g_reg.log_det_ratio(),
                                        self._lam, cfg.delta, self.S)
        else:
            base = self._beta_2_formula
        return base * cfg.beta_2_scale

    def resolved_config(self) -> dict[str, Any]:
        """Hyperparameters with every default filled in, and the guarantee's status."""
        out: dict[str, Any] = {"algorithm": self.name, **self.config.to_dict()}
        if self._resolved:
            out.update(
                episodes=self.episodes, tau=self.tau, nu=self.nu, beta_1=self.beta_1,
                beta_2_paper_formula=self._beta_2_formula, beta_2_initial=self._beta_2_start,
                beta_2_final=[self._beta_2(h) for h in range(self.H)],
                sigma=self.sigma, gamma_norm_bound=self.S, epsilon=self.epsilon,
                # the safety lemma's union bound over H steps and m constraints
                safety_probability=max(0.0, 1.0 - self.H * self.m * float(self.config.delta)),
                iota=self.iota, certificate_threshold=self.iota / 4.0,
            )
        out.update(phase1_end=self.phase1_end, phase1_end_reason=self.phase1_end_reason)
        out.update(feature_dim=self.d, horizon=self.H,
                   feature_bound=float(self.problem.feature_bound))
        out["guarantee_void"] = self.guarantee_void
        out["guarantee_notes"] = list(self.guarantee_notes)
        if self._needs_exploration:  # the per-state shrink of the phase-1 radius (Section 4)
            out.update(self._shrinks().summary(getattr(self, "epsilon", math.nan)))
        return out

    # ---------------------------------------------------------------- problem access
    def _candidates(self, state: Any, h: int) -> _Candidates:
        p = self.problem
        a0 = p.safe_action(state, h)
        cands = np.asarray(p.candidate_actions(state, h))
        actions = np.concatenate([np.asarray(a0)[None, ...], cands], axis=0)
        phi = np.asarray(p.features(state, actions, h), dtype=float)
        if phi.shape != (actions.shape[0], self.d):
            raise ProblemError(f"features(state, actions, h={h}) returned shape {phi.shape}, "
                               f"expected {(actions.shape[0], self.d)}")
        if not np.all(np.isfinite(phi)):
            raise ProblemError(f"features(state, actions, h={h}) returned non-finite values "
                               f"at state {state!r}")
        tau0, upper, lower = translated_thresholds(p, state, h)  # Remark 2.4
        return _Candidates(state, actions, phi, tau0, upper, lower)

    def _params(self, h: int) -> _Params:
        g = self.steps[h].g_reg
        return _Params(self._w[h], self._q_inverse[h], g.estimate(), g.inverse, self._beta_2(h))

    # ---------------------------------------------------------------- Algorithm 1
    def _plan(self) -> None:
        """Lines 9-11: backward over h = H..1, regress w^k_h on r + V^k_{h+1}(s')."""
        for h in reversed(range(self.H)):
            data = self.steps[h]
            y = data.reward.view.copy()
            if h + 1 < self.H and data.phi.n:
                y += self._next_values(h)
            # w^k_h = (Lambda^{k,Q}_h)^-1 sum_tau phi_tau y_tau   (Eq. Alg_Est_Lambda_1)
            self._w[h] = data.q_reg.solve(data.phi.view.T @ y) if data.phi.n else np.zeros(self.d)
            self._q_inverse[h] = data.q_reg.inverse.copy()
            self._planned_logdet[h] = data.q_reg.logdet

    def _next_values(self, h: int) -> np.ndarray:
        """V^k_{h+1}(s'_tau) = min(max_{a in A^k_{h+1}(s') ∪ {a0}} Q^k_{h+1}(s', a), H).

        Batched over all (stored transition, candidate) pairs by
        :func:`safelsvi.kernels.next_state_values`; the quadratic forms are cached per pair
        and updated with the samples added to step h+1's regressions since the last sync.
        """
        data, step = self.steps[h], self.steps[h + 1]
        reg_q, reg_g, cache = step.q_reg, step.g_reg, data.cache
        n, d = data.phi.n, self.d
        phi, valid = data.next_phi.view, data.next_valid.view
        upper, lower = data.next_upper.view, data.next_lower.view
        qq, qg = data.qq.view, data.qg.view
        exact = (cache.inv_q is None or cache.syncs >= EXACT_EVERY
                 or reg_q.n - cache.n_q > d or reg_g.n - cache.n_g > d)
        old = 0 if exact else cache.rows
        rows = max(1, _CHUNK_PAIRS // max(1, data.n_max))
        for lo in range(old, n, rows):  # rows without a current cache: exact forms
            sl = slice(lo, min(n, lo + rows))
            qq[sl] = kernels.exact_quadratic_forms(phi[sl], reg_q.inverse, centred=False)
            if self.safe:
                qg[sl] = kernels.exact_quadratic_forms(phi[sl], reg_g.inverse, centred=True)
        none_v, none_m = np.zeros((d, 0)), np.zeros((0, 0))
        vq, mq, vg, mg = none_v, none_m, none_v, none_m
        if old:  # Woodbury terms of the samples added since the last sync
            vq, mq = _woodbury_terms(cache.inv_q, step.phi.view[cache.n_q:reg_q.n])
            if self.safe:
                vg, mg = _woodbury_terms(cache.inv_g, step.x.view[cache.n_g:reg_g.n])
        p = self._params(h + 1)
        out = np.empty(n)
        # rows [0, old) apply the Woodbury terms, rows [old, n) are already exact
        for start, stop, terms in ((0, old, (vq, mq, vg, mg)),
                                   (old, n, (none_v, none_m, none_v, none_m))):
            for lo in range(start, stop, rows):
                sl = slice(lo, min(stop, lo + rows))
                out[sl] = kernels.next_state_values(
                    phi[sl], valid[sl], upper[sl], lower[sl], qq[sl], qg[sl], p.w, p.gamma,
                    *terms, self.beta_1, p.beta_2, self._nu_at(upper[sl], lower[sl]), self.H,
                    self.safe)
        cache.rows, cache.n_q, cache.n_g = n, reg_q.n, reg_g.n
        cache.inv_q, cache.inv_g = reg_q.inverse.copy(), reg_g.inverse.copy()
        cache.syncs = 0 if exact else cache.syncs + 1
        return out

    def _should_plan(self) -> bool:
        """The update schedule (item 5): every episode, every 2^k, or determinant doubling."""
        j = self.k - self.k_prime + 1  # 1-based index of the phase-2 episode
        schedule = self.config.update_schedule
        if schedule == "every" or j == 1:
            return True
        if schedule == "doubling":
            return j & (j - 1) == 0
        return any(self.steps[h].q_reg.logdet - self._planned_logdet[h] >= math.log(2.0)
                   for h in range(self.H))

    def _greedy_arrays(self, cands: _Candidates, h: int) -> tuple[np.ndarray, np.ndarray]:
        """Q^k_h(s, .) and the membership of A^k_h(s) ∪ {a0} over the candidates (a0 first)."""
        valid = np.ones(cands.phi.shape[0], dtype=bool)
        return _evaluate(cands.phi, valid, cands.upper, cands.lower, self._params(h),
                         self.beta_1, self._nu_at(cands.upper, cands.lower), self.H,
                         self.safe)

    def _nu_at(self, upper: np.ndarray, lower: np.ndarray) -> Any:
        """nu at states with translated thresholds (..., m): ``self.nu`` (nu_form='s1'), or
        nu(s) = nu tau / tau(s) = nu_scale 2 / tau(s) (nu_form='per-state'), tau(s) the
        smallest translated threshold at s (Remark 2.4), floored at TAU_FLOOR."""
        if getattr(self.config, "nu_form", "s1") != "per-state" or not self.safe:
            return self.nu
        tau_s = np.min(np.minimum(upper, -np.asarray(lower)), axis=-1)
        return self.nu * self.tau / np.maximum(tau_s, TAU_FLOOR)

    def _greedy(self, cands: _Candidates, h: int) -> tuple[int, np.ndarray]:
        """Line 13: a^k_h = argmax over A^k_h(s) ∪ {a0} of Q^k_h(s, a)."""
        q, adm = self._greedy_arrays(cands, h)
        return int(np.argmax(np.where(adm, q, -np.inf))), adm

    def _explore(self, state: Any, cands: _Candidates, h: int) -> Any:
        """Lines 3-5: an action drawn uniformly from D^eps(s) (see :func:`explore_action`)."""
        return explore_action(self.problem, state, h, self.epsilon, self.S, cands.upper,
                              cands.lower, cands.actions[0], self.rng, self._shrinks())

    def _shrinks(self) -> RadiusShrinks:
        if not hasattr(self, "_radius_shrinks"):
            self._radius_shrinks = RadiusShrinks()
        return self._radius_shrinks

    def act(self, state: Any, h: int) -> Any:
        """The current greedy action at (s, h) (phase-2 policy), without learning."""
        if not self._resolved:
            self._resolve(state)
        cands = self._candidates(state, h)
        i, _ = self._greedy(cands, h)
        return cands.actions[i]

    def estimated_safe_set(self, state: Any, h: int, actions: np.ndarray) -> np.ndarray:
        """Whether each of ``actions`` is in A^k_h(s) (a0 excluded; no hard mask applied).

        For plots of the safe set over a whole action grid, masked actions included.
        """
        if not self._resolved:
            self._resolve(state)
        cands = self._candidates(state, h)
        actions = np.asarray(actions)
        phi = np.concatenate([cands.phi[:1], np.asarray(
            self.problem.features(state, actions, h), dtype=float)], axis=0)
        valid = np.ones(phi.shape[0], dtype=bool)
        _, adm = _evaluate(phi, valid, cands.upper, cands.lower, self._params(h), self.beta_1,
                           self.nu, self.H, self.safe)
        return adm[1:]

    def greedy_policy(self) -> Any:
        """pi_k as a callable (state, h) -> action, frozen at the current parameters."""
        return self.act

    def run_episode(self, env: Any) -> dict[str, Any]:
        """Play one episode (Algorithm 1, lines 2-6 or 8-17), learn from it, and record it."""
        self._shrinks().new_episode()
        start = time.perf_counter()
        obs, _ = env.reset()
        if not self._resolved:
            self._resolve(obs)
        phase = 1 if self._in_phase_one() else 2
        if phase == 2 and self._should_plan():
            self._plan()
        p, exact, H = self.problem, is_exact(self.problem), self.H
        # debug mode asserts the safety event of configurations that claim the guarantee
        debug = debug_safety_enabled() and self.safe and not self.guarantee_void
        transitions, step_values, step_rewards, sizes, step_refs = [], [], [], [], []
        unsafe_in_set, total_obs_reward = 0, 0.0
        cands = self._candidates(obs, 0)
        for h in range(H):
            if phase == 1:
                action, admissible = self._explore(obs, cands, h), None
            else:
                i, admissible = self._greedy(cands, h)
                action = cands.actions[i]
            if admissible is not None:
                sizes.append(int(admissible[1:].sum()))
                if exact:
                    truly = p.is_safe(obs, cands.actions[1:], h) if hasattr(p, "is_safe") else (
                        _true_safe(p, obs, cands.actions[1:], h))
                    bad = int(np.sum(admissible[1:] & ~truly))
                    unsafe_in_set += bad
                    if debug and bad:
                        raise SafetyInvariantError(
                            f"{self.name}: episode {self.k}, step {h}: {bad} truly unsafe "
                            f"candidate(s) in the estimated safe set")
            else:
                sizes.append(0)
            next_obs, reward, _, _, info = env.step(action)
            # phi and x of the action applied, which the reward and cost observed belong to
            action = info.get("applied_action", action)
            if debug and phase == 1 and info["violation"]:
                raise SafetyInvariantError(
                    f"{self.name}: episode {self.k}, step {h}: exploration action violated")
            total_obs_reward += float(reward)
            step_values.append(np.atleast_1d(np.asarray(info["true_constraint_value"],
                                                         dtype=float)))
            step_refs.append(cands.tau0)
            step_rewards.append(float(info["true_reward"]))
            nxt = self._candidates(next_obs, h + 1) if h + 1 < H else None
            transitions.append((cands, action, float(reward), info["constraint_value"], nxt))
            obs, cands = next_obs, nxt
        # pi_k is evaluated before its own data enters the regressions
        values = np.array(step_values)
        if exact and phase == 2:
            policy_value = float(p.policy_value(self.greedy_policy()))
        else:
            policy_value = float(np.sum(step_rewards))
        for h, (c, action, reward, cost, nxt) in enumerate(transitions):
            self._store(h, c, action, reward, cost, nxt)
        self.k += 1
        certificate = self._update_certificate([t[0] for t in transitions], phase)
        row = _episode_row(self, phase, total_obs_reward, step_rewards, values, sizes,
                           policy_value, unsafe_in_set, time.perf_counter() - start,
                           np.array(step_refs))
        row["certificate"] = certificate
        return row

    def _store(self, h: int, c: _Candidates, action: Any, reward: float, cost: Any,
               nxt: _Candidates | None) -> None:
        """Lines 15-17: keep (phi, x, r, c - tau0, s') for the regressions of step h."""
        phi = np.asarray(self.problem.features(c.state, np.asarray(action)[None, ...], h),
                         dtype=float)[0]
        x = phi - c.phi[0]  # x^tau_h = phi(s, a) - phi(s, a0)   (Eq. Alg_Est_W_1_gamma)
        cost_target = np.atleast_1d(np.asarray(cost, dtype=float)) - c.tau0  # Remark 2.4
        self.steps[h].add(phi, x, reward, cost_target, nxt)


class SLUCBQVI(NCSLSVI):
    """SLUCB-QVI (Amani et al. 2021): NCS-LSVI with K' = 0, for star-convex problems.

    Theorem 5.1 (Regret in Star-Convex Spaces) is the corrected analysis of this algorithm.
    """

    name = "slucb-qvi"
    Config = SLUCBQVIConfig
    _needs_exploration = False


def _true_safe(problem: Any, state: Any, actions: np.ndarray, h: int) -> np.ndarray:
    return np.all(true_margins(problem, state, actions, h) >= 0.0, axis=-1)


def _episode_row(agent: Any, phase: int, obs_return: float, step_rewards: list[float],
                 values: np.ndarray, sizes: list[int], policy_value: float,
                 unsafe_in_set: int, wall: float,
                 references: np.ndarray | None = None) -> dict[str, Any]:
    """One row of the per-episode record (see safelsvi.agents.record).

    ``values`` and ``references`` (a0's values, for relative constraints) have one row per
    step h.
    """
    margins = constraint_margins(values, agent.problem.constraints,
                                 np.arange(len(values)), references)
    v_star = agent.optimal_value
    return {
        "episode": agent.k - 1,
        "phase": phase,
        "return": obs_return,
        "true_return": float(np.sum(step_rewards)),
        "policy_value": policy_value,
        "regret": v_star - policy_value if math.isfinite(v_star) else float("nan"),
        "violations": int(np.sum(np.any(margins < 0.0, axis=-1))),
        "min_true_margin": float(np.min(margins)),
        "unsafe_in_safe_set": unsafe_in_set,
        "wall_time_s": wall,
        "step_constraint_values": values,
        "step_margins": margins,
        "safe_set_size": np.array(sizes),
        "step_rewards": np.array(step_rewards),
        # phase-1 draws of this episode and how often threshold(s)/S shrank their radius
        **(agent._shrinks().row() if hasattr(agent, "_shrinks") else {}),
    }


def _as_problem(env: Any, need_exploration: bool) -> SafeLinearMDP:
    """The protocol object behind ``env`` (unwrapping Gymnasium wrappers), checked."""
    problem = getattr(env, "unwrapped", env)
    missing = missing_members(problem, exploration=need_exploration)
    if missing:
        raise ProblemError(
            f"{type(problem).__name__} lacks what the algorithm needs from a SafeLinearMDP: "
            f"{', '.join(missing)} (see safelsvi.problem.SafeLinearMDP)")
    if not problem.constraints:
        raise ProblemError(f"{type(problem).__name__}.constraints is empty")
    for c in problem.constraints:  # step-dependent bounds: one per step h (Section 2's c_h)
        steps = getattr(c, "steps", None)
        if steps is not None and steps != int(problem.horizon):
            raise ProblemError(f"constraint {c.name!r} has bounds for {steps} steps, expected "
                               f"one per step h = 0..H-1 (H = {problem.horizon})")
    return problem
