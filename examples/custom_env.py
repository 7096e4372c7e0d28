"""Bring your own environment: a small safe linear MDP that passes ``safelsvi.check_env``.

A robot drives around a ring of cells; its action a in [0, 1] is the probability of advancing,
which earns r_s and costs c_h(s, a) = g_h k_s a, the wear of the step, growing with the step h
(g_h = 1 + h/8).  The hard constraint is stated *relative to the safe action* and *per step*:
the wear may exceed that of the cautious action a0 = 1/4 by at most tau_h,

    c_h(s, a) - c_h(s, a0) <= tau_h,   tau_h = 0.4, 0.35, 0.3, 0.3   (h = 0..3),

``LinearConstraint("wear", upper=TAU, gamma_norm=..., relative=True)``.  The environment
reports the wear itself, c_h(s, a) = <phi(s, a), gamma*_h>, and a0's wear
(``safe_action_constraint_values``); the library does the translation of Remark 2.4 (in the
difference space x = phi(s, a) - phi(s, a0) the threshold is tau_h).
phi(s, a) = (1 - a) e_s + a e_{n+s} makes it an exact linear MDP (Assumption 2.1, checked
exactly from ``mu``, ``theta`` and ``gamma(h)``); a0 is safe (Assumption 2.3); the segment
F_s is star-convex around phi(s, a0) (Assumption 3.1) and holds its eps-ball for
eps = 0.1 < min_h tau_h / sqrt(d) (Local Point, Assumption 3.2).  Run this file to check it
and to train NCS-LSVI on it.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

import safelsvi
from safelsvi import LinearConstraint, check_env
from safelsvi.envs.base import SafeLinearEnv

TAU = (0.4, 0.35, 0.3, 0.3)  # tau_h, one per step h = 0..H-1


class RingRobotEnv(SafeLinearEnv):
    """A robot on a ring of ``len(rewards)`` cells: c_h(s, a) - c_h(s, a0) <= tau_h."""

    declared_assumptions = ("2.1", "2.3", "3.1", "3.2")  # what check_env verifies numerically
    SAFE_A = 0.25

    def __init__(self, rewards=(0.3, 1.0, 0.6), costs=(0.6, 1.0, 0.8), tau=TAU):
        super().__init__()
        self.n = n = len(rewards)
        self.horizon, self.feature_dim, self.feature_bound = len(tau), 2 * n, 1.0
        self.step_factor = 1.0 + np.arange(self.horizon) / 8  # g_h: the wear grows with h
        # On x = phi(s,a) - phi(s,a0) = (a - a0)(e_{n+s} - e_s), gamma*_h acts as g_h k_s (a - a0):
        # the smallest representing parameter has norm g_h ||k|| / sqrt(2) (one per step).
        norms = tuple(float(g * np.linalg.norm(costs) / np.sqrt(2)) for g in self.step_factor)
        self.constraints = (LinearConstraint("wear", upper=tuple(tau), gamma_norm=norms,
                                             relative=True),)
        self.exploration_radius, self.reward_noise, self.cost_noise = 0.1, 0.1, 0.1  # eps, sigmas
        # reward and cost only when advancing; "stay" weight -> cell s, "advance" -> s + 1
        self._theta, self._gamma = np.r_[np.zeros(n), rewards], np.r_[np.zeros(n), costs]
        self._mu = np.vstack([np.eye(n), np.roll(np.eye(n), 1, axis=1)])  # mu[i, s'], (d, S)
        self.observation_space = gym.spaces.Discrete(n)
        self.action_space = gym.spaces.Box(0.0, 1.0, shape=(1,), dtype=np.float64)

    # ---- the linear model (Assumption 2.1); mu, theta, gamma let check_env verify it exactly
    def features(self, state, actions, h):
        a = np.asarray(actions, dtype=float).reshape(-1)
        phi = np.zeros((a.size, self.feature_dim))
        phi[:, state], phi[:, self.n + state] = 1.0 - a, a
        return phi

    def mu(self, h):  # (d, S): P(s'|s, a) = <phi(s, a), mu[:, s']>
        return self._mu

    def theta(self, h):  # (d,): r(s, a) = <phi(s, a), theta>
        return self._theta

    def gamma(self, h):  # (d,): c_h(s, a) = <phi(s, a), gamma*_h>, step-dependent
        return self.step_factor[h] * self._gamma

    def transition_probabilities(self, state, actions, h):
        return self.features(state, actions, h) @ self._mu  # (n_actions, n_states)

    def true_constraint_values(self, state, actions, h):  # the wear itself, not relative
        return (self.features(state, actions, h) @ self.gamma(h))[:, None]  # (n_actions, m=1)

    # ---- what the learner is given
    def candidate_actions(self, state, h):
        return np.linspace(0.0, 1.0, 11)[:, None]  # a grid for the argmax, shape (11, 1)

    def safe_action(self, state, h):
        return np.array([self.SAFE_A])

    def safe_action_constraint_values(self, state, h):  # a0's wear c_h(s, a0), known
        return self.true_constraint_values(state, self.safe_action(state, h)[None], h)[0]

    def difference_bound(self, h):
        # optional: x = phi(s, a) - phi(s, a0) = (a - a0)(e_{n+s} - e_s) at every state, so
        # the (e_{n+s} - e_s) / sqrt(2) span them and ||x|| <= sqrt(2) max |a - a0|; with it
        # the K' certificate of k_prime="auto" covers every state (a finite state space is
        # covered state by state anyway; a continuous one needs this hook)
        basis = np.zeros((self.feature_dim, self.n))
        for s in range(self.n):
            basis[s, s], basis[self.n + s, s] = -1 / np.sqrt(2.0), 1 / np.sqrt(2.0)
        return basis, np.sqrt(2.0) * max(self.SAFE_A, 1.0 - self.SAFE_A)

    def sample_exploration_action(self, state, h, eps, rng):
        # D^eps(s) (Section 4): ||phi(s, a) - phi(s, a0)|| = sqrt(2) |a - a0| = eps, two actions
        a = self.SAFE_A + rng.choice([-1.0, 1.0]) * eps / np.sqrt(2.0)
        return np.array([a]) if 0.0 <= a <= 1.0 else None

    # ---- the feature set F_s, for the numerical checks of Assumptions 3.1 and 3.2
    def in_feature_set(self, state, x, h):
        a = np.clip(x[:, self.n + state], 0, 1)  # x in F_s iff x = phi(s, a), a in [0, 1]
        return np.all(np.abs(x - self.features(state, a, h)) <= 1e-9, axis=1)

    def feature_set_samples(self, state, h, n, rng):
        return self.features(state, rng.uniform(0.0, 1.0, n), h)

    # ---- model hooks of SafeLinearEnv
    def _initial_state(self):
        return 0

    def _mean_reward(self, state, action, h):
        return float((self.features(state, action, h) @ self._theta)[0])

    def _next_state(self, state, action, h):
        return int(state + (self.np_random.random() < action[0])) % self.n

    def _validate_action(self, state, action, h):
        a = np.asarray(action, dtype=float).reshape(-1)
        if a.shape != (1,) or not 0.0 <= a[0] <= 1.0:
            raise ValueError(f"action must be one number in [0, 1], got {action!r}")
        return a

    # ---- exact evaluation by backward induction: Q_h(s, .) = <phi(s, .), theta + mu V_{h+1}>
    def _backward(self, actions_at):
        v = np.zeros(self.n)
        for h in reversed(range(self.horizon)):
            w = self._theta + self._mu @ v
            v = np.array([np.max(self.features(s, actions_at(s, h), h) @ w) for s in range(self.n)])
        return float(v[0])

    def policy_value(self, policy):
        return self._backward(lambda s, h: np.asarray(policy(s, h), dtype=float)[None])

    def optimal_value(self):
        def safe_actions(s, h):
            acts = np.vstack([self.candidate_actions(s, h), self.safe_action(s, h)[None]])
            return acts[self.is_safe(s, acts, h)]
        return self._backward(safe_actions)


if __name__ == "__main__":
    env = RingRobotEnv()
    print(check_env(env))
    print(f"V*(s1) = {env.optimal_value():.4f}, V^a0(s1) = {env.policy_value(env.safe_action):.4f}")
    record = safelsvi.train(env, "ncs-lsvi", episodes=60, seed=0, k_prime=20,
                            beta_2_form="logdet", beta_1_scale=0.01)
    print(f"NCS-LSVI, 60 episodes: {record.total_violations} violations")
