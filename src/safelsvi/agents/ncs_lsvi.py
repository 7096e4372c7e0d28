"""NCS-LSVI (Algorithm 1 of the paper) and its special case SLUCB-QVI (K' = 0).

Read beside the paper's Algorithm 1 (Section 4).  :meth:`NCSLSVI.run_episode` is one
episode k of it, and the methods below it follow the algorithm's lines in order:

=============  ==================================================  ======================
lines          what                                                where
=============  ==================================================  ======================
1-2, 7-8       phase 1 while k <= K' (``k_prime="auto"``: until    ``_in_phase_one``
               the safe-set lemma's hypothesis holds, or the cap)
3-5            a^k_h drawn uniformly from D^eps(s), the radius     ``_explore``,
               capped by Cauchy-Schwarz (or aimed on the same      ``_phase_one_direction``
               sphere: ``phase_one``)
9-12           backward over h = H..1: w^k_h, gamma^k_h, the       ``_plan`` (the shared
               estimated safe set A^k_h(s) (its radius beta_2 and  :class:`~.planner.
               the weight nu of the safety bonus) and Q^k_h        Planner`), ``_beta_2``,
                                                                   ``_nu_at``
13             a^k_h = argmax over A^k_h(s) ∪ {a0} of Q^k_h        ``_greedy``
15-17          play, observe r and c, store (phi, x, r, c - tau0)  ``_play``, ``_store``
after each     the data's check of the safe-set lemma (auto K')    ``_update_certificate``
once (s1)      the theory's defaults: tau, nu, beta_1, beta_2      ``_resolve``
=============  ==================================================  ======================

``_plan``, ``_greedy``, ``_play`` and ``_store`` are inherited from
:class:`~.lsvi.OptimisticLSVI`, which LSVI-UCB shares with a planner without safe set.

Notation in code:

=======================  =================================================================
paper                    code
=======================  =================================================================
h = 1..H                 ``h = 0..H-1``;  H: ``self.H``
k, K', K                 ``self.k`` (episodes played), ``self.k_prime``, ``self.episodes``
s, a, a0 = a^0_s         ``state``, ``cands.actions`` (a0 first), ``cands.actions[0]``
phi(s, a)                ``cands.phi`` (a batch: one row per candidate, a0 first)
x = phi(s,a)-phi(s,a0)   ``x`` (stored per transition; per candidate in the planner)
c^tau_h, tau0(s)         the observed cost; ``cands.tau0`` (a0's known values, Remark 2.4)
tau, tau - tau0(s)       ``self.tau``; ``cands.upper`` (and ``cands.lower``, two-sided)
Lambda^{k,Q}_h           ``self.steps[h].q_reg`` (its inverse: ``.inverse``)
Lambda^{k,gamma}_h       ``self.steps[h].g_reg``
gamma^k_h                ``g_reg.estimate()`` (one column per constraint)
w^k_h                    ``self._w[h]`` (the planner's ``w``)
beta_1, beta_2, nu       ``self.beta_1``, ``self._beta_2(h)``, ``self.nu`` (``_nu_at``: nu(s))
eps, S, sigma, delta     ``self.epsilon``, ``self.S`` (bound on ||gamma*||), ``self.sigma``,
                         ``config.delta``
iota                     ``self.iota`` (safe-set lemma, Appendix C)
D^eps(s)                 :func:`~.common.explore_action`
A^k_h(s)                 the admissible mask of :func:`~.planner.evaluate` (a0 always in)
b^k_h                    ``beta_1 ||phi||_{(Lambda^Q)^-1}`` + g^k_{h,nu}
g^k_{h,nu}               ``nu beta_2 ||x||_{(Lambda^gamma)^-1} H``
V^k_{h+1}(s')            :meth:`~.planner.Planner.next_values`
=======================  =================================================================

Where the rest lives: the stored data and the cached quadratic forms in
:mod:`~.storage`; the backward induction and the safe-set test (shared with LSVI-UCB,
which has no safe set) in :mod:`~.planner`; one episode's play in :mod:`~.lsvi`; the
thresholds and the phase-1 draw (shared with the safe baseline) in :mod:`~.common`.  The
slow, obvious twin of the planner lives in ``tests/agents/reference.py``.
"""

from __future__ import annotations

import math
import time
import warnings
from typing import Any

import numpy as np

from safelsvi import theory
from safelsvi.agents.certificate import SafeSetCertificate
from safelsvi.agents.common import (
    Candidates,
    episode_row,
    explore_action,
    translated_thresholds,
)
from safelsvi.agents.config import HyperparameterError, NCSLSVIConfig, SLUCBQVIConfig
from safelsvi.agents.lsvi import OptimisticLSVI
from safelsvi.agents.planner import SafeSet
from safelsvi.problem import ProblemError, exceeds

__all__ = ["NCSLSVI", "SLUCBQVI", "GuaranteeWarning"]

#: smallest tau(s) of the per-state nu(s) = nu_scale 2 / tau(s) (a0 on the boundary)
TAU_FLOOR = 1e-6


class GuaranteeWarning(UserWarning):
    """A configuration that voids the high-probability safety guarantee."""


class NCSLSVI(OptimisticLSVI):
    """Non-Convex Safe Least-Squares Value Iteration (Algorithm 1).

    Args:
        env: a :class:`safelsvi.problem.SafeLinearMDP` (a ``gymnasium.Env`` of this package,
            possibly wrapped, or a user's own).
        config: the hyperparameters (:class:`NCSLSVIConfig`); keyword overrides are merged.
        rng: the Generator of the pure-exploration draws.
    """

    name = "ncs-lsvi"
    #: what the readers show and how they group it (no reader names an algorithm)
    label, has_safe_set, has_phase_one = "NCS-LSVI", True, True
    Config: type[NCSLSVIConfig] = NCSLSVIConfig
    _needs_exploration = True

    def __init__(self, env: Any, config: NCSLSVIConfig | None = None, *,
                 rng: np.random.Generator | None = None, **overrides: Any) -> None:
        # the planner with the estimated safe set; its radius and weight are looked up on
        # the agent at each use (they are resolved once s1 is known)
        safe_set = SafeSet(beta_2=lambda h: self._beta_2(h),
                           nu_at=lambda upper, lower: self._nu_at(upper, lower))
        super().__init__(env, config, rng, overrides,
                         need_exploration=self._needs_exploration, safe_set=safe_set)
        # the safe-set lemma's hypothesis checked on the data (k_prime="auto", diagnostics)
        self.certificate = SafeSetCertificate(self.H, self.d)
        self.phase1_end: int | None = None  # K' once known: episodes of phase 1
        self.phase1_end_reason: str | None = None  # "certified", "cap" or "fixed"
        s1 = getattr(self.problem, "start_state", None)
        if getattr(self.config, "iota", None) is not None and s1 is not None:
            self._check_iota(translated_thresholds(self.problem, s1, 0))  # bad iota fails early
        if (self.config.safe_set_expansion and self.config.expansion_step == "sphere"
                and (self._n_states is None
                     or not callable(getattr(self.problem, "exploration_action_along", None)))):
            raise HyperparameterError(
                "expansion_step='sphere' needs a finite state space and the environment's "
                f"exploration_action_along; {type(self.problem).__name__} has "
                + ("no finite state space" if self._n_states is None
                   else "no exploration_action_along") + " (use 'admitted')")
        if getattr(self.config, "expansion_reach", "episodes") != "episodes" and \
                self._n_states is None:
            raise HyperparameterError(
                "expansion_reach='visits' counts the visits of each state and needs a finite "
                f"state space (a Discrete observation space); {type(self.problem).__name__} "
                "has none")
        if self.config.expansion_patience is not None and self._n_states is None:
            raise HyperparameterError(
                "expansion_patience needs a finite state space (a Discrete observation "
                f"space); {type(self.problem).__name__} has none")
        rule = getattr(self.config, "phase_one", "uniform")
        if (rule != "uniform" and self.config.k_prime != 0
                and not callable(getattr(self.problem, "exploration_action_along", None))):
            raise HyperparameterError(
                f"phase_one={rule!r} needs the environment's exploration_action_along(state, "
                f"h, eps, direction); {type(self.problem).__name__} has none (use 'uniform')")

    # ---------------------------------------------------------------- Algorithm 1
    def run_episode(self, env: Any) -> dict[str, Any]:
        """Play episode k (Algorithm 1, lines 2-6 or 8-17), learn from it, and record it."""
        start, obs = self._begin_episode(env)
        if not self._resolved:
            self._resolve(obs)
        phase = 1 if self._in_phase_one() else 2  # line 2: k <= K'; line 8: k > K'
        if phase == 2 and self._should_plan():
            self._plan()  # lines 9-12 (on the update schedule)
        if phase == 2:
            self._schedule_expansion()  # expansion_budget (none: expansion as configured)
        # lines 3-5 (phase 1) or 13 (phase 2) at each step h, then lines 15-17
        visited, row_args, references = self._play(env, obs, phase, self._explore)
        certificate = self._update_certificate(visited, phase)
        row = episode_row(self, phase, *row_args, time.perf_counter() - start, references)
        row["certificate"] = certificate
        return row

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

    def _explore(self, state: Any, cands: Candidates, h: int) -> Any:
        """Lines 3-5: an action drawn uniformly from D^eps(s) (see :func:`explore_action`),
        or, with ``phase_one`` aimed, the point of D^eps(s) along
        :meth:`_phase_one_direction`."""
        return explore_action(self.problem, state, h, self.epsilon, self.S, cands.upper,
                              cands.lower, cands.actions[0], self.rng, self._shrinks(),
                              direction=self._phase_one_direction(cands, h))

    def _phase_one_direction(self, cands: Candidates, h: int) -> np.ndarray | None:
        """Where an aimed phase-1 step points (``phase_one``), None for a uniform draw.

        The target t is the candidate of largest width beta_2 ||x_t||_{(Lambda^gamma_h)^-1}
        at (s, h) ('widest': the largest term of the safe-set certificate at s, so these
        steps are a G-optimal design over the candidates' differences); with 'plausible'
        only among those still undecided, plausibly safe (<x, gamma^k_h> - beta_2 ||x||
        within the bounds) but not in A^k_h(s).  The direction is (Lambda^gamma_h)^-1 x_t:
        among the steps x of one small norm, the one that most shrinks ||x_t|| (the
        Sherman-Morrison reduction (x^T Lambda^-1 x_t)^2 / (1 + x^T Lambda^-1 x)).  Which
        way the step points does not matter to safety: that of phase 1 rests on the step's
        norm alone (Cauchy-Schwarz, Section 4)."""
        rule, mix = self.config.phase_one, float(self.config.phase_one_mix)
        if rule == "uniform" or mix <= 0.0 or cands.n_candidates == 0:
            return None  # the paper's draw, from the same stream
        if mix < 1.0 and not self.rng.random() < mix:  # this step is the paper's draw
            return None
        reg = self.steps[h].g_reg
        x = cands.phi[1:] - cands.phi[:1]
        xg = x @ reg.inverse
        width = self._beta_2(h) * np.sqrt(np.maximum(np.sum(xg * x, axis=-1), 0.0))
        if rule == "plausible":
            pred = x @ reg.estimate()  # <x, gamma^k_h>, (n, m)
            w = width[:, None]
            plausible = np.all((pred - w <= cands.upper) & (pred + w >= cands.lower), axis=-1)
            admitted = np.all((pred + w <= cands.upper) & (pred - w >= cands.lower), axis=-1)
            width = np.where(plausible & ~admitted, width, -np.inf)
        t = int(np.argmax(width))
        return xg[t] if width[t] > 0.0 else None

    # lines 11-12: what the estimated safe set gives the planner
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

    def _nu_at(self, upper: np.ndarray, lower: np.ndarray) -> Any:
        """nu at states with translated thresholds (..., m): ``self.nu`` (nu_form='s1'), or
        nu(s) = nu tau / tau(s) = nu_scale 2 / tau(s) (nu_form='per-state'), tau(s) the
        smallest translated threshold at s (Remark 2.4), floored at TAU_FLOOR."""
        if getattr(self.config, "nu_form", "s1") != "per-state":
            return self.nu
        tau_s = np.min(np.minimum(upper, -np.asarray(lower)), axis=-1)
        return self.nu * self.tau / np.maximum(tau_s, TAU_FLOOR)

    # after each episode: the safe-set lemma's hypothesis on the data (k_prime="auto")
    def _update_certificate(self, visited: list[Candidates], phase: int) -> np.ndarray:
        """Per step h, beta_2 max_x ||x||_{(Lambda^gamma_h)^-1} bounded over the differences
        the certificate covers (:mod:`~.certificate`: every state where the problem allows,
        else the states visited so far) by :func:`safelsvi.theory.safe_set_certificate`,
        under the data the next episode's safe set uses and the radius's largest value up
        to episode K (:meth:`_beta_2_cap`); ends an auto phase 1 once <= iota/4 at every h
        (the safe-set lemma's hypothesis, Appendix C).

        Phase 1 only, where it decides (auto K') or, with ``record_certificate``, diagnoses
        (fixed K') the end of the exploration; the other rows hold NaN."""
        if phase == 2 or (self.config.k_prime != "auto" and not self.config.record_certificate):
            return np.full(self.H, np.nan)
        if not self.certificate.covers_every_state:
            for h, cands in enumerate(visited):
                self.certificate.observe(h, cands.phi)
        values = np.array([self.certificate.value(h, self._beta_2_cap(h),
                                                  self.steps[h].g_reg.inverse, self._lam)
                           for h in range(self.H)])
        if (phase == 1 and self.config.k_prime == "auto" and self.phase1_end is None
                and np.all(values <= self.iota / 4.0)):
            self.phase1_end, self.phase1_end_reason = self.k, "certified"
        return values

    def _beta_2_cap(self, h: int) -> float:
        """The largest beta_2 at step h up to episode K (the planned episodes).

        The paper's form and a set beta_2 do not change with the data.  The log-determinant
        form grows with it, so a certificate issued at K' would not bind later episodes;
        bounded by :func:`safelsvi.theory.log_det_ratio_bound` (one row of Lambda^gamma_h
        per later episode, of norm at most :meth:`_row_norm_bound`), it does."""
        cfg = self.config
        if cfg.beta_2 is not None or cfg.beta_2_form != "logdet":
            return self._beta_2(h)
        g = self.steps[h].g_reg
        bound = theory.log_det_ratio_bound(float(np.trace(g.gram)), max(self.episodes - self.k, 0),
                                           self._row_norm_bound(), self._lam, self.d)
        return theory.beta_2_logdet(self.sigma, bound, self._lam, cfg.delta,
                                    self.S) * cfg.beta_2_scale

    def _row_norm_bound(self) -> float:
        """A bound on ||x|| of every later row of Lambda^gamma_h: a played candidate (within
        the certificate's radius, where it covers every state), a0 (0) or a phase-1 draw
        (radius eps); else ||phi(s,a)|| + ||phi(s,a0)|| <= 2 L."""
        if self.certificate.covers_every_state:
            eps = self.epsilon if math.isfinite(self.epsilon) else 0.0
            return max(float(np.max(self.certificate.radius)), eps)
        return 2.0 * float(self.problem.feature_bound)

    def _setup_certificate(self) -> None:
        """What the certificate covers (:mod:`~.certificate`), once, before phase 1: the
        problem's ``difference_bound(h)``, or every state of a finite state space."""
        bound = getattr(self.problem, "difference_bound", None)
        if callable(bound):
            for h in range(self.H):
                self.certificate.declare(h, *self._checked_difference_bound(bound, h))
        elif self._n_states is not None:
            for h in range(self.H):
                for s in range(self._n_states):
                    self.certificate.observe(h, self._candidates(s, h).phi)
            self.certificate.scope = "every state"
        elif self.config.k_prime == "auto":
            warnings.warn(
                f"{self.name}: k_prime='auto' certifies the safe set at the visited states "
                f"only (the state space is not finite and the environment declares no "
                f"difference_bound(h)): an unvisited state's differences are not bounded",
                GuaranteeWarning, stacklevel=4)

    def _checked_difference_bound(self, bound: Any, h: int) -> tuple[np.ndarray, float]:
        """``difference_bound(h)`` validated: a (d, k) orthonormal basis and a norm >= 0."""
        where = f"{type(self.problem).__name__}.difference_bound({h})"
        try:
            basis, radius = bound(h)
            basis, radius = np.asarray(basis, dtype=float), float(radius)
        except (TypeError, ValueError):
            raise ProblemError(f"{where} must return (basis, radius): a (d, k) array and a "
                               f"number") from None
        if basis.ndim != 2 or basis.shape[0] != self.d or not np.all(np.isfinite(basis)):
            raise ProblemError(f"{where} must return a finite basis of shape ({self.d}, k), "
                               f"got shape {basis.shape}")
        if not np.allclose(basis.T @ basis, np.eye(basis.shape[1]), atol=1e-9):
            raise ProblemError(f"{where}: the basis must have orthonormal columns")
        if not (math.isfinite(radius) and radius >= 0):
            raise ProblemError(f"{where}: the radius must be a finite number >= 0, got "
                               f"{radius!r}")
        return basis, radius

    # ---------------------------------------------------------------- the theory's defaults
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
        if self.k_prime > 0 or self.config.k_prime == "auto":
            self._setup_certificate()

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
                certificate_scope=self.certificate.scope,
            )
        out.update(phase1_end=self.phase1_end, phase1_end_reason=self.phase1_end_reason)
        out.update(feature_dim=self.d, horizon=self.H,
                   feature_bound=float(self.problem.feature_bound))
        out["guarantee_void"] = self.guarantee_void
        out["guarantee_notes"] = list(self.guarantee_notes)
        if self._needs_exploration:  # the per-state shrink of the phase-1 radius (Section 4)
            out.update(self._shrinks().summary(getattr(self, "epsilon", math.nan)))
        return out


class SLUCBQVI(NCSLSVI):
    """SLUCB-QVI (Amani et al. 2021): NCS-LSVI with K' = 0, for star-convex problems.

    Theorem 5.1 (Regret in Star-Convex Spaces) is the corrected analysis of this algorithm.
    """

    name = "slucb-qvi"
    label, has_safe_set, has_phase_one = "SLUCB-QVI", True, False
    Config = SLUCBQVIConfig
    _needs_exploration = False
