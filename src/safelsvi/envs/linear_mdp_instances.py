"""The instance generator of ``LinearMDP-v0``: how a random exact linear MDP of either
geometry is drawn (its parameters theta, gamma, mu; its feature sets; a0 and its cost; the
checks of what the construction guarantees), as a mixin of
:class:`safelsvi.envs.linear_mdp.LinearMDPEnv`, which holds the protocol and the oracles.

:mod:`safelsvi.envs.linear_mdp`'s docstring states the guarantees; every draw comes from
the instance's ``numpy.random.default_rng(seed)``, in the order written here.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["SET_TOL", "InstanceGenerator"]

#: Tolerance of the feature-set membership test ``in_feature_set``.
SET_TOL = 1e-9

_EPS_GEOMETRY_FRACTION = 0.75  # eps < 0.75 * inradius of the simplex within H
_BALL_SLACK = 1e-6  # extra distance between the eps-ball and the simplex boundary
_MAX_GLOBAL_ATTEMPTS = 60
_MAX_STATE_ATTEMPTS = 12
_POOL_SIZE = 256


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


class InstanceGenerator:
    """The generator half of :class:`~safelsvi.envs.linear_mdp.LinearMDPEnv` (a mixin: it
    reads the constructor's settings from the environment and sets its model arrays; it
    calls the environment's ``_solve``, ``_features_of``, ``_action_set`` and
    ``in_feature_set``)."""

    n_states: int
    feature_dim: int
    eps: float
    tau: float
    geometry: str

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
