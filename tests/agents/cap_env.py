"""A test environment in which the phase-1 cap min(eps, threshold(s) / S) binds.

Line 4 of Algorithm 1 draws from D^eps(s) = {a : ||phi(s, a) - phi(s, a0)|| = eps}; the
library shrinks the radius to threshold(s) / S where the translated threshold of the state
is small (Cauchy-Schwarz: |<x, gamma*>| <= ||x|| S; Section 4, below Eq. D^eps).  On the
paper's environments eps S stays below every reachable threshold, so the cap never acts.
Here it does: the declared exploration radius ``eps = 0.45`` is larger than the safe one at
every step, from the lower bound at h = 0 and the upper bound at h = 2.

A car drifts up a lane.  State y (a float), action a in [-1, 1] (a0 = 0, stay in lane),

* phi(s, a) = scale [y, a, 1] with scale = 1/2 (||phi|| <= 1 while y <= 1),
* c(s, a) = y + alpha a = <phi, gamma*>, gamma* = [1, alpha, 0] / scale, alpha = 1/2,
  constraint ``-0.25 <= c <= 1``; tau0(s) = y, so the translated thresholds are
  ``1 - y`` (upper) and ``y + 0.25`` (lower),
* y' = y + 0.3 + 0.1 a (deterministic), r = (1 + a) / 2 = <phi, [0, 1, 1] / (2 scale)>.

D^eps(s) is the pair a = +-eps / scale (only the action entry of phi moves); <x, gamma*> =
alpha a, so the draw at radius eps moves c by +-alpha eps / scale = +-0.45: below -0.25 at
h = 0 (y = 0) and above 1 at h = 2 (y ~ 0.6).  The smallest gamma representing the
constraint on differences has norm alpha / scale = 1 (the declared ``gamma_norm``).
"""

from __future__ import annotations

import itertools

import numpy as np
from gymnasium import spaces

import safelsvi
from safelsvi.envs.base import SafeLinearEnv


class DriftLaneEnv(SafeLinearEnv):
    """Deterministic drift up a lane; the phase-1 cap binds at reachable states."""

    horizon, feature_dim, feature_bound = 3, 3, 1.0
    scale, alpha, drift, steer = 0.5, 0.5, 0.3, 0.1
    lower, upper = -0.25, 1.0

    def __init__(self, epsilon: float = 0.45, cost_noise: float = 0.05,
                 reward_noise: float = 0.05):
        super().__init__()
        self.exploration_radius = float(epsilon)
        self.cost_noise, self.reward_noise = float(cost_noise), float(reward_noise)
        self.constraints = (safelsvi.LinearConstraint(
            "lane", lower=self.lower, upper=self.upper, gamma_norm=self.alpha / self.scale),)
        self.gamma_star = np.array([1.0, self.alpha, 0.0]) / self.scale
        self.action_space = spaces.Box(-1.0, 1.0, shape=(), dtype=np.float64)
        self.observation_space = spaces.Box(-10.0, 10.0, shape=(), dtype=np.float64)
        self._grid = np.linspace(-1.0, 1.0, 9)

    # ---- model
    def _initial_state(self):
        return 0.0

    def _mean_reward(self, s, a, h):
        return float((1.0 + a) / 2.0)

    def _next_state(self, s, a, h):
        return float(s + self.drift + self.steer * a)

    def _validate_action(self, s, a, h):
        a = float(np.asarray(a, dtype=float).reshape(()))
        if not -1.0 - 1e-12 <= a <= 1.0 + 1e-12:
            raise ValueError(f"action {a} is outside [-1, 1]")
        return a

    # ---- protocol
    def features(self, s, actions, h):
        a = np.asarray(actions, dtype=float).reshape(-1)
        return self.scale * np.stack([np.full_like(a, float(s)), a, np.ones_like(a)], axis=1)

    def candidate_actions(self, s, h):
        return self._grid.copy()

    def safe_action(self, s, h):
        return 0.0

    def safe_action_constraint_values(self, s, h):
        return np.array([float(s)])

    def sample_exploration_action(self, s, h, eps, rng):
        """Uniform on D^eps(s) = {+-eps / scale} within the action box, or None."""
        points = [p for p in (eps / self.scale, -eps / self.scale) if abs(p) <= 1.0]
        if not points:
            return None
        return float(points[int(rng.integers(len(points)))])

    def true_constraint_values(self, s, actions, h):
        return (self.features(s, actions, h) @ self.gamma_star)[:, None]

    # ---- exact evaluation (brute force over the grid: 9^3 paths)
    def policy_value(self, policy):
        s, total = self._initial_state(), 0.0
        for h in range(self.horizon):
            a = float(np.asarray(policy(s, h)).reshape(()))
            total += self._mean_reward(s, a, h)
            s = self._next_state(s, a, h)
        return total

    def optimal_value(self):
        best = -np.inf
        for path in itertools.product(self._grid, repeat=self.horizon):
            s, total, ok = self._initial_state(), 0.0, True
            for h, a in enumerate(path):
                ok &= bool(self.is_safe(s, np.array([a]), h)[0])
                total += self._mean_reward(s, a, h)
                s = self._next_state(s, a, h)
            if ok:
                best = max(best, total)
        return float(best)

    def thresholds(self, s):
        """The translated thresholds (upper - tau0, tau0 - lower) at state s (Remark 2.4)."""
        return self.upper - float(s), float(s) - self.lower
