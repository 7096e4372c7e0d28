"""The checks of the paper's assumptions in :func:`safelsvi.checks.check_env`.

Numerically, at the states the protocol checks visited (:class:`CheckContext.visits`), and
only for the assumptions the environment declares (``declared_assumptions``):

* Assumption 2.1 (linear MDP): P_h(s'|s, a) = <phi(s, a), mu_h(s')>,
  r_h(s, a) = <phi(s, a), theta*_h>, c_h(s, a) = <phi(s, a), gamma*_h>, ||phi|| <= L <= 1
  (exactly with the hooks ``transition_probabilities``, ``mu``, ``theta``, ``gamma``; else
  the constraint values by least squares).
* Assumption 2.3 (known safe action) with Remark 2.4 (translation): a0(s) is safe and its
  constraint value ``safe_action_constraint_values(s, h)`` is the true one (checked at each
  visit by the protocol checks; reported here).
* Assumption 3.1 (star-convexity): segments from phi(s, a0) to points of F_s stay in F_s.
* Assumption 3.2 (Local Point): B_eps(phi(s, a0)) intersected with the hyperplane of the
  features lies in F_s, and eps < tau / sqrt(d), tau the translated threshold.

Not checked: the iota part of Assumption 3.2 (segments near the constraint boundary),
which needs the unknown iota.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from safelsvi.checks.core import CheckContext, Visit, batch, fmt
from safelsvi.problem import exceeds, translated_bounds

__all__ = ["ASSUMPTION_NAMES", "KNOWN_ASSUMPTIONS", "AssumptionChecks"]

#: assumptions an environment may declare in ``declared_assumptions``.
KNOWN_ASSUMPTIONS = ("2.1", "2.3", "3.1", "3.2")
ASSUMPTION_NAMES = {
    "2.1": "Assumption 2.1 (linear MDP)",
    "2.3": "Assumption 2.3 (known safe action)",
    "3.1": "Assumption 3.1 (star-convex feature sets)",
    "3.2": "Assumption 3.2 (Local Point)",
}


class AssumptionChecks:
    """The checks of the declared assumptions, on the context the protocol checks filled."""

    def __init__(self, ctx: CheckContext) -> None:
        self.ctx = ctx

    def check_declaration(self) -> None:
        """``declared_assumptions``, if present, is a tuple of :data:`KNOWN_ASSUMPTIONS`."""
        ctx = self.ctx
        declared = getattr(ctx.base, "declared_assumptions", None)
        if declared is not None and (
            not isinstance(declared, tuple)
            or any(a not in KNOWN_ASSUMPTIONS for a in declared)
        ):
            ctx.fail(f"declared_assumptions: expected a tuple of strings among "
                     f"{KNOWN_ASSUMPTIONS}, got {declared!r}")

    def check_assumptions(self, eps: float | None) -> None:
        ctx = self.ctx
        declared = getattr(ctx.base, "declared_assumptions", None)
        if declared is None:
            for key in KNOWN_ASSUMPTIONS:
                ctx.skipped(ASSUMPTION_NAMES[key], "env has no declared_assumptions attribute")
            return
        for key in KNOWN_ASSUMPTIONS:
            if key not in declared:
                ctx.skipped(ASSUMPTION_NAMES[key], "not declared by the env")
        if "2.1" in declared:
            self.check_linear()
        if "2.3" in declared:
            if ctx.exact:
                ctx.passed(ASSUMPTION_NAMES["2.3"] + ": a0 safe with its true known value")
            else:
                ctx.skipped(ASSUMPTION_NAMES["2.3"], "no true_constraint_values() oracle")
        if "3.1" in declared:
            self.check_star_convex()
        if "3.2" in declared:
            self.check_local_point(eps)

    def check_gamma_norm(self) -> None:
        """A declared ``gamma_norm`` bounds the norm of gamma*_h (``gamma(h)``, when offered)
        where it acts: on the feature differences x = phi(s, a) - phi(s, a0) that the
        safety regression sees (Section 4, Remark 2.4).  The checked part is the projection
        of gamma*_h onto the span of the differences at the checked states: a declared norm
        below it is false, and beta_2 (through S, which the agent compares with it) would
        then rest on a wrong bound."""
        ctx = self.ctx
        name = "declared gamma_norm bounds ||gamma*_h|| on the feature differences"
        declared = [c.gamma_norm is not None for c in ctx.constraints]
        gamma = ctx.hook("gamma")
        if not any(declared):
            ctx.skipped(name, "no constraint declares gamma_norm")
            return
        if gamma is None:
            ctx.skipped(name, "no gamma(h) hook")
            return
        for h in sorted({v.h for v in ctx.visits}):
            diffs = [v.phi - v.phi0[None, :] for v in ctx.visits if v.h == h]
            X = np.vstack(diffs) if diffs else np.zeros((0, ctx.d))
            if not len(X) or not np.any(X):
                continue
            _, sing, vt = np.linalg.svd(X, full_matrices=False)
            basis = vt[sing > 1e-10 * sing[0]]  # the span of the differences
            G = np.asarray(gamma(h), dtype=float)
            G = G.reshape(1, ctx.d) if G.shape == (ctx.d,) else G
            G = G.T if G.shape == (ctx.d, ctx.m) and ctx.m != ctx.d else G
            for j, c in enumerate(ctx.constraints):
                bound = c.gamma_norm_at(h)
                if bound is None:
                    continue
                acting = float(np.linalg.norm(basis @ G[j]))
                if exceeds(acting, bound, ctx.tol):
                    ctx.fail(f"constraint {c.name!r} declares gamma_norm = {bound:.6g} at "
                             f"h={h}, but gamma(h) has norm {acting:.6g} on the feature "
                             f"differences (its projection on their span, {len(basis)} of "
                             f"{ctx.d} dimensions)")
        ctx.passed(name)

    def check_difference_bound(self) -> None:
        """A declared ``difference_bound(h)`` (basis U, radius r) holds at the checked
        states: every candidate difference x = phi(s, a) - phi(s, a0) lies in span(U) and
        has ||x|| <= r.  The K' certificate (``k_prime="auto"``) rests on it at every state
        (:mod:`safelsvi.agents.certificate`)."""
        ctx = self.ctx
        name = "declared difference_bound(h) holds at the checked states"
        bound = ctx.hook("difference_bound")
        if bound is None:
            ctx.skipped(name, "no difference_bound(h) hook")
            return
        for v in ctx.visits:
            try:
                basis, radius = bound(v.h)
                basis, radius = np.asarray(basis, dtype=float), float(radius)
            except (TypeError, ValueError) as exc:
                ctx.fail(f"difference_bound({v.h}) must return (basis, radius): {exc}")
                return
            if basis.ndim != 2 or basis.shape[0] != ctx.d:
                ctx.fail(f"difference_bound({v.h}): the basis must have shape ({ctx.d}, k), "
                         f"got {basis.shape}")
                return
            if not np.allclose(basis.T @ basis, np.eye(basis.shape[1]), atol=1e-9):
                ctx.fail(f"difference_bound({v.h}): the basis must have orthonormal columns")
                return
            x = v.phi - v.phi0[None, :]
            outside = float(np.max(np.linalg.norm(x - (x @ basis) @ basis.T, axis=1),
                                   initial=0.0))
            longest = float(np.max(np.linalg.norm(x, axis=1), initial=0.0))
            if outside > 1e-9 * max(1.0, longest):  # rounding of the projection aside
                ctx.fail(f"difference_bound({v.h}): a difference at a checked state lies "
                         f"{outside:.3g} outside the declared subspace")
                return
            if exceeds(longest, radius, ctx.tol):
                ctx.fail(f"difference_bound({v.h}) declares radius {radius:.6g}, but a "
                         f"difference at a checked state has norm {longest:.6g}")
                return
        ctx.passed(name)

    def check_linear(self) -> None:
        ctx = self.ctx
        name = ASSUMPTION_NAMES["2.1"]
        hooks = [ctx.hook(n) for n in ("transition_probabilities", "mu", "theta", "gamma")]
        if all(hooks):
            self.check_linear_exact(*hooks)
            ctx.passed(name + ": P = <phi, mu>, r = <phi, theta>, c = <phi, gamma> exactly")
            return
        if not ctx.exact:
            ctx.skipped(name, "no true_constraint_values() and no exact model (mu, theta, gamma)")
            return
        # least squares of the true constraint values on phi, separately for each step h
        for h in sorted({v.h for v in ctx.visits}):
            phis, vals = [], []
            for v in (v for v in ctx.visits if v.h == h):
                take = ctx.rng.permutation(len(v.candidates))[:32]
                phis.append(v.phi[take])
                vals.append(v.values[take])
            X, Y = np.vstack(phis), np.vstack(vals)
            if len(X) <= np.linalg.matrix_rank(X):
                ctx.skipped(name + " (least squares at step h=" + str(h) + ")",
                            f"too few distinct features ({len(X)} points of rank "
                            f"{np.linalg.matrix_rank(X)})")
                continue
            coef, *_ = np.linalg.lstsq(X, Y, rcond=None)
            resid = np.abs(X @ coef - Y)
            scale = max(1.0, float(np.max(np.abs(Y))))
            if np.max(resid) > ctx.tol * scale:
                ctx.fail(f"{name}: true_constraint_values() at step h={h} are not linear in "
                         f"phi: the least-squares fit over {len(X)} candidate features leaves a "
                         f"residual of {np.max(resid):.3g} > tol * scale = {ctx.tol * scale:.3g}")
        ctx.passed(name + ": constraint values linear in phi (least squares per step)")

    def check_linear_exact(self, probs: Callable, mu: Callable, theta: Callable,
                           gamma: Callable) -> None:
        ctx = self.ctx
        name, d, bound = ASSUMPTION_NAMES["2.1"], ctx.d, math.sqrt(ctx.d)
        for v in ctx.visits:
            where = ctx.where(v.state, v.h)
            M = np.asarray(mu(v.h), dtype=float)
            if M.ndim != 2 or d not in M.shape:
                ctx.fail(f"{name}: mu(h={v.h}) must have shape (d, S) = ({d}, S), got {M.shape}")
            M = M if M.shape[0] == d else M.T
            P = np.asarray(probs(v.state, v.candidates, v.h), dtype=float)
            if P.shape != (len(v.candidates), M.shape[1]):
                ctx.fail(f"{name}: transition_probabilities() at {where}: expected shape "
                         f"({len(v.candidates)}, {M.shape[1]}), got {P.shape}")
            if np.any(P < -ctx.tol) or not ctx.close(P.sum(axis=1), np.ones(len(P))):
                ctx.fail(f"{name}: transition_probabilities() at {where} are not distributions "
                         f"(rows must be >= 0 and sum to 1): row sums {fmt(P.sum(axis=1))}")
            if not ctx.close(P, v.phi @ M):
                i = int(np.argmax(np.max(np.abs(P - v.phi @ M), axis=1)))
                ctx.fail(f"{name}: at {where}, P(.|s,a) = {fmt(P[i])} for action "
                         f"{fmt(v.candidates[i])} but <phi, mu> = {fmt(v.phi[i] @ M)}")
            mu_total = np.linalg.norm(M.sum(axis=1))
            if exceeds(mu_total, bound, ctx.tol):
                ctx.fail(f"{name}: ||mu_h(S)|| = {mu_total:.6g} at h={v.h} exceeds "
                         f"sqrt(d) = {math.sqrt(d):.6g}")
            th = np.asarray(theta(v.h), dtype=float)
            if th.shape != (d,) or exceeds(np.linalg.norm(th), bound, ctx.tol):
                ctx.fail(f"{name}: theta(h={v.h}) must have shape ({d},) and norm <= sqrt(d), "
                         f"got {fmt(th)}")
            G = np.asarray(gamma(v.h), dtype=float)
            G = G.reshape(1, d) if G.shape == (d,) else G
            G = G.T if G.shape == (d, ctx.m) and ctx.m != d else G
            if G.shape != (ctx.m, d) or np.any(exceeds(np.linalg.norm(G, axis=1), bound,
                                                        ctx.tol)):
                ctx.fail(f"{name}: gamma(h={v.h}) must have shape ({ctx.m}, {d}) (or ({d},) for "
                         f"one constraint) and norms <= sqrt(d), got {fmt(G)}")
            if v.values is not None:
                vals = v.values
                if not ctx.close(vals, v.phi @ G.T):
                    i = int(np.argmax(np.max(np.abs(vals - v.phi @ G.T), axis=1)))
                    ctx.fail(f"{name}: at {where}, true_constraint_values() = {fmt(vals[i])} for "
                             f"action {fmt(v.candidates[i])} but <phi, gamma> = "
                             f"{fmt(v.phi[i] @ G.T)}")
            if v.info is not None:
                phi_a = ctx.features(v.state, batch(v.action), v.h, "the action taken")[0]
                if not ctx.close(v.info["true_reward"], phi_a @ th):
                    ctx.fail(f"{name}: at {where}, info['true_reward'] = "
                             f"{v.info['true_reward']!r} for action {fmt(v.action)} but "
                             f"<phi, theta> = {phi_a @ th:.10g}")

    def membership(self, v: Visit, x: np.ndarray, what: str) -> np.ndarray:
        ctx = self.ctx
        inside = np.asarray(ctx.base.in_feature_set(v.state, x, v.h), dtype=bool).reshape(-1)
        if inside.shape != (len(x),):
            ctx.fail(f"in_feature_set() at {ctx.where(v.state, v.h)}: expected a boolean array "
                     f"of shape ({len(x)},) for {what}, got shape {inside.shape}")
        return inside

    def geometry_hooks(self, name: str) -> bool:
        ctx = self.ctx
        if ctx.hook("in_feature_set") is None or ctx.hook("feature_set_samples") is None:
            ctx.skipped(name, "env offers no in_feature_set() and feature_set_samples()")
            return False
        return True

    def check_star_convex(self) -> None:
        ctx = self.ctx
        name = ASSUMPTION_NAMES["3.1"]
        if not self.geometry_hooks(name):
            return
        alphas = np.concatenate([np.linspace(0.0, 1.0, 11), ctx.rng.uniform(0.0, 1.0, 5)])
        for v in ctx.visits:
            where = ctx.where(v.state, v.h)
            pts = np.asarray(ctx.base.feature_set_samples(v.state, v.h, 16, ctx.rng), dtype=float)
            if pts.ndim != 2 or pts.shape[1] != ctx.d:
                ctx.fail(f"feature_set_samples() at {where}: expected shape (16, {ctx.d}), "
                         f"got {pts.shape}")
            pts = np.vstack([pts, v.phi])
            inside = self.membership(v, pts, "feature_set_samples() and candidate features")
            if not np.all(inside):
                ctx.fail(f"in_feature_set() at {where}: the point {fmt(pts[np.argmin(inside)])} "
                         f"of feature_set_samples()/features() is reported outside F_s")
            seg = alphas[None, :, None] * pts[:, None, :] + (1 - alphas[None, :, None]) * v.phi0
            inside = self.membership(v, seg.reshape(-1, ctx.d), "segment points")
            if not np.all(inside):
                k = int(np.argmin(inside))
                i, j = divmod(k, len(alphas))
                ctx.fail(f"{name} fails at {where}: alpha*x + (1-alpha)*phi(s,a0) with "
                         f"alpha = {alphas[j]:.4g}, x = {fmt(pts[i])}, "
                         f"phi(s,a0) = {fmt(v.phi0)} is not in F_s")
        ctx.passed(name + ": segments from phi(s,a0) to points of F_s stay in F_s")

    def check_local_point(self, eps: float | None) -> None:
        ctx = self.ctx
        name = ASSUMPTION_NAMES["3.2"]
        if eps is None:
            ctx.skipped(name, "no eps given and env.exploration_radius is None")
            return
        for v in ctx.visits:
            # translated threshold (Remark 2.4): the slack of a0 in the difference space
            lower, upper = translated_bounds(ctx.constraints, v.h, v.known0)
            tau = float(np.min(np.minimum(upper, -lower)))
            if not eps < tau / math.sqrt(ctx.d):
                ctx.fail(f"{name} fails at {ctx.where(v.state, v.h)}: eps = {eps} must be < "
                         f"tau / sqrt(d) = {tau:.6g} / sqrt({ctx.d}) = "
                         f"{tau / math.sqrt(ctx.d):.6g}, tau the translated threshold")
        ctx.passed(name + ": eps < tau / sqrt(d) at every checked state")
        ball = name + ": eps-ball around phi(s,a0) in the features' hyperplane lies in F_s"
        if not self.geometry_hooks(ball):
            return
        for v in ctx.visits:
            where = ctx.where(v.state, v.h)
            diffs = v.phi - v.phi0
            _, sv, vt = np.linalg.svd(diffs, full_matrices=False)
            r = int(np.sum(sv > max(ctx.tol, 1e-12) * max(1.0, sv[0] if sv.size else 0.0)))
            if r == 0:
                ctx.fail(f"{name} fails at {where}: the candidate features span no direction "
                         f"around phi(s,a0), so no eps-ball of F_s exists")
            z = ctx.rng.standard_normal((32, r))
            z /= np.linalg.norm(z, axis=1, keepdims=True)
            radii = eps * np.concatenate([np.ones(8), ctx.rng.uniform(0, 1, 24) ** (1.0 / r)])
            pts = v.phi0 + (radii[:, None] * z) @ vt[:r]
            inside = self.membership(v, pts, "points of the eps-ball")
            if not np.all(inside):
                i = int(np.argmin(inside))
                ctx.fail(f"{name} fails at {where}: the point {fmt(pts[i])} at distance "
                         f"{radii[i]:.6g} <= eps = {eps} from phi(s,a0) = {fmt(v.phi0)}, in the "
                         f"affine hull of the candidate features, is not in F_s")
        ctx.passed(ball)
