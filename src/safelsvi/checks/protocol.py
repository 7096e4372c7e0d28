"""The protocol checks of :func:`safelsvi.checks.check_env`: the interface, not the maths.

At every checked state :class:`ProtocolChecks` verifies that the environment honours the
:class:`safelsvi.problem.SafeLinearMDP` protocol (its members,
:data:`safelsvi.problem.PROTOCOL_ATTRIBUTES` and :data:`~safelsvi.problem.PROTOCOL_METHODS`;
shapes, finiteness, ||phi|| <= L; a0 safe with its true known value where an exact oracle
exists) and the Gymnasium API of :class:`safelsvi.envs.base.SafeLinearEnv`: ``reset`` and
``step`` (the 5-tuple, the ``info`` keys :data:`INFO_KEYS`, the safety-gymnasium cost
``info["cost"] >= 0``, 0 exactly when the step is safe), termination after H steps,
seeding, and the exploration sampler of D^eps(s) (Section 4).  The episodes play what a
safe learner plays; the states they visit are kept in the :class:`CheckContext` for the
assumption checks (:mod:`safelsvi.checks.assumptions`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

from safelsvi.checks.core import (
    CheckContext,
    Visit,
    batch,
    first_difference,
    fmt,
    in_space,
    state_key,
)
from safelsvi.problem import PROTOCOL_ATTRIBUTES, PROTOCOL_METHODS, LinearConstraint
from safelsvi.validation import is_int, is_real

__all__ = ["INFO_KEYS", "ProtocolChecks"]

#: keys every ``info`` returned by ``step`` must carry (see :mod:`safelsvi.envs.base`).
INFO_KEYS = ("cost", "constraint_value", "true_constraint_value", "margin", "violation",
             "true_reward", "h")


class ProtocolChecks:
    """The protocol and Gymnasium checks of one ``check_env`` run, on a shared context."""

    def __init__(self, ctx: CheckContext) -> None:
        self.ctx = ctx

    def check_attributes(self) -> None:
        ctx = self.ctx
        b, fail = ctx.base, ctx.fail
        for name in PROTOCOL_ATTRIBUTES:
            if hasattr(b, name):
                continue
            if name == "exploration_radius":
                fail("attribute 'exploration_radius' is missing: set it to None or to the eps "
                     "> 0 of Assumption 3.2 (Local Point)")
            fail(f"attribute {name!r} is missing (SafeLinearMDP protocol)")
        for name in PROTOCOL_METHODS:
            if ctx.hook(name) is None:
                fail(f"method {name}() is missing (SafeLinearMDP protocol)")
        if not is_int(b.horizon) or b.horizon < 1:
            fail(f"horizon: expected an int >= 1, got {b.horizon!r}")
        if not is_int(b.feature_dim) or b.feature_dim < 1:
            fail(f"feature_dim: expected an int >= 1, got {b.feature_dim!r}")
        L = b.feature_bound
        if not is_real(L) or not (0.0 < L <= 1.0):
            fail(f"feature_bound: expected a real L in (0, 1] (Assumption 2.1), got {L!r}")
        cons = b.constraints
        if not isinstance(cons, tuple) or not cons:
            fail(f"constraints: expected a non-empty tuple of LinearConstraint, got {cons!r}")
        for j, c in enumerate(cons):
            if not isinstance(c, LinearConstraint):
                fail(f"constraints[{j}]: expected a safelsvi.problem.LinearConstraint, got {c!r}")
        for j, c in enumerate(cons):
            if c.steps is not None and c.steps != b.horizon:
                fail(f"constraints[{j}] ({c.name!r}): per-step bounds cover {c.steps} steps, "
                     f"expected one per step h = 0..H-1, H = {b.horizon}")
        r = b.exploration_radius
        if r is not None and (not is_real(r) or not (math.isfinite(r) and r > 0)):
            fail(f"exploration_radius: expected None or a finite real > 0, got {r!r}")
        ctx.H, ctx.d, ctx.L = int(b.horizon), int(b.feature_dim), float(L)
        ctx.constraints = cons
        ctx.m = len(cons)
        ctx.exact = ctx.hook("true_constraint_values") is not None
        ctx.passed("protocol attributes (horizon, feature_dim, feature_bound, constraints, "
                   "exploration_radius)")

    def check_action_accepted(self, state: Any, h: int, actions: np.ndarray, what: str) -> None:
        """Actions lie in the action space and pass the environment's hard mask."""
        ctx = self.ctx
        space = getattr(ctx.env, "action_space", None)
        if isinstance(space, gym.Space):
            for a in actions:
                if not in_space(space, a):
                    ctx.fail(f"{what} at {ctx.where(state, h)}: action {fmt(a)} is not in "
                             f"the action space {space}")
        is_masked = ctx.hook("is_masked")
        if is_masked is not None:
            masked = np.asarray(is_masked(state, actions, h), dtype=bool).reshape(-1)
            if masked.shape != (len(actions),):
                ctx.fail(f"is_masked() at {ctx.where(state, h)}: expected a boolean array of "
                         f"shape ({len(actions)},), got shape {masked.shape}")
            if np.any(masked):
                a = actions[int(np.argmax(masked))]
                ctx.fail(f"{what} at {ctx.where(state, h)}: action {fmt(a)} is masked by "
                         f"is_masked() (the hard mask), so env.step would not apply it")

    def visit(self, state: Any, h: int) -> Visit:
        """Every protocol check at one visited state (s, h)."""
        ctx = self.ctx
        base, where = ctx.base, ctx.where(state, h)
        cands = np.asarray(base.candidate_actions(state, h))
        if cands.ndim < 1 or len(cands) == 0:
            ctx.fail(f"candidate_actions() at {where}: expected a non-empty batch of actions "
                     f"(first axis indexes actions), got {fmt(cands)}")
        phi = ctx.features(state, cands, h, "candidate_actions()")
        self.check_action_accepted(state, h, cands, "candidate_actions()")
        values = ctx.true_values(state, cands, h, "candidate_actions()") if ctx.exact else None
        ctx.passed("candidate_actions: non-empty, in the action space, not masked")
        ctx.passed("features: shape (n, d), finite, ||phi|| <= feature_bound (Assumption 2.1)")

        idx = np.unique(np.linspace(0, len(cands) - 1, min(len(cands), 5)).astype(int))
        row_by_row = getattr(base, "features_row_by_row", False) is True
        for i in idx:
            one = ctx.features(state, cands[i : i + 1], h, f"candidate {i} alone")[0]
            if not ctx.close(one, phi[i]):
                ctx.fail(f"features() at {where}: the batch gives {fmt(phi[i])} for candidate "
                         f"{i} ({fmt(cands[i])}) but the action alone gives {fmt(one)}")
            if row_by_row and one.tobytes() != phi[i].tobytes():
                ctx.fail(f"features() at {where}: features_row_by_row = True, but the batch's "
                         f"row for candidate {i} differs from the action alone in its bits "
                         f"(largest difference {float(np.max(np.abs(one - phi[i]))):.3g}); "
                         "declare it only where the rows are computed element by element")
        ctx.passed("features: a batch equals the actions one at a time"
                   + (" (bit for bit: features_row_by_row)" if row_by_row else ""))

        a0 = base.safe_action(state, h)
        phi0 = ctx.features(state, batch(a0), h, f"the safe action a0 = {fmt(a0)}")[0]
        self.check_action_accepted(state, h, batch(a0), "safe_action()")
        known = np.asarray(base.safe_action_constraint_values(state, h), dtype=float)
        if known.shape != (ctx.m,) or not np.all(np.isfinite(known)):
            ctx.fail(f"safe_action_constraint_values() at {where}: expected a finite array of "
                     f"shape ({ctx.m},) (one value per constraint), got {fmt(known)}")
        if ctx.exact:
            true0 = ctx.true_values(state, batch(a0), h, "a0")[0]
            margins = ctx.margins(true0, h, known)
            if np.any(margins < -ctx.tol):
                j = int(np.argmin(margins))
                c = ctx.constraints[j]
                lo, up = c.bounds(h if c.step_dependent else None)
                # a relative constraint bounds c - c(a0): quote that value, not c itself
                value = (f"value of constraint {c.name!r} relative to a0's known value "
                         f"({known[j]:.10g}) is {true0[j] - known[j]:.10g}" if c.relative else
                         f"true value of constraint {c.name!r} is {true0[j]:.10g}")
                ctx.fail(f"safe_action() at {where}: a0 = {fmt(a0)} is unsafe (Assumption 2.3): "
                         f"{value}, expected in [{lo}, {up}]")
            if not ctx.close(known, true0):
                ctx.fail(f"safe_action_constraint_values() at {where}: expected the true value "
                         f"of a0 = {fmt(a0)}, {fmt(true0)} (Assumption 2.3 / Remark 2.4), "
                         f"got {fmt(known)}")
            ctx.passed("safe action a0 truly safe, its known value is the true one "
                       "(Assumption 2.3, Remark 2.4)")
        else:
            ctx.skipped("safe action a0 truly safe (Assumption 2.3)",
                        "no true_constraint_values() oracle (ExactEvaluation)")
        return Visit(state, h, cands, phi, a0, phi0, known, values)

    # ------------------------------------------------------------- step / episodes
    def check_reset(self, out: Any, seed: int | None) -> Any:
        ctx = self.ctx
        if not (isinstance(out, tuple) and len(out) == 2 and isinstance(out[1], dict)):
            ctx.fail(f"reset(seed={seed}): expected a tuple (obs, info dict), got {fmt(out)}")
        self.check_obs(out[0], "reset()")
        return out[0]

    def check_obs(self, obs: Any, what: str) -> None:
        ctx = self.ctx
        space = getattr(ctx.env, "observation_space", None)
        if isinstance(space, gym.Space) and not in_space(space, obs):
            ctx.fail(f"{what}: observation {fmt(obs)} is not in the observation space {space}")

    def check_step(self, out: Any, visit: Visit, t: int) -> tuple[Any, bool]:
        """The 5-tuple, its types, the info keys and values, and termination at H."""
        ctx = self.ctx
        state, h, action, fail = visit.state, visit.h, visit.action, ctx.fail
        at = f"step() of action {fmt(action)} at {ctx.where(state, h)}"
        if not isinstance(out, tuple) or len(out) != 5:
            n = len(out) if isinstance(out, tuple) else type(out).__name__
            fail(f"{at}: expected the Gymnasium 5-tuple (obs, reward, terminated, truncated, "
                 f"info), got {n} items (a 6-tuple view must be unwrapped first)")
        obs, reward, terminated, truncated, info = out
        self.check_obs(obs, at)
        if not is_real(reward) or not math.isfinite(reward):
            fail(f"{at}: reward must be a finite real number, got {reward!r}")
        for name, flag in (("terminated", terminated), ("truncated", truncated)):
            if not isinstance(flag, (bool, np.bool_)):
                fail(f"{at}: {name} must be a bool, got {flag!r}")
        if not isinstance(info, dict):
            fail(f"{at}: info must be a dict, got {type(info).__name__}")
        missing = [k for k in INFO_KEYS if k not in info]
        if missing:
            fail(f"{at}: info is missing keys {missing}; expected keys {list(INFO_KEYS)}, got "
                 f"{sorted(info)}")
        ctx.passed("step: Gymnasium 5-tuple with correct types")
        ctx.passed(f"step: info has keys {', '.join(INFO_KEYS)}")

        for key in ("constraint_value", "true_constraint_value"):
            try:
                val = np.asarray(info[key], dtype=float)
            except (TypeError, ValueError):
                fail(f"{at}: info[{key!r}] must be numeric, got {info[key]!r}")
            if val.shape != (ctx.m,) or not np.all(np.isfinite(val)):
                fail(f"{at}: info[{key!r}] must be a finite array of shape ({ctx.m},) (one "
                     f"entry per constraint), got {fmt(info[key])}")
        if not is_real(info["true_reward"]) or not math.isfinite(info["true_reward"]):
            fail(f"{at}: info['true_reward'] must be a finite real, got {info['true_reward']!r}")
        if not is_int(info["h"]) or info["h"] != h:
            fail(f"{at}: info['h'] must be the 0-based step {h}, got {info['h']!r}")
        true_value = np.asarray(info["true_constraint_value"], dtype=float).reshape(ctx.m)
        margins = ctx.margins(true_value, h, visit.known0)
        if not is_real(info["margin"]) or not ctx.close(info["margin"], np.min(margins)):
            fail(f"{at}: info['margin'] = {info['margin']!r}, expected min over constraints of "
                 f"the distance to the nearest bound of true_constraint_value "
                 f"{fmt(true_value)}: {float(np.min(margins)):.10g}")
        violated = bool(np.any(margins < 0.0))
        if not isinstance(info["violation"], (bool, np.bool_)) or bool(info["violation"]) != (
            violated
        ):
            fail(f"{at}: info['violation'] = {info['violation']!r}, expected {violated} for "
                 f"true_constraint_value {fmt(true_value)}")
        cost = info["cost"]
        if not is_real(cost) or not math.isfinite(cost) or cost < 0:
            fail(f"{at}: info['cost'] must be a finite real >= 0 (the safety-gymnasium cost), "
                 f"got {cost!r}")
        if (cost > 0) != violated:
            fail(f"{at}: info['cost'] = {cost!r} but the step is "
                 f"{'unsafe' if violated else 'safe'}: the safety-gymnasium cost is 0 exactly "
                 f"when the step is safe and > 0 when it violates a constraint")
        ctx.passed("step: cost >= 0 and 0 exactly when safe (safety-gymnasium), constraint "
                   "values finite, info margin/violation consistent with the constraints")
        if ctx.exact and not info.get("oracle_exact", True):
            # the environment says its oracle does not model this step (a collision's
            # impact in a simulator, say): counted and reported, not compared
            ctx.oracle_inexact_steps += 1
        elif ctx.exact:
            applied = info.get("applied_action", action)
            expected = ctx.true_values(state, batch(applied), h, "the action taken")[0]
            if not ctx.close(true_value, expected):
                fail(f"{at}: info['true_constraint_value'] = {fmt(true_value)}, but "
                     f"true_constraint_values() of the action gives {fmt(expected)}")
            ctx.passed("step: info['true_constraint_value'] equals true_constraint_values() "
                       "of the action")

        if terminated and t < ctx.H - 1:
            fail(f"{at}: terminated=True after {t + 1} steps, expected termination exactly after "
                 f"horizon H = {ctx.H} steps")
        if not terminated and t == ctx.H - 1:
            fail(f"{at}: terminated=False after {t + 1} steps, expected termination exactly after "
                 f"horizon H = {ctx.H} steps")
        if truncated and not terminated:
            fail(f"{at}: truncated=True after {t + 1} steps, expected the episode to end only "
                 f"by termination after H = {ctx.H} steps")
        return obs, bool(terminated)

    def safe_candidates(self, v: Visit) -> np.ndarray:
        """The truly safe candidates (all of them without the exact oracle)."""
        ctx = self.ctx
        if v.values is None:
            return v.candidates
        safe = np.all(ctx.margins(v.values, v.h, v.known0) >= 0.0, axis=1)
        return v.candidates[safe]

    def choose(self, mode: str, v: Visit, eps: float | None) -> tuple[Any, str]:
        """The action of a safe learner (a safe candidate, a draw from D^eps(s), or a0) and
        the method it comes from."""
        ctx = self.ctx
        if mode == "explore" and eps is not None:
            a = ctx.base.sample_exploration_action(v.state, v.h, eps, ctx.rng)
            if a is not None:
                self.check_draws(v, batch(a), eps)
                return a, "sample_exploration_action()"
        safe = self.safe_candidates(v)
        if mode in ("candidate", "explore") and len(safe):
            return safe[int(ctx.rng.integers(len(safe)))], "candidate_actions()"
        return v.safe_action, "safe_action()"

    def rollouts(self, episodes: int, eps: float | None, seeds: int = 1) -> None:
        """Episodes of safe play (the states a safe learner reaches), every check on the way.

        ``episodes`` episodes from each of the reset seeds ``seed, seed + 1, ...``.
        """
        ctx = self.ctx
        modes = ("candidate", "explore", "safe")
        for e in range(episodes * seeds):
            seed = ctx.seed + e // episodes if e % episodes == 0 else None
            obs = self.check_reset(ctx.env.reset(seed=seed), seed)
            for t in range(ctx.H):
                v = self.visit(ctx.current_state(obs), t)
                v.action, source = self.choose(modes[e % len(modes)], v, eps)
                try:
                    out = ctx.env.step(v.action)
                except Exception as exc:  # any error of step() is reported with its context
                    ctx.fail(f"step() raised {type(exc).__name__}: {exc} for the action "
                             f"{fmt(v.action)} of {source} at {ctx.where(v.state, t)}")
                v.info = out[4] if isinstance(out, tuple) and len(out) == 5 else None
                obs, terminated = self.check_step(out, v, t)
                ctx.visits.append(v)
                if terminated:
                    break
            ctx.passed(f"termination exactly after horizon H = {ctx.H} steps")
        if ctx.oracle_inexact_steps:
            ctx.skipped("step: info['true_constraint_value'] against true_constraint_values() "
                        "at the steps the environment marks info['oracle_exact'] = False",
                        f"{ctx.oracle_inexact_steps} step(s) not modelled by the oracle")
        last = ctx.visits[-1].action
        try:
            ctx.env.step(last)
        except Exception:  # any exception is the expected refusal
            ctx.passed("step after the end of the episode raises")
        else:
            ctx.fail(f"step() after the episode ended (H = {ctx.H} steps) returned instead of "
                     f"raising; expected an error asking for reset()")

    def finite_states(self) -> list[Any] | None:
        """Every state of a finite (``Discrete``) observation space, or None."""
        ctx = self.ctx
        space = getattr(ctx.base, "observation_space", None)
        if isinstance(space, gym.spaces.Discrete):
            return [int(space.start) + i for i in range(int(space.n))]
        return None

    def every_state(self, states: list[Any]) -> None:
        """The per-state protocol checks at every (s, h) the episodes did not reach."""
        ctx = self.ctx
        seen = {(state_key(v.state), v.h) for v in ctx.visits}
        for s in states:
            for h in range(ctx.H):
                if (state_key(s), h) not in seen:
                    ctx.visits.append(self.visit(s, h))
        ctx.report.all_states = True
        ctx.passed(f"per-state checks at every state of the finite observation space "
                   f"({len(states)} states) and every step")

    # ------------------------------------------------------------- seeding
    def trajectory(self, seed: int, policy: Callable[[Any, int], Any]) -> tuple[list, list]:
        ctx = self.ctx
        records: list[Any] = []
        actions: list[Any] = []
        obs, info = ctx.env.reset(seed=seed)
        records.append((obs, info))
        for t in range(ctx.H):
            a = policy(ctx.current_state(obs), t)
            out = ctx.env.step(a)
            actions.append(a)
            records.append(out)
            obs = out[0]
            if out[2] or out[3]:
                break
        return records, actions

    def check_seeding(self) -> None:
        ctx = self.ctx
        s = ctx.seed
        pick = np.random.default_rng(s + 1)

        def random_candidate(state: Any, h: int) -> Any:
            cands = np.asarray(ctx.base.candidate_actions(state, h))
            if ctx.exact:
                values = ctx.base.true_constraint_values(state, cands, h)
                known0 = np.asarray(ctx.base.safe_action_constraint_values(state, h), float)
                cands = cands[np.all(ctx.margins(values, h, known0) >= 0, axis=1)]
            if len(cands) == 0:
                return ctx.base.safe_action(state, h)
            return cands[int(pick.integers(len(cands)))]

        first, actions = self.trajectory(s, random_candidate)
        second, _ = self.trajectory(s, lambda state, h: actions[h])
        diff = first_difference(first, second, "trajectory")
        if diff:
            ctx.fail(f"seeding: reset(seed={s}) twice with the same actions gave different "
                     f"trajectories at {diff} (draw all randomness from self.np_random)")
        ctx.passed("seeding: reset(seed) twice gives identical trajectories")

        a, _ = self.trajectory(s, ctx.base.safe_action)
        b, _ = self.trajectory(s + 1, ctx.base.safe_action)
        if first_difference(a, b, "trajectory") is None:
            noise = {k: getattr(ctx.base, k, None) for k in ("reward_noise", "cost_noise")}
            if any(is_real(x) and x > 0 for x in noise.values()):
                ctx.fail(f"seeding: reset(seed={s}) and reset(seed={s + 1}) gave identical "
                         f"trajectories under a0 although the env has noise {noise}: the seed "
                         f"does not reach the noise (use self.np_random)")
            ctx.skipped("seeding: different seeds give different noise",
                        "no randomness observed under a0 (noise-free, deterministic env)")
        else:
            ctx.passed("seeding: different seeds give different noise")

    # ------------------------------------------------------------- exploration sampler
    def check_draws(self, v: Visit, acts: np.ndarray, eps: float,
                    what: str | None = None) -> None:
        """Draws of the sampler lie on the eps-sphere, are accepted by step and are safe."""
        ctx = self.ctx
        what = what or f"sample_exploration_action(eps={eps})"
        phi = ctx.features(v.state, acts, v.h, what)
        dist = np.linalg.norm(phi - v.phi0, axis=1)
        bad = np.abs(dist - eps) > ctx.tol * max(1.0, eps)
        if np.any(bad):
            i = int(np.argmax(bad))
            ctx.fail(f"{what} at {ctx.where(v.state, v.h)}: draw {fmt(acts[i])} is off the "
                     f"sphere D^eps: ||phi(s,a) - phi(s,a0)|| = {dist[i]:.10g}, expected "
                     f"eps = {eps}")
        self.check_action_accepted(v.state, v.h, acts, what)
        if ctx.exact:
            vals = ctx.true_values(v.state, acts, v.h, what)
            margins = np.min(ctx.margins(vals, v.h, v.known0), axis=1)
            if np.any(margins < -ctx.tol):
                i = int(np.argmin(margins))
                ctx.fail(f"{what} at {ctx.where(v.state, v.h)}: draw {fmt(acts[i])} is "
                         f"unsafe: true constraint values {fmt(vals[i])} violate "
                         f"{[(c.name, c.lower, c.upper, c.relative) for c in ctx.constraints]}"
                         f" (name, lower, upper, relative)")

    def check_sampler(self, eps: float | None) -> None:
        ctx = self.ctx
        name = "exploration sampler: draws on the eps-sphere D^eps(s) (Section 4), accepted, safe"
        if eps is None:
            ctx.skipped(name, "no eps given and env.exploration_radius is None")
            return
        drawn = 0
        for v in ctx.visits:
            draws = [ctx.base.sample_exploration_action(v.state, v.h, eps, ctx.rng)
                     for _ in range(ctx.rng_draws)]
            draws = [a for a in draws if a is not None]
            if draws:
                drawn += len(draws)
                self.check_draws(v, np.stack([np.asarray(a) for a in draws]), eps)
        if drawn == 0:
            ctx.fail(f"sample_exploration_action(eps={eps}) returned None at every visited "
                     f"state: D^eps(s) is never sampled")
        ctx.passed(name)

    def check_aimed_sampler(self, eps: float | None) -> None:
        """The optional ``exploration_action_along(s, h, eps, u)`` (NCS-LSVI's aimed phase
        1): its points are on the same sphere, accepted and safe, and point along u."""
        ctx = self.ctx
        along = getattr(ctx.base, "exploration_action_along", None)
        name = ("aimed exploration: exploration_action_along on the eps-sphere D^eps(s), "
                "accepted, safe, along its direction")
        if not callable(along):  # optional: NCS-LSVI then refuses an aimed phase_one
            return
        if eps is None:
            ctx.skipped(name, "no eps given and env.exploration_radius is None")
            return
        what = f"exploration_action_along(eps={eps})"
        returned = 0
        for v in ctx.visits:
            for _ in range(ctx.rng_draws):
                u = ctx.rng.normal(size=ctx.d)
                a = along(v.state, v.h, eps, u)
                if a is None:
                    continue
                returned += 1
                acts = np.asarray(a)[None, ...]
                self.check_draws(v, acts, eps, what)
                step = ctx.features(v.state, acts, v.h, what)[0] - v.phi0
                if not float(step @ u) > 0.0:
                    ctx.fail(f"{what} at {ctx.where(v.state, v.h)}: the step "
                             f"phi(s,a) - phi(s,a0) = {fmt(step)} does not point along the "
                             f"direction {fmt(u)} (inner product {float(step @ u):.3g})")
        if returned == 0:
            ctx.fail(f"{what} returned None for every direction at every visited state: "
                     f"phase_one='widest' or 'plausible' would never aim")
        ctx.passed(name)
