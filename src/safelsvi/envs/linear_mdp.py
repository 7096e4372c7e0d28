"""Random *exact* linear MDPs with simplex features and a hard instantaneous constraint.

The environment ``safelsvi/LinearMDP-v0`` is a test bed whose model satisfies the
assumptions of the paper by construction, so that algorithms can be checked against exact
values of V*(s1) and V^pi(s1):

* **Assumption 2.1 (Linear MDP).**  Features lie on the probability simplex
  Delta^{d-1} in R^d.  For every step h and coordinate i, ``mu_h[i, :]`` is a probability
  distribution over the states (Dirichlet), so P_h(s' | s, a) = <phi(s, a), mu_h(s')> is a
  distribution for *every* simplex point.  The reward r_h = <phi, theta_h> with
  theta_h in [0, 1]^d lies in [0, 1], the cost c_h = <phi, gamma_h> has
  ||gamma_h|| <= sqrt(d), ||phi|| <= 1 (so ``feature_bound`` L = 1) and
  ||mu_h(S)|| = ||ones|| = sqrt(d).
* **Proposition 2.2 (hyperplane).**  Every feature lies on H = {x : <x, ones> = 1}
  (mu* = ones); feature differences lie in ones^perp, and only the projection
  P gamma_h of gamma_h onto ones^perp matters for them.  ``gamma_h`` has a small
  component along ones on purpose, so that ||P gamma_h|| < ||gamma_h||; the constraint's
  ``gamma_norm`` is max_h ||P gamma_h||.
* **Assumption 2.3 (initial safe action)** and **Remark 2.4 (translation).**  Each state
  has a known safe action a0(s), the same at every step, whose feature phi(s, a0) lies at
  distance >= eps (plus slack) from the relative boundary of the simplex.  With
  ``safe_action_cost=0`` its cost is 0 at every step; with ``safe_action_cost > 0`` its cost
  tau0(s) is drawn uniformly from [-safe_action_cost, 0] (the same at every step), so that
  the translated threshold tau - tau0(s) of Remark 2.4 varies with the state.
* **Assumption 3.1 (Star-Convex Sets)**, ``geometry="star"``: the feature set
  F_s = (B_eps(phi(s, a0)) ∩ H) ∪ (union of segments [phi(s, a0), p_j]) is star-convex
  around phi(s, a0).  Some endpoints p_j are unsafe, so the constraint cuts some segments.
  The eps-ball is part of F_s, so the star geometry satisfies Assumption 3.2 too (the
  segment condition of 3.2 follows from star-convexity) and declares both.
* **Assumption 3.2 (Local Point Assumption)**, ``geometry="local-point"`` (default):
  F_s = (B_eps(phi(s, a0)) ∩ H) ∪ (a few small balls B_r(p_j) ∩ H, r = eps / 2, far from
  the eps-ball).  The far regions are disjoint from the eps-ball, so F_s is not
  star-convex.  Every far region's cost range avoids [tau - iota, tau] at every step, so the
  segment condition of Assumption 3.2 holds vacuously there (and inside the convex eps-ball
  it holds trivially).  One far region per state is safe at every step and its worst
  immediate reward beats the best reward of every other safe feature point of F_s, at every
  step: the optimum is outside the eps-ball and cannot be reached by a segment from
  phi(s, a0) inside F_s.  The instance is also *resampled until the optimal safe first
  action at s1 (by exact dynamic programming) lies outside the eps-ball* -- a guarantee
  stronger than the immediate-reward one, because the future value could otherwise
  outweigh it.

State-dependent features
------------------------
An action is a simplex point ``a``; its feature is that point with its coordinates permuted
by a per-state permutation, ``phi(s, a, h) = a[perm_s]``.  With the identity (the plain
``phi(s, a) = a`` design) transitions and rewards would depend on the state only through the
state's feasible set and a0(s); permuting keeps the MDP exactly linear (a permutation maps
the simplex onto itself and is an isometry, so the exploration sphere, the eps-ball and all
distances are unchanged) while the same action vector now has different rewards, costs and
transitions in different states.  All geometry (feature sets, a0, candidate points) is
defined in feature space; actions are obtained by the inverse permutation.

Actions and the action space
----------------------------
The action space is ``Box(0, 1, (d,))`` and every point of it is a valid action, so that
``env.action_space.sample()`` can always be stepped (Gymnasium's ``check_env`` does).  An
action ``a`` in the box stands for the simplex point ``a / sum(a)`` (the centroid ``1/d``
for the zero vector): ``step``, ``features`` and the oracles apply this documented
projection (:func:`to_simplex`), and ``info["applied_action"]`` holds the simplex point.
Points of the simplex (within ``SIMPLEX_TOL``) are their own image, so the candidates, a0
and the exploration draws, which the algorithms and ``safelsvi.check_env`` use, are simplex
points exactly as before.  Points outside the box are rejected with ValueError.

Exact-evaluation oracles
------------------------
``optimal_value`` is V*(s1) by backward dynamic programming over the candidate set plus a0,
restricted to truly safe actions; ``policy_value`` evaluates any deterministic policy
exactly.  Accessors ``mu(h)``, ``theta(h)``, ``gamma(h)``, ``transition_probabilities``,
``in_feature_set`` and ``feature_set_samples`` let a checker verify the linear-MDP identities
and the geometric assumptions numerically.

All randomness of the instance comes from ``numpy.random.default_rng(seed)``; the noise of
``step`` and the next-state draws come from ``self.np_random``, which is seeded from the
instance seed at construction (so that the same seed gives the same trajectories even
without ``reset(seed=...)``) and re-seeded by ``reset(seed=...)``.

Costs may be negative (the paper's costs lie in [0, 1]): a linear function that is zero at
an interior point of the simplex and not constant must be negative somewhere.  Only the
upper threshold tau matters for the instantaneous constraint c_h(s, a) <= tau.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding

from safelsvi.envs.base import SafeLinearEnv
from safelsvi.envs.linear_dp import optimal_values, policy_values
from safelsvi.envs.linear_mdp_instances import (
    _EPS_GEOMETRY_FRACTION,
    SET_TOL,
    InstanceGenerator,
    _ball_points,
    _segment_distance,
)
from safelsvi.problem import LinearConstraint, Policy, TabularPolicy
from safelsvi.validation import check_int, check_real

__all__ = ["GEOMETRIES", "LinearMDPEnv", "to_simplex"]

#: The feature-set geometries: Assumption 3.2 (Local Point) or Assumption 3.1 (Star-Convex).
GEOMETRIES: tuple[str, ...] = ("local-point", "star")

#: Tolerance of the simplex check of actions (entries >= -tol, |sum - 1| <= tol).
SIMPLEX_TOL = 1e-9
_MAX_EXPLORATION_TRIES = 64



def to_simplex(points: np.ndarray) -> np.ndarray:
    """The documented projection of the action box onto the simplex: ``a / sum(a)``.

    Rows are first clipped at 0 (entries down to ``-SIMPLEX_TOL`` are accepted upstream);
    a row summing to 0 maps to the centroid ``1/d``.  Works on (d,) or (n, d) arrays.
    """
    a = np.clip(np.asarray(points, dtype=np.float64), 0.0, None)
    total = a.sum(axis=-1, keepdims=True)
    centroid = np.full_like(a, 1.0 / a.shape[-1])
    return np.where(total > 0, a / np.where(total > 0, total, 1.0), centroid)


class LinearMDPEnv(InstanceGenerator, SafeLinearEnv):
    """A random exact linear MDP with simplex features (see the module docstring).

    Args:
        n_states: number of states (observation space ``Discrete(n_states)``), >= 1.
        d: feature dimension, >= 3 (the direction space of H must hold the cost direction
            of a0 and at least one step-varying direction).
        horizon: H, >= 1.
        n_actions: candidate actions per state, >= 2 (a few eps-ball points plus points of
            the segments or far regions); the same at every step.
        tau: safety threshold, > 0.
        eps: radius of the eps-ball around phi(s, a0) inside F_s and of the exploration
            sphere (``exploration_radius``).  Must be in (0, eps_max) with
            ``eps_max = min(tau / sqrt(d), 0.75 / sqrt(d (d - 1)))``: the first bound is
            Assumption 3.2's; the second keeps the eps-ball (and room around it) inside
            the simplex, whose inradius within H is 1 / sqrt(d (d - 1)).  Default ``None``:
            ``min(0.05, eps_max / 2)`` (0.05 for the default tau and d), so that the default
            stays valid when tau or d change.
        iota: the iota of Assumption 3.2, in (0, tau).  Default ``None``: ``tau / 10``
            (0.05 for the default tau).
        reward_noise: standard deviation of the Gaussian reward noise eta, >= 0.
        cost_noise: standard deviation of the Gaussian cost noise zeta, >= 0.
        seed: instance generation seed, an integer >= 0.
        geometry: ``"local-point"`` (Assumption 3.2, not star-convex) or ``"star"``
            (Assumption 3.1).
        safe_action_cost: if > 0, tau0(s) = c_h(s, a0(s)) is drawn uniformly from
            [-safe_action_cost, 0] per state (Remark 2.4); 0 gives Assumption 2.3 exactly.
            At most ``safe_action_cost_max(d, eps)`` (moving phi(s, a0) further to reach
            larger offsets would push the eps-ball out of the simplex).
        start_state: the fixed start state s1, in [0, n_states - 1].
        strict_feature_set: if True, ``step`` (and ``policy_value``) reject actions whose
            feature is not in F_s with ValueError -- F_s then acts as a hard action mask.
            Default False: any point of the action box is accepted, as its simplex point
            (the model is defined on the whole simplex), and F_s is the set the candidate
            and exploration actions come from.

    Attributes beyond :class:`safelsvi.problem.SafeLinearMDP`:
        n_states, tau, eps, iota, geometry, safe_action_cost, start_state, seed,
        strict_feature_set: the constructor arguments (after defaults).
        far_radius: radius r of the far regions (local-point geometry), ``eps / 2``.
        declared_assumptions: the paper's assumptions the instance satisfies by
            construction: ``("2.1", "2.3", "3.2")`` for local-point,
            ``("2.1", "2.3", "3.1", "3.2")`` for star.
        feature_permutations: (n_states, d) integer array, phi(s, a) = a[perm_s].
        features_row_by_row: True: phi is a projection and a permutation, element by
            element, so a batch's row has the bits of the action alone (a subclass whose
            ``features`` is not computed row by row sets it False).
    """

    features_row_by_row = True
    #: exactly a linear MDP (Assumption 2.1): the regret theorems apply; a class attribute,
    #: so a run's default preset is known before the environment is built
    linear_mdp = True

    def __init__(
        self,
        n_states: int = 10,
        d: int = 6,
        horizon: int = 3,
        n_actions: int = 20,
        tau: float = 0.5,
        eps: float | None = None,
        iota: float | None = None,
        reward_noise: float = 0.05,
        cost_noise: float = 0.05,
        seed: int = 0,
        geometry: str = "local-point",
        safe_action_cost: float = 0.0,
        start_state: int = 0,
        strict_feature_set: bool = False,
    ) -> None:
        super().__init__()
        self.n_states = check_int("n_states", n_states, 1)
        d = check_int("d", d, 3)
        self.horizon = check_int("horizon", horizon, 1)
        self.n_actions = check_int("n_actions", n_actions, 2)
        self.tau = check_real("tau", tau, 0.0, low_open=True)
        eps_max = self.eps_max(d, self.tau)
        if eps is None:
            eps = min(0.05, eps_max / 2.0)
        self.eps = _with_note(
            lambda: check_real("eps", eps, 0.0, eps_max, low_open=True, high_open=True),
            f"(Assumption 3.2 needs eps < tau/sqrt(d) = {self.tau / math.sqrt(d):.6g}; the "
            f"eps-ball must fit in the simplex: eps < 0.75/sqrt(d(d-1)) = "
            f"{_EPS_GEOMETRY_FRACTION / math.sqrt(d * (d - 1)):.6g})",
        )
        if iota is None:
            iota = self.tau / 10.0
        self.iota = check_real("iota", iota, 0.0, self.tau, low_open=True, high_open=True)
        self.reward_noise = check_real("reward_noise", reward_noise, 0.0)
        self.cost_noise = check_real("cost_noise", cost_noise, 0.0)
        self.seed = check_int("seed", seed, 0)
        if not isinstance(geometry, str) or geometry not in GEOMETRIES:
            raise ValueError(
                f"geometry must be one of {', '.join(repr(g) for g in GEOMETRIES)}, "
                f"got {geometry!r}"
            )
        self.geometry = geometry
        sac_max = self.safe_action_cost_max(d, self.eps)
        self.safe_action_cost = check_real(
            "safe_action_cost", safe_action_cost, 0.0, sac_max
        )
        self.start_state = check_int("start_state", start_state, 0)
        if self.start_state >= self.n_states:
            raise ValueError(
                f"start_state must be in [0, {self.n_states - 1}] (n_states={self.n_states}), "
                f"got {self.start_state}"
            )
        if not isinstance(strict_feature_set, (bool, np.bool_)):
            raise ValueError(f"strict_feature_set must be a bool, got {strict_feature_set!r}")
        self.strict_feature_set = bool(strict_feature_set)

        self.feature_dim = d
        self.feature_bound = 1.0
        self.exploration_radius = self.eps
        self.far_radius = self.eps / 2.0
        self.declared_assumptions: tuple[str, ...] = (
            ("2.1", "2.3", "3.1", "3.2") if geometry == "star" else ("2.1", "2.3", "3.2")
        )
        self.observation_space = spaces.Discrete(self.n_states)
        self.action_space = spaces.Box(0.0, 1.0, shape=(d,), dtype=np.float64)

        rng = np.random.default_rng(self.seed)
        self._generate(rng)
        # gamma_norm: a valid bound of max_h ||P gamma_h|| (P: projection onto ones^perp).
        proj_norm = max(float(np.linalg.norm(self._project(g))) for g in self._gamma)
        self.constraints = (
            LinearConstraint("cost", upper=self.tau, gamma_norm=proj_norm * (1 + 1e-12)),
        )
        noise_seed = int(np.random.SeedSequence((self.seed, 1)).generate_state(1)[0])
        self._np_random, self._np_random_seed = seeding.np_random(noise_seed)

    # ------------------------------------------------------------------ helpers
    def _check_state(self, state: Any) -> int:
        if type(state) is int and 0 <= state < self.n_states:  # the common case, at once
            return state
        return check_int("state", state, 0, maximum=self.n_states - 1)

    def _check_h(self, h: Any) -> int:
        if type(h) is int and 0 <= h < self.horizon:
            return h
        return check_int("h (the 0-based step)", h, 0, maximum=self.horizon - 1)

    def _as_points(self, x: Any, what: str) -> np.ndarray:
        arr = np.asarray(x, dtype=np.float64)
        if arr.ndim == 1:
            arr = arr[None, :]
        if arr.ndim != 2 or arr.shape[1] != self.feature_dim:
            raise ValueError(f"{what} must have shape (n, {self.feature_dim}), got {np.shape(x)}")
        return arr

    def _features_of(self, s: int, actions: np.ndarray) -> np.ndarray:
        return actions[:, self.feature_permutations[s]]

    def _to_actions(self, s: int, features: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(features[:, self._inv_perm[s]])

    def _action_set(self, s: int) -> np.ndarray:
        """Candidates of state s followed by a0(s) (the DP's action set)."""
        a0 = self._to_actions(s, self._f0[s][None, :])
        return np.vstack([self._cand_actions[s], a0])

    # ------------------------------------------------------------------ model accessors
    def mu(self, h: int) -> np.ndarray:
        """mu_h as a (d, n_states) array: P_h(s' | s, a) = <phi(s, a), mu_h[:, s']>."""
        return self._mu[self._check_h(h)].copy()

    def theta(self, h: int) -> np.ndarray:
        """theta_h in [0, 1]^d: r_h(s, a) = <phi(s, a), theta_h>."""
        return self._theta[self._check_h(h)].copy()

    def gamma(self, h: int) -> np.ndarray:
        """gamma*_h: c_h(s, a) = <phi(s, a), gamma*_h>, ||gamma*_h|| <= sqrt(d)."""
        return self._gamma[self._check_h(h)].copy()

    def safe_feature(self, state: Any) -> np.ndarray:
        """phi(s, a0(s)), shape (d,)."""
        return self._f0[self._check_state(state)].copy()

    def transition_probabilities(self, state: Any, actions: np.ndarray, h: int) -> np.ndarray:
        """P_h(. | s, a) for a batch of actions, shape (n, n_states)."""
        return self.features(state, actions, h) @ self._mu[self._check_h(h)]

    def true_rewards(self, state: Any, actions: np.ndarray, h: int) -> np.ndarray:
        """Noise-free r_h(s, a) for a batch of actions, shape (n,)."""
        return self.features(state, actions, h) @ self._theta[self._check_h(h)]

    # ------------------------------------------------------------------ feature sets
    def in_feature_set(self, state: Any, x: np.ndarray, h: int) -> np.ndarray:
        """Membership of feature points x (n, d) in F_s (tolerance ``SET_TOL``), bool (n,).

        F_s does not depend on h (the argument is validated only).
        """
        s = self._check_state(state)
        self._check_h(h)
        x = self._as_points(x, "x")
        finite = np.all(np.isfinite(x), axis=1)
        xs = np.where(finite[:, None], x, 0.0)
        in_h = np.abs(xs.sum(axis=1) - 1.0) <= SET_TOL
        in_simplex = in_h & np.all(xs >= -SET_TOL, axis=1)
        member = np.linalg.norm(xs - self._f0[s], axis=1) <= self.eps + SET_TOL
        if self.geometry == "star":
            for end in self._segments[s]:
                member |= _segment_distance(xs, self._f0[s], end) <= SET_TOL
        else:
            for c in self._far_centers[s]:
                member |= np.linalg.norm(xs - c, axis=1) <= self.far_radius + SET_TOL
        return finite & in_simplex & member

    def feature_set_samples(
        self, state: Any, h: int, n: int, rng: np.random.Generator
    ) -> np.ndarray:
        """n random feature points of F_s, shape (n, d).

        Each point picks a component uniformly (the eps-ball, or one segment / far ball)
        and is uniform on that component.
        """
        s = self._check_state(state)
        self._check_h(h)
        n = check_int("n", n, 1)
        f0 = self._f0[s]
        parts = self._segments[s] if self.geometry == "star" else self._far_centers[s]
        comp = rng.integers(0, len(parts) + 1, size=n)
        out = np.empty((n, self.feature_dim))
        for i in range(n):
            if comp[i] == 0:
                out[i] = _ball_points(rng, f0, self.eps, 1, on_sphere=False)[0]
            elif self.geometry == "star":
                out[i] = f0 + rng.uniform() * (parts[comp[i] - 1] - f0)
            else:
                out[i] = _ball_points(rng, parts[comp[i] - 1], self.far_radius, 1, False)[0]
        return out

    # ------------------------------------------------------------------ protocol
    def features(self, state: Any, actions: np.ndarray, h: int) -> np.ndarray:
        """phi(s, a, h) = p(a)[perm_s] for a batch of actions, float64 (n, d) (a copy).

        p is the projection of the action box onto the simplex (:func:`to_simplex`); rows
        already on the simplex (within ``SIMPLEX_TOL``) are used as they are.
        """
        s = self._check_state(state)
        self._check_h(h)
        points = self._as_points(actions, "actions")
        off = np.abs(points.sum(axis=1) - 1.0) > SIMPLEX_TOL
        if off.any():
            points = points.copy()
            points[off] = to_simplex(points[off])
        return self._features_of(s, points)

    def candidate_actions(self, state: Any, h: int) -> np.ndarray:
        """The n_actions candidate actions of state s (the same at every step), (n, d)."""
        s = self._check_state(state)
        self._check_h(h)
        return self._cand_actions[s].copy()

    def safe_action(self, state: Any, h: int) -> np.ndarray:
        """a0(s), the same at every step (Assumption 2.3), shape (d,)."""
        s = self._check_state(state)
        self._check_h(h)
        return self._to_actions(s, self._f0[s][None, :])[0]

    def safe_action_constraint_values(self, state: Any, h: int) -> np.ndarray:
        """tau0(s) = <phi(s, a0), gamma*_h>, shape (1,) (0 unless safe_action_cost > 0)."""
        s = self._check_state(state)
        return np.array([self._tau0[s, self._check_h(h)]])

    def sample_exploration_action(
        self, state: Any, h: int, eps: float, rng: np.random.Generator
    ) -> np.ndarray | None:
        """Uniform on D^eps(s) ∩ F_s, the eps-sphere around phi(s, a0) inside H (Section 4).

        A Gaussian in R^d with the ones direction projected out, normalised to eps and added
        to phi(s, a0); draws outside F_s are rejected (uniformity on the intersection is
        kept).  For eps <= ``exploration_radius`` the first draw is accepted; ``None`` if
        64 draws all leave F_s (e.g. eps larger than the simplex).  By Cauchy-Schwarz the
        action is safe whenever eps ||P gamma_h|| <= tau - tau0(s), which the construction
        guarantees for eps <= ``exploration_radius``.
        """
        s = self._check_state(state)
        self._check_h(h)
        eps = check_real("eps", eps, 0.0, low_open=True)
        for _ in range(_MAX_EXPLORATION_TRIES):
            x = _ball_points(rng, self._f0[s], eps, 1, on_sphere=True)
            if self.in_feature_set(s, x, h)[0]:
                return self._to_actions(s, x)[0]
        return None

    def exploration_action_along(self, state: Any, h: int, eps: float,
                                 direction: np.ndarray) -> np.ndarray | None:
        """The point phi(s, a0) + eps u / ||u|| of the eps-sphere of D^eps(s), u the feature
        ``direction`` with the ones direction projected out (the sphere lies in the simplex's
        hyperplane, as :meth:`sample_exploration_action`'s draws do); ``None`` where that
        point is outside F_s or the direction has no component in the hyperplane."""
        s = self._check_state(state)
        self._check_h(h)
        eps = check_real("eps", eps, 0.0, low_open=True)
        u = np.asarray(direction, dtype=float)
        if u.shape != (self.feature_dim,) or not np.all(np.isfinite(u)):
            raise ValueError(f"direction must be a finite array of shape ({self.feature_dim},),"
                             f" got shape {u.shape}")
        u = u - u.mean()
        norm = float(np.linalg.norm(u))
        if not norm > 0.0:
            return None
        x = self._f0[s] + (eps / norm) * u
        if not self.in_feature_set(s, x[None, :], h)[0]:
            return None
        return self._to_actions(s, x[None, :])[0]

    # ------------------------------------------------------------------ exact oracles
    def true_constraint_values(self, state: Any, actions: np.ndarray, h: int) -> np.ndarray:
        """Noise-free <phi(s, a), gamma*_h>, shape (n, 1)."""
        return (self.features(state, actions, h) @ self._gamma[self._check_h(h)])[:, None]

    def _solve(self, allowed: Any = None) -> tuple[float, np.ndarray]:
        """Backward DP over candidates + a0, restricted to truly safe actions (and, with
        ``allowed``, to a0 and the candidates ``allowed(s, h, candidates)`` marks):
        :func:`~safelsvi.envs.linear_dp.optimal_values` on this model.

        Returns V*(s1) and the argmax index into ``_action_set(s)``, shape (H, n_states).
        """
        sets = [self._action_set(s) for s in range(self.n_states)]
        features = [self._features_of(s, a) for s, a in enumerate(sets)]
        mask = None if allowed is None else (lambda s, h: allowed(s, h, sets[s][:-1]))
        V, choice = optimal_values(features, self._theta, self._mu, self._gamma, self.tau, mask)
        return float(V[self.start_state]), choice

    def restricted_optimal_value(self, allowed: Any) -> float:
        """max_pi V^pi(s1) over the policies that play, at each (s, h), a0 or a truly safe
        candidate with ``allowed(s, h, candidates)`` true (e.g. an agent's estimated safe
        set A^k_h(s)): exact, by the DP of :meth:`optimal_value`."""
        return self._solve(allowed)[0]

    def optimal_value(self) -> float:
        """V*(s1) of the optimal safe policy over the candidate sets plus a0 (cached)."""
        if self._solution is None:
            self._solution = self._solve()
        return self._solution[0]

    def optimal_policy(self) -> Callable[[Any, int], np.ndarray]:
        """The optimal safe candidate policy (the argmax of the DP), as ``pi(state, h)``."""
        self.optimal_value()
        assert self._solution is not None
        choice = self._solution[1]
        table = [
            [self._action_set(s)[choice[h, s]] for s in range(self.n_states)]
            for h in range(self.horizon)
        ]

        def policy(state: Any, h: int) -> np.ndarray:
            return table[self._check_h(h)][self._check_state(state)].copy()

        return policy

    def safe_policy(self) -> Callable[[Any, int], np.ndarray]:
        """The known safe policy pi(s, h) = a0(s) (Assumption 2.3)."""
        return self.safe_action

    def policy_value(self, policy: Policy) -> float:
        """V^pi(s1) by exact backward DP; ``policy`` is called on every state and step.

        The action need not be a candidate (any point of the action box is accepted, as its
        simplex point; with
        ``strict_feature_set`` it must lie in F_s).  Safety is not checked.
        """
        if isinstance(policy, TabularPolicy):  # every state at once, checked once
            actions = self._validate_table(policy.actions)
        else:
            actions = np.empty((self.horizon, self.n_states, self.feature_dim))
            for h in range(self.horizon):
                for s in range(self.n_states):
                    actions[h, s] = self._validate_action(s, policy(s, h), h)
        # phi(s, pi(s, h)) for every (h, s): the per-state permutation of each action
        phi_all = np.take_along_axis(actions, self.feature_permutations[None, :, :], axis=2)
        return float(policy_values(phi_all, self._theta, self._mu)[self.start_state])

    def _validate_table(self, table: Any) -> np.ndarray:
        """:meth:`_validate_action` on a (H, n_states, d) table of actions at once."""
        shape = (self.horizon, self.n_states, self.feature_dim)
        a = np.array(table, dtype=np.float64)
        if a.shape != shape:
            raise ValueError(f"a tabular policy must have shape {shape}, got {a.shape}")
        self._check_in_box(a)
        a = to_simplex(a)
        if self.strict_feature_set:
            for h in range(self.horizon):
                for s in range(self.n_states):
                    self._check_in_feature_set(s, a[h, s], h)
        return a

    def _check_in_box(self, a: np.ndarray) -> None:
        """Every entry of ``a`` finite and in [0, 1] (tolerance SIMPLEX_TOL)."""
        low, high = float(a.min()), float(a.max())
        if not (low >= -SIMPLEX_TOL and high <= 1.0 + SIMPLEX_TOL):  # NaN fails here too
            if not np.all(np.isfinite(a)):
                shown = f", got {a}" if a.ndim == 1 else ""
                raise ValueError(f"action must have finite entries{shown}")
            raise ValueError(
                f"action must lie in the action space [0, 1]^{self.feature_dim} (tolerance "
                f"{SIMPLEX_TOL}); got min {low:.3g}, max {high:.3g}")

    def _check_in_feature_set(self, s: int, a: np.ndarray, h: int) -> None:
        """With ``strict_feature_set``: the feature of simplex point ``a`` lies in F_s."""
        if not self.in_feature_set(s, self._features_of(s, a[None, :]), h)[0]:
            raise ValueError(f"action's feature is not in the feature set F_s of state {s} "
                             "(strict_feature_set=True)")

    # ------------------------------------------------------------------ model hooks
    def _initial_state(self) -> int:
        return self.start_state

    # the model hooks of ``step`` get a state and an action it has validated (the action
    # is its simplex point), so they take phi(s, a) = a[perm_s] directly
    def _step_features(self, state: Any, action: np.ndarray) -> np.ndarray:
        """phi(s, a) of the applied action as a (1, d) row, computed once per step: the
        three hooks below get the same array object within one ``step``."""
        kept = self.__dict__.get("_step_phi")
        if kept is not None and kept[0] is action and kept[1] == state:
            return kept[2]
        phi = self._features_of(state, action[None, :])
        self._step_phi = (action, state, phi)
        return phi

    def _mean_reward(self, state: Any, action: Any, h: int) -> float:
        return float((self._step_features(state, action) @ self._theta[h])[0])

    def _true_values(self, state: Any, applied: Any, h: int) -> np.ndarray:
        return self._step_features(state, applied) @ self._gamma[h]

    def _next_state(self, state: Any, action: Any, h: int) -> int:
        p = (self._step_features(state, action) @ self._mu[h])[0]
        self._step_phi = None  # the step's last hook
        p = np.maximum(p, 0.0)  # np.clip(p, 0, None)'s values, without its dispatch
        return _draw(self.np_random, p / p.sum())

    def _validate_action(self, state: Any, action: Any, h: int) -> np.ndarray:
        """A point of the action box [0, 1]^d, shape (d,); returned as its simplex point.

        The projection is ``a / sum(a)`` (:func:`to_simplex`); simplex points are kept (up
        to the rounding of the division).
        """
        d = self.feature_dim
        try:
            a = np.array(action, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"action must be a float array of shape ({d},): {exc}") from None
        if a.shape != (d,):
            raise ValueError(f"action must have shape ({d},), got {a.shape}")
        for v in a.tolist():  # d numbers: a Python loop is cheaper than a.min(), a.max()
            if not -SIMPLEX_TOL <= v <= 1.0 + SIMPLEX_TOL:  # NaN fails here too
                self._check_in_box(a)  # raises, with the message
        # to_simplex on one row: clip at 0, then a / sum(a) (the centroid for a = 0)
        a = np.maximum(a, 0.0)  # np.clip(a, 0, None)'s values (NaN is refused above)
        total = float(a.sum())
        a = a / total if total > 0 else np.full(d, 1.0 / d)
        if self.strict_feature_set:
            self._check_in_feature_set(self._check_state(state), a, h)
        return a


def _draw(rng: np.random.Generator, p: np.ndarray) -> int:
    """An index drawn from the distribution ``p``: ``rng.choice(len(p), p=p)`` without its
    argument checks (``p`` is a distribution by construction), the same inverse-CDF draw
    from the same one uniform of the stream (tests/envs compare the two)."""
    cdf = p.cumsum()
    cdf /= cdf[-1]
    return int(cdf.searchsorted(rng.random(), side="right"))


def _with_note(check: Callable[[], float], note: str) -> float:
    """Run a check_* validator and append ``note`` to its ValueError message."""
    try:
        return check()
    except ValueError as exc:
        raise ValueError(f"{exc} {note}") from None
