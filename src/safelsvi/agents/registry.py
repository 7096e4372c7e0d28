"""The algorithms by name, and what a name tells before any agent exists.

Each class carries what the readers need to know of it: ``name`` (the command line's),
``label``, ``has_safe_set`` and ``has_phase_one``; ``Config`` is its hyperparameter
dataclass.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

from safelsvi.agents.baseline import SafeBaseline
from safelsvi.agents.lsvi_ucb import LSVIUCB
from safelsvi.agents.ncs_lsvi import NCSLSVI, SLUCBQVI
from safelsvi.validation import is_int, json_value, suggest

__all__ = ["ALGORITHMS", "config_class", "hyperparameter_defaults", "planned_phase2_start",
           "resolve_algorithm"]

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
    raise ValueError(f"unknown algorithm {name!r}{suggest(str(name).lower(), ALGORITHMS)}; "
                     f"known: {', '.join(ALGORITHMS)}")


def planned_phase2_start(algorithm: str, hyperparameters: Any) -> int:
    """K' as planned, the one rule for it: ``k_prime`` (its default where unset; 0 for the
    algorithms without phase 1), or with ``k_prime="auto"`` its cap ``k_prime_cap``, the
    episode phase 1 ends at the latest.  A run of N phase-2 episodes has K = this + N."""
    fields = {f.name: f.default for f in resolve_algorithm(algorithm).Config.fields()}
    merged = {**fields, **dict(hyperparameters)}
    k_prime = merged.get("k_prime", 0)
    if k_prime == "auto":
        k_prime = merged.get("k_prime_cap", 0)
    return int(k_prime) if is_int(k_prime) else 0


def config_class(algorithm: str) -> type:
    """The hyperparameter dataclass of an algorithm name."""
    return resolve_algorithm(algorithm).Config


def hyperparameter_defaults(algorithm: str) -> dict[str, Any]:
    """Defaults of an algorithm's hyperparameters as JSON values (``episodes`` excluded: it
    is set per run)."""
    return dict(_hyperparameter_defaults(algorithm))


@functools.cache
def _hyperparameter_defaults(algorithm: str) -> dict[str, Any]:
    out = {}
    for f in dataclasses.fields(config_class(algorithm)):
        if f.name == "episodes":
            continue
        default = f.default if f.default is not dataclasses.MISSING else None
        out[f.name] = json_value(default, f.name)
    return out

