"""A slow, obvious transcription of Algorithm 1's phase 2, for the tests only.

Every matrix is rebuilt from the logged transitions and inverted afresh; every state and
every action is handled in a Python loop.  The fast path (``safelsvi.agents.ncs_lsvi`` with
its planner, ``safelsvi.agents.planner``, and the kernels) must agree with it to 1e-10.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np


class TransitionLog(gym.Wrapper):
    """Logs (h, s, a, r, observed cost, s') of every step."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.log: list[tuple[int, Any, Any, float, np.ndarray, Any]] = []
        self._obs = None
        self._h = 0

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._obs, self._h = obs, 0
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        cost = np.atleast_1d(np.asarray(info["constraint_value"], dtype=float))
        self.log.append((self._h, self._obs, np.asarray(action), float(reward), cost, obs))
        self._obs, self._h = obs, self._h + 1
        return obs, reward, terminated, truncated, info


class ReferencePlanner:
    """Algorithm 1, lines 9-13, from scratch.

    Args:
        problem: the environment (protocol methods).
        log: transitions (h, s, a, r, c, s') of all episodes so far (both phases).
        lam, beta_1, nu: the agent's resolved constants.
        beta_2: callable h -> beta_2 at step h, or None to compute it here: the
            log-determinant form with (sigma, delta, S) given in ``logdet``, or the paper's
            form of Section 4 with (sigma, K, delta, S) given in ``paper``.
        beta_2_scale: multiplier on the computed beta_2.
        safe: False for LSVI-UCB.
    """

    def __init__(self, problem, log, lam, beta_1, nu, beta_2=None, logdet=None, safe=True,
                 paper=None, beta_2_scale=1.0):
        self.p, self.lam, self.beta_1, self.nu, self.safe = problem, lam, beta_1, nu, safe
        self.H, self.d = problem.horizon, problem.feature_dim
        self.by_h = [[t for t in log if t[0] == h] for h in range(self.H)]
        self.w = [None] * self.H
        self.q_inv = [None] * self.H
        self.gamma = [None] * self.H
        self.g_inv = [None] * self.H
        self.beta_2 = [0.0] * self.H
        for h in range(self.H):
            g_gram = self.lam * np.eye(self.d)
            g_rhs = np.zeros((self.d, len(problem.constraints)))
            for _, s, a, _, c, _ in self.by_h[h]:
                x = self._phi(s, a, h) - self._phi(s, problem.safe_action(s, h), h)
                g_gram += np.outer(x, x)
                tau0 = np.asarray(problem.safe_action_constraint_values(s, h)).reshape(-1)
                g_rhs += np.outer(x, c - tau0)
            self.g_inv[h] = np.linalg.inv(g_gram)
            self.gamma[h] = np.linalg.solve(g_gram, g_rhs)
            if beta_2 is not None:
                self.beta_2[h] = beta_2(h)
            elif logdet is not None:
                sigma, delta, s_bound = logdet
                ratio = np.linalg.slogdet(g_gram)[1] - self.d * math.log(self.lam)
                self.beta_2[h] = sigma * math.sqrt(2 * (0.5 * ratio + math.log(1 / delta))) + (
                    math.sqrt(self.lam) * s_bound)
            elif paper is not None:
                sigma, episodes, delta, s_bound = paper
                self.beta_2[h] = sigma * math.sqrt(self.d * math.log(
                    (2 + 2 * episodes * self.H / self.lam) / delta)) + math.sqrt(self.lam) * s_bound
            self.beta_2[h] *= beta_2_scale
        for h in reversed(range(self.H)):
            gram = self.lam * np.eye(self.d)
            rhs = np.zeros(self.d)
            for _, s, a, r, _, s2 in self.by_h[h]:
                phi = self._phi(s, a, h)
                gram += np.outer(phi, phi)
                target = r + (self.value(s2, h + 1) if h + 1 < self.H else 0.0)
                rhs += phi * target
            self.q_inv[h] = np.linalg.inv(gram)
            self.w[h] = np.linalg.solve(gram, rhs)

    def _phi(self, s, a, h):
        return np.asarray(self.p.features(s, np.asarray(a)[None, ...], h), dtype=float)[0]

    def actions(self, s, h):
        a0 = self.p.safe_action(s, h)
        return [a0, *list(self.p.candidate_actions(s, h))]

    def q_and_admissible(self, s, h):
        """Q^k_h(s, a) and a in A^k_h(s) ∪ {a0}, one action at a time."""
        acts = self.actions(s, h)
        phi0 = self._phi(s, acts[0], h)
        tau0 = np.asarray(self.p.safe_action_constraint_values(s, h)).reshape(-1)
        qs, adm = [], []
        for i, a in enumerate(acts):
            phi = self._phi(s, a, h)
            x = phi - phi0
            q = phi @ self.w[h] + self.beta_1 * math.sqrt(max(phi @ self.q_inv[h] @ phi, 0))
            ok = True
            if self.safe:
                xnorm = math.sqrt(max(x @ self.g_inv[h] @ x, 0))
                q += self.nu * self.beta_2[h] * xnorm * self.H
                for j, con in enumerate(self.p.constraints):
                    pred = x @ self.gamma[h][:, j]
                    if pred + self.beta_2[h] * xnorm > con.upper - tau0[j]:
                        ok = False
                    if pred - self.beta_2[h] * xnorm < con.lower - tau0[j]:
                        ok = False
            qs.append(q)
            adm.append(ok or i == 0)
        return np.array(qs), np.array(adm)

    def value(self, s, h):
        q, adm = self.q_and_admissible(s, h)
        return min(max(qi for qi, ok in zip(q, adm, strict=True) if ok), self.H)

    def act(self, s, h):
        q, adm = self.q_and_admissible(s, h)
        best = max(range(len(q)), key=lambda i: (q[i] if adm[i] else -math.inf, -i))
        return self.actions(s, h)[best]
