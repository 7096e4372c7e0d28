"""The algorithms: NCS-LSVI, SLUCB-QVI, LSVI-UCB and the safe baseline, and ``train``."""

from __future__ import annotations

import difflib
from typing import Any

import numpy as np

from safelsvi.agents.baseline import SafeBaseline
from safelsvi.agents.config import (
    HyperparameterError,
    LSVIUCBConfig,
    NCSLSVIConfig,
    SafeBaselineConfig,
    SLUCBQVIConfig,
)
from safelsvi.agents.lsvi_ucb import LSVIUCB
from safelsvi.agents.ncs_lsvi import NCSLSVI, SLUCBQVI, GuaranteeWarning, SafetyInvariantError
from safelsvi.agents.record import TrainingRecord

#: command-line name -> class
ALGORITHMS: dict[str, type] = {
    "ncs-lsvi": NCSLSVI,
    "slucb-qvi": SLUCBQVI,
    "lsvi-ucb": LSVIUCB,
    "safe-baseline": SafeBaseline,
}


def resolve_algorithm(name: str) -> type:
    """The class of an algorithm name; ValueError with a suggestion if unknown."""
    if isinstance(name, str) and name.lower() in ALGORITHMS:
        return ALGORITHMS[name.lower()]
    close = difflib.get_close_matches(str(name).lower(), list(ALGORITHMS), n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    raise ValueError(f"unknown algorithm {name!r}{hint}; known: {', '.join(ALGORITHMS)}")


def spawn_streams(seed: int | np.random.SeedSequence) -> tuple[int, np.random.Generator]:
    """From one root seed: the environment's reset seed and the agent's Generator."""
    root = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
    env_seq, agent_seq = root.spawn(2)
    return int(env_seq.generate_state(1)[0]), np.random.default_rng(agent_seq)


def make_agent(env: Any, algorithm: Any, *, episodes: int | None = None,
               rng: np.random.Generator | None = None, **hyperparameters: Any) -> Any:
    """An agent from a name, a class or a configured instance (then no overrides allowed)."""
    if isinstance(algorithm, (NCSLSVI, SafeBaseline)):
        if hyperparameters:
            raise ValueError("hyperparameters cannot be given with a configured agent instance")
        return algorithm
    cls = resolve_algorithm(algorithm) if isinstance(algorithm, str) else algorithm
    if not (isinstance(cls, type) and issubclass(cls, (NCSLSVI, SafeBaseline))):
        raise ValueError(f"algorithm must be a name among {', '.join(ALGORITHMS)}, an agent "
                         f"class or an agent instance; got {algorithm!r}")
    if episodes is not None and "episodes" not in hyperparameters:
        hyperparameters["episodes"] = episodes
    config = cls.Config.from_overrides(**hyperparameters)
    return cls(env, config, rng=rng)


def train(env: Any, algorithm: Any, episodes: int = 1000, seed: int = 0,
          **hyperparameters: Any) -> TrainingRecord:
    """Run ``algorithm`` on ``env`` for ``episodes`` episodes (both phases) from one seed.

    Args:
        env: an environment id (``"Merge-v0"``) or instance.
        algorithm: ``"ncs-lsvi"``, ``"slucb-qvi"``, ``"lsvi-ucb"``, ``"safe-baseline"``, an
            agent class, or a configured agent instance.
        episodes: K, the total number of episodes (the paper's K includes the K' of phase 1).
        seed: root seed; the environment's noise and the agent's draws are independent
            streams spawned from it (numpy SeedSequence).
        **hyperparameters: fields of the algorithm's config dataclass.

    Returns:
        The per-episode :class:`TrainingRecord` (``record["regret"]`` etc.).
    """
    from safelsvi.envs import make

    if isinstance(episodes, bool) or not isinstance(episodes, (int, np.integer)) or episodes < 1:
        raise ValueError(f"episodes must be an integer >= 1, got {episodes!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
    env_id = env if isinstance(env, str) else getattr(getattr(env, "spec", None), "id", None)
    if isinstance(env, str):
        env = make(env)
    env_seed, rng = spawn_streams(int(seed))
    agent = make_agent(env, algorithm, episodes=int(episodes), rng=rng, **hyperparameters)
    if getattr(agent, "rng", None) is not rng and not isinstance(algorithm, (NCSLSVI,
                                                                              SafeBaseline)):
        agent.rng = rng
    env.reset(seed=env_seed)
    rows = [agent.run_episode(env) for _ in range(int(episodes))]
    config = {"env": env_id, "seed": int(seed), "episodes": int(episodes),
              **agent.resolved_config()}
    return TrainingRecord(rows, config, agent.optimal_value)


__all__ = [
    "ALGORITHMS",
    "LSVIUCB",
    "NCSLSVI",
    "SLUCBQVI",
    "GuaranteeWarning",
    "HyperparameterError",
    "LSVIUCBConfig",
    "NCSLSVIConfig",
    "SLUCBQVIConfig",
    "SafeBaseline",
    "SafeBaselineConfig",
    "SafetyInvariantError",
    "TrainingRecord",
    "make_agent",
    "resolve_algorithm",
    "spawn_streams",
    "train",
]
