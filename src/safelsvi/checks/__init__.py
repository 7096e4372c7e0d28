"""A conformance checker for safe linear-MDP environments, in the spirit of
``gymnasium.utils.env_checker``.

``check_env(env)`` runs a few short episodes and verifies, at every checked state, that the
environment honours the :class:`safelsvi.problem.SafeLinearMDP` protocol and the Gymnasium
API of :class:`safelsvi.envs.base.SafeLinearEnv` (including the safety-gymnasium cost:
``info["cost"] >= 0``, 0 exactly when the step is safe), :mod:`safelsvi.checks.protocol`,
and (numerically, where the environment declares them) the paper's assumptions,
:mod:`safelsvi.checks.assumptions`:

* Assumption 2.1 (linear MDP): P_h(s'|s, a) = <phi(s, a), mu_h(s')>,
  r_h(s, a) = <phi(s, a), theta*_h>, c_h(s, a) = <phi(s, a), gamma*_h>, ||phi|| <= L <= 1.
* Assumption 2.3 (known safe action) with Remark 2.4 (translation): a0(s) is safe and its
  constraint value ``safe_action_constraint_values(s, h)`` is the true one.
* Assumption 3.1 (star-convexity): segments from phi(s, a0) to points of F_s stay in F_s.
* Assumption 3.2 (Local Point): B_eps(phi(s, a0)) intersected with the hyperplane of the
  features lies in F_s, and eps < tau / sqrt(d), tau the translated threshold.

The episodes play what a safe learner plays (truly safe candidates, draws from D^eps(s) and
a0), from several reset seeds (``seeds``), so states reachable only through unsafe actions
are not visited.  On a finite (``Discrete``) observation space the per-state checks and the
assumptions then also run at every state and every step (``all_states``), so that a false
declaration cannot pass because the episodes of one seed missed the state where it fails.
Constraints may depend on the step and be relative to a0 (:class:`LinearConstraint`): the
checks use the bounds of the step and, for relative constraints, a0's known value.  Norms
are compared with a relative tolerance (:func:`safelsvi.problem.exceeds`).  Not checked: the
iota part of Assumption 3.2 (segments near the constraint boundary), which needs the
unknown iota, and whether sampled next states follow ``transition_probabilities``.

It raises :class:`EnvCheckError` on the first failure, with a message naming the method,
the state and step, and the expected and observed values; on success it returns a
:class:`CheckReport` of the checks passed and of those skipped (with the reason).

Optional environment hooks that enable more checks
---------------------------------------------------
``declared_assumptions``
    tuple of strings among ``"2.1", "2.3", "3.1", "3.2"``: the assumptions to verify.
``true_constraint_values(state, actions, h)``
    the exact oracle of :class:`safelsvi.problem.ExactEvaluation`; without it the checks of
    true safety are skipped.
``transition_probabilities(state, actions, h)``, ``mu(h)``, ``theta(h)``, ``gamma(h)``
    the exact linear model: probabilities of shape ``(n, S)``, ``mu`` of shape ``(d, S)``
    (or ``(S, d)``), ``theta`` of shape ``(d,)``, ``gamma`` of shape ``(d,)`` or ``(m, d)``.
    With all four, Assumption 2.1 is checked exactly; otherwise the constraint values are
    checked to be linear in phi by least squares.  With ``gamma(h)``, a constraint's
    declared ``gamma_norm`` is checked against the norm of gamma*_h on the span of the
    feature differences x = phi(s, a) - phi(s, a0) (what the safety regression sees).
``difference_bound(h)``
    ``(basis, radius)``: an orthonormal ``(d, k)`` basis of a subspace that holds every
    difference x = phi(s, a) - phi(s, a0(s)) at step h, at every state, and a bound on
    their norms.  check_env verifies it at the checked states; the K' certificate
    (``k_prime="auto"``) then covers every state of a continuous problem (on a finite one
    it checks every state itself).
``in_feature_set(state, x, h)`` and ``feature_set_samples(state, h, n, rng)``
    membership of points ``x`` of shape ``(n, d)`` in F_s (a boolean array of shape ``(n,)``)
    and ``n`` points of F_s; they enable the geometric checks of Assumptions 3.1 and 3.2.
``is_masked(state, actions, h)``
    boolean array: which actions a hard mask (e.g. the Collav module of the merging
    scenario, Appendix A.1) forbids; candidates, a0 and exploration draws must pass it.
``info["applied_action"]``
    if ``step`` reports it, the action the system actually applied (used for the check of
    ``info["true_constraint_value"]``).
``info["oracle_exact"]``
    False at a step that ``true_constraint_values`` does not model (a collision's impact in
    a simulator): that step's ``info["true_constraint_value"]`` is not compared with the
    oracle, and the report counts such steps among the skipped checks.
``true_rewards(state, actions, h)``, ``next_states(state, actions, h)``
    noise-free rewards of a batch of actions, and (deterministic environments) their next
    states: with ``transition_probabilities`` they let check_env measure how far the
    problem is from a linear MDP (:mod:`safelsvi.checks.misspecification`), reported in
    ``CheckReport.misspecification`` whatever the environment declares.
``deterministic``
    True when s' is a function of (s, a): the learners then read V^pi(s1) off the episode
    pi played instead of a second rollout.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from safelsvi.checks.assumptions import KNOWN_ASSUMPTIONS, AssumptionChecks
from safelsvi.checks.core import CheckContext, CheckReport, EnvCheckError, state_key
from safelsvi.checks.misspecification import describe, measure_misspecification
from safelsvi.checks.protocol import INFO_KEYS, ProtocolChecks
from safelsvi.validation import check_int, check_positive

__all__ = ["INFO_KEYS", "KNOWN_ASSUMPTIONS", "CheckReport", "EnvCheckError", "check_env"]


def check_env(
    env: Any,
    *,
    episodes: int = 5,
    seed: int = 0,
    eps: float | None = None,
    tol: float = 1e-8,
    rng_draws: int = 8,
    seeds: int = 3,
    all_states: bool | None = None,
) -> CheckReport:
    """Check that ``env`` is a valid safe linear MDP for this library's algorithms.

    Args:
        env: the environment, possibly wrapped by Gymnasium wrappers; the protocol methods
            are taken from ``env.unwrapped``, the episodes are stepped through ``env``.
        episodes: number of short episodes to roll out from each seed; they cycle through
            random candidate actions, exploration draws from D^eps(s) and the safe action a0.
        seed: the root seed (``reset(seed=seed)`` and the checker's own generator).
        seeds: the episodes are rolled out from the reset seeds ``seed, ..., seed + seeds - 1``
            (``episodes * seeds`` episodes in all): on continuous state spaces the checks
            see only the states these episodes visit, so more seeds and episodes check more.
        all_states: whether to run the per-state checks and the assumptions at every state
            of a finite (``Discrete``) observation space and every step h, reachable or not.
            Default ``None``: yes when the observation space is finite, so that a false
            declaration cannot pass because the episodes missed the state where it fails.
        eps: radius of the exploration sphere D^eps(s) (Section 4, Algorithm 1 lines 1-6)
            and of the Local Point ball (Assumption 3.2); defaults to
            ``env.exploration_radius``.  The sampler checks are skipped if both are None.
        tol: tolerance of the numerical checks: absolute (relative for values above 1), and
            relative for the comparisons of norms with their bounds (||phi|| <= L, the
            sqrt(d) bounds of Assumption 2.1).
        rng_draws: exploration draws per visited state.

    Returns:
        A :class:`CheckReport` of the checks passed and skipped.

    Raises:
        EnvCheckError: on the first failed check, saying which method failed, at which state
            and step, and the expected and observed values.
    """
    for name, value in (("episodes", episodes), ("rng_draws", rng_draws), ("seeds", seeds)):
        check_int(f"check_env: {name}", value, 1)
    check_positive("check_env: tol", tol)
    check_positive("check_env: eps", eps, allow_none=True)
    ctx = CheckContext(env, float(tol), int(seed), int(rng_draws))
    protocol, assumptions = ProtocolChecks(ctx), AssumptionChecks(ctx)
    protocol.check_attributes()
    assumptions.check_declaration()
    radius = eps if eps is not None else ctx.base.exploration_radius
    protocol.rollouts(int(episodes), radius, int(seeds))
    states = protocol.finite_states()
    if all_states is None:
        all_states = states is not None
    elif not isinstance(all_states, (bool, np.bool_)):
        raise ValueError(f"check_env: all_states must be None, True or False, got {all_states!r}")
    if all_states:
        if states is None:
            raise ValueError("check_env: all_states=True needs a finite (gymnasium.spaces."
                             "Discrete) observation space")
        protocol.every_state(states)
    pairs: dict[Any, tuple[Any, int]] = {}
    for v in ctx.visits:
        pairs.setdefault((state_key(v.state), v.h), (v.state, v.h))
    ctx.report.checked = list(pairs.values())
    ctx.report.states_checked = len(pairs)
    protocol.check_seeding()
    protocol.check_sampler(radius)
    protocol.check_aimed_sampler(radius)
    assumptions.check_assumptions(radius)
    assumptions.check_gamma_norm()
    assumptions.check_difference_bound()
    measured = measure_misspecification(ctx)
    ctx.report.misspecification = {**measured, "lines": describe(measured)}
    return ctx.report
