"""The algorithms by name, and what a name tells before any agent exists.

Each class carries what the readers need to know of it: ``name`` (the command line's),
``label``, ``has_safe_set`` and ``has_phase_one``; ``Config`` is its hyperparameter
dataclass.
"""

from __future__ import annotations

from typing import Any

from safelsvi.agents.baseline import SafeBaseline
from safelsvi.agents.lsvi_ucb import LSVIUCB
from safelsvi.agents.ncs_lsvi import NCSLSVI, SLUCBQVI
from safelsvi.validation import is_int, suggest

__all__ = ["ALGORITHMS", "planned_phase2_start", "resolve_algorithm"]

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
