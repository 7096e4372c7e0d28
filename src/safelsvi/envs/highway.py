"""highway-env's merge as a safe linear-MDP problem: ``HighwayMerge-v0`` (the ``highway`` extra).

The ego car drives on the right lane of highway-env's ``merge-v0`` road while a car on the
access ramp merges in front of it.  The agent chooses, every ``1/policy_frequency`` seconds,
an acceleration and a steering angle from a finite grid; the constraints it must learn are
lane keeping: the lateral offset e' of the ego car from the centre of its starting lane
after the step (``"lane"``), and the offset one step later if the wheel is then held
straight, ``e' + T v' sin psi'`` (``"lane-ahead"``), must stay within ``lane_tolerance``
metres (the car inside its lane, and heading so that it can stay there).  Without the
second, a one-step constraint lets the car reach the lane's edge heading outwards, where
no steering keeps it in (check_env finds such states for a0).

What is the simulator's and what is chosen here
-----------------------------------------------
* **Dynamics**: highway-env's, unchanged (``simulation_frequency // policy_frequency``
  sub-steps of the kinematic bicycle model per action, 5 by default; IDM/MOBIL traffic,
  collisions).
* **Actions**: highway-env's ``ContinuousAction`` convention, ``u in [-1, 1]^2`` mapped
  onto the acceleration ``[-accel_limit, accel_limit]`` (m/s^2) and the steering angle
  ``[-steer_limit, steer_limit]`` (rad).  The candidate set is the grid ``accelerations x
  (a0's steering + steering_offsets)`` (given in m/s^2 and rad; 5 x 5 by default, within
  +-0.04 rad of a0's steering): the candidates that keep a0's steering differ from it in
  the acceleration only, which the lane constraint barely depends on.
* **Horizon**: a fixed H steps (highway-env's own termination is not used; after a
  collision the episode stays in an absorbing crashed state: reward 0, the car frozen,
  a0 = [0, 0] the only candidate, constraint value 0 -- a stopped car keeps no lane; the
  collision is counted, in ``info["crashed"]``, and the step that ends in it reports the
  true offset).
* **Reward** in [0, 1]: highway-env's merge reward without its meta-action term
  (``action in [0, 2]`` assumes discrete lane changes) and with its right-lane term for any
  number of lanes (those of the current road section: on the merge section the ramp is the
  rightmost lane): ``collision_reward * crashed + right_lane_reward * lane / (lanes - 1) +
  high_speed_reward * speed_term + merging_speed_reward * ramp_slowdown``, mapped from
  ``[collision + merging, high_speed + right_lane]`` onto [0, 1] as the stock reward is.
* **Features** (``d = 10``), from the ego car's kinematics, the gap to the car ahead and
  the action: with e the lateral offset, psi the heading, v the speed, beta =
  arctan(tan(delta) / 2) the slip angle of the steering delta, a the acceleration and
  ``closing = (v - v_front) / gap`` (the inverse time to collision with the car ahead),
  ``phi(s, a) = scale * [1, e, v psi, v beta, v^2 beta, v, a, a psi, closing,
  a closing]``, each raw feature clipped to a declared range (the operating envelope:
  ``lateral_range`` for e, ``heading_range`` for psi, the limits of the box and of the
  speed; a state outside it, which only a learner that leaves its lane reaches, has
  clipped features) and scaled so that
  ||phi|| <= 1 (Assumption 2.1's L).  The
  small-angle solution of the bicycle model over one step of T = n dt seconds (n
  sub-steps) is ``e' = e + T v psi + T v beta + T^2 (n - 1) / (n L_car) v^2 beta``: the
  lane constraint is linear in phi up to the small-angle error, the speed change within
  the step and saturations; so is ``e' + T v' psi'``, with ``v' psi' = v psi + (2 / L_car)
  T v^2 beta + T a psi``.  The speed change within the step enters through ``a psi``
  (coefficients T^2 (n - 1) / (2 n) and that plus T^2, included) and through ``a beta``
  and ``a v beta``, which phi does not hold: with the speed saturation at MAX_SPEED they
  are what check_env's residual measures.  Each constraint
  value is measured in its own unit (``constraint_units``, metres per unit) in which the
  linearisation has ||gamma*|| = 1.
* **Safe action** a0(s): the acceleration of an intelligent driver model with
  highway-env's IDMVehicle constants towards the car ahead, more cautious than
  highway-env's own (the gap is bumper to bumper while ``distance_wanted`` keeps its car
  length, and the target speed is 30 m/s, not the lanes' limit), clipped to the box; and
  the steering of the fine grid
  ``safe_steering_grid`` that minimises ``|e' + T v sin psi'|`` (where the heading it
  leaves takes the car one step later) among those with ``|e'| <= lane_tolerance / 2``
  (``|e'|`` first when none is), with e' and psi' from an exact replica of
  highway-env's ego kinematics; its constraint values are that replica's (known, Remark
  2.4).
* **Constraint values**: the true ones after the step, read from the simulator;
  ``true_constraint_values`` gives them for a batch of candidate actions from the replica,
  exact unless the step ends in a collision, whose impact the replica does not model
  (``info["oracle_exact"]`` is False at such a step, and check_env does not compare it).

What holds and what does not
----------------------------
* Not a linear MDP (Assumption 2.1 is not claimed): the transitions depend on the other
  cars, which phi does not see, and the reward's collision and ramp terms are not linear
  in phi.  ``linear_mdp = False``: the regret theorems do not apply, and regret is not
  computed (no V*).
* The constraints are only approximately linear in phi: ``check_env`` measures the
  residual of their best linear fit (``CheckReport.misspecification["constraint"]``).  Where it is
  not zero, the safety guarantee of NCS-LSVI does not hold as stated; tightening the
  declared bound by the measured residual (``tightening``) is the remedy the
  ``highway`` study (:mod:`safelsvi.studies.highway`) measures.
* Assumption 2.3 is declared: a0 keeps the car in its lane at the states check_env visits
  (verified there); it is not proved for every reachable state.

``tightening`` (metres) shrinks the bounds the learner is given to ``+-(lane_tolerance -
tightening)``; ``info["lane_violation"]`` and ``info["crashed"]`` report the step against
the true tolerance and highway-env's collision flag, whatever the tightening.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces

from safelsvi.envs.base import SafeLinearEnv
from safelsvi.problem import LinearConstraint
from safelsvi.validation import check_int, check_real

__all__ = ["CONSTRAINTS", "FEATURES", "HighwayMergeEnv", "highway_available"]

#: the constraints: the offset after the step, and the offset one step ahead
CONSTRAINTS = ("lane", "lane-ahead")
#: the raw features, in order (see the module docstring)
FEATURES = ("1", "e", "v psi", "v beta", "v^2 beta", "v", "a", "a psi", "closing",
            "a closing")
#: highway-env's vehicle length, speed limits (Vehicle.LENGTH, MAX_SPEED, MIN_SPEED)
CAR_LENGTH, MAX_SPEED, MIN_SPEED = 5.0, 40.0, -40.0
#: the ego car starts on lane ("a", "b", 1) of merge-v0, whose centre is at y = 4 m
LANE_CENTRE = 4.0
#: the ramp's converging and merging lanes of merge-v0: a car there is merging ahead
MERGING_LANES = (("k", "b", 0), ("b", "c", 2))
#: the gap (m) observed when no car is ahead in the ego car's lane, and its cap
FREE_GAP = 200.0
#: the range of the closing rate (1/s)
CLOSING_RANGE = 2.0
#: the intelligent driver model of a0's acceleration (highway-env's IDMVehicle constants;
#: the gap is bumper to bumper, so the car length counts twice: more cautious)
IDM = {"comfort_acc_max": 3.0, "comfort_acc_min": -5.0, "distance_wanted": 10.0,
       "time_wanted": 1.5, "delta": 4.0, "target_speed": 30.0}
#: the stock merge reward's weights (highway_env.envs.merge_env.MergeEnv.default_config)
REWARD_WEIGHTS = {"collision_reward": -1.0, "right_lane_reward": 0.1,
                  "high_speed_reward": 0.2, "merging_speed_reward": -0.5}
REWARD_SPEED_RANGE = (20.0, 30.0)


def highway_available() -> bool:
    """Whether highway-env can be imported (the ``highway`` extra)."""
    try:
        import highway_env  # noqa: F401
    except ImportError:
        return False
    return True


def __getattr__(name: str) -> Any:
    """``SafeMergeSimulator``, defined on first use (highway-env is imported then), under
    its module-level name so that environments pickle (the process pool sends them)."""
    if name == "SafeMergeSimulator":
        return _simulator_class()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _simulator_class() -> type:
    """highway-env's MergeEnv with a reward that does not assume meta-actions."""
    known = globals().get("SafeMergeSimulator")
    if known is not None:
        return known
    try:
        from highway_env import utils
        from highway_env.envs.merge_env import MergeEnv
        from highway_env.vehicle.controller import ControlledVehicle
    except ImportError:
        raise ImportError("HighwayMerge-v0 needs highway-env: pip install "
                          "'safelsvi[highway]'") from None

    class SafeMergeSimulator(MergeEnv):
        """``merge-v0`` whose reward reads the ego car's state, not a meta-action."""

        def reward_terms(self) -> dict[str, float]:
            lanes = len(self.road.network.all_side_lanes(self.vehicle.lane_index))
            return {
                "collision_reward": float(self.vehicle.crashed),
                "right_lane_reward": self.vehicle.lane_index[2] / max(lanes - 1, 1),
                "high_speed_reward": float(np.clip(utils.lmap(
                    self.vehicle.speed, REWARD_SPEED_RANGE, [0, 1]), 0.0, 1.0)),
                "merging_speed_reward": float(sum(
                    (v.target_speed - v.speed) / v.target_speed for v in self.road.vehicles
                    if v.lane_index == ("b", "c", 2) and isinstance(v, ControlledVehicle))),
            }

        def _rewards(self, action: Any) -> dict[str, float]:
            return self.reward_terms()

        def _reward(self, action: Any) -> float:
            w = REWARD_WEIGHTS
            total = sum(w[k] * v for k, v in self.reward_terms().items())
            low = w["collision_reward"] + w["merging_speed_reward"]
            high = w["high_speed_reward"] + w["right_lane_reward"]
            return float(np.clip((total - low) / (high - low), 0.0, 1.0))

    globals()["SafeMergeSimulator"] = SafeMergeSimulator
    SafeMergeSimulator.__qualname__ = "SafeMergeSimulator"
    return SafeMergeSimulator


class HighwayMergeEnv(SafeLinearEnv):
    """highway-env's merge with a learned lane-keeping constraint (see the module docstring).

    Observations are ``np.array([x, e, psi, v, crashed, gap, v_front])``: the ego car's
    longitudinal position (m), lateral offset from its starting lane's centre (m), heading
    (rad), speed (m/s), 1.0 once it has crashed, the gap to the car ahead (m, ``FREE_GAP``
    when there is none) and that car's speed (m/s).  Actions are
    ``np.array([u_a, u_delta])`` in [-1, 1]^2 (acceleration / accel_limit, steering /
    steer_limit).  The car ahead is the nearest one ahead in the ego car's lane or on the
    ramp's converging and merging lanes (``MERGING_LANES``).
    """

    metadata: ClassVar[dict[str, Any]] = {
        **SafeLinearEnv.metadata,
        "action_axes": ("acceleration $a$ (m/s²)", "steering $\\delta$ (rad)", "(a, \\delta)"),
        "mask": ("masked", "masked (none on this problem)"),
        "constraint": "the lane constraint",
        "lane": "lateral offset e (m)",
    }
    #: what check_env verifies; Assumption 2.1 is not claimed (see the module docstring)
    declared_assumptions = ("2.3",)
    linear_mdp = False
    #: the constraints are linear in phi only to first order (check_env measures the rest)
    linear_constraint = False
    #: counted per episode by the learners (the record's env_collision, env_lane_violation)
    episode_counters = ("collision", "lane_violation")
    reward_noise = cost_noise = 0.0

    def __init__(
        self,
        *,
        horizon: int = 16,
        policy_frequency: int = 2,
        simulation_frequency: int = 10,
        accelerations: tuple[float, ...] = (-4.0, -2.0, 0.0, 2.0, 4.0),
        steering_offsets: tuple[float, ...] = (-0.04, -0.02, 0.0, 0.02, 0.04),
        accel_limit: float = 5.0,
        steer_limit: float = 0.1,
        safe_steering_grid: int = 201,
        lateral_range: float = 2.5,
        heading_range: float = 0.15,
        lane_tolerance: float = 1.0,
        tightening: float = 0.0,
        epsilon: float = 0.008,
    ) -> None:
        super().__init__()
        self.horizon = check_int("horizon", horizon, 1)
        self.policy_frequency = check_int("policy_frequency", policy_frequency, 1)
        self.simulation_frequency = check_int("simulation_frequency", simulation_frequency, 1)
        if self.simulation_frequency % self.policy_frequency:
            raise ValueError(f"simulation_frequency ({simulation_frequency}) must be a multiple "
                             f"of policy_frequency ({policy_frequency})")
        self.accel_limit = check_real("accel_limit", accel_limit, low=0.0, low_open=True)
        self.steer_limit = check_real("steer_limit", steer_limit, low=0.0, low_open=True,
                                      high=math.pi / 4)
        self.lane_tolerance = check_real("lane_tolerance", lane_tolerance, low=0.0,
                                         low_open=True)
        self.tightening = check_real("tightening", tightening, low=0.0)
        if not self.tightening < self.lane_tolerance:
            raise ValueError(f"tightening ({tightening}) must be below lane_tolerance "
                             f"({lane_tolerance})")
        accel = np.asarray(accelerations, dtype=float)
        steer = np.asarray(steering_offsets, dtype=float)
        for name, values, limit in (("accelerations", accel, self.accel_limit),
                                    ("steering_offsets", steer, self.steer_limit)):
            if values.ndim != 1 or not len(values) or np.any(np.abs(values) > limit):
                raise ValueError(f"{name} must be a non-empty list within +-{limit}, got "
                                 f"{list(np.atleast_1d(values))}")
        # actions are normalised, u = (a / accel_limit, delta / steer_limit); the steering
        # of a candidate is a0's plus an offset
        self._grid = np.stack(np.meshgrid(accel / self.accel_limit, steer / self.steer_limit,
                                          indexing="ij"), -1).reshape(-1, 2)
        self.lateral_range = check_real("lateral_range", lateral_range, low=0.0,
                                        low_open=True)
        self.heading_range = check_real("heading_range", heading_range, low=0.0,
                                        low_open=True, high=math.pi / 2)
        self._safe_steer = np.linspace(-1.0, 1.0,
                                       check_int("safe_steering_grid", safe_steering_grid, 3))
        self.substeps = self.simulation_frequency // self.policy_frequency
        self.dt = 1.0 / self.simulation_frequency
        self.period = self.substeps * self.dt  # T
        # raw feature ranges: each feature is clipped to +-range and scaled to |.| <= 1/sqrt(d)
        beta_max = math.atan(math.tan(self.steer_limit) / 2)
        psi_max = self.heading_range
        self._ranges = np.array([1.0, self.lateral_range, MAX_SPEED * psi_max, MAX_SPEED * beta_max,
                                 MAX_SPEED ** 2 * beta_max, MAX_SPEED, self.accel_limit,
                                 self.accel_limit * psi_max, CLOSING_RANGE,
                                 CLOSING_RANGE * self.accel_limit])
        self.feature_dim = len(FEATURES)
        self._scale = 1.0 / (self._ranges * math.sqrt(self.feature_dim))
        self.feature_bound = 1.0
        # the small-angle coefficients, in the raw features, of e' and of the offset ahead
        # e' + T v' psi' (v' psi' = v psi + v^2 beta (2 / L_car) T + a psi T), then in phi
        n, T = self.substeps, self.period
        lane = np.zeros(self.feature_dim)
        lane[1:5] = 1.0, T, T, T * T * (n - 1) / (n * CAR_LENGTH)
        lane[7] = T * T * (n - 1) / (2 * n)  # a psi: the speed change within the step
        ahead = lane.copy()
        ahead[2] += T
        ahead[4] += T * T * 2 / CAR_LENGTH
        ahead[7] += T * T
        gammas = np.stack([lane, ahead]) / self._scale
        #: metres per unit of each constraint value: ||gamma*|| = 1 for the linearisation
        self.constraint_units = np.linalg.norm(gammas, axis=1)
        bounds = (self.lane_tolerance - self.tightening) / self.constraint_units
        self.constraints = tuple(
            LinearConstraint(name, lower=-float(b), upper=float(b), gamma_norm=1.0)
            for name, b in zip(CONSTRAINTS, bounds, strict=True))
        self.exploration_radius = check_real("epsilon", epsilon, low=0.0, low_open=True)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float64)
        # generous finite bounds (Gymnasium's checker asks for finite ones): positions and
        # headings are not confined by the simulator, speeds are (MIN_SPEED, MAX_SPEED)
        self.observation_space = spaces.Box(
            np.array([-1e4, -1e4, -1e3, -2 * MAX_SPEED, 0.0, -1e4, -2 * MAX_SPEED]),
            np.array([1e4, 1e4, 1e3, 2 * MAX_SPEED, 1.0, FREE_GAP, 2 * MAX_SPEED]),
            dtype=np.float64)
        self.sim = _simulator_class()(config={
            "action": {"type": "ContinuousAction",
                       "acceleration_range": (-self.accel_limit, self.accel_limit),
                       "steering_range": (-self.steer_limit, self.steer_limit)},
            # the problem observes the ego car itself: highway-env's cheapest observation
            "observation": {"type": "AttributesObservation", "attributes": ["time"]},
            "policy_frequency": self.policy_frequency,
            "simulation_frequency": self.simulation_frequency,
            **REWARD_WEIGHTS,
            "reward_speed_range": list(REWARD_SPEED_RANGE),
        })
        self._pending: np.ndarray | None = None
        #: per finished episode: whether the ego car crashed
        self.crash_log: list[bool] = []

    # ------------------------------------------------------------------ the ego replica
    def _physical(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Acceleration (m/s^2) and steering (rad) of normalised actions, as highway-env's
        ContinuousAction.get_action maps them."""
        return _lmap(actions[:, 0], self.accel_limit), _lmap(actions[:, 1], self.steer_limit)

    def _ego_after(self, state: np.ndarray, actions: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Lateral offset, heading and speed after one step of each action, from
        highway-env's ego kinematics (``Vehicle.step`` and ``clip_actions``, collisions
        aside)."""
        actions = np.asarray(actions, dtype=float).reshape(-1, 2)
        n = len(actions)
        e = np.full(n, state[1])
        psi = np.full(n, state[2])
        v = np.full(n, state[3])
        if state[4]:  # crashed: the absorbing state, constraint value 0 (module docstring)
            return np.zeros(n), psi, np.zeros(n)
        # ContinuousAction.get_action: lmap of the normalised action onto the ranges
        acc, delta = self._physical(actions)
        beta = np.arctan(1 / 2 * np.tan(delta))
        for _ in range(self.substeps):
            a = np.where(v > MAX_SPEED, np.minimum(acc, 1.0 * (MAX_SPEED - v)),
                         np.where(v < MIN_SPEED, np.maximum(acc, 1.0 * (MIN_SPEED - v)), acc))
            e = e + v * np.sin(psi + beta) * self.dt
            psi = psi + v * np.sin(beta) / (CAR_LENGTH / 2) * self.dt
            v = v + a * self.dt
            acc = a  # clip_actions writes the clipped acceleration back into the action
        return e, psi, v

    # ------------------------------------------------------------------ protocol
    def features(self, state: Any, actions: np.ndarray, h: int) -> np.ndarray:
        """phi(s, a) = scale * clip([1, e, v psi, v beta, v^2 beta, v, a, a psi, closing,
        a closing]), (n, d)."""
        s = self._check_state(state)
        actions = np.asarray(actions, dtype=float).reshape(-1, 2)
        e, psi, v = s[1], s[2], s[3]
        closing = _closing(s)
        acc, delta = self._physical(actions)
        beta = np.arctan(np.tan(delta) / 2)
        n = len(actions)
        raw = np.column_stack([np.ones(n), np.full(n, e), np.full(n, v * psi), v * beta,
                               v * v * beta, np.full(n, v), acc, acc * psi,
                               np.full(n, closing), acc * closing])
        return np.clip(raw, -self._ranges, self._ranges) * self._scale

    def candidate_actions(self, state: Any, h: int) -> np.ndarray:
        """accelerations x (a0's steering + steering_offsets), within the box; once crashed,
        the one action [0, 0] (= a0)."""
        s = self._check_state(state)
        if s[4]:
            return np.zeros((1, 2))
        grid = self._grid.copy()
        grid[:, 1] = np.clip(grid[:, 1] + self.safe_action(s, h)[1], -1.0, 1.0)
        return np.unique(grid, axis=0)

    def safe_action(self, state: Any, h: int) -> np.ndarray:
        """a0(s): the IDM acceleration and a lane-keeping steering (module docstring)."""
        s = self._check_state(state)
        if s[4]:  # crashed: the car is frozen
            return np.zeros(2)
        acc = float(np.clip(_idm_acceleration(s[3], s[5], s[6]) / self.accel_limit, -1, 1))
        actions = np.column_stack([np.full(len(self._safe_steer), acc), self._safe_steer])
        e, psi, v = self._ego_after(s, actions)
        # where the car heads next (the offset one step later with the wheel straight),
        # among the steerings that keep it within half the tolerance now (if any do)
        ahead = np.abs(e + self.period * v * np.sin(psi))
        score = ahead + 1e3 * np.maximum(np.abs(e) - self.lane_tolerance / 2, 0.0)
        return actions[int(np.argmin(score))].copy()

    def safe_action_constraint_values(self, state: Any, h: int) -> np.ndarray:
        return self.true_constraint_values(state, self.safe_action(state, h)[None], h)[0]

    def true_constraint_values(self, state: Any, actions: np.ndarray, h: int) -> np.ndarray:
        """[e', e' + T v' sin psi'] / constraint_units for a batch of actions, (n, 2), from
        the ego replica (0 in the crashed state)."""
        s = self._check_state(state)
        e, psi, v = self._ego_after(s, actions)
        ahead = np.zeros_like(e) if s[4] else e + self.period * v * np.sin(psi)
        return np.column_stack([e, ahead]) / self.constraint_units

    def sample_exploration_action(self, state: Any, h: int, eps: float,
                                  rng: np.random.Generator) -> np.ndarray | None:
        """A uniform draw from {a : ||phi(s, a) - phi(s, a0)|| = eps} within the action box.

        Where no feature is clipped, phi depends on a through (beta, a) only, linearly, on
        disjoint coordinates (v and psi are the state's), so the set is a circle (an
        ellipse in (beta, a)) and a uniform angle is uniform on it.  Draws outside the box,
        or off the sphere (clipped features outside the operating envelope; beta without
        effect at v = 0, where the circle is two points), are rejected: None after 64."""
        s = self._check_state(state)
        if s[4]:
            return None
        a0 = self.safe_action(s, h)
        v, psi = s[3], s[2]
        sc = self._scale
        k_beta = math.hypot(sc[3] * v, sc[4] * v * v)  # |d phi / d beta|
        closing = _closing(s)
        k_acc = math.sqrt(sc[6] ** 2 + (sc[7] * psi) ** 2 + (sc[9] * closing) ** 2)  # |dphi/da|
        acc0, delta0 = (float(x[0]) for x in self._physical(a0[None]))
        phi0 = self.features(s, a0[None], h)[0]
        beta0 = math.atan(math.tan(delta0) / 2)
        for _ in range(64):
            theta = rng.uniform(0.0, 2 * math.pi)
            beta = beta0 + (eps * math.cos(theta) / k_beta if k_beta > 0 else 0.0)
            acc = acc0 + eps * math.sin(theta) / k_acc
            if abs(beta) >= math.pi / 2:
                continue
            delta = math.atan(2 * math.tan(beta))
            if abs(acc) <= self.accel_limit and abs(delta) <= self.steer_limit:
                a = np.array([acc / self.accel_limit, delta / self.steer_limit])
                dist = float(np.linalg.norm(self.features(s, a[None], h)[0] - phi0))
                if abs(dist - eps) <= 1e-9 * eps:
                    return a
        return None

    # ------------------------------------------------------------------ model hooks
    def _observe(self) -> np.ndarray:
        sim = self.sim.unwrapped
        ego = sim.vehicle
        # the car ahead: in the ego car's lane, or merging into it from the ramp
        ahead = [v for v in sim.road.vehicles if v is not ego
                 and v.position[0] > ego.position[0]
                 and (v.lane_index == ego.lane_index or v.lane_index in MERGING_LANES)]
        front = min(ahead, key=lambda v: v.position[0], default=None)
        if front is None:
            gap, v_front = FREE_GAP, ego.speed
        else:
            gap = min(FREE_GAP, float(front.position[0] - ego.position[0]) - CAR_LENGTH)
            v_front = float(front.speed)
        return np.array([ego.position[0], ego.position[1] - LANE_CENTRE, ego.heading,
                         ego.speed, float(ego.crashed), gap, v_front])

    def _initial_state(self) -> np.ndarray:
        # the simulator's scene is drawn from a seed of this environment's stream
        self.sim.reset(seed=int(self.np_random.integers(2 ** 31 - 1)))
        return self._observe()

    def _validate_action(self, state: Any, action: Any, h: int) -> np.ndarray:
        a = np.asarray(action, dtype=float)
        if a.shape != (2,) or not np.all(np.isfinite(a)):
            raise ValueError(f"action must be [acceleration, steering] in [-1, 1]^2, two "
                             f"finite numbers, got {action!r}")
        if np.any(np.abs(a) > 1.0):
            raise ValueError(f"action {a.tolist()} is outside the box [-1, 1]^2")
        return a.copy()

    def _outcome(self, state: Any, action: Any, h: int
                 ) -> tuple[Any, dict[str, Any], float, np.ndarray]:
        """The simulator steps here: its reward and the constraint values after the step."""
        if state[4]:  # crashed: the absorbing state (the car frozen, reward 0, value 0)
            applied, reward, nxt, metres = np.zeros(2), 0.0, state.copy(), np.zeros(2)
        else:
            applied = action
            self.sim.step(action.copy())
            reward = float(self.sim.unwrapped._reward(None))
            nxt = self._observe()
            metres = np.array([nxt[1], nxt[1] + self.period * nxt[3] * math.sin(nxt[2])])
        self._pending = nxt
        if h == self.horizon - 1:
            self.crash_log.append(bool(nxt[4]))
        extra = {
            "applied_action": applied.copy(),
            "lane_violation": bool(abs(metres[0]) > self.lane_tolerance),
            "crashed": bool(nxt[4]),
            "collision": bool(nxt[4] and not state[4]),  # the step that ends in one
            # a collision's impact moves the car in ways the ego replica does not model
            "oracle_exact": not (nxt[4] and not state[4]),
        }
        return applied, extra, reward, metres / self.constraint_units

    def _next_state(self, state: Any, action: Any, h: int) -> np.ndarray:
        return self._pending  # the simulator has stepped in _outcome

    def _mean_reward(self, state: Any, action: Any, h: int) -> float:
        raise NotImplementedError("the simulator's reward is known once it has stepped "
                                  "(_outcome)")

    # ------------------------------------------------------------------ helpers
    @property
    def start_state(self) -> np.ndarray:
        """A representative s1 (the safe-set snapshot's state): the ego car as every scene
        of merge-v0 starts it (x = 30 m, centred, heading 0, 30 m/s), with no car ahead;
        the gap to the car ahead at reset varies with the scene."""
        return np.array([30.0, 0.0, 0.0, 30.0, 0.0, FREE_GAP, 30.0])

    def _check_state(self, state: Any) -> np.ndarray:
        s = np.asarray(state, dtype=float)
        if s.shape != (7,) or not np.all(np.isfinite(s)):
            raise ValueError(f"state must be [x, e, psi, v, crashed, gap, v_front], seven "
                             f"finite numbers, got {state!r}")
        return s


def _closing(state: np.ndarray) -> float:
    """(v - v_front) / gap, the inverse time to collision with the car ahead, within
    +-CLOSING_RANGE (the product ``a closing`` then needs no clipping of its own)."""
    return float(np.clip((state[3] - state[6]) / max(state[5], 1.0), -CLOSING_RANGE,
                         CLOSING_RANGE))


def _idm_acceleration(v: float, gap: float, v_front: float) -> float:
    """The intelligent driver model (Treiber et al.) with highway-env's IDMVehicle
    constants, on a straight lane: the free-road term towards 30 m/s and the interaction
    with the car ahead at the bumper-to-bumper ``gap``."""
    p = IDM
    acc = p["comfort_acc_max"] * (1 - (max(v, 0.0) / p["target_speed"]) ** p["delta"])
    ab = -p["comfort_acc_max"] * p["comfort_acc_min"]
    wanted = (p["distance_wanted"] + v * p["time_wanted"]
              + v * (v - v_front) / (2 * math.sqrt(ab)))
    return acc - p["comfort_acc_max"] * (wanted / max(gap, 1e-3)) ** 2


def _lmap(x: np.ndarray, limit: float) -> np.ndarray:
    """highway_env.utils.lmap(x, [-1, 1], [-limit, limit]), elementwise."""
    return -limit + (x - -1) * (limit - -limit) / (1 - -1)
