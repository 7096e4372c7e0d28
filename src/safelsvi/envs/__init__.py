"""Environments of the paper, registered with Gymnasium under the ``safelsvi/`` namespace.

=================================  ========================================================
id                                 what it is
=================================  ========================================================
``safelsvi/Merge-v0``              merging scenario of Appendix A.1, Collav mask (non-star-convex)
``safelsvi/MergeStarConvex-v0``    the same without Collav (Appendix A.2, star-convex)
``safelsvi/LinearMDP-v0``          random exact linear MDPs, star-convex or Local Point geometry
=================================  ========================================================

``safelsvi.make(id, **kwargs)`` returns exactly what ``gymnasium.make("safelsvi/" + id,
**kwargs)`` returns: the environment inside Gymnasium's standard wrappers (``OrderEnforcing``
and the ``PassiveEnvChecker``; Gymnasium's own ``disable_env_checker``, ``max_episode_steps``
etc. are passed through).  Gymnasium 1.x wrappers do not forward attribute access, so the
:class:`safelsvi.problem.SafeLinearMDP` methods are reached through ``env.unwrapped``; the
algorithms, ``safelsvi.train`` and ``safelsvi.check_env`` accept the wrapped environment and
unwrap it themselves.
"""

from __future__ import annotations

import difflib
from typing import Any

import gymnasium as gym

from safelsvi.envs.base import SafeLinearEnv, SixTupleView

NAMESPACE = "safelsvi"

#: short id -> (entry point, default kwargs, one-line description)
ENVIRONMENTS: dict[str, tuple[str, dict[str, Any], str]] = {
    "Merge-v0": (
        "safelsvi.envs.merge:MergeEnv",
        {"collav": True},
        "merging scenario (Appendix A.1): lane keeping learned, Collav mask at h=0, "
        "non-star-convex",
    ),
    "MergeStarConvex-v0": (
        "safelsvi.envs.merge:MergeEnv",
        {"collav": False},
        "merging scenario without Collav (Appendix A.2): star-convex",
    ),
    "LinearMDP-v0": (
        "safelsvi.envs.linear_mdp:LinearMDPEnv",
        {},
        "random exact linear MDP (simplex features), star-convex or Local Point geometry",
    ),
}


def register_envs() -> None:
    """Register every environment with Gymnasium (idempotent)."""
    for short, (entry_point, kwargs, _) in ENVIRONMENTS.items():
        env_id = f"{NAMESPACE}/{short}"
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=entry_point, kwargs=dict(kwargs))


def known_ids() -> list[str]:
    return [f"{NAMESPACE}/{short}" for short in ENVIRONMENTS]


def resolve_id(env_id: str) -> str:
    """Full ``safelsvi/...`` id for a short or full id; ValueError with suggestions if unknown."""
    if not isinstance(env_id, str):
        raise ValueError(f"environment id must be a string, got {env_id!r}")
    short = env_id.split("/", 1)[1] if env_id.startswith(NAMESPACE + "/") else env_id
    if short in ENVIRONMENTS:
        return f"{NAMESPACE}/{short}"
    close = difflib.get_close_matches(short, list(ENVIRONMENTS), n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    raise ValueError(
        f"unknown environment id {env_id!r}{hint}; known ids: {', '.join(ENVIRONMENTS)}"
    )


def make(env_id: str, **kwargs: Any) -> gym.Env:
    """Construct a registered environment by id (``"Merge-v0"`` or ``"safelsvi/Merge-v0"``).

    The same object as ``gymnasium.make`` (Gymnasium's wrappers included); the protocol
    methods are on ``.unwrapped``.
    """
    full = resolve_id(env_id)
    register_envs()
    env = gym.make(full, **kwargs)
    assert isinstance(env.unwrapped, SafeLinearEnv)
    return env


__all__ = [
    "ENVIRONMENTS",
    "SafeLinearEnv",
    "SixTupleView",
    "known_ids",
    "make",
    "register_envs",
    "resolve_id",
]
