"""``train``: one run of an algorithm on an environment from one seed, and its helpers.

:func:`spawn_streams` splits the seed into the environment's and the agent's streams,
:func:`make_agent` builds an agent from a name, a class or an instance, and
:func:`safe_set_snapshot` captures the estimated safe set at s1 over the action grid.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from safelsvi.agents.baseline import SafeBaseline
from safelsvi.agents.config import Hyperparameters
from safelsvi.agents.lsvi import OptimisticLSVI
from safelsvi.agents.record import TrainingRecord
from safelsvi.agents.registry import ALGORITHMS, resolve_algorithm
from safelsvi.envs import make
from safelsvi.validation import check_int, is_int

__all__ = ["make_agent", "safe_set_snapshot", "spawn_streams", "train"]


def spawn_streams(seed: int | np.random.SeedSequence) -> tuple[int, np.random.Generator]:
    """From one root seed: the environment's reset seed and the agent's Generator."""
    root = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
    env_seq, agent_seq = root.spawn(2)
    return int(env_seq.generate_state(1)[0]), np.random.default_rng(agent_seq)


def make_agent(env: Any, algorithm: Any, *, episodes: int | None = None,
               rng: np.random.Generator | None = None, config: Hyperparameters | None = None,
               **hyperparameters: Any) -> Any:
    """An agent from a name, a class or a configured instance (then no overrides allowed).

    ``config`` is an already validated config of the algorithm (``NCSLSVIConfig`` etc.):
    it is used as it is (keyword overrides, ``episodes`` when the config has none, or a
    ``preset`` of None, which becomes the problem's default, give a validated copy);
    without it the config is built from ``hyperparameters``.
    """
    if isinstance(algorithm, (OptimisticLSVI, SafeBaseline)):
        if hyperparameters or config is not None:
            raise ValueError("hyperparameters cannot be given with a configured agent instance")
        return algorithm
    cls = resolve_algorithm(algorithm) if isinstance(algorithm, str) else algorithm
    if not (isinstance(cls, type) and issubclass(cls, (OptimisticLSVI, SafeBaseline))):
        raise ValueError(f"algorithm must be a name among {', '.join(ALGORITHMS)}, an agent "
                         f"class or an agent instance; got {algorithm!r}")
    if config is not None:
        if not isinstance(config, cls.Config):
            raise TypeError(f"config must be a {cls.Config.__name__} for {cls.__name__}, got "
                            f"{type(config).__name__}")
        if episodes is not None and config.episodes is None:
            hyperparameters.setdefault("episodes", episodes)
        config = config.replace(**hyperparameters) if hyperparameters else config
    else:
        if episodes is not None and "episodes" not in hyperparameters:
            hyperparameters["episodes"] = episodes
        config = cls.Config.from_overrides(**hyperparameters)
    return cls(env, config, rng=rng)


def safe_set_snapshot(agent: Any, env: Any, h: int = 0) -> dict[str, np.ndarray]:
    """The estimated safe set at s1 over the environment's whole action grid.

    Returns arrays over the grid (``env.action_grid`` if the environment has one, else its
    candidate set at s1): ``actions``, ``estimated`` (in A^k_h(s1)), ``masked`` (removed by
    a hard mask such as Collav) and ``truly_safe``.
    """
    problem = env.unwrapped if hasattr(env, "unwrapped") else env
    s1 = problem.start_state if hasattr(problem, "start_state") else env.reset()[0]
    grid = getattr(problem, "action_grid", None)
    actions = np.asarray(grid if grid is not None else problem.candidate_actions(s1, h))
    if isinstance(agent, OptimisticLSVI):
        estimated = agent.estimated_safe_set(s1, h, actions)
    else:
        estimated = np.zeros(len(actions), dtype=bool)
    masked = (problem.is_masked(s1, actions, h) if hasattr(problem, "is_masked")
              else np.zeros(len(actions), dtype=bool))
    truly = (problem.is_safe(s1, actions, h) if hasattr(problem, "is_safe")
             else np.ones(len(actions), dtype=bool))
    return {"actions": actions, "estimated": estimated & ~masked, "masked": masked,
            "truly_safe": truly}


def train(env: Any, algorithm: Any, episodes: int = 1000,
          seed: int | np.random.SeedSequence = 0, *,
          snapshot_episodes: tuple[int, ...] = (), callback: Any = None,
          config: Hyperparameters | None = None, **hyperparameters: Any) -> TrainingRecord:
    """Run ``algorithm`` on ``env`` for ``episodes`` episodes (both phases) from one seed.

    Args:
        env: an environment id (``"Merge-v0"``) or instance.
        algorithm: ``"ncs-lsvi"``, ``"slucb-qvi"``, ``"lsvi-ucb"``, ``"safe-baseline"``, an
            agent class, or a configured agent instance.
        episodes: K, the total number of episodes (the paper's K includes the K' of phase 1).
        seed: root seed; the environment's noise and the agent's draws are independent
            streams spawned from it (numpy SeedSequence), whatever form ``algorithm`` takes
            (a configured instance draws from this run's stream, not its own).
        snapshot_episodes: 0-based episodes before which the estimated safe set at s1 is
            captured over the action grid (:func:`safe_set_snapshot`), in
            ``record.snapshots``.
        callback: called as ``callback(k, row)`` after each episode (progress bars).
        config: a validated config of the algorithm (``NCSLSVIConfig`` etc.), used as it
            is; ``hyperparameters`` then override some of its fields.
        **hyperparameters: fields of the algorithm's config dataclass.

    Returns:
        The per-episode :class:`TrainingRecord` (``record["regret"]`` etc.).
    """
    episodes = check_int("episodes", episodes, 1)
    if not isinstance(seed, np.random.SeedSequence) and (not is_int(seed) or seed < 0):
        raise ValueError(f"seed must be an integer >= 0 or a SeedSequence, got {seed!r}")
    env_id = env if isinstance(env, str) else getattr(getattr(env, "spec", None), "id", None)
    if isinstance(env, str):
        env = make(env)
    env_seed, rng = spawn_streams(seed if isinstance(seed, np.random.SeedSequence) else int(seed))
    agent = make_agent(env, algorithm, episodes=episodes, rng=rng, config=config,
                       **hyperparameters)
    # the seed governs every stream whatever form the algorithm took: a configured instance
    # draws from this run's Generator, not the one it was built with, and an instance built
    # without K plans for the episodes it is given (its K enters beta_1 and beta_2)
    agent.rng = rng
    if agent.config.episodes is None and not getattr(agent, "_resolved", False):
        agent.config = agent.config.replace(episodes=episodes)
    env.reset(seed=env_seed)
    rows, snapshots = [], {}
    wanted = {int(e) for e in snapshot_episodes}
    for k in range(episodes):
        if k in wanted:
            snapshots[k] = safe_set_snapshot(agent, env)
        rows.append(agent.run_episode(env))
        if callback is not None:
            callback(k, rows[-1])
    seed_repr = seed.entropy if isinstance(seed, np.random.SeedSequence) else int(seed)
    resolved = agent.resolved_config()
    # "episodes": the episodes this call ran; "planned_episodes": the K of the radii
    config_out = {"env": env_id, "seed": seed_repr, **resolved, "episodes": episodes,
                  "planned_episodes": resolved.get("episodes")}
    record = TrainingRecord(rows, config_out, agent.optimal_value)
    record.snapshots = snapshots
    return record
