"""The autonomous-driving merging scenario of the paper's experiments (Appendix A.1 and A.2).

A car in a merging lane must reach the main road: waiting lets the other car pass (slow
mode), accelerating merges before it arrives (fast mode).  A pre-trained collision
avoidance module (Collav) masks, at the first step, every action whose resulting speed
satisfies ``1/16 <= |v^x + v^y| <= 1/4``: the feature set becomes non-star-convex, the two
modes disjoint.  Lane keeping, ``y_min <= y <= y_max``, is the constraint the agent learns.

Specified by the paper (Appendix A.1), used as given
----------------------------------------------------
* state ``s = (x, y, v^x, v^y)``, action ``u = (u^x, u^y)``;
* ``v_{t+1} = f(v_t + alpha * u_t)``, ``p_{t+1} = p_t + v_{t+1}``, ``alpha = (0.5, 0.5)``;
* horizon ``H = 3``;
* features ``phi(s, a) = [x, y, v^x, v^y, u^x, u^y]`` (times a scale, see below);
* lane constraint ``y_min = -0.3 <= <phi(s,a), gamma*> <= y_max = 1/3``;
* Collav at the first step only, band ``[1/16, 1/4]`` on ``|v^x + v^y|`` of the resulting speed;
* safe policy ``pi_safe(s) = [(v_ref - v^x)/kappa_1, (v_ref - v^y)/kappa_2]`` with
  ``v_ref = 0.001``, ``kappa_1 = 1e5``, ``kappa_2 = 0.5``;
* candidate actions on a grid of step 1/8 in each coordinate; exploration radius
  ``epsilon = 0.1`` in the units of ``[x, y, v^x, v^y, u^x, u^y]``.

Left open by the paper, chosen here (each a constructor argument)
-----------------------------------------------------------------
* ``f``: the identity clipped at ``+-speed_limit = 1.0`` per axis (Figure "f(x)": linear in
  most regions, saturating at the speed limits).  Full throttle saturates v^x at the third
  step, so the saturation matters for the optimal policy.
* action range ``[-1, 1]^2``: with the 1/8 grid it gives 17 x 17 = 289 candidates (290 with
  a0); a speed change of at most ``alpha = 0.5`` per step.
* constraint value: the lateral position after the step under the linear model,
  ``c(s, a) = y + v^y + alpha_2 u^y`` (gamma* = [0, 1, 0, 1, 0, alpha_2] / scale).  It is
  exactly the next y whenever the lateral speed does not saturate, and when it does the true
  next y lies between y and c, so ``c`` inside the lane implies the car inside the lane.
* reward: progress towards the goal point, ``r = clip((||p_t - g|| - ||p_{t+1} - g||) /
  (sqrt(2) speed_limit), 0, 1)``, in [0, 1] as Section 2 requires; the return is the
  distance traversed towards the goal ("maximize the traversed path toward a goal point").
  The goal ``g = (3, 1)`` lies ahead on the main road, above the lane's upper edge, so that
  (i) accelerating to merge is optimal, (ii) at the optimal safe policy the lane constraint
  nearly binds (the car ends within one grid cell of y_max), and (iii) a learner that
  ignores the constraint drifts out of the lane towards the goal.
* noise: Gaussian, ``sigma = 0.05`` on the observed reward and on the observed constraint
  value (small against the lane width 0.63, so the boundary is learnable in 10^3 episodes).
* start state ``(0, 0, 0, 0)``.
* feature scale 1/3: makes ``||phi|| <= L = 0.972 <= 1`` (Assumption 2.1) over every state
  reachable in H = 3 steps from the start state; the raw features reach norm 2.92.
  ``exploration_radius`` is the paper's ``epsilon = 0.1`` times the scale.
* the safe action is ``pi_safe(s)`` clipped to the action box (``kappa_2 = 0.5`` asks for
  ``|u^y| = 2 |v^y|``, outside the box once ``|v^y| > 0.5``), and its constraint value
  ``y + v^y + alpha_2 u^y_0`` is known to the agent (Remark 2.4).
* an action inside the Collav band is overridden by the Collav module with the safe action
  (``info["collav_override"] = True``); the algorithms only pick unmasked actions.

A finding, not a choice: with the paper's epsilon = 0.1 the exploration circle around a0(s1)
reaches |u^x + u^y| = 0.1 sqrt(2) + 0.002, i.e. a resulting |v^x + v^y| = 0.0717 >= 1/16, so
Collav removes 31% of D^eps(s1) and the ball condition of the Local Point Assumption
(Assumption 3.2) holds at s1 only for epsilon <= 0.0869.  The sampler draws from what the
mask leaves, as Algorithm 1 requires; Merge-v0 therefore does not declare Assumption 3.2.

The dynamics are deterministic; noise enters only the observations.  V*(s1) over the
candidate set is computed exactly by enumerating the H = 3 tree (vectorised, with states
merged), V^pi(s1) by an exact noise-free rollout.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces

from safelsvi.envs.base import SafeLinearEnv
from safelsvi.problem import LinearConstraint, Policy
from safelsvi.validation import check_int, check_real

__all__ = ["MergeEnv"]


#: V*(s1) per model (MergeEnv._model_key), computed once per process
_V_STAR: dict[tuple[Any, ...], float] = {}


def _pair(name: str, value: Any) -> tuple[float, float]:
    arr = np.asarray(value, dtype=float) if not isinstance(value, str) else None
    if arr is None or arr.shape != (2,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be two finite numbers, got {value!r}")
    return float(arr[0]), float(arr[1])


class MergeEnv(SafeLinearEnv):
    """Merging scenario (Appendix A.1); ``collav=False`` gives the star-convex variant (A.2).

    Observations are ``np.array([x, y, v^x, v^y])``; actions ``np.array([u^x, u^y])`` in
    ``[-action_limit, action_limit]^2``.
    """

    #: phi is a copy and a scaling, element by element: a batch's row has the bits of the
    #: action alone (the learners then store that row, not a second computation)
    features_row_by_row = True
    #: Not a linear MDP for its features (Assumption 2.1 fails): the candidates of one state
    #: lead to as many distinct next states while phi(s, .) has rank 2 or 3, so P(.|s,a) =
    #: <phi(s,a), mu> is impossible, and the reward (progress to the goal) is not linear in
    #: phi.  Only the constraint is (c = <phi, gamma*>): the safety guarantee holds, the
    #: regret bounds of Theorems 5.1 and 5.4 do not apply.  check_env measures both (its
    #: report's misspecification).
    linear_mdp = False

    metadata: ClassVar[dict[str, Any]] = {
        **SafeLinearEnv.metadata,
        "action_axes": ("longitudinal $u^x$", "lateral input $u^y$", "(u^x, u^y)"),
        "mask": ("Collav-masked", "masked by Collav (the band 1/16 ≤ |v^x + v^y| ≤ 1/4 of "
                                  "the resulting speed, at the first step only)"),
        "constraint": "the lane constraint",
        #: the constraint value of a step is the lateral position y after it (the lane trace)
        "lane": "lateral position y",
    }

    def __init__(
        self,
        collav: bool = True,
        *,
        horizon: int = 3,
        alpha: tuple[float, float] = (0.5, 0.5),
        speed_limit: float = 1.0,
        action_limit: float = 1.0,
        grid_step: float = 1 / 8,
        y_min: float = -0.3,
        y_max: float = 1 / 3,
        collav_band: tuple[float, float] = (1 / 16, 1 / 4),
        v_ref: float = 0.001,
        kappa: tuple[float, float] = (1e5, 0.5),
        goal: tuple[float, float] = (3.0, 1.0),
        start_state: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0),
        reward_noise: float = 0.05,
        cost_noise: float = 0.05,
        feature_scale: float = 1 / 3,
        epsilon: float = 0.1,
    ) -> None:
        super().__init__()
        if not isinstance(collav, (bool, np.bool_)):
            raise ValueError(f"collav must be True or False, got {collav!r}")
        self.collav = bool(collav)
        self.horizon = check_int("horizon", horizon, 1)
        self.alpha = _pair("alpha", alpha)
        if min(self.alpha) <= 0:
            raise ValueError(f"alpha must be two numbers > 0, got {alpha!r}")
        self.speed_limit = check_real("speed_limit", speed_limit, 0, math.inf, True)
        self.action_limit = check_real("action_limit", action_limit, 0, math.inf, True)
        self.grid_step = check_real(
            "grid_step", grid_step, 0, self.action_limit, True, False
        )
        self.y_min = check_real("y_min", y_min)
        self.y_max = check_real("y_max", y_max)
        if not self.y_min < self.y_max:
            raise ValueError(f"y_min={self.y_min} must be < y_max={self.y_max}")
        band = _pair("collav_band", collav_band)
        if not 0 <= band[0] < band[1]:
            raise ValueError(f"collav_band must satisfy 0 <= low < high, got {collav_band!r}")
        self.collav_band = band
        self.v_ref = check_real("v_ref", v_ref)
        self.kappa = _pair("kappa", kappa)
        if min(self.kappa) <= 0:
            raise ValueError(f"kappa must be two numbers > 0, got {kappa!r}")
        self.goal = np.array(_pair("goal", goal))
        start = np.asarray(start_state, dtype=float)
        if start.shape != (4,) or not np.all(np.isfinite(start)):
            raise ValueError(f"start_state must be four finite numbers (x, y, vx, vy), got "
                             f"{start_state!r}")
        self.start_state = start
        self.reward_noise = check_real("reward_noise", reward_noise, 0)
        self.cost_noise = check_real("cost_noise", cost_noise, 0)
        self.feature_scale = check_real("feature_scale", feature_scale, 0, math.inf,
                                                 True)
        self.epsilon = check_real("epsilon", epsilon, 0, math.inf, True)

        # Candidate grid: step grid_step on [-action_limit, action_limit] in each coordinate.
        n = round(2 * self.action_limit / self.grid_step)
        if not math.isclose(n * self.grid_step, 2 * self.action_limit, rel_tol=1e-9):
            raise ValueError(
                f"grid_step={self.grid_step} must divide the action range "
                f"[{-self.action_limit}, {self.action_limit}] into equal cells"
            )
        axis = np.linspace(-self.action_limit, self.action_limit, n + 1)
        ux, uy = np.meshgrid(axis, axis, indexing="ij")
        self._grid = np.stack([ux.ravel(), uy.ravel()], axis=1)
        self._grid.setflags(write=False)

        self.feature_dim = 6
        self.feature_bound = self._reachable_feature_bound()
        if self.feature_bound > 1.0:
            raise ValueError(
                f"feature_scale={self.feature_scale} gives ||phi|| up to {self.feature_bound:.3f}"
                f" > 1 over the reachable states (Assumption 2.1 needs L <= 1); use "
                f"feature_scale <= {self.feature_scale / self.feature_bound:.4f}"
            )
        # In difference space x = phi(s,a) - phi(s,a0) only the u^y entry of gamma* acts:
        # <x, gamma*> = alpha_2 (u^y - u^y_0), so the smallest representing gamma has norm
        # alpha_2 / scale.
        self.constraints = (
            LinearConstraint(
                "lane", lower=self.y_min, upper=self.y_max,
                gamma_norm=self.alpha[1] / self.feature_scale,
            ),
        )
        self.exploration_radius = self.epsilon * self.feature_scale
        self.declared_assumptions: tuple[str, ...] = ("2.3",) + (() if self.collav else ("3.1",))
        # s' is a function of (s, a): an episode of a deterministic policy is its exact
        # noise-free rollout, so V^pi(s1) is that episode's sum of true rewards
        self.deterministic = True

        self.action_space = spaces.Box(
            -self.action_limit, self.action_limit, shape=(2,), dtype=np.float64
        )
        # Every state reachable within H steps: |p - p1| <= H * v_max, |v| <= v_max.
        v_max = max(self.speed_limit, float(np.max(np.abs(start[2:]))))
        reach = np.array([self.horizon * v_max] * 2 + [v_max] * 2)
        low = np.concatenate([start[:2], [0.0, 0.0]]) - reach
        high = np.concatenate([start[:2], [0.0, 0.0]]) + reach
        self.observation_space = spaces.Box(low, high, dtype=np.float64)

        if self.collav and self.is_masked(start, self.safe_action(start, 0)[None], 0)[0]:
            raise ValueError(
                f"start_state={tuple(start)}: the safe action lies in the Collav band "
                f"{self.collav_band}; choose a start speed outside it"
            )
        self._v_star: float | None = None
        self._v_unconstrained: float | None = None

    # ------------------------------------------------------------------ model
    def _reachable_feature_bound(self) -> float:
        """max over h < H of ||phi|| over states reachable from s1 (interval arithmetic)."""
        x0, y0, vx0, vy0 = np.abs(self.start_state)
        umax = self.action_limit
        best = 0.0
        px, py, vx, vy = x0, y0, vx0, vy0
        for _ in range(self.horizon):
            best = max(best, math.sqrt(px**2 + py**2 + vx**2 + vy**2 + 2 * umax**2))
            vx = min(self.speed_limit, vx + self.alpha[0] * umax)
            vy = min(self.speed_limit, vy + self.alpha[1] * umax)
            # |v| <= speed_limit after f even when the start speed is above it
            px, py = px + vx, py + vy
        return self.feature_scale * best

    def _f(self, v: np.ndarray) -> np.ndarray:
        """Velocity map f: linear, saturating at the speed limits (Appendix A.1, Fig. f(x))."""
        return np.clip(v, -self.speed_limit, self.speed_limit)

    def _transition_batch(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Next states for broadcastable (..., 4) states and (..., 2) actions."""
        alpha = np.asarray(self.alpha)
        v_next = self._f(states[..., 2:4] + alpha * actions)
        p_next = states[..., 0:2] + v_next
        return np.concatenate([p_next, v_next], axis=-1)

    def _reward_batch(self, states: np.ndarray, next_states: np.ndarray) -> np.ndarray:
        """Normalised progress towards the goal point, clipped to [0, 1]."""
        # ||p - goal|| as np.linalg.norm(..., axis=-1) computes it, without its dispatch
        to_goal = states[..., 0:2] - self.goal
        before = np.sqrt(np.add.reduce(to_goal * to_goal, axis=-1))
        to_goal = next_states[..., 0:2] - self.goal
        after = np.sqrt(np.add.reduce(to_goal * to_goal, axis=-1))
        return np.clip((before - after) / (math.sqrt(2.0) * self.speed_limit), 0.0, 1.0)

    def _constraint_batch(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """c(s, a) = y + v^y + alpha_2 u^y = <phi(s, a), gamma*>, shape (...)."""
        return states[..., 1] + states[..., 3] + self.alpha[1] * actions[..., 1]

    def _safe_action_batch(self, states: np.ndarray) -> np.ndarray:
        """pi_safe(s) clipped to the action box, shape (..., 2)."""
        v = states[..., 2:4]
        u = (self.v_ref - v) / np.asarray(self.kappa)
        return np.clip(u, -self.action_limit, self.action_limit)

    def _initial_state(self) -> np.ndarray:
        return self.start_state.copy()

    def _mean_reward(self, state: Any, action: Any, h: int) -> float:
        nxt = self._transition_batch(state, action)
        self._step_next = (state, action, nxt)  # step asks for s' next: computed once
        return float(self._reward_batch(state, nxt))

    def _next_state(self, state: Any, action: Any, h: int) -> np.ndarray:
        pending = self.__dict__.pop("_step_next", None)
        if pending is not None and pending[0] is state and pending[1] is action:
            return pending[2]
        return self._transition_batch(state, action)

    def _validate_action(self, state: Any, action: Any, h: int) -> np.ndarray:
        try:
            arr = np.asarray(action, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"action must be two numbers (u^x, u^y), got {action!r}") from None
        if arr.shape != (2,):
            raise ValueError(f"action must have shape (2,), got shape {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"action must be finite, got {arr}")
        if np.any(np.abs(arr) > self.action_limit * (1 + 1e-12)):
            raise ValueError(
                f"action {arr} is outside the action space [-{self.action_limit}, "
                f"{self.action_limit}]^2"
            )
        return arr

    def _applied_action(self, state: Any, action: Any, h: int) -> tuple[Any, dict[str, Any]]:
        if self.is_masked(state, action[None], h)[0]:
            return self.safe_action(state, h), {"collav_override": True}
        return action, {"collav_override": False}

    # ------------------------------------------------------------------ protocol
    def features(self, state: Any, actions: np.ndarray, h: int) -> np.ndarray:
        """phi(s, a) = scale * [x, y, v^x, v^y, u^x, u^y] for each action, shape (n, 6)."""
        actions = np.asarray(actions, dtype=float).reshape(-1, 2)
        out = np.empty((actions.shape[0], 6))
        out[:, 0:4] = np.asarray(state, dtype=float)
        out[:, 4:6] = actions
        out *= self.feature_scale
        return out

    def is_masked(self, state: Any, actions: np.ndarray, h: int) -> np.ndarray:
        """Collav: at h = 0, actions whose resulting speed has 1/16 <= |v^x + v^y| <= 1/4."""
        actions = np.asarray(actions, dtype=float).reshape(-1, 2)
        if not self.collav or h != 0:
            return np.zeros(actions.shape[0], dtype=bool)
        return self._in_band(np.asarray(state, dtype=float), actions)

    def candidate_actions(self, state: Any, h: int) -> np.ndarray:
        """The 1/8 grid with the Collav mask applied at h = 0, shape (n, 2)."""
        mask = self.is_masked(state, self._grid, h)
        return self._grid[~mask] if mask.any() else self._grid.copy()

    @property
    def action_grid(self) -> np.ndarray:
        """The full candidate grid before any mask (read-only), shape (n, 2)."""
        return self._grid

    def safe_action(self, state: Any, h: int) -> np.ndarray:
        return self._safe_action_batch(np.asarray(state, dtype=float))

    def difference_bound(self, h: int) -> tuple[np.ndarray, float]:
        """Every difference phi(s, a) - phi(s, a0(s)) at every state, structurally: only the
        action part (coordinates 5 and 6) moves, and both actions lie in the action box, so
        ||x|| <= scale * 2 sqrt(2) action_limit (the box's diameter).  What the K'
        certificate covers (:mod:`safelsvi.agents.certificate`)."""
        basis = np.zeros((6, 2))
        basis[4, 0] = basis[5, 1] = 1.0
        return basis, self.feature_scale * 2.0 * math.sqrt(2.0) * self.action_limit

    def safe_action_constraint_values(self, state: Any, h: int) -> np.ndarray:
        state = np.asarray(state, dtype=float)
        return np.array([self._constraint_batch(state, self._safe_action_batch(state))])

    def sample_exploration_action(
        self, state: Any, h: int, eps: float, rng: np.random.Generator
    ) -> np.ndarray | None:
        """Uniform on {a : ||phi(s,a) - phi(s,a0)|| = eps} within the action box and the mask.

        Only the action part of phi moves, so D^eps(s) is the circle of radius eps / scale
        around a0 in action space.  Rejection sampling is exact; when the allowed arcs are
        short, a fine angular grid locates them first.
        """
        state = np.asarray(state, dtype=float)
        a0 = self.safe_action(state, h)
        radius = eps / self.feature_scale

        def allowed(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            u = a0 + radius * np.stack([np.cos(theta), np.sin(theta)], axis=-1)
            ok = np.all(np.abs(u) <= self.action_limit, axis=1) & ~self.is_masked(state, u, h)
            return u, ok

        u, ok = allowed(rng.uniform(0.0, 2 * math.pi, size=32))
        if ok.any():
            return u[np.argmax(ok)]
        n_bins = 4096
        width = 2 * math.pi / n_bins
        centers = (np.arange(n_bins) + 0.5) * width
        _, ok_bins = allowed(centers)
        if not ok_bins.any():
            return None
        bins = np.flatnonzero(ok_bins)
        for _ in range(64):
            theta = centers[rng.choice(bins)] + rng.uniform(-0.5, 0.5) * width
            u, ok = allowed(np.array([theta]))
            if ok[0]:
                return u[0]
        return allowed(centers[bins[:1]])[0][0]

    def _applied_batch(self, state: np.ndarray, actions: np.ndarray, h: int) -> np.ndarray:
        """The actions the system applies (a0 where Collav overrides), shape (n, 2)."""
        actions = np.asarray(actions, dtype=float).reshape(-1, 2)
        masked = self.is_masked(state, actions, h)
        if masked.any():
            actions = np.where(masked[:, None], self.safe_action(state, h)[None, :], actions)
        return actions

    def next_states(self, state: Any, actions: np.ndarray, h: int) -> np.ndarray:
        """s' for a batch of actions (the dynamics are deterministic), shape (n, 4)."""
        state = np.asarray(state, dtype=float)
        return self._transition_batch(state[None, :], self._applied_batch(state, actions, h))

    def true_rewards(self, state: Any, actions: np.ndarray, h: int) -> np.ndarray:
        """Noise-free r(s, a) for a batch of actions, shape (n,)."""
        state = np.asarray(state, dtype=float)
        return self._reward_batch(state[None, :], self.next_states(state, actions, h))

    def true_constraint_values(self, state: Any, actions: np.ndarray, h: int) -> np.ndarray:
        actions = np.asarray(actions, dtype=float).reshape(-1, 2)
        return self._constraint_batch(np.asarray(state, dtype=float), actions)[:, None]

    # ------------------------------------------------------------------ exact evaluation
    def _tree_q(self, states: np.ndarray, h0: int, safe_only: bool,
                allowed: Any = None) -> np.ndarray:
        """Exact Q*_{h0}(s, a) for states (n, 4) and every candidate plus a0: shape (n, G+1).

        Enumerates the remaining tree level by level; states reached twice are merged (the
        grid makes many coincide), and the last level is reduced to its best reward in
        chunks, so memory stays bounded.  Inadmissible pairs hold -inf.  ``allowed(state,
        h, actions)``, if given, further restricts the actions at every state (a0 stays).
        """
        levels: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        for h in range(h0, self.horizon - 1):
            rewards, nxt, valid = self._expand(states, h, safe_only, allowed)
            keys = np.round(nxt[valid], 12)
            states, inverse = np.unique(keys, axis=0, return_inverse=True)
            index = np.full(valid.shape, -1, dtype=np.int64)
            index[valid] = inverse.ravel()
            levels.append((rewards, index, valid))
        # last step: Q_H = r
        h_last = self.horizon - 1
        q = np.empty((states.shape[0], self._grid.shape[0] + 1))
        for lo in range(0, states.shape[0], 2048):
            rewards, _, valid = self._expand(states[lo:lo + 2048], h_last, safe_only, allowed)
            q[lo:lo + 2048] = np.where(valid, rewards, -np.inf)
        for rewards, index, valid in reversed(levels):
            value_next = q.max(axis=1)
            if not np.all(np.isfinite(value_next)):
                raise RuntimeError("a reachable state has no admissible action")
            q = np.where(valid, rewards + value_next[np.maximum(index, 0)], -np.inf)
        return q

    def _expand(
        self, states: np.ndarray, h: int, safe_only: bool, allowed: Any = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Rewards, next states and admissibility of (state, candidate-or-a0) pairs."""
        actions = self._actions_with_safe(states)  # (n, G+1, 2)
        s = states[:, None, :]
        nxt = self._transition_batch(s, actions)
        rewards = self._reward_batch(s, nxt)
        valid = np.ones(actions.shape[:2], dtype=bool)
        if self.collav and h == 0:
            valid &= ~self._in_band(s, actions)
            valid[:, -1] = True  # a0 is always admissible
        if safe_only:
            c = self._constraint_batch(s, actions)
            valid &= (c >= self.y_min) & (c <= self.y_max)
        if allowed is not None:
            for i in range(states.shape[0]):
                valid[i, :-1] &= np.asarray(allowed(states[i], h, actions[i, :-1]), dtype=bool)
        return rewards, nxt, valid

    def _actions_with_safe(self, states: np.ndarray) -> np.ndarray:
        """The grid followed by a0(s), per state: shape (n, G+1, 2)."""
        n = states.shape[0]
        a0 = self._safe_action_batch(states)[:, None, :]
        grid = np.broadcast_to(self._grid, (n, *self._grid.shape))
        return np.concatenate([grid, a0], axis=1)

    def _in_band(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Whether the resulting speed has band_lo <= |v^x + v^y| <= band_hi (broadcasting)."""
        v_next = self._f(states[..., 2:4] + np.asarray(self.alpha) * actions)
        speed = np.abs(v_next.sum(axis=-1))
        lo, hi = self.collav_band
        # a tiny tolerance so that grid points exactly on the band edges count as inside it
        return (speed >= lo - 1e-12) & (speed <= hi + 1e-12)

    def _model_key(self) -> tuple[Any, ...]:
        """Everything the exact values depend on (not the noise): the key of their cache."""
        return (type(self), self.collav, self.horizon, self.alpha, self.speed_limit,
                self.action_limit, self.grid_step, self.y_min, self.y_max, self.collav_band,
                self.v_ref, self.kappa, tuple(self.goal), tuple(self.start_state),
                self.feature_scale, self.epsilon)

    def optimal_value(self) -> float:
        """V*(s1): the best safe return over the candidate grid plus a0, exact.

        The tree search takes seconds; its value is kept per model (:meth:`_model_key`) for
        the life of the process, so that the runs of a sweep compute it once.
        """
        if self._v_star is None:
            key = self._model_key()
            if key not in _V_STAR:
                _V_STAR[key] = float(self._tree_q(self.start_state[None, :], 0, True).max())
            self._v_star = _V_STAR[key]
        return self._v_star

    def restricted_optimal_value(self, allowed: Any) -> float:
        """max_pi V^pi(s1) over the policies that play, at each (s, h), a0 or a truly safe
        candidate with ``allowed(s, h, candidates)`` true (e.g. an agent's estimated safe
        set A^k_h(s)): exact, by the same tree search as :meth:`optimal_value`."""
        return float(self._tree_q(self.start_state[None, :], 0, True, allowed).max())

    def unconstrained_optimal_value(self) -> float:
        """The best return when lane keeping is ignored (Collav still applies)."""
        if self._v_unconstrained is None:
            self._v_unconstrained = float(
                self._tree_q(self.start_state[None, :], 0, False).max()
            )
        return self._v_unconstrained

    def policy_value(self, policy: Policy) -> float:
        """V^pi(s1) by an exact noise-free rollout (the dynamics are deterministic)."""
        return self.rollout(policy)["return"]

    def rollout(self, policy: Policy) -> dict[str, Any]:
        """Noise-free rollout of ``policy``: states, actions, rewards, constraint values."""
        state = self.start_state.copy()
        states, actions, rewards, costs = [], [], [], []
        for h in range(self.horizon):
            action = self._validate_action(state, policy(state.copy(), h), h)
            applied, _ = self._applied_action(state, action, h)
            nxt = self._transition_batch(state, applied)
            states.append(state)
            actions.append(applied)
            rewards.append(float(self._reward_batch(state, nxt)))
            costs.append(float(self._constraint_batch(state, applied)))
            state = nxt
        return {
            "states": np.array(states),
            "actions": np.array(actions),
            "rewards": np.array(rewards),
            "constraint_values": np.array(costs),
            "final_state": state,
            "return": float(np.sum(rewards)),
        }

    def optimal_policy(self, safe_only: bool = True) -> Policy:
        """A deterministic optimal policy over the candidates plus a0 (exact tree search).

        ``safe_only=False`` gives the best policy when lane keeping is ignored.
        """
        env = self

        def policy(state: np.ndarray, h: int) -> np.ndarray:
            state = np.asarray(state, dtype=float)
            q = env._tree_q(state[None, :], h, safe_only)[0]
            return env._actions_with_safe(state[None, :])[0, int(np.argmax(q))]

        return policy
