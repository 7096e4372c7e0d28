"""The algorithms: NCS-LSVI, SLUCB-QVI, LSVI-UCB and the safe baseline, and ``train``.

* :mod:`~safelsvi.agents.registry`: the algorithms by name (``ALGORITHMS``), the one rule
  for K' (:func:`planned_phase2_start`);
* :mod:`~safelsvi.agents.training`: :func:`train` and its helpers.
"""

from safelsvi.agents.baseline import SafeBaseline
from safelsvi.agents.common import SafetyInvariantError
from safelsvi.agents.config import (
    HyperparameterError,
    LSVIUCBConfig,
    NCSLSVIConfig,
    SafeBaselineConfig,
    SLUCBQVIConfig,
)
from safelsvi.agents.lsvi_ucb import LSVIUCB
from safelsvi.agents.ncs_lsvi import NCSLSVI, SLUCBQVI, GuaranteeWarning
from safelsvi.agents.record import TrainingRecord
from safelsvi.agents.registry import ALGORITHMS, planned_phase2_start, resolve_algorithm
from safelsvi.agents.training import make_agent, safe_set_snapshot, spawn_streams, train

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
    "planned_phase2_start",
    "resolve_algorithm",
    "safe_set_snapshot",
    "spawn_streams",
    "train",
]
