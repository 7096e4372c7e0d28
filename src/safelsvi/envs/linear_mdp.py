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
from safelsvi.problem import LinearConstraint, Policy, TabularPolicy
from safelsvi.validation import check_int, check_real

__all__ = ["GEOMETRIES", "LinearMDPEnv", "to_simplex"]

#: The feature-set geometries: Assumption 3.2 (Local Point) or Assumption 3.1 (Star-Convex).
GEOMETRIES: tuple[str, ...] = ("local-point", "star")

#: Tolerance of the simplex check of actions (entries >= -tol, |sum - 1| <= tol).
SIMPLEX_TOL = 1e-9
#: Tolerance of the feature-set membership test ``in_feature_set``.
SET_TOL = 1e-9

_EPS_GEOMETRY_FRACTION = 0.75  # eps < 0.75 * inradius of the simplex within H
_BALL_SLACK = 1e-6  # extra distance between the eps-ball and the simplex boundary
_MAX_GLOBAL_ATTEMPTS = 60
_MAX_STATE_ATTEMPTS = 12
_POOL_SIZE = 256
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


def _unit_directions(rng: np.random.Generator, n: int, d: int) -> np.ndarray:
    """n uniform unit vectors of ones^perp (the direction space of H), shape (n, d)."""
    while True:
        z = rng.standard_normal((n, d))
        z -= z.mean(axis=1, keepdims=True)
        norms = np.linalg.norm(z, axis=1, keepdims=True)
        if np.all(norms > 1e-12):
            return z / norms


def _ball_points(
    rng: np.random.Generator, center: np.ndarray, radius: float, n: int, on_sphere: bool
) -> np.ndarray:
    """n points of the ball (or sphere) of ``radius`` around ``center`` inside H."""
    d = center.shape[0]
    dirs = _unit_directions(rng, n, d)
    if on_sphere:
        radii = np.full((n, 1), radius)
    else:
        radii = radius * rng.uniform(size=(n, 1)) ** (1.0 / (d - 1))
    return center[None, :] + radii * dirs


def _segment_distance(x: np.ndarray, start: np.ndarray, end: np.ndarray) -> np.ndarray:
    """Euclidean distance of points x (n, d) to the segment [start, end]."""
    direction = end - start
    length2 = float(direction @ direction)
    rel = x - start[None, :]
    t = np.clip(rel @ direction / length2, 0.0, 1.0) if length2 > 0 else np.zeros(len(x))
    return np.linalg.norm(rel - t[:, None] * direction[None, :], axis=1)


class LinearMDPEnv(SafeLinearEnv):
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
    """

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
        self.linear_mdp = True  # exactly (Assumption 2.1): the regret theorems apply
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

    # ------------------------------------------------------------------ static bounds
    @staticmethod
    def eps_max(d: int, tau: float) -> float:
        """Supremum of valid eps: min(tau / sqrt(d), 0.75 / sqrt(d (d - 1)))."""
        return min(tau / math.sqrt(d), _EPS_GEOMETRY_FRACTION / math.sqrt(d * (d - 1)))

    @staticmethod
    def _room(d: int, eps: float) -> float:
        """How far phi(s, a0) may move from the centroid keeping its eps-ball in the simplex."""
        return 1.0 / math.sqrt(d * (d - 1)) - eps - _BALL_SLACK

    @classmethod
    def safe_action_cost_max(cls, d: int, eps: float) -> float:
        """Largest valid ``safe_action_cost`` for this d and eps (see the constructor)."""
        room_u = 0.6 * cls._room(d, eps)
        return 0.75 * room_u * 0.75 * math.sqrt(d)

    # ------------------------------------------------------------------ generation
    @staticmethod
    def _project(x: np.ndarray) -> np.ndarray:
        """Projection onto ones^perp (the direction space of the hyperplane H)."""
        return x - x.mean(axis=-1, keepdims=True)

    def _generate(self, rng: np.random.Generator) -> None:
        n, d, H = self.n_states, self.feature_dim, self.horizon
        self._mu = np.stack(
            [rng.dirichlet(np.ones(n), size=d) for _ in range(H)]
        )  # (H, d, n): mu_h[i, :] is a distribution over next states
        perms = np.stack([rng.permutation(d) for _ in range(n)])
        perms[self.start_state] = np.arange(d)  # s1 keeps phi(s1, a) = a
        self.feature_permutations = perms
        self._inv_perm = np.argsort(perms, axis=1)
        for _ in range(_MAX_GLOBAL_ATTEMPTS):
            self._generate_parameters(rng)
            if self._generate_feature_sets(rng) and self._accept_instance():
                break
        else:
            raise RuntimeError(
                "LinearMDPEnv: could not construct an instance satisfying the declared "
                f"assumptions after {_MAX_GLOBAL_ATTEMPTS} attempts (tau={self.tau}, "
                f"eps={self.eps}, iota={self.iota}, d={d}); try another seed, a larger "
                "tau or a smaller iota"
            )
        # tau0 computed exactly as true_constraint_values computes the cost of a0
        self._tau0 = np.array(
            [
                [
                    self.true_constraint_values(s, self.safe_action(s, h)[None, :], h)[0, 0]
                    for h in range(H)
                ]
                for s in range(n)
            ]
        )  # (n, H)
        self._solution: tuple[float, np.ndarray] | None = None
        self._check_construction()

    def _generate_parameters(self, rng: np.random.Generator) -> None:
        """theta_h, gamma_h and the safe features phi(s, a0) (Assumptions 2.1 and 2.3).

        With an orthonormal basis (u, w, v_1, ...) of ones^perp: gamma_h = alpha u +
        sum_k z_hk v_k + beta ones, with alpha and beta the same at every step, and
        phi(s, a0) = centroid + a_s w + b_s u.  Then <phi(s, a0), gamma_h> =
        alpha b_s + beta for every h, and b_s = (tau0(s) - beta) / alpha gives the cost tau0(s)
        at every step.  (The w direction, cost-free at every step, lets phi(s, a0) vary with
        the state also when tau0 = 0; it exists when d >= 4.)
        """
        d, H, n = self.feature_dim, self.horizon, self.n_states
        basis, _ = np.linalg.qr(self._project(rng.standard_normal((d - 1, d))).T)
        u = basis[:, 0]
        k_w = 1 if d >= 4 else 0
        w = basis[:, 1] if k_w else None
        vs = basis[:, 1 + k_w :]  # (d, d - 2 - k_w), at least one column
        room = self._room(d, self.eps)
        room_u = 0.6 * room
        alpha = rng.uniform(0.5, 1.0)
        if self.safe_action_cost > 0:
            alpha = max(alpha, self.safe_action_cost / (0.75 * room_u))
        alpha = min(alpha, 0.75 * math.sqrt(d))
        beta = rng.uniform(-1.0, 1.0) * 0.25 * alpha * room_u
        z_base = rng.standard_normal(vs.shape[1])
        z_base *= rng.uniform(1.2, 2.0) / max(np.linalg.norm(z_base), 1e-12)
        gammas = []
        budget = 0.98 * (d - d * beta**2) - alpha**2  # ||gamma_h||^2 <= d (Assumption 2.1)
        for _ in range(H):
            z = z_base + 0.3 * rng.standard_normal(vs.shape[1])
            if z @ z > budget:
                z *= math.sqrt(budget / (z @ z))
            gammas.append(alpha * u + vs @ z + beta)
        self._gamma = np.array(gammas)  # (H, d)
        # Risky is rewarding: theta correlates with the cost at the vertices, so that the
        # constraint binds (the unconstrained optimum is usually unsafe).
        g0 = self._project(self._gamma[0])
        theta_base = 0.5 + 0.35 * g0 / np.abs(g0).max() + rng.uniform(-0.25, 0.25, size=d)
        self._theta = np.clip(theta_base[None, :] + rng.uniform(-0.2, 0.2, size=(H, d)), 0.0, 1.0)
        if self.safe_action_cost > 0:
            tau0 = rng.uniform(-self.safe_action_cost, 0.0, size=n)
        else:
            tau0 = np.zeros(n)
        b = (tau0 - beta) / alpha
        a = rng.uniform(-0.3 * room, 0.3 * room, size=n) if k_w else np.zeros(n)
        f0 = np.full((n, d), 1.0 / d) + b[:, None] * u[None, :]
        if w is not None:
            f0 += a[:, None] * w[None, :]
        self._f0 = f0

    def _pool(self, rng: np.random.Generator, margin: float) -> np.ndarray:
        """Simplex points whose coordinates are all >= margin: the (shrunk) vertices and
        random points (Dirichlet(0.4), which favours the faces)."""
        d = self.feature_dim
        q = np.vstack([np.eye(d), rng.dirichlet(np.full(d, 0.4), size=_POOL_SIZE)])
        return (1.0 - d * margin) * q + margin

    def _generate_feature_sets(self, rng: np.random.Generator) -> bool:
        """Per-state feature sets F_s and candidate feature points; False if it failed."""
        self._segments: list[np.ndarray] = []  # star: (n_rays, d) endpoints per state
        self._far_centers: list[np.ndarray] = []  # local-point: (n_far, d) per state
        self._far_safe: list[np.ndarray] = []  # local-point: bool (n_far, H) per state
        self._cand_features: list[np.ndarray] = []
        for s in range(self.n_states):
            for _ in range(_MAX_STATE_ATTEMPTS):
                if self.geometry == "star":
                    ok = self._star_state(s, rng)
                else:
                    ok = self._local_state(s, rng)
                if ok:
                    break
            else:
                return False
        self._cand_actions = [self._to_actions(s, x) for s, x in enumerate(self._cand_features)]
        return True

    def _ball_candidates(self, s: int, rng: np.random.Generator, n_ball: int) -> np.ndarray:
        n_sphere = (n_ball + 1) // 2
        parts = [_ball_points(rng, self._f0[s], self.eps, n_sphere, on_sphere=True)]
        if n_ball > n_sphere:
            parts.append(_ball_points(rng, self._f0[s], self.eps, n_ball - n_sphere, False))
        return np.vstack(parts)

    @staticmethod
    def _split(total: int, parts: int) -> list[int]:
        base, extra = divmod(total, parts)
        return [base + (1 if j < extra else 0) for j in range(parts)]

    def _star_state(self, s: int, rng: np.random.Generator) -> bool:
        """Assumption 3.1: F_s = eps-ball ∪ segments [phi(s, a0), p_j]."""
        d, f0 = self.feature_dim, self._f0[s]
        n_ball = max(1, self.n_actions // 5)
        m = self.n_actions - n_ball
        n_rays = min(m, d, max(2, m // 3))
        pool = self._pool(rng, 0.0)
        ok = np.linalg.norm(pool - f0, axis=1) >= 3.0 * self.eps
        costs = pool @ self._gamma.T  # (pool, H)
        unsafe = np.flatnonzero(ok & np.all(costs > self.tau, axis=1))
        safe = np.flatnonzero(ok & np.all(costs <= self.tau, axis=1))
        chosen: list[int] = []
        if len(unsafe):
            chosen.append(int(rng.choice(unsafe)))
        if len(safe) and len(chosen) < n_rays:
            chosen.append(int(rng.choice(safe)))
        rest = np.setdiff1d(np.flatnonzero(ok), chosen)
        need = n_rays - len(chosen)
        if len(rest) < need:
            return False
        chosen.extend(int(j) for j in rng.choice(rest, size=need, replace=False))
        ends = pool[chosen]
        points = [self._ball_candidates(s, rng, n_ball)]
        for end, k in zip(ends, self._split(m, n_rays), strict=True):
            t = np.arange(1, k + 1) / k
            points.append(f0[None, :] + t[:, None] * (end - f0)[None, :])
        self._segments.append(ends)
        self._cand_features.append(np.vstack(points))
        return True

    def _local_state(self, s: int, rng: np.random.Generator) -> bool:
        """Assumption 3.2: F_s = eps-ball ∪ far balls whose costs avoid [tau - iota, tau].

        Cost and reward ranges of a far ball B_r(p) ∩ H at step h are
        <p, gamma_h> ± r ||P gamma_h|| and <p, theta_h> ± r ||P theta_h|| (Cauchy-Schwarz).
        The *good* region is safe (cost < tau - iota) at every step and its lowest reward
        beats the highest reward of the eps-ball at every step.  Every other far region
        avoids [tau - iota, tau] at every step, and at the steps where it is safe its highest
        reward is below the good region's lowest.  A *tempting* region (unsafe at some step
        where it beats the good region's reward) is included when one exists, so that the
        constraint binds.
        """
        d, f0, r = self.feature_dim, self._f0[s], self.far_radius
        n_ball = max(1, self.n_actions // 4)
        m = self.n_actions - n_ball
        n_far = min(4, max(2, m // 2)) if m >= 2 else 1
        margin = (r + _BALL_SLACK) * math.sqrt((d - 1) / d)  # far balls inside the simplex
        pool = self._pool(rng, margin)
        far = np.linalg.norm(pool - f0, axis=1) > 2.0 * (self.eps + r) + _BALL_SLACK
        g_norm = np.linalg.norm(self._project(self._gamma), axis=1)  # (H,)
        t_norm = np.linalg.norm(self._project(self._theta), axis=1)
        cost = pool @ self._gamma.T  # (pool, H)
        rew = pool @ self._theta.T
        tol = 1e-6
        below = cost + r * g_norm < self.tau - self.iota - tol  # safe, outside the band
        above = cost - r * g_norm > self.tau + tol  # unsafe
        avoid = far[:, None] & (below | above)  # (pool, H)
        ball_hi = f0 @ self._theta.T + self.eps * t_norm  # (H,)
        rew_lo = rew - r * t_norm
        rew_hi = rew + r * t_norm
        good_margin = np.min(rew_lo - ball_hi[None, :], axis=1)
        good = np.flatnonzero(far & np.all(below, axis=1) & (good_margin > tol))
        if not len(good):
            return False
        # tempting[i, j]: region j avoids the band and beats good[i] at a step where unsafe
        valid = np.all(avoid, axis=1)
        tempting = valid[None, :] & np.any(
            above[None, :, :] & (rew_lo[None, :, :] > rew_hi[good][:, None, :] + tol), axis=2
        )
        has_tempting = tempting.any(axis=1)
        pick = good[has_tempting] if has_tempting.any() else good
        best = good_margin[pick].max()
        top = pick[good_margin[pick] >= 0.5 * best]
        g = int(rng.choice(top))
        centers, safe_at = [pool[g]], [below[g]]
        others = valid & np.all(above | (rew_hi < rew_lo[g][None, :] - tol), axis=1)
        others[g] = False
        order: list[int] = []
        tempt_g = np.flatnonzero(tempting[int(np.flatnonzero(good == g)[0])] & others)
        if len(tempt_g):  # the most rewarding tempting region first
            order.append(int(tempt_g[np.argmax(rew_lo[tempt_g].max(axis=1))]))
        order.extend(int(j) for j in rng.permutation(np.flatnonzero(others)) if j not in order)
        sep = 2.0 * r + self.eps
        for j in order:
            if len(centers) >= n_far:
                break
            if all(np.linalg.norm(pool[j] - c) > sep for c in centers):
                centers.append(pool[j])
                safe_at.append(below[j])
        points = [self._ball_candidates(s, rng, n_ball)]
        for c, k in zip(centers, self._split(m, len(centers)), strict=True):
            pts = [c[None, :]]
            if k > 1:
                pts.append(_ball_points(rng, c, r, k - 1, on_sphere=False))
            points.append(np.vstack(pts))
        self._far_centers.append(np.array(centers))
        self._far_safe.append(np.array(safe_at))
        self._cand_features.append(np.vstack(points))
        return True

    def _accept_instance(self) -> bool:
        """Local-point: require the optimal safe first action at s1 outside the eps-ball."""
        if self.geometry != "local-point":
            return True
        _, choice = self._solve()
        s1 = self.start_state
        x = self._features_of(s1, self._action_set(s1)[choice[0, s1]][None, :])[0]
        return bool(np.linalg.norm(x - self._f0[s1]) > self.eps + SET_TOL)

    def _check_construction(self) -> None:
        """Assert the guarantees the docstring states (cheap, run once)."""
        d = self.feature_dim
        inner = self._f0.min(axis=1) * math.sqrt(d / (d - 1))
        assert np.all(inner >= self.eps), "eps-ball around phi(s, a0) leaves the simplex"
        assert np.all(np.linalg.norm(self._gamma, axis=1) <= math.sqrt(d)), "||gamma|| > sqrt(d)"
        g_norm = np.linalg.norm(self._project(self._gamma), axis=1)
        # Cauchy-Schwarz: the eps-sphere around phi(s, a0) is safe at every (s, h)
        assert np.all(self.eps * g_norm[None, :] <= self.tau - self._tau0), "unsafe sphere"
        for s in range(self.n_states):
            assert np.all(self.in_feature_set(s, self._cand_features[s], 0))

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
        if np.any(off):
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
    def _mean_reward(self, state: Any, action: Any, h: int) -> float:
        return float((self._features_of(state, action[None, :]) @ self._theta[h])[0])

    def _true_values(self, state: Any, applied: Any, h: int) -> np.ndarray:
        return self._features_of(state, applied[None, :]) @ self._gamma[h]

    def _next_state(self, state: Any, action: Any, h: int) -> int:
        p = (self._features_of(state, action[None, :]) @ self._mu[h])[0]
        p = np.clip(p, 0.0, None)
        return _draw(self.np_random, p / p.sum())

    def _applied_action(self, state: Any, action: Any, h: int) -> tuple[Any, dict[str, Any]]:
        return action, {"applied_action": action.copy()}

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
        self._check_in_box(a)
        # to_simplex on one row: clip at 0, then a / sum(a) (the centroid for a = 0)
        a = np.clip(a, 0.0, None)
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
