"""Environments of the paper, registered with Gymnasium under the ``safelsvi/`` namespace.

=================================  ========================================================
id                                 what it is
=================================  ========================================================
``safelsvi/Merge-v0``              merging scenario of Appendix A.1, Collav mask (non-star-convex)
``safelsvi/MergeStarConvex-v0``    the same without Collav (Appendix A.2, star-convex)
``safelsvi/LinearMDP-v0``          random exact linear MDPs, star-convex or Local Point geometry
``safelsvi/HighwayMerge-v0``       highway-env's merge, lane keeping learned (``highway`` extra)
=================================  ========================================================

``HighwayMerge-v0`` is registered always; making it without highway-env installed raises an
ImportError that names the extra (``pip install 'safelsvi[highway]'``).

``safelsvi.make(id, **kwargs)`` returns exactly what ``gymnasium.make("safelsvi/" + id,
**kwargs)`` returns: the environment inside Gymnasium's standard wrappers (``OrderEnforcing``
and the ``PassiveEnvChecker``; Gymnasium's own ``disable_env_checker``, ``max_episode_steps``
etc. are passed through).  Gymnasium 1.x wrappers do not forward attribute access, so the
:class:`safelsvi.problem.SafeLinearMDP` methods are reached through ``env.unwrapped``; the
algorithms, ``safelsvi.train`` and ``safelsvi.check_env`` accept the wrapped environment and
unwrap it themselves.
"""

from __future__ import annotations

import functools
import importlib
import inspect
from typing import Any

import gymnasium as gym

from safelsvi.envs.base import SafeLinearEnv, SixTupleView
from safelsvi.validation import json_value, suggest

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
    "HighwayMerge-v0": (
        "safelsvi.envs.highway:HighwayMergeEnv",
        {},
        "highway-env's merge (the highway extra): lane keeping learned, not a linear MDP",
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


def _external(env_id: str) -> str:
    """A Gymnasium ``module:Env-v0`` id: import ``module`` (it registers the id), check it."""
    module, _, name = env_id.partition(":")
    if not module or not name:
        raise ValueError(f"malformed environment id {env_id!r}: expected module:Env-v0")
    try:
        importlib.import_module(module)
    except ImportError as exc:
        raise ValueError(f"environment id {env_id!r}: cannot import module {module!r} "
                         f"({exc})") from None
    if name not in gym.registry:
        raise ValueError(f"environment id {env_id!r}: module {module!r} registers no "
                         f"{name!r}{suggest(name, gym.registry)}")
    return env_id


def entry_point(env_id: str) -> tuple[Any, dict[str, Any]]:
    """The entry point (a ``"module:Class"`` string or a callable) and registered kwargs."""
    if ":" in env_id and not env_id.startswith(NAMESPACE + "/"):
        spec = gym.spec(_external(env_id).partition(":")[2])
        return spec.entry_point, dict(spec.kwargs or {})
    point, kwargs, _ = ENVIRONMENTS[resolve_id(env_id).split("/", 1)[1]]
    return point, dict(kwargs)


def resolve_id(env_id: str) -> str:
    """Full ``safelsvi/...`` id for a short or full id; ValueError with suggestions if unknown.

    A Gymnasium ``module:Env-v0`` id (as ``gymnasium.make`` takes it: the module is
    imported and registers ``Env-v0``) is returned unchanged.
    """
    if not isinstance(env_id, str):
        raise ValueError(f"environment id must be a string, got {env_id!r}")
    if ":" in env_id:
        return _external(env_id)
    short = env_id.split("/", 1)[1] if env_id.startswith(NAMESPACE + "/") else env_id
    if short in ENVIRONMENTS:
        return f"{NAMESPACE}/{short}"
    raise ValueError(f"unknown environment id {env_id!r}{suggest(short, ENVIRONMENTS)}; "
                     f"known ids: {', '.join(ENVIRONMENTS)}")


def make(env_id: str, **kwargs: Any) -> gym.Env:
    """Construct a registered environment by id (``"Merge-v0"``, ``"safelsvi/Merge-v0"`` or
    a user's Gymnasium ``"module:Env-v0"``).

    The same object as ``gymnasium.make`` (Gymnasium's wrappers included); the protocol
    methods are on ``.unwrapped``.
    """
    full = resolve_id(env_id)
    register_envs()
    env = gym.make(full, **kwargs)
    if ":" not in full:  # a user's ``module:Env-v0`` need not follow the protocol
        assert hasattr(env.unwrapped, "candidate_actions"), full
    return env


__all__ = [
    "ENVIRONMENTS",
    "SafeLinearEnv",
    "SixTupleView",
    "entry_point",
    "env_accepts_any",
    "env_class",
    "env_defaults",
    "known_ids",
    "make",
    "register_envs",
    "resolve_id",
]


def env_class(env: str) -> tuple[Any, dict[str, Any]]:
    """The class (or factory) behind an environment id and its registered kwargs."""
    point, kwargs = entry_point(env)
    if isinstance(point, str):
        module, _, qualname = point.partition(":")
        point = getattr(importlib.import_module(module), qualname)
    return point, kwargs


def env_defaults(env: str) -> dict[str, Any]:
    """Constructor defaults of an environment, with its registration's kwargs applied (JSON
    values; a default that is none is shown by its repr)."""
    return dict(_env_defaults(env))


@functools.cache
def _env_defaults(env: str) -> dict[str, Any]:
    cls, kwargs = env_class(env)
    out: dict[str, Any] = {}
    for name, param in _signature(cls).parameters.items():
        if name == "self" or param.kind in (param.VAR_POSITIONAL, param.VAR_KEYWORD):
            continue
        default = None if param.default is inspect.Parameter.empty else param.default
        try:
            out[name] = json_value(default, name)
        except ValueError:
            out[name] = repr(default)
    for name, value in kwargs.items():
        out[name] = json_value(value, name)
    return out


def env_accepts_any(env: str) -> bool:
    """Whether the environment's constructor takes ``**kwargs`` (any env_kwargs)."""
    cls, _ = env_class(env)
    return any(p.kind == p.VAR_KEYWORD for p in _signature(cls).parameters.values())


def _signature(point: Any) -> inspect.Signature:
    return inspect.signature(point.__init__ if isinstance(point, type) else point)

