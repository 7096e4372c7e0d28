"""Why a configuration learns or does not: the optimism bonuses and the price of the safe set.

* :func:`optimism_profile` measures, for an agent at its current parameters, the two
  bonuses of line 12 of Algorithm 1 at s1 against the reward scale (rewards lie in [0, 1],
  so V* <= H): the Q bonus b = beta_1 ||phi||_{(Lambda^Q_h)^-1} and the safety bonus
  g = nu beta_2 ||x||_{(Lambda^gamma_h)^-1} H, and how often the backward induction clips
  V^k_{h+1} = min(max_a Q, H) at H over the stored next states.  A V clipped at H carries
  no information about the data: the agent explores every such direction.
* :func:`regret_decomposition` splits the regret of the greedy policy pi_k at checkpoints
  of a run, exactly, on environments that offer ``restricted_optimal_value``:

      V* - V^{pi_k}  =  [V* - V*_{A^k}]  +  [V*_{A^k} - V^{pi_k}]
                        price of the       cost of learning Q
                        safe set

  where V*_{A^k} is the best value of a policy that plays, at every state, a0 or a truly
  safe action of the current estimated safe sets A^k_h(s).  The first term shrinks only as
  the safe set grows (data near the lane boundary); the second is what optimism must
  remove.  A regret plateau with a price near 0 is a policy Q cannot leave; a plateau
  equal to the price is the safe set's conservatism.  With safe-set expansion, the cost
  of learning Q splits once more, into V*_{A^k} - V^{Q-greedy} (line 13 without the
  expansion, over the same Q^k and sets: what the regression leaves) and
  V^{Q-greedy} - V^{pi_k}, what the expansion's choices and D^eps(s) steps cost.

``python -m safelsvi.studies.diagnostics --out DIR`` writes both for the paper's
configurations (``DIR/learning.md`` and ``DIR/decomposition.png``); with ``--family
linear``, for the *tuning* instances of :mod:`~safelsvi.studies.linear_benchmark`
(instance seed 101, d in {6, 10}, H = 3; never the evaluation instances) under the
practical preset and under the second exploration study's pick (nu_scale = 0.1), with
K' = 100 (``DIR/learning_linear.md``, ``DIR/decomposition_linear.png``); with
``--family evaluation``, at the tail of the run (episodes 4500, 4750 and 4999 of 5000, the
window of the benchmark's tail) on every *evaluation* instance of the whole split, under
the ``practical``, ``linear`` and ``linear-expansion`` presets (the last the default on a
linear MDP; ``--preset`` chooses among them) (``DIR/learning_evaluation.md`` and
``DIR/decomposition_evaluation.json``): what limits each tail, measured where the
benchmark's frontier was measured.  Each (case, seed) is kept in ``DIR/decomposition_runs/``
as it ends, so a cut-off run resumes where it stopped; rows of presets not asked for are
kept from the earlier ``decomposition_evaluation.json``.  A measurement, not a selection:
nothing is chosen from it.

:func:`information_floor` bounds the price of the safe set from below, with no run: the
price V* - V*_{P_K} of the largest sets P_K that any data of K episodes could let the
safe-set test admit.  Line 11 admits a at (s, h) only if beta_2 ||x||_{(Lambda^gamma_h)^-1}
<= tau - tau0(s) - <x, gamma*_h>, the slack of x = phi(s, a) - phi(s, a0).  Each episode
adds one row y to Lambda^gamma_h, and y is a phase-1 draw (norm <= eps), a0 (y = 0) or an
admitted candidate, so Lambda^gamma_h = lambda I + K M with M a mixture of such rows;
||x||^2_{Lambda^-1} is bounded below by Cauchy-Schwarz and by the best such design
(:func:`design_lower_bound`, Frank-Wolfe with its duality gap).  P_K is the fixed point of
that test grown from the eps-sphere.  The radius is beta_2 at its smallest, less the ridge
bias and 3 sigma of noise (:func:`floor_inputs`).  With ``--family floor``
(``DIR/information_floor.md``, ``DIR/information_floor.json``) it is computed on every
evaluation instance at K = 1000, 5000 and 10^4 and set beside the price measured by
``--family evaluation`` in the same directory: a price at the floor is beta_2's (no
exploration rule that keeps the safe set removes it); a price above it is not.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import warnings
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

import numpy as np

from safelsvi.agents import make_agent, spawn_streams
from safelsvi.analysis.style import new_figure
from safelsvi.envs import make
from safelsvi.running.backends import init_worker
from safelsvi.studies import linear_benchmark as lb
from safelsvi.studies.paper import CONFIGURATIONS, PHASE2_EPISODES

__all__ = ["design_lower_bound", "information_floor", "optimism_profile", "possible_sets",
           "regret_decomposition"]


def optimism_profile(agent: Any) -> dict[str, Any]:
    """Bonus magnitudes at s1 and the fraction of stored next states where V is clipped at H.

    Call after the agent has planned (phase 2).  Returns medians over the candidates at s1
    in A^k_1(s1) (a0 included) and, per step h < H - 1, the clipped fraction.
    """
    p = agent.problem
    s1 = p.start_state if hasattr(p, "start_state") else None
    out: dict[str, Any] = {"beta_1": agent.beta_1, "nu": agent.nu, "H": agent.H}
    if s1 is not None:
        bonuses = agent.bonus_profile(s1, 0)
        adm = bonuses["admissible"]
        out.update(q_bonus_median=float(np.median(bonuses["q_bonus"][adm])),
                   safety_bonus_median=float(np.median(bonuses["safety_bonus"][adm])),
                   safe_set_size_s1=int(adm[1:].sum()))
    out["clipped_fraction"] = agent.clipped_fraction()
    return out


def regret_decomposition(env: Any, algorithm: str, episodes: int, checkpoints: Sequence[int],
                         seed: int = 0, **hyperparameters: Any) -> dict[str, np.ndarray]:
    """The exact split of the greedy policy's regret at ``checkpoints`` (0-based episodes,
    before the episode is played) into the price of the safe set and the cost of learning Q,
    and of the latter, ``cost_of_expansion``: V^{Q-greedy} - V^{pi_k}, with the Q-greedy
    policy of line 13 over the same sets and Q (``q_greedy_policy``; 0 without expansion),
    so that cost_of_learning - cost_of_expansion = V*_{A^k} - V^{Q-greedy} (>= 0 while
    A^k holds only truly safe actions) is what the regression of Q leaves inside the safe
    sets; of that, ``cost_of_bonuses``: V^{estimate-greedy} - V^{Q-greedy}, with the
    greedy policy of the point estimate <phi, w^k_h> (``estimate_greedy_policy``: line 13
    without the step's bonuses b and g), what the bonuses cost at that step, and of that,
    ``cost_of_safety_bonus``: the same with b kept and g alone left out.  The rest,
    V*_{A^k} - V^{estimate-greedy} (>= 0 likewise), is the estimate's own error.

    Also records :func:`optimism_profile`'s clipped fraction (mean over h) and bonuses.
    """
    env = make(env) if isinstance(env, str) else env
    problem = env.unwrapped if hasattr(env, "unwrapped") else env
    if not hasattr(problem, "restricted_optimal_value"):
        raise ValueError(f"{type(problem).__name__} has no restricted_optimal_value: the "
                         f"decomposition needs an exact environment that offers it")
    env_seed, rng = spawn_streams(np.random.SeedSequence(seed))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        agent = make_agent(env, algorithm, episodes=episodes, rng=rng, **hyperparameters)
    env.reset(seed=env_seed)
    v_star = float(problem.optimal_value())
    wanted = sorted({int(c) for c in checkpoints if 0 <= int(c) < episodes})
    rows: dict[str, list[float]] = {k: [] for k in (
        "episode", "regret", "price_of_safe_set", "cost_of_learning", "cost_of_expansion",
        "cost_of_bonuses", "cost_of_safety_bonus", "clipped_fraction", "q_bonus_median",
        "safety_bonus_median")}
    # the Q-greedy policy of line 13 (no expansion) and the point estimate's, where the
    # agent has them (finite states)
    tabular = getattr(agent, "_n_states", None) is not None
    q_greedy = getattr(agent, "q_greedy_policy", None) if tabular else None
    estimate_greedy = getattr(agent, "estimate_greedy_policy", None) if tabular else None
    for k in range(episodes):
        if k in wanted and k >= agent.k_prime:
            agent.plan_if_due()  # pi_k as episode k plays it (its schedule's plan)
            v_pi = float(problem.policy_value(agent.greedy_policy()))
            v_safe = float(problem.restricted_optimal_value(agent.estimated_safe_set))
            v_greedy = float(problem.policy_value(q_greedy())) if q_greedy else v_pi
            v_estimate = (float(problem.policy_value(estimate_greedy())) if estimate_greedy
                          else v_greedy)
            v_no_g = (float(problem.policy_value(estimate_greedy(q_bonus=True)))
                      if estimate_greedy else v_greedy)
            prof = optimism_profile(agent)
            rows["episode"].append(k)
            rows["regret"].append(v_star - v_pi)
            rows["price_of_safe_set"].append(v_star - v_safe)
            rows["cost_of_learning"].append(v_safe - v_pi)
            # of which the expansion's part, V^{Q-greedy} - V^{pi_k} (0 without expansion)
            rows["cost_of_expansion"].append(v_greedy - v_pi)
            # ... and the step bonuses' part, V^{estimate-greedy} - V^{Q-greedy}
            rows["cost_of_bonuses"].append(v_estimate - v_greedy)
            # ... of which the safety bonus g's, V^{estimate + b greedy} - V^{Q-greedy}
            rows["cost_of_safety_bonus"].append(v_no_g - v_greedy)
            finite = [c for c in prof["clipped_fraction"] if math.isfinite(c)]
            rows["clipped_fraction"].append(float(np.mean(finite)) if finite else math.nan)
            rows["q_bonus_median"].append(prof.get("q_bonus_median", math.nan))
            rows["safety_bonus_median"].append(prof.get("safety_bonus_median", math.nan))
        agent.run_episode(env)
    return {k: np.asarray(v, dtype=float) for k, v in rows.items()}


def design_lower_bound(targets: np.ndarray, rows: np.ndarray, radius: float, lam: float,
                       episodes: int, iterations: int = 200,
                       threshold: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Bounds on min over designs of ||x||^2_{(lambda I + K M)^-1}, per target x.

    M is any mixture of the rows y y^T (``rows``, (m, d)) and of the phase-1 sphere, whose
    matrices y y^T with ||y|| = ``radius`` have as hull the S >= 0 with tr S = radius^2:
    every Lambda^gamma_h that K episodes of such rows can build is lambda I + K M.  The
    objective is convex in M, so Frank-Wolfe (the linear step picks the row, or the sphere
    direction, of largest <y, u>^2 with u = (lambda I + K M)^-1 x) gives at every iterate
    a value f >= the minimum and a certified lower bound f - gap <= it, gap = K (max_y
    <y, u>^2 - u^T M u).  Returns (lower, upper), shape (n,).  With ``threshold``, a
    target stops once decided: its upper bound at or under the threshold, or its lower
    bound above it.
    """
    c = np.asarray(targets, dtype=float)
    y = np.asarray(rows, dtype=float).reshape(-1, c.shape[1])
    n, d = c.shape
    lower, upper = np.zeros(n), np.full(n, np.inf)
    active = np.ones(n, dtype=bool)
    m = np.zeros((n, d, d))
    eye = np.eye(d)
    for t in range(iterations):
        idx = np.flatnonzero(active)
        if not idx.size:
            break
        ci, mi = c[idx], m[idx]
        u = np.linalg.solve(lam * eye + episodes * mi, ci[..., None])[..., 0]
        f = np.einsum("nd,nd->n", ci, u)
        sphere = radius**2 * np.einsum("nd,nd->n", u, u)
        gain, vertex = sphere, None
        if len(y):
            proj = (u @ y.T) ** 2
            j = np.argmax(proj, axis=1)
            row_gain = proj[np.arange(idx.size), j]
            vertex = row_gain > sphere
            gain = np.maximum(sphere, row_gain)
        gap = episodes * (gain - np.einsum("nd,nde,ne->n", u, mi, u))
        upper[idx] = np.minimum(upper[idx], f)
        lower[idx] = np.maximum(lower[idx], f - gap)
        if threshold is not None:
            active[idx] = (upper[idx] > threshold[idx]) & (lower[idx] <= threshold[idx])
        unit = u / np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-300)
        v = radius**2 * unit[:, :, None] * unit[:, None, :]
        if vertex is not None and vertex.any():
            yj = y[j[vertex]]
            v[vertex] = yj[:, :, None] * yj[:, None, :]
        step = 2.0 / (t + 2.0)
        m[idx] = (1.0 - step) * mi + step * v
    return np.maximum(lower, 0.0), upper


def possible_sets(x: np.ndarray, slack: np.ndarray, beta_2: float, lam: float,
                  radius: float, episodes: int, rows_from: np.ndarray | None = None,
                  design_iterations: int = 200) -> np.ndarray:
    """Which differences x (rows, every state's candidates at one step h) data of
    ``episodes`` episodes could let the safe-set test admit, if gamma^k_h were exact.

    Admission of x needs beta_2^2 ||x||^2_{Lambda^-1} <= slack^2 (line 11 with the exact
    estimate).  Lambda^gamma_h = lambda I + the rows of at most K episodes, and each row y
    is a phase-1 draw (||y|| <= ``radius``), a0 (y = 0) or a candidate admitted before.
    Two bounds on ||x||^2_{Lambda^-1} from below, both necessary for admission: by
    Cauchy-Schwarz ||x||^4 / (lambda ||x||^2 + K max_y <x, y>^2), and the best design of
    K such rows (:func:`design_lower_bound`, ``design_iterations`` > 0).  Grown from the
    sphere alone to its fixed point, the set holds every candidate that can be admitted
    within K episodes: before the first one outside it, every row was inside it.
    ``radius`` is eps for NCS-LSVI and 0 without a phase 1; ``slack`` <= 0 (truly unsafe,
    or on the boundary) is never possible.  ``rows_from`` (default: all) marks the
    candidates that can be played at this step, the only ones whose rows enter
    Lambda^gamma_h (a state no policy reaches at h adds none).
    """
    x = np.asarray(x, dtype=float)
    slack = np.asarray(slack, dtype=float)
    nx2 = np.einsum("nd,nd->n", x, x)
    safe = slack > 0.0
    room = np.where(safe, slack, 0.0) ** 2 / beta_2**2  # ||x||^2_{Lambda^-1} must reach it
    need = np.where(safe, nx2**2 / np.where(safe, room, 1.0) - lam * nx2, np.inf)
    overlap = (x @ x.T) ** 2  # <x, y>^2 for y another candidate's row
    playable = (np.ones(len(x), dtype=bool) if rows_from is None
                else np.asarray(rows_from, dtype=bool))
    possible = np.zeros(len(x), dtype=bool)
    while True:
        rows = possible & playable
        m = radius**2 * nx2
        if rows.any():
            m = np.maximum(m, overlap[:, rows].max(axis=1))
        new = ~possible & (episodes * m >= need)
        if new.any() and design_iterations > 0:
            idx = np.flatnonzero(new)
            lower, _ = design_lower_bound(x[idx], x[rows], radius, lam, episodes,
                                          design_iterations, threshold=room[idx])
            new[idx] = lower <= room[idx]
        if not new.any():
            return possible
        possible = possible | new


def information_floor(env: Any, episodes: Sequence[int], *, beta_2: float, lam: float,
                      radius: float) -> dict[str, Any]:
    """The price of the safe set no run of K episodes can go below, if gamma* were
    estimated exactly: V* - V*_{P_K} for each K of ``episodes`` (:func:`possible_sets` at
    every step, over every state's candidates).

    ``beta_2`` is the smallest radius the run uses (the log-determinant form grows with
    the data; an agent's ``resolved_config()["beta_2_initial"]``), ``lam`` its lambda and
    ``radius`` its phase-1 radius (eps, or 0 without a phase 1).  The bound leaves out
    the estimate's error: an estimate whose error lowers the predicted cost can admit a
    candidate earlier, so a measured price a little under the floor is possible.
    """
    env = make(env) if isinstance(env, str) else env
    p = env.unwrapped if hasattr(env, "unwrapped") else env
    for need in ("n_states", "candidate_actions", "true_constraint_values",
                 "restricted_optimal_value"):
        if not hasattr(p, need):
            raise ValueError(f"{type(p).__name__} has no {need}: the information floor "
                             f"needs a finite exact environment")
    states, horizon = range(int(p.n_states)), int(p.horizon)
    # rows of Lambda^gamma_h come only from states reachable at step h (any actions)
    reach = [np.zeros(len(states), dtype=bool) for _ in range(horizon)]
    reach[0][int(getattr(p, "start_state", 0))] = True
    if hasattr(p, "transition_probabilities"):
        for h in range(1, horizon):
            for s in np.flatnonzero(reach[h - 1]):
                acts = np.vstack([p.candidate_actions(s, h - 1),
                                  p.safe_action(s, h - 1)[None, :]])
                reach[h] |= np.any(p.transition_probabilities(s, acts, h - 1) > 0, axis=0)
    else:
        for h in range(1, horizon):
            reach[h][:] = True
    rows: list[tuple[np.ndarray, np.ndarray, list[int], np.ndarray]] = []
    for h in range(horizon):
        bounds = np.array([c.bounds(h) for c in p.constraints], dtype=float)  # (m, 2)
        relative = np.array([c.relative for c in p.constraints])
        xs, slacks, sizes = [], [], []
        for s in states:
            cands, a0 = p.candidate_actions(s, h), p.safe_action(s, h)[None, :]
            xs.append(p.features(s, cands, h) - p.features(s, a0, h))
            c = p.true_constraint_values(s, cands, h)  # (n, m)
            c = np.where(relative, c - p.true_constraint_values(s, a0, h), c)
            slacks.append(np.min(np.minimum(bounds[:, 1] - c, c - bounds[:, 0]), axis=1))
            sizes.append(len(cands))
        rows.append((np.concatenate(xs), np.concatenate(slacks), sizes,
                     np.repeat(reach[h], sizes)))
    v_star = float(p.optimal_value())
    floors, sizes_out = [], []
    for k in episodes:
        masks: dict[tuple[int, int], np.ndarray] = {}
        total = 0
        for h, (x, slack, sizes, playable) in enumerate(rows):
            ok = possible_sets(x, slack, beta_2, lam, radius, int(k), playable)
            total += int(ok.sum())
            for s, part in zip(states, np.split(ok, np.cumsum(sizes)[:-1]), strict=True):
                masks[s, h] = part
        v = float(p.restricted_optimal_value(lambda s, h, _c, m=masks: m[s, h]))
        floors.append(v_star - v)
        sizes_out.append(total)
    return {"episodes": [int(k) for k in episodes], "v_star": v_star,
            "floor": [float(f) for f in floors], "possible": sizes_out,
            "candidates": int(sum(sum(r[2]) for r in rows))}


#: the estimate's noise allowed for, in units of sigma ||x||_{Lambda^-1} (per check)
NOISE_ALLOWANCE = 3.0


def floor_inputs(env: Any, algorithm: str, episodes: int, **hyperparameters: Any
                 ) -> dict[str, float]:
    """The radius, lambda and phase-1 radius of a run, as :func:`information_floor` takes
    them (the agent resolved at s1, nothing played).

    ``beta_2`` is the run's radius at its start (its smallest: the log-determinant form
    grows with the data).  ``beta_2_effective`` takes off what the estimate's error can
    give back: the ridge bias, |<x, lambda Lambda^-1 gamma*>| <= sqrt(lambda) ||gamma*||
    ||x||_{Lambda^-1} (||gamma*|| in the difference space, the constraints' declared
    ``gamma_norm``; exact when there is no cost noise), and ``NOISE_ALLOWANCE`` sigma
    ||x||_{Lambda^-1} of noise.  The ridge estimate shrinks <x, gamma^k_h> toward 0, so it
    admits a costly candidate earlier than the exact estimate would: the floor is taken
    at ``beta_2_effective``.
    """
    env = make(env) if isinstance(env, str) else env
    p = env.unwrapped if hasattr(env, "unwrapped") else env
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        agent = make_agent(env, algorithm, episodes=episodes, rng=np.random.default_rng(0),
                           **hyperparameters)
        env.reset(seed=0)
        agent.greedy_policy()  # resolves the radii at s1
    cfg = agent.resolved_config()
    phase_one = cfg.get("k_prime") not in (0, None)
    lam, beta_2, sigma = float(cfg["lam"]), float(cfg["beta_2_initial"]), float(cfg["sigma"])
    declared = [c.gamma_norm for c in p.constraints]
    gamma_norm = (max(max(np.atleast_1d(g)) for g in declared)
                  if all(g is not None for g in declared) else float(cfg["gamma_norm_bound"]))
    bias = math.sqrt(lam) * gamma_norm
    return {"beta_2": beta_2, "lam": lam,
            "radius": float(cfg["epsilon"]) if phase_one else 0.0,
            "beta_2_effective": max(beta_2 - bias - NOISE_ALLOWANCE * sigma, 0.0),
            "bias": bias, "sigma": sigma}


# ----------------------------------------------------------------------------- the page
def _cases() -> list[tuple[str, str, str, dict[str, Any], int]]:
    out = []
    for family in ("practical", "theory"):
        radii = {**CONFIGURATIONS[family], "update_schedule": "doubling"}
        out.append((f"NCS-LSVI K'=300, {family}", "Merge-v0", "ncs-lsvi",
                    {**radii, "k_prime": 300}, 300 + PHASE2_EPISODES))
        out.append((f"SLUCB-QVI Merge-v0, {family}", "Merge-v0", "slucb-qvi", radii,
                    PHASE2_EPISODES))
        out.append((f"SLUCB-QVI MergeStarConvex-v0, {family}", "MergeStarConvex-v0",
                    "slucb-qvi", radii, PHASE2_EPISODES))
    return out


#: the second exploration study's pick on the tuning instances
#: (benchmarks/results/exploration_tuning_nu/study.md)
LINEAR_PICK = {"beta_1_scale": 1e-4, "nu_scale": 0.1}
LINEAR_EPISODES = 5000


def _linear_cases() -> list[tuple[str, Any, str, dict[str, Any], int]]:
    out = []
    for inst in lb.instances("tuning", quick=True):
        for algorithm, base in lb._algorithms(inst.geometry):
            # the practical preset set (LinearMDP-v0's default is the linear preset)
            for label, extra in (("practical", {"preset": "practical"}),
                                 ("nu_scale=0.1", {"preset": "practical", **LINEAR_PICK})):
                out.append((f"{algorithm} {inst.geometry} d={inst.d}, {label}",
                            ("LinearMDP-v0", inst.env_kwargs), algorithm,
                            {**base, **extra}, LINEAR_EPISODES))
    return out


#: the tail window of the benchmark (the last 10% of 5000 episodes), where the split is read
EVALUATION_EPISODES = 5000
EVALUATION_CHECKPOINTS = (4500, 4750, 4999)
#: ``--family evaluation``'s presets: ``practical``, ``linear`` (the default on a linear MDP
#: until the twelfth exploration study) and ``linear-expansion`` (the default since)
EVALUATION_PRESETS = ("practical", "linear", "linear-expansion")
#: where ``--family evaluation`` keeps one file per (case, seed) as it goes, in DIR
EVALUATION_STORE = "decomposition_runs"
#: the fields of a stored row; a row of another format is not read back but run anew
#: (2: with cost_of_expansion; 4: with cost_of_bonuses and cost_of_safety_bonus)
EVALUATION_ROW_FORMAT = 4


def _evaluation_cases(presets: Sequence[str] = EVALUATION_PRESETS
                      ) -> list[tuple[str, dict[str, Any], str, str, dict[str, Any]]]:
    """(instance label, env kwargs, algorithm, preset, hyperparameters) over the whole
    evaluation split, for each preset (the benchmark's algorithms, K' and schedule)."""
    out = []
    for preset in presets:
        for inst in lb.instances("evaluation"):
            for algorithm, base in lb._algorithms(inst.geometry):
                out.append((inst.name, inst.env_kwargs, algorithm, preset,
                            {**base, "preset": preset}))
    return out


def _evaluation_run(task: tuple[Any, ...]) -> dict[str, Any]:
    """One (case, seed, episodes, checkpoints): the decomposition at the checkpoints, as
    plain numbers."""
    (label, kwargs, algorithm, preset, hyper), seed, episodes, checkpoints = task
    env = make("LinearMDP-v0", **kwargs)
    r = regret_decomposition(env, algorithm, episodes, checkpoints, seed=seed, **hyper)
    return {"instance": label, "algorithm": algorithm, "preset": preset, "seed": seed,
            "episodes": episodes, "v_star": float(env.unwrapped.optimal_value()),
            **{k: [float(x) for x in r[k]] for k in ("episode", "regret",
                                                      "price_of_safe_set",
                                                      "cost_of_learning",
                                                      "cost_of_expansion",
                                                      "cost_of_bonuses",
                                                      "cost_of_safety_bonus")}}


def _task_path(store: Path, task: tuple[Any, ...]) -> Path:
    """The file of one task in ``store``: readable, and keyed by a hash of the whole task
    (case, hyperparameters, seed, episodes, checkpoints), so a changed task is run anew."""
    (label, _, algorithm, preset, _), seed, episodes, _ = task
    key = hashlib.sha256(json.dumps([EVALUATION_ROW_FORMAT, task], sort_keys=True,
                                    default=str).encode()).hexdigest()
    slug = "_".join(f"{preset} {label} {algorithm} seed{seed} K{episodes}".replace("=", "")
                    .split())
    return store / f"{slug}_{key[:10]}.json"


def _store_row(path: Path, row: dict[str, Any]) -> None:
    """Write one row atomically (a cut-off write leaves no half file behind)."""
    part = path.with_suffix(".part")
    part.write_text(json.dumps(row) + "\n")
    part.replace(path)


def evaluation_decomposition(seeds: int = 2, workers: int = 2,
                             cases: Sequence[tuple[Any, ...]] | None = None,
                             presets: Sequence[str] = EVALUATION_PRESETS,
                             episodes: int = EVALUATION_EPISODES,
                             checkpoints: Sequence[int] = EVALUATION_CHECKPOINTS,
                             store: Path | None = None) -> list[dict[str, Any]]:
    """:func:`regret_decomposition` at the tail of every evaluation instance under each of
    ``presets`` (or of ``cases``), seeds 9000, 9001, ... (apart from tuning and evaluation
    seeds), on ``workers`` processes; one row per (case, seed), in task order.

    With ``store`` (a directory), each row is written there as soon as its task ends and a
    task whose row is already there is read, not run: a cut-off run resumes and loses only
    the tasks in flight."""
    cases = _evaluation_cases(presets) if cases is None else cases
    tasks = [(case, 9000 + s, episodes, tuple(checkpoints)) for case in cases
             for s in range(seeds)]
    rows: list[dict[str, Any] | None] = [None] * len(tasks)
    paths: list[Path | None] = [None] * len(tasks)
    if store is not None:
        store.mkdir(parents=True, exist_ok=True)
        for i, task in enumerate(tasks):
            paths[i] = path = _task_path(store, task)
            if path.exists():
                rows[i] = json.loads(path.read_text())
    todo = [i for i, row in enumerate(rows) if row is None]

    def keep(i: int, row: dict[str, Any]) -> None:
        rows[i] = row
        if paths[i] is not None:
            _store_row(paths[i], row)

    if workers <= 1:
        for i in todo:
            keep(i, _evaluation_run(tasks[i]))
    elif todo:
        # the local backend's initializer: one thread per worker, exit with the driver
        with ProcessPoolExecutor(workers, initializer=init_worker) as pool:
            futures = {pool.submit(_evaluation_run, tasks[i]): i for i in todo}
            for future in as_completed(futures):
                keep(futures[future], future.result())
    return [row for row in rows if row is not None]


def _evaluation_page(rows: list[dict[str, Any]], command: str) -> list[str]:
    """The tail split per instance and its means per (geometry, algorithm, d), in % of V*."""
    presets = list(dict.fromkeys(r["preset"] for r in rows))
    cases: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    for r in rows:
        cases.setdefault((r["preset"], r["instance"], r["algorithm"]), []).append(r)

    def share(rs: list[dict[str, Any]], key: str) -> float:
        # rows measured before a share was: the expansion's is 0, as it is without
        # expansion; the step bonuses' is not known (nan, shown as a dash)
        if key in ("cost_of_bonuses", "cost_of_safety_bonus") and any(key not in r
                                                                       for r in rs):
            return math.nan
        return 100.0 * float(np.mean([np.mean(r.get(key, 0.0)) / r["v_star"] for r in rs]))

    def cell(value: float) -> str:
        return "—" if math.isnan(value) else f"{value:.2f}"

    lines = ["# What limits the tails on the evaluation split", "",
             f"`{command}`", "",
             "The exact split of the greedy policy's regret V* - V^{pi_k} into the price of "
             "the safe set (V* - V*_{A^k}) and the cost of learning Q (V*_{A^k} - V^{pi_k}), "
             f"at episodes {', '.join(str(int(e)) for e in rows[0]['episode'])} of "
             f"{rows[0]['episodes']} (the benchmark's tail window), averaged over them and "
             "over the seeds 9000+ (apart from tuning and evaluation seeds), in % of V*. "
             "Every evaluation instance; the benchmark's algorithms, K' and schedule; the "
             f"presets {', '.join(f'`{p}`' for p in presets)}. A measurement: nothing is "
             "selected from it.", ""]
    lines += ["Of the cost of learning Q, the expansion's part is V^{Q-greedy} - V^{pi_k}: "
              "pi_k is the policy the episode plays, the Q-greedy policy is line 13 without "
              "expansion (argmax of the same Q^k over the same A^k ∪ {a0}); it is 0 for a "
              "preset without expansion. The rest, V*_{A^k} - V^{Q-greedy}, is what the "
              "regression of Q leaves inside the safe sets. Of that, the step bonuses' part is "
              "V^{estimate-greedy} - V^{Q-greedy}: the estimate-greedy policy is line 13 "
              "without the bonuses b and g of its step (argmax of <phi, w^k_h> over the same "
              "sets; w^k_h is still fitted on the optimistic V^k_{h+1}). What remains, "
              "V*_{A^k} - V^{estimate-greedy}, is the estimate's own error. Of the step "
              "bonuses' part, g's is V^{estimate + b greedy} - V^{Q-greedy} (b kept, the "
              "safety bonus g left out); the rest is b's. A dash: not measured (rows written "
              "before this share was).", ""]
    if "linear-expansion" in presets:
        lines += ["Under `linear-expansion` pi_k includes its D^eps(s) steps (safe by phase "
                  "1's Cauchy-Schwarz argument); such a step is not a candidate of A^k, so the "
                  "expansion's part, and with it the cost of learning Q, can be below 0 where "
                  "the steps do better than the best policy inside the safe sets.", ""]
    keys = ("regret", "price_of_safe_set", "cost_of_learning", "cost_of_expansion",
            "cost_of_bonuses", "cost_of_safety_bonus")
    groups: dict[tuple[str, str, str, int], list[tuple[float, ...]]] = {}
    for (preset, label, algorithm), rs in cases.items():
        geometry, d = label.split()[0], int(label.split()[1].removeprefix("d="))
        groups.setdefault((preset, geometry, algorithm, d), []).append(
            tuple(share(rs, key) for key in keys))
    lines += ["| preset | geometry, algorithm | d | problems | regret | price of the safe "
              "set | cost of learning Q | of which the expansion | of which the step "
              "bonuses | of those, g's | price / regret |",
              "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for (preset, geometry, algorithm, d), vals in sorted(groups.items()):
        reg, price, cost, expansion, bonuses, g_part = (float(np.mean(v))
                                                        for v in zip(*vals, strict=True))
        ratio = price / reg if reg > 0 else math.nan
        lines.append(f"| {preset} | {geometry}, {algorithm} | {d} | {len(vals)} | {reg:.2f} | "
                     f"{price:.2f} | {cost:.2f} | {expansion:.2f} | "
                     f"{cell(bonuses)} | {cell(g_part)} | {_pct(ratio)} |")
    lines += ["", "Per instance:", "",
              "| preset | instance | algorithm | V* | regret | price of the safe set | "
              "cost of learning Q | of which the expansion | of which the step bonuses | "
              "of those, g's |", "|---|---|---|---:|---:|---:|---:|---:|---:|---:|"]

    def order(key: tuple[str, str, str]) -> tuple[Any, ...]:
        preset, label, algorithm = key  # "geometry d=D H=H seed=S": numbers as numbers
        geometry, *rest = label.split()
        return (preset, geometry, *(int(part.split("=")[1]) for part in rest), algorithm)

    for (preset, label, algorithm), rs in sorted(cases.items(), key=lambda kv: order(kv[0])):
        lines.append(f"| {preset} | {label} | {algorithm} | {rs[0]['v_star']:.3f} | "
                     f"{share(rs, 'regret'):.2f} | {share(rs, 'price_of_safe_set'):.2f} | "
                     f"{share(rs, 'cost_of_learning'):.2f} | "
                     f"{share(rs, 'cost_of_expansion'):.2f} | "
                     f"{cell(share(rs, 'cost_of_bonuses'))} | "
                     f"{cell(share(rs, 'cost_of_safety_bonus'))} |")
    return lines


#: the K of the floor's page: 1000, the benchmark's 5000 and its 10^4 episodes
FLOOR_EPISODES = (1000, 5000, 10_000)


def evaluation_floor(episodes: Sequence[int] = FLOOR_EPISODES) -> list[dict[str, Any]]:
    """:func:`information_floor` of every evaluation instance and benchmark algorithm (its
    K' and radii; the presets share them), at ``beta_2_effective`` and, for comparison,
    at beta_2 itself (``floor_exact``: the estimate taken as exact), one row each."""
    rows = []
    for inst in lb.instances("evaluation"):
        for algorithm, base in lb._algorithms(inst.geometry):
            env = make("LinearMDP-v0", **inst.env_kwargs)
            inputs = floor_inputs(env, algorithm, lb.EPISODES, **base)
            common = {"lam": inputs["lam"], "radius": inputs["radius"]}
            r = information_floor(env, episodes, beta_2=inputs["beta_2_effective"], **common)
            exact = information_floor(env, episodes, beta_2=inputs["beta_2"], **common)
            rows.append({"instance": inst.name, "algorithm": algorithm, **inputs, **r,
                         "floor_exact": exact["floor"], "possible_exact": exact["possible"]})
    return rows


def _floor_page(rows: list[dict[str, Any]], measured: list[dict[str, Any]],
                command: str) -> list[str]:
    """The floor per instance beside the price measured at the tail (if given)."""
    price: dict[tuple[str, str, str], list[float]] = {}
    for r in measured:
        price.setdefault((r["instance"], r["algorithm"], r["preset"]), []).append(
            100.0 * float(np.mean(r["price_of_safe_set"])) / r["v_star"])
    presets = sorted({k[2] for k in price})
    ks = rows[0]["episodes"]
    at = ks.index(5000) if 5000 in ks else len(ks) - 1
    lines = ["# The information floor of the price of the safe set", "", f"`{command}`", "",
             *FLOOR_READING.strip().splitlines(), "",
             "| instance | algorithm | beta_2 | effective | "
             + " | ".join(f"floor, K = {k}" for k in ks)
             + f" | exact-estimate floor, K = {ks[at]}"
             + "".join(f" | measured price, `{p}`" for p in presets) + " |",
             "|---|---|---:|---:|" + "---:|" * (len(ks) + 1 + len(presets))]
    for r in rows:
        cells = [f"{100.0 * f / r['v_star']:.2f}" for f in r["floor"]]
        cells.append(f"{100.0 * r['floor_exact'][at] / r['v_star']:.2f}")
        got = [price.get((r["instance"], r["algorithm"], p)) for p in presets]
        cells += ["—" if g is None else f"{np.mean(g):.2f}" for g in got]
        lines.append(f"| {r['instance']} | {r['algorithm']} | {r['beta_2']:.3g} | "
                     f"{r['beta_2_effective']:.3g} | " + " | ".join(cells) + " |")
    return lines


FLOOR_READING = """
Every number is % of V*. The floor at K is V* - V*_{P_K}: P_K holds every candidate that
data of K episodes could let the safe-set test admit (`information_floor`; no run is
made). It is taken at the effective radius: beta_2 at its smallest, less the ridge bias
sqrt(lambda) ||gamma*|| and 3 sigma of noise (in units of ||x||_{Lambda^-1}), because the
estimate's error can admit a candidate earlier than an exact estimate would; the
exact-estimate floor (beta_2 itself) is shown beside it. The measured price is
V* - V*_{A^k} of `--family evaluation` in this directory, averaged over the tail of 5000
episodes: compare it with the floor at K = 5000. A price at the floor is what the safety
radius costs: no exploration rule that keeps the safe set goes below it. The floor lets
every candidate have the design of K rows best for it alone, so a price above it does not
say that some rule would reach it.
"""


def _pct(x: float) -> str:
    return "—" if not math.isfinite(x) else f"{x:.0%}"


READING = """
How to read it: the regret of the greedy policy pi_k is split exactly into the price of
the safe set (V* minus the best value inside the current estimated safe sets) and the
cost of learning Q (the rest); "V clipped at H" is the fraction of stored next states at
which the backward induction's V^k_{h+1} = min(max Q, H) is clipped (no data enter it);
the bonuses are medians over the candidates of A^k_1(s1), against rewards in [0, 1].
"""


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True)
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--family", choices=("paper", "linear", "evaluation", "floor"),
                        default="paper",
                        help="the paper's Merge configurations, the linear benchmark's "
                             "tuning instances, the tail of its whole evaluation split, or "
                             "the information floor of that split (no runs)")
    parser.add_argument("--workers", type=int, default=None,
                        help="processes for --family evaluation (default 2)")
    parser.add_argument("--preset", action="append", choices=EVALUATION_PRESETS,
                        dest="presets", default=None,
                        help="a preset of --family evaluation, repeatable (default: "
                             + ", ".join(EVALUATION_PRESETS) + ")")
    args = parser.parse_args(argv)
    for flag, value in (("--workers", args.workers), ("--preset", args.presets)):
        if value is not None and args.family != "evaluation":
            parser.error(f"{flag} applies to --family evaluation only, not {args.family}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.family == "floor":
        rows = evaluation_floor()
        (out / "information_floor.json").write_text(json.dumps(rows, indent=1) + "\n")
        measured_path = out / "decomposition_evaluation.json"
        measured = json.loads(measured_path.read_text()) if measured_path.exists() else []
        command = f"python -m safelsvi.studies.diagnostics --out {args.out} --family floor"
        (out / "information_floor.md").write_text(
            "\n".join(_floor_page(rows, measured, command)) + "\n")
        return 0
    if args.family == "evaluation":
        presets = tuple(dict.fromkeys(args.presets or EVALUATION_PRESETS))
        rows = evaluation_decomposition(args.seeds, 2 if args.workers is None else args.workers,
                                        presets=presets, store=out / EVALUATION_STORE)
        # the rows of the presets not asked for this time are kept, not lost
        path = out / "decomposition_evaluation.json"
        kept = [r for r in (json.loads(path.read_text()) if path.exists() else [])
                if r["preset"] not in presets]
        if kept:
            print(f"kept the rows of {', '.join(dict.fromkeys(r['preset'] for r in kept))} "
                  f"from {path}")
        order = {p: i for i, p in enumerate(EVALUATION_PRESETS)}
        rows = sorted(kept + rows, key=lambda r: order.get(r["preset"], len(order)))
        path.write_text(json.dumps(rows, indent=1) + "\n")
        present = tuple(dict.fromkeys(r["preset"] for r in rows))
        chosen = ("" if present == EVALUATION_PRESETS
                  else "".join(f" --preset {p}" for p in present))
        command = (f"python -m safelsvi.studies.diagnostics --out {args.out} --seeds "
                   f"{args.seeds} --family evaluation{chosen}")
        (out / "learning_evaluation.md").write_text(
            "\n".join(_evaluation_page(rows, command)) + "\n")
        return 0
    linear = args.family == "linear"
    results: dict[str, dict[str, np.ndarray]] = {}
    starts: dict[str, int] = {}  # phase-2 start of each case
    offsets = (0, 1, 3, 7, 15, 31, 63, 127, 255, 511, 999) + (
        (1999, 3999, 4899) if linear else ())
    for name, env, algorithm, hyper, episodes in (_linear_cases() if linear else _cases()):
        start = hyper.get("k_prime", 0)
        checks = [start + j for j in offsets if start + j < episodes]
        runs = [regret_decomposition(make(env[0], **env[1]) if isinstance(env, tuple) else env,
                                     algorithm, episodes, checks, seed=9000 + s, **hyper)
                for s in range(args.seeds)]
        results[name] = {k: np.mean([r[k] for r in runs], axis=0) for k in runs[0]}
        starts[name] = start
    family = " --family linear" if linear else ""
    lines = ["# Learning diagnostics" + (" on the linear benchmark's tuning instances"
                                         if linear else ""), "",
             f"`python -m safelsvi.studies.diagnostics --out {args.out} --seeds "
             f"{args.seeds}{family}` (seeds 9000+, apart from tuning and evaluation seeds; "
             f"means over seeds; every number exact, from the environment's model).", "",
             "| configuration | phase-2 episode | regret V*−V^π | price of the safe set | "
             "cost of learning Q | V clipped at H | Q bonus at s1 | safety bonus at s1 |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    lines[2:2] = [*READING.strip().splitlines(), ""]
    for name, r in results.items():
        start = starts[name]
        for i in range(len(r["episode"])):
            lines.append(f"| {name} | {int(r['episode'][i]) - start} | {r['regret'][i]:.3f} | "
                         f"{r['price_of_safe_set'][i]:.3f} | {r['cost_of_learning'][i]:.3f} | "
                         f"{_pct(r['clipped_fraction'][i])} | {r['q_bonus_median'][i]:.3g} | "
                         f"{r['safety_bonus_median'][i]:.3g} |")
    suffix = "_linear" if linear else ""
    (out / f"learning{suffix}.md").write_text("\n".join(lines) + "\n")
    try:
        names = list(results)
        cols = min(4, (len(names) + 1) // 2)
        rows = -(-len(names) // cols)
        fig = new_figure(11, 3 * rows)
    except ModuleNotFoundError:  # no matplotlib (the plot extra): the table only
        return 0
    for i, name in enumerate(names):
        ax = fig.add_subplot(rows, cols, i + 1)
        r = results[name]
        start = starts[name]
        t = np.maximum(r["episode"] - start, 0) + 1
        ax.plot(t, r["regret"], "k-o", ms=3, label="regret V*−V^π_k")
        ax.plot(t, r["price_of_safe_set"], "-s", ms=3, color="#0072B2",
                label="price of the safe set V*−V*_{A^k}")
        ax.plot(t, r["cost_of_learning"], "-^", ms=3, color="#D55E00",
                label="cost of learning Q V*_{A^k}−V^π_k")
        ax.set_xscale("log")
        ax.set_title(name, fontsize=8)
        ax.set_xlabel("phase-2 episode + 1", fontsize=8)
        ax.tick_params(labelsize=7)
        if i == 0:
            ax.legend(fontsize=6)
    fig.savefig(out / f"decomposition{suffix}.png", dpi=150)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
