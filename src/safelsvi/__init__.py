"""safelsvi: reinforcement learning in linear MDPs that never breaks a hard safety constraint.

Implements "Provably Efficient RL for Linear MDPs under Instantaneous Safety Constraints in
Non-Convex Feature Spaces" (ICML 2025): the environments of its experiments, the
safe linear-MDP protocol its algorithms need, and a checker for user environments.
"""

from safelsvi.agents import (
    LSVIUCB,
    NCSLSVI,
    SLUCBQVI,
    LSVIUCBConfig,
    NCSLSVIConfig,
    SafeBaseline,
    SafeBaselineConfig,
    SLUCBQVIConfig,
    TrainingRecord,
    train,
)
from safelsvi.checks import EnvCheckError, check_env
from safelsvi.envs import SixTupleView, make, register_envs
from safelsvi.problem import ExactEvaluation, LinearConstraint, ProblemError, SafeLinearMDP
from safelsvi.version import __version__

register_envs()

__all__ = [
    "LSVIUCB",
    "NCSLSVI",
    "SLUCBQVI",
    "EnvCheckError",
    "ExactEvaluation",
    "LSVIUCBConfig",
    "LinearConstraint",
    "NCSLSVIConfig",
    "ProblemError",
    "SLUCBQVIConfig",
    "SafeBaseline",
    "SafeBaselineConfig",
    "SafeLinearMDP",
    "SixTupleView",
    "TrainingRecord",
    "__version__",
    "check_env",
    "make",
    "register_envs",
    "train",
]
