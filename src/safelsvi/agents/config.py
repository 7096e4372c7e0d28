"""Hyperparameter dataclasses: the single source of the algorithms' names, defaults and docs.

Each field carries its documentation in ``metadata["help"]``; the command line, config
files and ``safelsvi algos`` are views of these classes.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from safelsvi.agents.presets import EXPANSION_FIELDS, PRESET_FIELDS, PRESETS
from safelsvi.validation import (
    check_int,
    check_positive,
    check_probability,
    is_real,
    suggest,
    user_stacklevel,
)

__all__ = [
    "EXPANSION_STEPS",
    "EXPANSION_TARGETS",
    "EXPLORATIONS",
    "PHASE_ONE_RULES",
    "UPDATE_SCHEDULES",
    "Hyperparameters",
    "LSVIUCBConfig",
    "NCSLSVIConfig",
    "SLUCBQVIConfig",
    "SafeBaselineConfig",
]

#: Update schedules of the policy parameters (w_h and the Q Gram matrix), item 5 of the
#: algorithms' design: ``every`` is Algorithm 1 exactly; ``doubling`` is the paper's
#: speed-up "update w every 2^k episodes" (Appendix A.1); ``det-doubling`` recomputes when
#: det(Lambda^{k,Q}_h) has doubled for some h since the last update (rare switching).
UPDATE_SCHEDULES = ("every", "doubling", "det-doubling")
BETA_2_FORMS = ("paper", "logdet")
NU_FORMS = ("s1", "per-state")
#: How phase 2 is optimistic in Q (the safe set is the same either way)
EXPLORATIONS = ("ucb", "phe")
#: Where phase 1 points its step in D^eps(s) (Algorithm 1, lines 3-5): ``uniform`` is the
#: paper's draw; the others aim at a candidate's difference (``_phase_one_direction``)
PHASE_ONE_RULES = ("uniform", "widest", "plausible")
#: what safe_set_expansion may play: an admitted candidate, or also a point of D^eps(s)
EXPANSION_STEPS = ("admitted", "sphere")
EXPANSION_TARGETS = ("plausible", "estimated", "reachable")
#: how expansion_target="reachable" counts the probes a target has left at its state
EXPANSION_REACH = ("episodes", "visits")


def _help(text: str, **kwargs: Any) -> Any:
    return field(metadata={"help": text}, **kwargs)


class HyperparameterError(ValueError):
    """An invalid or unknown hyperparameter (raised before any episode runs)."""


def _plain(value: Any) -> Any:
    """A numpy scalar as the Python scalar it stands for (np.int64(3) -> 3), else unchanged."""
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    if isinstance(value, np.str_):
        return str(value)
    return value


@functools.cache
def _field_defaults(cls: type) -> dict[str, Any]:
    """{field: default} of a config class (computed once per class)."""
    return {f.name: f.default for f in dataclasses.fields(cls)}


@dataclass
class Hyperparameters:
    """Base class: validation at construction, overrides with did-you-mean, a description.

    As scikit-learn's parameter validation, a config is checked once, where it is made:
    ``__post_init__`` (so also :meth:`from_overrides` and :meth:`replace`) runs
    :meth:`validate`, and so does assigning a field of a built config, so a bad value fails
    at the line that wrote it and a config object is valid for as long as it exists.
    Numpy scalars are accepted wherever Python numbers are, and stored as Python numbers.
    """

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            object.__setattr__(self, f.name, _plain(getattr(self, f.name)))
        # the preset fills the fields of PRESET_FIELDS left unset (None); which ones it
        # filled is kept, so that ``replace(preset=...)`` fills them anew
        preset = PRESETS.get(getattr(self, "preset", None))  # type: ignore[arg-type]
        filled = []
        if preset is not None:
            for name in PRESET_FIELDS:
                if name in preset.values and getattr(self, name, 0) is None:
                    setattr(self, name, preset.values[name])
                    filled.append(name)
            filled += self._expansion_from(preset)
        self._from_preset = tuple(filled)
        self._checked_validate()
        object.__setattr__(self, "_built", True)

    def _expansion_from(self, preset: Any) -> list[str]:
        """safe_set_expansion left unset (None): the preset's expansion, its options as a
        group (EXPANSION_FIELDS), or off.  Options set away from their defaults need
        safe_set_expansion set as well (validate says so), so the preset never mixes its
        options with a user's.  A preset whose expansion counts the episodes left
        (expansion_target='reachable') turns it off, with a warning, where episodes (K) is
        not known."""
        if not hasattr(self, "safe_set_expansion") or self.safe_set_expansion is not None:
            return []
        defaults = _field_defaults(type(self))
        if any(getattr(self, name) != defaults[name] for name in EXPANSION_FIELDS):
            # an option set without safe_set_expansion: off, as before the presets could
            # turn it on (validate reports the options that need it)
            self.safe_set_expansion = False
            return ["safe_set_expansion"]
        on = preset.values.get("safe_set_expansion", False) is True
        if (on and preset.values.get("expansion_target") == "reachable"
                and getattr(self, "episodes", None) is None):
            warnings.warn(f"preset {preset.name!r}: its safe-set expansion counts the episodes "
                          "left (expansion_target='reachable') and needs episodes (K); "
                          "without it this agent runs without expansion", UserWarning,
                          stacklevel=user_stacklevel())
            on = False
        self.safe_set_expansion = on
        if not on:
            return ["safe_set_expansion"]
        for name in EXPANSION_FIELDS:
            if name in preset.values:
                setattr(self, name, preset.values[name])
        return ["safe_set_expansion", *EXPANSION_FIELDS]

    def _checked_validate(self) -> None:
        object.__setattr__(self, "_validating", True)
        try:
            self.validate()
        finally:
            object.__setattr__(self, "_validating", False)

    def __setattr__(self, name: str, value: Any) -> None:
        value = _plain(value)
        if not self.__dict__.get("_built") or self.__dict__.get("_validating"):
            object.__setattr__(self, name, value)
            return
        old = self.__dict__.get(name, dataclasses.MISSING)
        object.__setattr__(self, name, value)
        try:
            self._checked_validate()
        except Exception:
            if old is dataclasses.MISSING:
                object.__delattr__(self, name)
            else:
                object.__setattr__(self, name, old)
            raise

    @classmethod
    def fields(cls) -> list[dataclasses.Field]:
        return list(dataclasses.fields(cls))

    @classmethod
    def names(cls) -> list[str]:
        return [f.name for f in cls.fields()]

    @classmethod
    def from_overrides(cls, **overrides: Any) -> Hyperparameters:
        """Build from keyword overrides; unknown names raise with a suggestion."""
        names = cls.names()
        for key in overrides:
            if key not in names:
                raise HyperparameterError(
                    f"unknown hyperparameter {key!r} for {cls.__name__}{suggest(key, names)}; "
                    f"known: {', '.join(names)}"
                )
        return cls(**overrides)  # validated by __post_init__

    def replace(self, **overrides: Any) -> Hyperparameters:
        """A copy with some fields changed, validated (the original is unchanged)."""
        merged = {**dataclasses.asdict(self), **overrides}
        defaults = _field_defaults(type(self))
        for name in getattr(self, "_from_preset", ()):
            if name not in overrides:  # filled by the (possibly new) preset again
                merged[name] = defaults[name] if name in EXPANSION_FIELDS else None
        return type(self).from_overrides(**merged)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def describe(cls) -> str:
        """One line per hyperparameter: name=default  help."""
        lines = []
        for f in cls.fields():
            default = f.default if f.default is not dataclasses.MISSING else None
            lines.append(f"{f.name}={default!r}  {f.metadata.get('help', '')}")
        return "\n".join(lines)

    def validate(self) -> None:  # overridden
        pass

# the package's validators (safelsvi.validation), raising HyperparameterError
_positive = functools.partial(check_positive, error=HyperparameterError)
_integer = functools.partial(check_int, error=HyperparameterError)


def _choice(name: str, value: Any, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise HyperparameterError(f"{name} must be one of {allowed}, got {value!r}")


def _iota(iota: Any, tau: Any) -> None:
    """0 < iota < tau (Assumption 3.2); with tau=None the upper side is checked at s1."""
    if iota is None:
        return
    if not (is_real(tau) and tau > 0):
        tau = None  # unset, or invalid (tau's own check reports it)
    top = "tau" if tau is None else f"tau = {tau!r}"
    ok = is_real(iota) and math.isfinite(iota)
    if not (ok and iota > 0 and (tau is None or iota < tau)):
        raise HyperparameterError(f"iota must be a number in (0, {top}), got {iota!r}")


def _common(cfg: Any) -> None:
    """Checks shared by the LSVI-based configs: K, delta, lambda, beta_1, schedule."""
    _integer("episodes", cfg.episodes, 1, allow_none=True)
    check_probability("delta", cfg.delta, error=HyperparameterError)
    if cfg.preset is not None:
        _choice("preset", cfg.preset, tuple(PRESETS))
    _positive("lam", cfg.lam, allow_none=True)
    _positive("c_beta", cfg.c_beta)
    _positive("beta_1", cfg.beta_1, allow_none=True, allow_zero=True)
    _positive("beta_1_scale", cfg.beta_1_scale, allow_none=True)
    _choice("update_schedule", cfg.update_schedule, UPDATE_SCHEDULES)
    _integer("refactor_every", cfg.refactor_every, 1)


@dataclass
class NCSLSVIConfig(Hyperparameters):
    """NCS-LSVI (Algorithm 1).  Defaults follow Theorem 5.4 unless stated."""

    k_prime: int | str = _help(
        "K', episodes of pure safe exploration before phase 2 (Algorithm 1, lines 1-6); the "
        "paper's experiment uses 1, 300 and 2000; theory.k_prime_lower_bound gives Theorem "
        "5.4's condition.  'auto': phase 1 ends after the first episode at which the data "
        "certify the hypothesis of the safe-set lemma at every step, beta_2 max_x "
        "||x||_{(Lambda^gamma_h)^-1} <= iota/4 (theory.safe_set_certificate), or at "
        "k_prime_cap",
        default=300,
    )
    iota: float | None = _help(
        "iota of the safe-set lemma (Appendix C) used by k_prime='auto': once certified, "
        "every action with true margin >= iota/2 is in the estimated safe set; in (0, tau); "
        "None: tau / 10 (theory.IOTA_FRACTION)",
        default=None,
    )
    k_prime_cap: int = _help(
        "largest K' of k_prime='auto' (>= 1): phase 1 ends there if the certificate has not "
        "held before (recorded as phase1_end_reason='cap')",
        default=2000,
    )
    episodes: int | None = _help(
        "K, the planned total number of episodes (both phases) used in beta_1 and the "
        "paper's beta_2; set by train()",
        default=None,
    )
    epsilon: float | None = _help(
        "radius of D^eps(s) in feature space (Eq. D^eps); None: the environment's "
        "exploration_radius (Assumption 3.2).  Shrunk per state to the largest radius that "
        "Cauchy-Schwarz proves safe, min(eps, threshold(s)/S) (Section 4, Lines 1-6)",
        default=None,
    )
    preset: str | None = _help(
        "where the constants left unset (None) come from: 'practical' (the optimism "
        "multipliers selected by the tuning protocol on the paper's problems, beta_2 at its "
        "guarantee level), 'linear' (the same safety side, the multipliers selected on exact "
        "linear MDPs) or 'theory' (the paper's constants); None: the problem's default, "
        "'linear' where it declares linear_mdp = True and 'practical' elsewhere "
        "(presets.default_preset, resolved when the agent meets the problem)",
        default=None)
    lam: float | None = _help(
        "lambda, ridge regulariser of both regressions (Theorem 5.4: 1); None: the preset's "
        "(theory 1, practical 0.05)", default=None)
    delta: float = _help(
        "delta, confidence level of each regression's radius (Theorem 5.4 asks delta in "
        "(0, 1/3)); by the union bound of the paper's safety lemma (Appendix D) the safety "
        "guarantee holds with probability >= 1 - H m delta over the H steps and m constraints",
        default=0.05)
    sigma: float | None = _help(
        "sigma, sub-Gaussian parameter of the observation noise (Section 2); None: the "
        "environment's cost_noise", default=None)
    c_beta: float = _help(
        "c_beta of beta_1 (Theorem 5.4 leaves it unspecified; 1 is the theorem's form with a "
        "unit constant)", default=1.0)
    beta_1: float | None = _help(
        "override of beta_1 = c_beta d H sqrt(log(dK/(tau delta))) (Theorem 5.4)", default=None)
    beta_1_scale: float | None = _help(
        "multiplier on beta_1 (affects regret, not safety); None: the preset's", default=None)
    beta_2_form: str | None = _help(
        "'paper': sigma sqrt(d log((2+2KH/lambda)/delta)) + sqrt(lambda) S (Section 4); "
        "'logdet': Abbasi-Yadkori et al. 2011 Thm 2, same guarantee, tighter early; None: the "
        "preset's (theory 'paper', practical 'logdet')", default=None)
    beta_2: float | None = _help(
        "override of beta_2 (a value below the formula's voids the safety guarantee)",
        default=None)
    beta_2_scale: float = _help(
        "multiplier on beta_2; below 1 voids the safety guarantee (warned and recorded)",
        default=1.0)
    gamma_norm_bound: float | None = _help(
        "S, bound on ||gamma*|| in beta_2; None: sqrt(d) (Assumption 2.1); below the true norm "
        "voids the guarantee", default=None)
    nu: float | None = _help(
        "nu, weight of the safety bonus g; None: nu_scale * 2/tau (Theorem 5.4: nu = 2/tau)",
        default=None)
    nu_form: str = _help(
        "'s1': one nu from tau at s1 (Theorems 5.1, 5.4); 'per-state': nu(s) = nu tau / "
        "tau(s) = nu_scale 2 / tau(s) with tau(s) the translated threshold at s, the nu the "
        "optimism argument needs when thresholds depend on the state (Remark 2.4)",
        default="s1")
    nu_scale: float | None = _help(
        "multiplier on nu = 2/tau when nu is not set (affects regret, not safety); None: the "
        "preset's", default=None)
    tau: float | None = _help(
        "tau used in nu and beta_1; None: the smallest translated threshold at s1 (distance "
        "from a0's constraint value to the nearest bound, Remark 2.4). With state-dependent "
        "thresholds the optimism argument needs nu >= 2 / (smallest threshold over the states "
        "visited): set tau to that when it is known (safety does not depend on tau)",
        default=None)
    update_schedule: str = _help(
        "when w_h is recomputed: 'every' episode (Algorithm 1), 'doubling' (every 2^k phase-2 "
        "episodes, Appendix A.1), 'det-doubling' (when det Lambda^Q_h doubles)",
        default="every")
    refactor_every: int = _help(
        "exact refactorisation period of the incremental inverses", default=256)
    exploration: str = _help(
        "optimism in Q over the estimated safe set: 'ucb' (Algorithm 1, line 12: the bonus "
        "beta_1 ||phi||_{(Lambda^Q)^-1}) or 'phe' (randomised, LSVI-PHE of Ishfaq et al. "
        "2021 in the linear case: Q is the max over phe_samples draws w ~ N(w_hat, "
        "(phe_scale beta_1)^2 (Lambda^Q)^-1), drawn at each plan, and no bonus b).  The "
        "safe set A^k_h(s), beta_2, the safety bonus g and phase 1 are the same for both",
        default="ucb")
    phe_samples: int = _help("M, the perturbed fits of exploration='phe' (>= 1)", default=8)
    phe_scale: float = _help(
        "the draws' standard deviation in units of beta_1 for exploration='phe'", default=1.0)
    safe_set_expansion: bool | None = _help(
        "line 13 in phase 2: where a plausibly safe candidate outside A^k_h(s) (its lower "
        "confidence bound within the bounds) has a larger Q than every admitted action, play "
        "the admitted action that most shrinks its width (planner.choose) instead of the "
        "argmax. The action stays in A^k_h(s) ∪ {a0}: safety is untouched.  None: the "
        "preset's, with its expansion options (on under 'linear-expansion', off under the "
        "others); set it to choose the options yourself", default=None)
    expansion_step: str = _help(
        "with safe_set_expansion: 'admitted' (the admitted action above) or 'sphere' (that, "
        "or the point of D^eps(s) along (Lambda^gamma_h)^-1 x_t, whichever shrinks the "
        "target's width more: planner.sphere_probe; finite state spaces, and the "
        "environment's exploration_action_along).  A point of D^eps(s) has ||x|| <= "
        "min(eps, threshold(s) / S), so it is safe by phase 1's argument (SLUCB-QVI, which "
        "has no phase 1, takes eps from the environment's exploration radius, and makes "
        "no such step without one); the regret recorded is that of the policy played, these "
        "steps included", default="admitted")
    expansion_budget: float | None = _help(
        "with safe_set_expansion: phase-2 episode j may expand only while the episodes that "
        "could expand number fewer than expansion_budget * sqrt(j); the other episodes "
        "play line 13's argmax.  Each expansion episode costs at most H of regret, "
        "so expansion adds at most H expansion_budget sqrt(K) (the order in K of the "
        "bounds of Theorems 5.1 and 5.4); the actions played are the same kinds as without "
        "a budget, so safety is untouched.  None: every episode", default=None)
    expansion_target: str = _help(
        "with safe_set_expansion: which candidates outside A^k_h(s) expansion aims at: "
        "'plausible' (those plausibly safe, their lower confidence bound within the bounds) "
        "or 'estimated' (those whose point estimate <x, gamma^k> is within the bounds too: "
        "the ones the data could admit, not those they are about to show unsafe) or "
        "'reachable' (of the estimated ones, those that K - k repeats, k at the last plan, "
        "of the one probe that shrinks their width most would admit: planner.reachable, a "
        "projection; needs episodes).  It "
        "changes only where expansion steps, never A^k_h(s), so safety is untouched",
        default="plausible")
    expansion_reach: str = _help(
        "with expansion_target='reachable': the probes a target at (h, s) may count on, "
        "'episodes' (one in every episode left, K - k at the last plan) or 'visits' (one "
        "per expected visit: K - k times the fraction of the k episodes before the last "
        "plan that were at s at step h, all K - k at k = 0; finite state spaces, which "
        "NCS-LSVI checks).  It changes only where expansion steps, "
        "never A^k_h(s), so safety is untouched", default="episodes")
    expansion_patience: int | None = _help(
        "with safe_set_expansion, on a finite state space: phase-2 episode k may expand "
        "only while fewer than expansion_patience episodes that could expand (allowed by "
        "expansion_budget too, if set) have passed since the safe set last grew (a "
        "candidate (h, s, a) in A^k_h(s) at the start of an episode for the first time in "
        "the run; that episode is the first of the P).  So expansion stops once P such "
        "episodes pass with no new admission, and resumes at the next one; each candidate "
        "is first admitted once, so expansion's episodes number at most expansion_patience "
        "(1 + H S N) over any K (N: the most candidates of a state, a0 excluded).  The "
        "actions played are the same kinds as without it, so safety is untouched.  None: "
        "no such limit", default=None)
    phase_one: str = _help(
        "where phase 1 steps in D^eps(s) (lines 3-5): 'uniform' (the paper: a uniform point "
        "of the eps-sphere); 'widest' (a G-optimal design: toward the candidate of largest "
        "width beta_2 ||x||_{(Lambda^gamma_h)^-1}, along (Lambda^gamma_h)^-1 x, the radius's "
        "direction that most shrinks that width); 'plausible' (the same among the "
        "candidates plausibly safe but not yet in A^k_h(s), uniform where there are none). "
        "Every step keeps ||x|| = the radius of D^eps(s), so phase 1's safety argument "
        "(Cauchy-Schwarz, Section 4) is unchanged; needs the environment's "
        "exploration_action_along", default="uniform")
    phase_one_mix: float = _help(
        "with phase_one other than 'uniform': the fraction of phase-1 steps that are aimed "
        "(each step decided by one draw); the rest are the paper's uniform draws, so the "
        "smallest eigenvalue of Lambda^gamma_h grows at (1 - mix) of the paper's rate at "
        "least", default=0.5)
    record_certificate: bool = _help(
        "with a fixed K', compute the safe-set certificate (theory.safe_set_certificate) "
        "after every phase-1 episode and record it (the record's certificate column, the "
        "diagnosis of benchmarks.kprime_auto); off, those rows hold NaN and phase 1 skips an "
        "eigendecomposition per step and episode. k_prime='auto' always computes it: its "
        "phase 1 ends on it", default=False)

    def validate(self) -> None:
        if self.k_prime != "auto":
            try:
                _integer("k_prime", self.k_prime, 0)
            except HyperparameterError:
                raise HyperparameterError(f"k_prime must be an integer >= 0 or 'auto', got "
                                          f"{self.k_prime!r}") from None
        _integer("k_prime_cap", self.k_prime_cap, 1)
        _iota(self.iota, self.tau)
        _common(self)
        _positive("epsilon", self.epsilon, allow_none=True)
        _positive("sigma", self.sigma, allow_none=True, allow_zero=True)
        _positive("beta_2", self.beta_2, allow_none=True, allow_zero=True)
        _positive("beta_2_scale", self.beta_2_scale)
        _positive("gamma_norm_bound", self.gamma_norm_bound, allow_none=True, allow_zero=True)
        _positive("nu", self.nu, allow_none=True, allow_zero=True)
        _positive("nu_scale", self.nu_scale, allow_none=True, allow_zero=True)
        _choice("nu_form", self.nu_form, NU_FORMS)
        _positive("tau", self.tau, allow_none=True)
        _choice("exploration", self.exploration, EXPLORATIONS)
        _integer("phe_samples", self.phe_samples, 1)
        _positive("phe_scale", self.phe_scale, allow_zero=True)
        _choice("phase_one", self.phase_one, PHASE_ONE_RULES)
        _choice("expansion_step", self.expansion_step, EXPANSION_STEPS)
        _positive("expansion_budget", self.expansion_budget, allow_none=True)
        if self.expansion_budget is not None and self.safe_set_expansion is not True:
            raise HyperparameterError("expansion_budget needs safe_set_expansion=True, got "
                                      f"safe_set_expansion={self.safe_set_expansion!r}")
        _choice("expansion_target", self.expansion_target, EXPANSION_TARGETS)
        if self.expansion_target != "plausible" and self.safe_set_expansion is not True:
            raise HyperparameterError("expansion_target needs safe_set_expansion=True, got "
                                      f"safe_set_expansion={self.safe_set_expansion!r}")
        if self.expansion_target == "reachable" and self.episodes is None:
            raise HyperparameterError("expansion_target='reachable' counts the episodes left "
                                      "and needs episodes (K), got episodes=None")
        _choice("expansion_reach", self.expansion_reach, EXPANSION_REACH)
        if self.expansion_reach != "episodes" and self.expansion_target != "reachable":
            raise HyperparameterError("expansion_reach needs expansion_target='reachable', got "
                                      f"expansion_target={self.expansion_target!r}")
        _integer("expansion_patience", self.expansion_patience, 1, allow_none=True)
        if self.expansion_patience is not None and self.safe_set_expansion is not True:
            raise HyperparameterError("expansion_patience needs safe_set_expansion=True, got "
                                      f"safe_set_expansion={self.safe_set_expansion!r}")
        if not (is_real(self.phase_one_mix) and 0.0 <= float(self.phase_one_mix) <= 1.0):
            raise HyperparameterError(f"phase_one_mix must be a number in [0, 1], got "
                                      f"{self.phase_one_mix!r}")
        for flag in ("safe_set_expansion", "record_certificate"):
            if getattr(self, flag) is None and flag == "safe_set_expansion":
                continue  # the preset's, filled once the preset is known
            if not isinstance(getattr(self, flag), bool):
                raise HyperparameterError(f"{flag} must be true or false, got "
                                          f"{getattr(self, flag)!r}")
        if self.beta_2_form is not None:
            _choice("beta_2_form", self.beta_2_form, BETA_2_FORMS)


@dataclass
class SLUCBQVIConfig(NCSLSVIConfig):
    """SLUCB-QVI (Amani et al. 2021): NCS-LSVI with K' = 0, for star-convex problems (Thm 5.1)."""

    k_prime: int = _help("K' = 0: no pure-exploration phase (Theorem 5.1)", default=0)

    def validate(self) -> None:
        super().validate()
        if self.k_prime != 0:
            raise HyperparameterError(
                f"SLUCB-QVI has no exploration phase: k_prime must be 0, got {self.k_prime}; "
                f"use NCS-LSVI for K' > 0")


@dataclass
class LSVIUCBConfig(Hyperparameters):
    """LSVI-UCB (Jin et al. 2020), unconstrained: argmax over the whole candidate set."""

    episodes: int | None = _help("K, the planned number of episodes (in beta); set by train()",
                                 default=None)
    preset: str | None = _help("where unset constants come from: 'practical', 'linear' or "
                               "'theory'; None: the problem's default (see NCS-LSVI)",
                               default=None)
    lam: float | None = _help("lambda, ridge regulariser (Jin et al. 2020: 1); None: the "
                              "preset's", default=None)
    delta: float = _help("delta, confidence level", default=0.05)
    c_beta: float = _help("c of beta = c d H sqrt(log(2dKH/delta)) (Jin et al. 2020, Thm 3.1)",
                          default=1.0)
    beta_1: float | None = _help("override of beta", default=None)
    beta_1_scale: float | None = _help("multiplier on beta; None: the preset's", default=None)
    update_schedule: str = _help("'every', 'doubling' or 'det-doubling' (see NCS-LSVI)",
                                 default="every")
    refactor_every: int = _help("exact refactorisation period of the incremental inverse",
                                default=256)

    def validate(self) -> None:
        _common(self)


@dataclass
class SafeBaselineConfig(Hyperparameters):
    """The safe reference: a0 always, or the phase-1 exploration policy forever."""

    episodes: int | None = _help("K, the planned number of episodes (unused)", default=None)
    policy: str = _help("'safe-action': play a0(s); 'exploration': draw from D^eps(s) forever",
                        default="safe-action")
    epsilon: float | None = _help("radius of D^eps(s) for policy='exploration' (see NCS-LSVI)",
                                  default=None)
    gamma_norm_bound: float | None = _help(
        "S used to shrink eps per state (see NCS-LSVI); None: sqrt(d)", default=None)

    def validate(self) -> None:
        _choice("policy", self.policy, ("safe-action", "exploration"))
        _positive("epsilon", self.epsilon, allow_none=True)
        _positive("gamma_norm_bound", self.gamma_norm_bound, allow_none=True)
