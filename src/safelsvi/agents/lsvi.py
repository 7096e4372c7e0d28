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

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from safelsvi.agents.common import (
    Candidates,
    RadiusShrinks,
    SafetyInvariantError,
    as_problem,
    candidate_set,
    configure,
    debug_safety_enabled,
    true_safe,
)
from safelsvi.agents.planner import Planner, SafeSet, q_bonus, safety_bonus, safety_width
from safelsvi.agents.storage import StepData
from safelsvi.problem import SafeLinearMDP, is_exact

__all__ = ["OptimisticLSVI"]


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
        self.config = configure(type(self), config, overrides)
        self.problem: SafeLinearMDP = as_problem(env, need_exploration=need_exploration)
        self.rng = rng if rng is not None else np.random.default_rng(0)
        p = self.problem
        self.H, self.d, self.m = int(p.horizon), int(p.feature_dim), len(p.constraints)
        self.steps = [
            StepData(self.d, self.m, self._lam, self._refactor_every, store_next=h < self.H - 1)
            for h in range(self.H)
        ]
        self.k = 0  # episodes played
        self.planner = Planner(self.steps, self.H, self.d, self._lam, safe_set)
        self._resolved = False
        self.guarantee_notes: list[str] = []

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
        return candidate_set(self.problem, state, h, self.d)

    def _params(self, h: int) -> Any:
        """What Q^k_h and A^k_h(s) need at step h (:class:`~.planner.Params`)."""
        return self.planner.params(h)

    def _plan(self) -> None:
        """Lines 9-11: backward over h = H..1, regress w^k_h on r + V^k_{h+1}(s')."""
        self.planner.plan(self.beta_1)

    def _should_plan(self) -> bool:
        """The update schedule (item 5): every episode, every 2^k, or determinant doubling."""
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
                                             self.beta_1,
                                             self.planner.nu_at(cands.upper, cands.lower))

    def _greedy(self, cands: Candidates, h: int) -> tuple[int, np.ndarray]:
        """Line 13: a^k_h = argmax over A^k_h(s) ∪ {a0} of Q^k_h(s, a)."""
        q, adm = self._greedy_arrays(cands, h)
        return int(np.argmax(np.where(adm, q, -np.inf))), adm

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
        _, adm = self.planner.q_and_admissible(phi, cands.upper, cands.lower, h, self.beta_1,
                                               self.nu)
        return adm[1:]

    def greedy_policy(self) -> Any:
        """pi_k as a callable (state, h) -> action, frozen at the current parameters."""
        return self.act

    # ---------------------------------------------------------------- introspection
    def plan_if_due(self) -> bool:
        """Plan now if the update schedule plans before the next episode, so that
        :meth:`greedy_policy` is pi_k as episode k will play it; whether it planned.

        Does nothing in phase 1, nor before the first episode (the constants are resolved
        at s1 then; with no data pi_1 is the same either way)."""
        if not self._resolved or self.k < self.k_prime or not self._should_plan():
            return False
        self._plan()
        return True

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
        out = {"q_bonus": q_bonus(cands.phi, params, self.beta_1), "admissible": admissible}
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
            v = self.planner.exact_next_values(h, self.beta_1)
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
        p, exact, H = self.problem, is_exact(self.problem), self.H
        # debug mode asserts the safety event of configurations that claim the guarantee
        debug = debug_safety_enabled() and self.safe and not self.guarantee_void
        transitions, step_values, step_rewards, sizes, step_refs = [], [], [], [], []
        unsafe_in_set, total_obs_reward = 0, 0.0
        cands = self._candidates(obs, 0)
        for h in range(H):
            if phase == 1:
                action, admissible = explore(obs, cands, h), None
            else:
                i, admissible = self._greedy(cands, h)
                action = cands.actions[i]
            if admissible is not None:
                sizes.append(int(admissible[1:].sum()))
                if exact:
                    truly = p.is_safe(obs, cands.actions[1:], h) if hasattr(p, "is_safe") else (
                        true_safe(p, obs, cands.actions[1:], h))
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
        row_args = (total_obs_reward, step_rewards, values, sizes, policy_value, unsafe_in_set)
        return [t[0] for t in transitions], row_args, np.array(step_refs)

    def _store(self, h: int, c: Candidates, action: Any, reward: float, cost: Any,
               nxt: Candidates | None) -> None:
        """Lines 15-17: keep (phi, x, r, c - tau0, s') for the regressions of step h."""
        phi = np.asarray(self.problem.features(c.state, np.asarray(action)[None, ...], h),
                         dtype=float)[0]
        x = phi - c.phi[0]  # x^tau_h = phi(s, a) - phi(s, a0)   (Eq. Alg_Est_W_1_gamma)
        cost_target = np.atleast_1d(np.asarray(cost, dtype=float)) - c.tau0  # Remark 2.4
        self.steps[h].add(phi, x, reward, cost_target, nxt)
