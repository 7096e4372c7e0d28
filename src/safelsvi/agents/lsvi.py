"""What the optimistic LSVI learners share: the stored data, a planner, one episode's play.

:class:`OptimisticLSVI` holds the data of every step h (:class:`~.storage.StepData`) and a
:class:`~.planner.Planner` -- with the estimated safe set for NCS-LSVI and SLUCB-QVI
(:mod:`safelsvi.agents.ncs_lsvi`), without it for LSVI-UCB (:mod:`safelsvi.agents.lsvi_ucb`)
-- and plays one episode (:meth:`OptimisticLSVI._play`): at each step h the action of the
phase, the transition observed, and the data stored once pi_k has been evaluated
(Algorithm 1, lines 15-17).  Each learner's ``run_episode`` says which phase it plays and
when it plans.
"""

from __future__ import annotations

import functools
import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from gymnasium import spaces

from safelsvi.agents.common import (
    Candidates,
    RadiusShrinks,
    SafetyInvariantError,
    action_key,
    as_problem,
    candidate_set,
    configure,
    count_info,
    debug_safety_enabled,
    env_counters,
    true_safe,
)
from safelsvi.agents.planner import (
    Planner,
    Reach,
    SafeSet,
    choose,
    evaluate,
    expansion_targets,
    q_base,
    q_bonus,
    safety_bonus,
    safety_width,
    sphere_probe,
)
from safelsvi.agents.presets import default_preset, sphere_steps_possible
from safelsvi.agents.storage import StepData
from safelsvi.problem import SafeLinearMDP, TabularPolicy, is_exact
from safelsvi.validation import user_stacklevel

__all__ = ["OptimisticLSVI"]


@dataclass
class _Stacked:
    """The candidate sets of every state of a finite problem at one step, padded."""

    phi: np.ndarray  # (S, N, d), a0 first in each row, zeros on padding
    valid: np.ndarray  # (S, N)
    upper: np.ndarray  # (S, m)
    lower: np.ndarray  # (S, m)
    sizes: np.ndarray  # (S,) candidates + a0 per state
    actions: np.ndarray  # (S, N, ...) the actions, padded with copies of a0
    x: np.ndarray  # (S, N, d) phi(s, a) - phi(s, a0), kept for evaluate
    one_sided: bool  # every lower bound is -inf

    @classmethod
    def of(cls, cands: list[Candidates]) -> _Stacked:
        sizes = np.array([c.phi.shape[0] for c in cands])
        n_max = int(sizes.max())
        phi = np.zeros((len(cands), n_max, cands[0].phi.shape[1]))
        valid = np.zeros(phi.shape[:2], dtype=bool)
        actions = []
        for s, c in enumerate(cands):
            phi[s, :sizes[s]] = c.phi
            valid[s, :sizes[s]] = True
            pad = np.repeat(c.actions[:1], n_max - sizes[s], axis=0)
            actions.append(np.concatenate([c.actions, pad], axis=0))
        lower = np.stack([c.lower for c in cands])
        return cls(phi, valid, np.stack([c.upper for c in cands]), lower, sizes,
                   np.stack(actions), phi - phi[..., :1, :], bool(np.all(lower == -np.inf)))


class OptimisticLSVI:
    """Least-squares value iteration with optimism, over a planner with or without a safe set.

    Subclasses set ``name`` and ``Config`` and define ``_resolve(s1)`` (the radii, once s1
    is known: ``beta_1`` and ``nu``) and ``run_episode``.
    """

    name: str
    Config: type

    def __init__(self, env: Any, config: Any, rng: np.random.Generator | None,
                 overrides: dict[str, Any], *, need_exploration: bool,
                 safe_set: SafeSet | None) -> None:
        self.problem: SafeLinearMDP = as_problem(env, need_exploration=need_exploration)
        # preset None: the problem's default (presets.default_preset), filled in the one
        # config the agent builds from ``config`` and the overrides
        given = overrides.get("preset", getattr(config, "preset", None))
        if given is None and (config is None or isinstance(config, type(self).Config)):
            overrides = {**overrides, "preset": default_preset(self.problem)}
        self.config = configure(type(self), config, overrides)
        self._fit_preset_expansion()
        self.rng = rng if rng is not None else np.random.default_rng(0)
        p = self.problem
        self.H, self.d, self.m = int(p.horizon), int(p.feature_dim), len(p.constraints)
        # the 2^k schedule plans rarely: its next-state candidates are kept as shared blocks
        # (memory linear in the transitions, storage.SharedCandidates)
        shared = getattr(self.config, "update_schedule", "every") == "doubling"
        space = getattr(p, "observation_space", None)
        finite = isinstance(space, spaces.Discrete) and int(getattr(space, "start", 0)) == 0
        self.steps = [
            StepData(self.d, self.m, self._lam, self._refactor_every, store_next=h < self.H - 1,
                     shared=shared, cached_candidates=finite)
            for h in range(self.H)
        ]
        self.k = 0  # episodes played
        self.planner = Planner(self.steps, self.H, self.d, self._lam, safe_set)
        self._resolved = False
        self.guarantee_notes: list[str] = []
        # a finite state space (Discrete): candidate sets are cached per (s, h) and pi_k is
        # evaluated as a table over every state at once
        self._n_states = int(space.n) if finite else None
        # episodes so far at each (h, s) of a finite state space (expansion_reach="visits"),
        # and as they were at the last plan
        self._visits = (np.zeros((self.H, self._n_states), dtype=np.int64) if finite
                        else None)
        self._plan_visits = self._visits
        self._candidate_cache: dict[tuple[int, int], Candidates] = {}
        # the problem declares that a row of a batch of features has the bits of the
        # action alone: phase 2 then stores the candidate set's row (_store)
        self._rows_are_features = getattr(p, "features_row_by_row", False) is True
        # the greedy step (line 13) per (h, state) under the current parameters; cleared
        # whenever w, the Gram matrices or gamma^k change (a plan or a stored transition)
        self._greedy_memo: dict[tuple[int, Any], tuple[int, np.ndarray, Any]] = {}
        self._table_value: tuple[np.ndarray, float] | None = None  # last table and V^pi
        self._stacks: dict[int, _Stacked] = {}  # per h: every state's candidates, padded
        # finite states, per h: the greedy index and admissible mask of every state
        self._greedy_rows: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        # finite states, per h, with expansion_step="sphere": where pi_k steps on D^eps(s)
        # instead, and that action (mask (S,), actions (S, ...)); kept as _greedy_rows
        self._probes: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        # ... and, with expansion, the Q^k_h of every candidate and the expansion targets
        # (planner.expansion_targets; None without sphere steps) they came from
        self._probe_q: dict[int, tuple[np.ndarray, tuple[np.ndarray, ...] | None]] = {}
        # expansion_budget: whether this episode may expand, and the episodes that did
        self._expansion_on = True
        self._expansion_for: int | None = None  # the episode k it was decided for
        self.expansion_episodes = 0
        self._planned_for: int | None = None  # the episode k plan_if_due last planned for
        # expansion_patience: per h, every (s, candidate) ever in A^k_h(s) at an episode's
        # start; the episodes that could expand since that set last grew; its growths
        self._ever_admitted: dict[int, np.ndarray] = {}
        self.since_growth = 0
        self.safe_set_growths = 0
        # finite states, per h: <phi, w> + b^k_h of every candidate, fixed between plans
        # (kept with the w it was computed from: a plan replaces w^k_h)
        self._q_base: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    @property
    def _lam(self) -> float:
        return float(self.config.lam)

    @property
    def _refactor_every(self) -> int:
        return int(self.config.refactor_every)

    @property
    def safe(self) -> bool:
        """Whether the planner keeps an estimated safe set."""
        return self.planner.with_safe_set

    @property
    def _w(self) -> list[np.ndarray]:
        return self.planner.w

    @functools.cached_property
    def _exact(self) -> bool:
        """Whether the problem offers the exact oracles (a Protocol check, done once)."""
        return is_exact(self.problem)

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

    def _shrinks(self) -> RadiusShrinks:
        if not hasattr(self, "_radius_shrinks"):
            self._radius_shrinks = RadiusShrinks()
        return self._radius_shrinks

    # ---------------------------------------------------------------- planning and acting
    def _candidates(self, state: Any, h: int) -> Candidates:
        """The candidate set at (s, h); cached per (s, h) on a finite state space (the
        protocol's methods are functions of (s, h))."""
        if self._n_states is None:
            return candidate_set(self.problem, state, h, self.d)
        key = (int(state), h)
        cands = self._candidate_cache.get(key)
        if cands is None:
            cands = self._candidate_cache[key] = candidate_set(self.problem, state, h, self.d)
        return cands

    def _parameters_changed(self) -> None:
        """w^k, the Gram matrices or gamma^k changed: forget the greedy steps computed."""
        self._greedy_memo.clear()
        self._greedy_rows.clear()
        self._probes.clear()
        self._probe_q.clear()

    @staticmethod
    def _state_key(state: Any) -> Any:
        if isinstance(state, (int, np.integer)):
            return int(state)
        arr = np.asarray(state)
        return (arr.dtype.str, arr.shape, arr.tobytes())

    def _params(self, h: int) -> Any:
        """What Q^k_h and A^k_h(s) need at step h (:class:`~.planner.Params`)."""
        return self.planner.params(h)

    def _plan(self) -> None:
        """Lines 9-11: backward over h = H..1, regress w^k_h on r + V^k_{h+1}(s')."""
        self._parameters_changed()
        self._plan_k = self.k  # expansion_target="reachable" counts the episodes left from here
        if self._visits is not None:  # and, with expansion_reach="visits", the visits so far
            self._plan_visits = self._visits.copy()
        # under the 2^k schedule the next plan is j episodes away (j: this plan's 1-based
        # phase-2 index), so its syncs are exact once j > d: the per-pair caches then go
        j = self.k - self.k_prime + 1
        keep = self.config.update_schedule != "doubling" or j <= self.d
        self.planner.plan(self._bonus_beta, keep_cache=keep, perturbation=self._perturbation())

    @property
    def _phe(self) -> bool:
        """Randomised optimism (LSVI-PHE) instead of the UCB bonus b^k_h."""
        return getattr(self.config, "exploration", "ucb") == "phe"

    @property
    def _expansion(self) -> bool:
        """Line 13 steers toward the best plausibly safe candidate (:func:`~.planner.choose`)."""
        return (bool(getattr(self.config, "safe_set_expansion", False)) and self.safe
                and self._expansion_on)

    def _schedule_expansion(self) -> None:
        """``expansion_budget`` c: phase-2 episode j (1-based) may expand only while the
        episodes that could expand number fewer than c sqrt(j), so expansion's episodes, at
        most H of regret each, add at most H c sqrt(K) (the sqrt(K) of Theorems 5.1 and 5.4).
        ``expansion_patience`` P (finite states): besides, fewer than P episodes that could
        expand since the safe set last grew (:meth:`_safe_set_grew`), so at most P (1 + H S N)
        over the run.  Decided once per episode, after any plan, before it is played (or
        evaluated by plan_if_due)."""
        budget = getattr(self.config, "expansion_budget", None)
        patience = getattr(self.config, "expansion_patience", None)
        if ((budget is None and patience is None) or self._expansion_for == self.k
                or not self.safe or not getattr(self.config, "safe_set_expansion", False)):
            return
        self._expansion_for = self.k
        on = True
        if budget is not None:
            on = self.expansion_episodes < float(budget) * math.sqrt(self.k - self.k_prime + 1)
        if patience is not None:
            # expansion_patience P: at most P episodes that could expand between two
            # growths of the set of candidates ever admitted (finite, so a bound in K)
            if self._safe_set_grew():
                self.since_growth = 0
                self.safe_set_growths += 1
            on = on and self.since_growth < int(patience)
            self.since_growth += int(on)
        if on != self._expansion_on:
            self._expansion_on = on
            self._parameters_changed()  # the greedy rows were computed under the other rule
        self.expansion_episodes += int(on)

    def _safe_set_grew(self) -> bool:
        """Whether some candidate (h, s, a) is in A^k_h(s) now for the first time in the
        run (finite states; the membership the episode about to start plays by)."""
        grew = False
        for h in range(self.H):
            _, adm = self._greedy_row(h)
            admitted = adm.copy()  # evaluate admits no padding column
            admitted[:, 0] = False  # a0, not a member of A^k_h(s)
            ever = self._ever_admitted.get(h)
            if ever is None:
                ever = self._ever_admitted[h] = np.zeros_like(admitted)
            new = admitted & ~ever
            if new.any():
                ever |= new
                grew = True
        return grew

    def _fit_preset_expansion(self) -> None:
        """A preset's sphere expansion (``linear-expansion``) on a problem that cannot take
        it (no finite state space, or no exploration_action_along) is turned off, with a
        warning; expansion the user set is left to the checks that name what it needs."""
        cfg = self.config
        if ("safe_set_expansion" not in getattr(cfg, "_from_preset", ())
                or not cfg.safe_set_expansion or sphere_steps_possible(self.problem)):
            return
        warnings.warn(f"preset {cfg.preset!r}: its safe-set expansion steps on D^eps(s) and "
                      f"needs a finite state space and exploration_action_along, which "
                      f"{type(getattr(self.problem, 'unwrapped', self.problem)).__name__} "
                      "lacks; this agent runs without expansion", UserWarning,
                      stacklevel=user_stacklevel())
        self.config = cfg.replace(safe_set_expansion=False)

    @property
    def _estimated_target(self) -> bool:
        """Expansion aims only at candidates whose point estimate is within the bounds
        (``expansion_target="estimated"``)."""
        return getattr(self.config, "expansion_target", "plausible") == "estimated"

    def _reach(self, stack: _Stacked | None = None, h: int | None = None) -> Reach | None:
        """``expansion_target="reachable"``: the probes a target may count on, K - k at the
        last plan (the rule is decided at the plans, as the parameters are), or with
        ``expansion_reach="visits"`` that times the fraction of the k episodes before the
        last plan that were at each state of ``stack`` at step ``h`` (every state counts
        them all at k = 0, before any episode); and with the sphere steps the radius r(s)
        of D^eps(s) of ``stack``'s states; else None."""
        if getattr(self.config, "expansion_target", "plausible") != "reachable":
            return None
        radius = self._sphere_radius(stack) if stack is not None and self._sphere_steps else None
        k = getattr(self, "_plan_k", self.k)
        remaining: Any = self.episodes - k
        if getattr(self.config, "expansion_reach", "episodes") == "visits":
            if h is None:
                raise ValueError("expansion_reach='visits' counts the visits of step h: "
                                 "_reach needs h")
            # before any episode (SLUCB-QVI's first plan) every state counts every episode
            rate = self._plan_visits[h] / k if k > 0 else np.ones(self._n_states)
            remaining = remaining * rate
        return Reach(remaining, radius)

    def _sphere_radius(self, stack: _Stacked) -> np.ndarray:
        """r(s) = min(eps, threshold(s) / S), the radius of D^eps(s) (explore_action's), per
        state of ``stack``."""
        slack = np.min(np.minimum(stack.upper, -stack.lower), axis=-1)
        eps = float(getattr(self, "epsilon", math.nan))
        eps = eps if math.isfinite(eps) else 0.0
        return np.maximum(np.minimum(eps, slack / self.S) if self.S > 0
                          else np.full(len(slack), eps), 0.0)

    @property
    def _sphere_steps(self) -> bool:
        """Expansion may step on D^eps(s) (``expansion_step="sphere"``, finite states)."""
        return (self._expansion and self._n_states is not None
                and getattr(self.config, "expansion_step", "admitted") == "sphere")

    @property
    def _bonus_beta(self) -> float:
        """beta_1 of the Q bonus b^k_h = beta_1 ||phi||: 0 under LSVI-PHE."""
        return 0.0 if self._phe else self.beta_1

    def _perturbation(self) -> Any:
        """LSVI-PHE (Ishfaq et al. 2021, linear case): at step h, M offsets
        sigma z L^T with z ~ N(0, I) and L L^T = (Lambda^Q_h)^-1, sigma = phe_scale beta_1,
        so that w_hat + offset ~ N(w_hat, sigma^2 (Lambda^Q_h)^-1); drawn from the agent's
        Generator at each plan (None under the UCB bonus)."""
        if not self._phe:
            return None
        sigma = float(self.config.phe_scale) * self.beta_1
        draws = int(self.config.phe_samples)

        def offsets(h: int, inverse: np.ndarray) -> np.ndarray:
            z = self.rng.standard_normal((draws, self.d))
            return sigma * z @ np.linalg.cholesky(0.5 * (inverse + inverse.T)).T

        return offsets

    def _begin_episode(self, env: Any) -> tuple[float, Any]:
        """The opening every episode shares: the exploration radius's per-episode count,
        the clock and ``env.reset()``.  (The caller resolves the defaults at s1 itself, so
        that a warning they raise names the caller of ``run_episode``.)"""
        self._shrinks().new_episode()
        start = time.perf_counter()
        obs, _ = env.reset()
        return start, obs

    def _should_plan(self) -> bool:
        """The update schedule (item 5): every episode, every 2^k, or determinant doubling."""
        if self._planned_for == self.k:  # plan_if_due planned for this episode already
            return False
        j = self.k - self.k_prime + 1  # 1-based index of the phase-2 episode
        schedule = self.config.update_schedule
        if schedule == "every" or j == 1:
            return True
        if schedule == "doubling":
            return j & (j - 1) == 0
        return any(self.steps[h].q_reg.logdet - self.planner.planned_logdet[h] >= math.log(2.0)
                   for h in range(self.H))

    def _greedy_arrays(self, cands: Candidates, h: int) -> tuple[np.ndarray, np.ndarray]:
        """Q^k_h(s, .) and the membership of A^k_h(s) ∪ {a0} over the candidates (a0 first)."""
        return self.planner.q_and_admissible(cands.phi, cands.upper, cands.lower, h,
                                             self._bonus_beta,
                                             self.planner.nu_at(cands.upper, cands.lower))

    def _greedy(self, cands: Candidates, h: int) -> tuple[int, np.ndarray]:
        """Line 13: a^k_h = argmax over A^k_h(s) ∪ {a0} of Q^k_h(s, a).

        Computed once per (h, s) under the current parameters: the episode's play and the
        exact evaluation of pi_k after it share it."""
        if self._n_states is not None:  # every state of step h at once
            best, adm = self._greedy_row(h)
            s = int(cands.state)
            return int(best[s]), adm[s, :self._stacks[h].sizes[s]]
        key = (h, self._state_key(cands.state))
        hit = self._greedy_memo.get(key)
        if hit is None:
            q, adm = self._greedy_arrays(cands, h)
            if self._expansion:  # the parameters only where the rule needs them
                i = int(choose(q, adm, cands.phi, np.ones(len(q), dtype=bool), cands.upper,
                               cands.lower, self.planner.params(h), True,
                               self._estimated_target, self._reach()))
            else:
                i = int(np.argmax(np.where(adm, q, -np.inf)))
            hit = self._greedy_memo[key] = (i, adm, cands.actions[i])
        return hit[0], hit[1]

    def _greedy_row(self, h: int) -> tuple[np.ndarray, np.ndarray]:
        """Line 13 at every state of a finite state space at step h, in one batch: the
        greedy index (S,) and the admissible mask (S, N), kept until the parameters change.
        <phi, w> + b^k_h changes only at a plan and is kept until the next one."""
        row = self._greedy_rows.get(h)
        if row is not None:
            return row
        stack = self._stacked_candidates(h)
        params = self._params(h)
        kept = self._q_base.get(h)
        if kept is None or kept[0] is not params.w:
            kept = self._q_base[h] = (params.w, q_base(stack.phi, params, self._bonus_beta))
        base = kept[1]
        q, adm = evaluate(stack.phi, stack.valid, stack.upper, stack.lower, params,
                          self._bonus_beta, self.planner.nu_at(stack.upper, stack.lower), self.H,
                          self.safe, base=base, x=stack.x, one_sided=stack.one_sided)
        reach = self._reach(stack, h) if self._expansion else None
        target = None
        if self._sphere_steps:  # _probe_row ranks the same Q, towards the same targets
            target = expansion_targets(q, adm, stack.phi, stack.valid, stack.upper,
                                       stack.lower, params, self._estimated_target, reach)
        if self._expansion:  # for _probe_row and q_greedy_policy
            self._probe_q[h] = (q, target)
        best = choose(q, adm, stack.phi, stack.valid, stack.upper, stack.lower, params,
                      self._expansion, self._estimated_target, reach, target)
        row = self._greedy_rows[h] = (best, adm)
        return row

    def _probe_row(self, h: int) -> tuple[np.ndarray, np.ndarray]:
        """Where pi_k steps on D^eps(s) at step h instead of its candidate, and the action
        (``expansion_step="sphere"``: :func:`~.planner.sphere_probe`), per state."""
        row = self._probes.get(h)
        if row is not None:
            return row
        best, adm = self._greedy_row(h)
        stack = self._stacked_candidates(h)
        params = self._params(h)
        # Q^k_h of every candidate and the expansion targets, as _greedy_row computed them
        q, target = self._probe_q[h]
        assert target is not None  # computed by _greedy_row with sphere steps
        radius = self._sphere_radius(stack)
        probe, direction = sphere_probe(q, adm, stack.phi, stack.valid, stack.upper,
                                        stack.lower, params, radius, self._estimated_target,
                                        self._reach(stack, h), target)
        actions = stack.actions[np.arange(len(best)), best].copy()
        for s in np.flatnonzero(probe):
            action = self.problem.exploration_action_along(int(s), h, float(radius[s]),
                                                           direction[s])
            if action is None:  # that point is outside the feature set: no probe here
                probe[s] = False
            else:
                actions[s] = action
        row = self._probes[h] = (probe, actions)
        return row

    def _stacked_candidates(self, h: int) -> _Stacked:
        """The candidate sets of every state at step h, padded to one (S, N, d) batch."""
        stack = self._stacks.get(h)
        if stack is None:
            cands = [self._candidates(s, h) for s in range(self._n_states or 0)]
            stack = self._stacks[h] = _Stacked.of(cands)
        return stack

    def act(self, state: Any, h: int) -> Any:
        """The current greedy action at (s, h) (phase-2 policy), without learning."""
        if not self._resolved:
            self._resolve(state)
        if self._n_states is not None:
            if self._sphere_steps:
                return self._probe_row(h)[1][int(state)].copy()
            best, _ = self._greedy_row(h)
            return self._stacked_candidates(h).actions[int(state), best[int(state)]].copy()
        hit = self._greedy_memo.get((h, self._state_key(state)))
        if hit is not None:  # the episode's play or an earlier call computed it
            return hit[2].copy()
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
        _, adm = self.planner.q_and_admissible(phi, cands.upper, cands.lower, h,
                                               self._bonus_beta,
                                               self.nu)
        return adm[1:]

    def greedy_policy(self) -> Any:
        """pi_k as a callable (state, h) -> action at the current parameters.

        On a finite state space it is a :class:`~safelsvi.problem.TabularPolicy` (frozen:
        the table of every state's greedy action), which an exact environment may evaluate
        at every state at once; elsewhere it is :meth:`act`.
        """
        if self._n_states is None:
            return self.act
        return TabularPolicy(self._greedy_table()[1])

    def q_greedy_policy(self) -> Any:
        """pi_k of line 13 as Algorithm 1 writes it, without safe-set expansion: argmax over
        A^k_h(s) ∪ {a0} of Q^k_h(s, .) at every (h, s) of a finite state space, with the
        same Q^k and the same sets as :meth:`greedy_policy`.  Without expansion the two are
        one policy; with it, V of this one less V of that one is what the expansion's
        choices and D^eps(s) steps cost (below 0: what they gain) at these parameters."""
        if self._n_states is None:
            raise ValueError("q_greedy_policy needs a finite state space")
        if not self._expansion:
            return self.greedy_policy()
        return self._argmax_policy(lambda h: self._probe_q[h][0])

    def estimate_greedy_policy(self, q_bonus: bool = False) -> Any:
        """The greedy policy of the regression's point estimate at each step: argmax over
        A^k_h(s) ∪ {a0} of <phi(s, a), w^k_h> at every (h, s) of a finite state space, with
        the same w^k and the same sets as :meth:`q_greedy_policy` but without the bonuses
        of line 12 at that step (w^k_h itself was fitted on the optimistic V^k_{h+1}); with
        ``q_bonus``, of <phi, w^k_h> + b^k_h (the safety bonus g^k_h alone left out).  V of
        :meth:`q_greedy_policy` less V of this one is what the step bonuses left out cost
        (below 0: what they gain) at these parameters."""
        if self._n_states is None:
            raise ValueError("estimate_greedy_policy needs a finite state space")
        # <phi, w^k_h> (+ b^k_h); with LSVI-PHE the max over the perturbed fits
        beta = self._bonus_beta if q_bonus else 0.0
        return self._argmax_policy(
            lambda h: q_base(self._stacked_candidates(h).phi, self._params(h), beta))

    def _argmax_policy(self, values: Callable[[int], np.ndarray]) -> Any:
        """The table of argmax over A^k_h(s) ∪ {a0} of ``values(h)`` (S, N) at every (h, s),
        with the admissible masks of :meth:`_greedy_row` (computed first, for every h)."""
        index = self._greedy_index()
        for h in range(self.H):
            adm = self._greedy_rows[h][1]
            index[h] = np.argmax(np.where(adm, values(h), -np.inf), axis=-1)
        return TabularPolicy(self._table_actions(index))

    def _greedy_index(self) -> np.ndarray:
        """The greedy index into the candidate set at every (h, s) of a finite state space."""
        if not self._resolved:
            self._resolve(getattr(self.problem, "start_state", 0))
        assert self._n_states is not None
        index = np.empty((self.H, self._n_states), dtype=np.int64)
        for h in range(self.H):
            index[h] = self._greedy_row(h)[0]
        return index

    def _table_actions(self, index: np.ndarray) -> np.ndarray:
        """The actions of a table of greedy indices, shape (H, S, ...)."""
        states = np.arange(index.shape[1])
        return np.stack([self._stacked_candidates(h).actions[states, index[h]]
                         for h in range(self.H)])

    def _greedy_table(self) -> tuple[np.ndarray, np.ndarray]:
        """The greedy index and action at every (h, s) of a finite state space (with
        ``expansion_step="sphere"``, the D^eps(s) steps in place of their candidates)."""
        index = self._greedy_index()
        return index, self._played_actions(index)

    def _played_actions(self, index: np.ndarray) -> np.ndarray:
        """The actions pi_k plays at every (h, s): the table's, or its D^eps(s) steps."""
        if not self._sphere_steps:
            return self._table_actions(index)
        return np.stack([self._probe_row(h)[1] for h in range(self.H)])

    def _policy_value(self) -> float:
        """V^{pi_k}(s1) from the environment's exact oracle, with pi_k as it is now.

        On a finite state space pi_k is a table of greedy indices into the cached candidate
        sets: the value is computed again only when the table changed."""
        if self._n_states is None:
            return float(self.problem.policy_value(self.greedy_policy()))
        index = self._greedy_index()
        if self._sphere_steps:  # the policy played, its D^eps(s) steps included
            return float(self.problem.policy_value(TabularPolicy(self._played_actions(index))))
        kept = self._table_value  # the tables have one shape, (H, S)
        if kept is not None and (kept[0] == index).all():
            return kept[1]
        value = float(self.problem.policy_value(TabularPolicy(self._table_actions(index))))
        self._table_value = (index, value)
        return value

    # ---------------------------------------------------------------- introspection
    def plan_if_due(self) -> bool:
        """Plan now if the update schedule plans before the next episode, so that
        :meth:`greedy_policy` is pi_k as episode k will play it; whether it planned.

        Does nothing in phase 1, nor before the first episode (the constants are resolved
        at s1 then; with no data pi_1 is the same either way)."""
        if not self._resolved or self.k < self.k_prime:
            return False
        planned = self._should_plan()
        if planned:
            self._plan()
            self._planned_for = self.k  # episode k's plan: run_episode does not plan again
        self._schedule_expansion()  # after the plan, as run_episode decides it
        return planned

    def bonus_profile(self, state: Any, h: int) -> dict[str, np.ndarray]:
        """The optimism bonuses over the candidates at (s, h), a0 first (line 12).

        ``q_bonus``: b^k_h = beta_1 ||phi||_{(Lambda^Q)^-1}; ``safety_bonus``: g^k_{h,nu} =
        nu beta_2 ||x||_{(Lambda^gamma)^-1} H (zeros without a safe set); ``admissible``:
        membership of A^k_h(s) ∪ {a0}.
        """
        if not self._resolved:
            self._resolve(state)
        cands = self._candidates(state, h)
        _, admissible = self._greedy_arrays(cands, h)
        params = self._params(h)
        out = {"q_bonus": q_bonus(cands.phi, params, self._bonus_beta),
               "admissible": admissible}
        if self.safe:
            width = safety_width(cands.phi - cands.phi[:1], params)
            out["safety_bonus"] = safety_bonus(
                width, self.planner.nu_at(cands.upper, cands.lower), self.H)
        else:
            out["safety_bonus"] = np.zeros(len(cands.phi))
        return out

    def clipped_fraction(self) -> list[float]:
        """Per step h < H - 1, the fraction of stored next states s' where V^k_{h+1}(s')
        is clipped at H (NaN without data or without a safe set)."""
        out = []
        for h in range(self.H - 1):
            if not self.steps[h].phi.n or not self.safe:
                out.append(math.nan)
                continue
            v = self.planner.exact_next_values(h, self._bonus_beta)
            out.append(float(np.mean(v >= self.H - 1e-12)))
        return out

    # ---------------------------------------------------------------- one episode
    def _play(self, env: Any, obs: Any, phase: int,
              explore: Callable[[Any, Candidates, int], Any] | None = None
              ) -> tuple[list[Candidates], tuple, np.ndarray]:
        """Play one episode from ``obs`` and store it (lines 15-17).

        Each step's action is ``explore(s, candidates, h)`` in phase 1 (lines 3-5) and the
        greedy a^k_h in phase 2 (line 13).  Returns the candidate sets visited, the
        arguments of :func:`~.common.episode_row` between ``phase`` and the wall time, and
        a0's constraint values per step (its ``references``).
        """
        p, exact, H = self.problem, self._exact, self.H
        # debug mode asserts the safety event of configurations that claim the guarantee
        debug = debug_safety_enabled() and self.safe and not self.guarantee_void
        transitions, step_values, step_rewards, sizes, step_refs = [], [], [], [], []
        unsafe_in_set, total_obs_reward = 0, 0.0
        counters = env_counters(p)
        cands = self._candidates(obs, 0)
        for h in range(H):
            if self._visits is not None:
                self._visits[h, int(obs)] += 1
            if phase == 1:
                action, admissible, i = explore(obs, cands, h), None, None
            else:
                i, admissible = self._greedy(cands, h)
                action = cands.actions[i]
                if self._sphere_steps and (probe := self._probe_row(h))[0][int(obs)]:
                    action, i = probe[1][int(obs)], None  # a step on D^eps(s)
            if admissible is not None:
                sizes.append(int(np.count_nonzero(admissible[1:])))
                if exact:
                    if cands.truly_safe is None:  # kept with a cached candidate set
                        cands.truly_safe = (p.is_safe(obs, cands.actions[1:], h)
                                            if hasattr(p, "is_safe")
                                            else true_safe(p, obs, cands.actions[1:], h))
                    truly = cands.truly_safe
                    bad = int(np.count_nonzero(admissible[1:] & ~truly))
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
            if debug and (phase == 1 or i is None) and info["violation"]:
                raise SafetyInvariantError(
                    f"{self.name}: episode {self.k}, step {h}: exploration action violated")
            total_obs_reward += float(reward)
            if counters:
                count_info(counters, info)
            step_values.append(np.atleast_1d(np.asarray(info["true_constraint_value"],
                                                         dtype=float)))
            step_refs.append(cands.tau0)
            step_rewards.append(float(info["true_reward"]))
            nxt = self._candidates(next_obs, h + 1) if h + 1 < H else None
            transitions.append((cands, action, float(reward), info["constraint_value"], nxt,
                                i))
            obs, cands = next_obs, nxt
        # pi_k is evaluated before its own data enters the regressions
        values = np.array(step_values)
        if exact and phase == 2 and not getattr(p, "deterministic", False):
            policy_value = self._policy_value()
        else:
            # the phase-1 estimate; or, where the environment declares deterministic
            # transitions, exactly V^{pi_k}(s1): the episode was pi_k's noise-free rollout
            policy_value = float(np.sum(step_rewards))
        for h, (c, action, reward, cost, nxt, chosen) in enumerate(transitions):
            self._store(h, c, action, reward, cost, nxt, chosen)
        self.k += 1
        self._env_counts = counters
        row_args = (total_obs_reward, step_rewards, values, sizes, policy_value, unsafe_in_set)
        return [t[0] for t in transitions], row_args, np.array(step_refs)

    def _store(self, h: int, c: Candidates, action: Any, reward: float, cost: Any,
               nxt: Candidates | None, chosen: int | None = None) -> None:
        """Lines 15-17: keep (phi, x, r, c - tau0, s') for the regressions of step h.

        phi is ``features`` of the action the environment applied, alone.  ``chosen``: the
        index in ``c`` of the greedy candidate requested (phase 2).  Where the problem
        declares ``features_row_by_row`` (a batch's row has the bits of the action alone)
        and the applied action is that candidate bit for bit, phi is the candidate set's
        row; otherwise it is computed once per (candidate, applied bits) and kept with the
        candidate set, which a finite problem caches per (s, h)."""
        phi = None
        key = action_key(action) if chosen is not None else None
        if key is not None:
            if self._rows_are_features and key == c.key_of(chosen):
                phi = c.phi[chosen]
            elif (kept := c.applied_phi.get(chosen)) is not None and kept[0] == key:
                phi = kept[1]
        if phi is None:
            phi = np.asarray(self.problem.features(c.state, np.asarray(action)[None, ...], h),
                             dtype=float)[0]
            if key is not None:
                c.applied_phi[chosen] = (key, phi)
        x = phi - c.phi[0]  # x^tau_h = phi(s, a) - phi(s, a0)   (Eq. Alg_Est_W_1_gamma)
        cost_target = np.atleast_1d(np.asarray(cost, dtype=float)) - c.tau0  # Remark 2.4
        self._parameters_changed()
        self.steps[h].add(phi, x, reward, cost_target, nxt)

