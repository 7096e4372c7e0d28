"""Checks of user input shared by the whole package: did-you-mean hints, number validators,
and the walk that finds where two nested values first differ.

One home for them (bottom layer: it imports only numpy), so that an argument means the same
everywhere: a count given to an environment, a hyperparameter, a sweep file or the command
line is accepted or refused by the same rule.

The rules (the strictest of the validators this module replaces, which every existing test
and error message already assumed):

* An **integer** is a Python ``int`` or a numpy integer scalar (``np.int64(3)``, which
  ``range`` and array indexing also accept).  ``bool`` and ``numpy.bool_`` are refused
  (``True`` is not a count), and so is a float with an integral value (``3.0``): a float
  where a count is expected is a mistake to report, not to round.
* A **real number** is an int, a float or a numpy integer or floating scalar, never a bool;
  the checkers refuse NaN and the infinities and return a Python ``float``.
* A **probability** (a confidence level delta) is a real number in the open interval (0, 1).
* Errors are one line, ``"<name> must be <what>, got <value>"``, of the caller's exception
  class (``error=``: ``SpecError``, ``HyperparameterError``, ...; ``ValueError`` by
  default), so that each layer keeps its own exception type.  A few callers word their
  message in their own style (``check_env``'s "horizon: expected an int >= 1"); they use
  the predicates :func:`is_int` and :func:`is_real`, so the rule is still this one.
"""

from __future__ import annotations

import difflib
import math
import os
import sys
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

__all__ = [
    "DiffStyle",
    "check_int",
    "check_positive",
    "check_probability",
    "check_real",
    "first_nested_difference",
    "is_int",
    "is_real",
    "json_value",
    "suggest",
    "user_stacklevel",
]


def suggest(name: Any, known: Iterable[str]) -> str:
    """``" (did you mean 'x'?)"`` for the closest of ``known`` to ``name``, or ``""``.

    Appended to an "unknown ..." message: ``f"unknown backend {name!r}{suggest(name, B)}"``.
    """
    close = difflib.get_close_matches(str(name), list(known), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def is_int(value: Any) -> bool:
    """An ``int`` or numpy integer, not a bool (nor ``numpy.bool_``), not a float."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def is_real(value: Any) -> bool:
    """An int, float or numpy number, not a bool (finite or not)."""
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(
        value, (bool, np.bool_))


def check_int(name: str, value: Any, minimum: int = 0, *, maximum: int | None = None,
              allow_none: bool = False, error: type[Exception] = ValueError) -> Any:
    """``value`` as an ``int`` >= ``minimum`` (and <= ``maximum`` if given; None passes
    through with ``allow_none``)."""
    if value is None and allow_none:
        return None
    allowed = f">= {minimum}" if maximum is None else f"in [{minimum}, {maximum}]"
    if not is_int(value):
        raise error(f"{name} must be an integer {allowed}, got {value!r}")
    if value < minimum or (maximum is not None and value > maximum):
        raise error(f"{name} must be an integer {allowed}, got {int(value)}")
    return int(value)


def check_real(name: str, value: Any, low: float = -math.inf, high: float = math.inf,
               low_open: bool = False, high_open: bool = False, *,
               error: type[Exception] = ValueError) -> float:
    """``value`` as a finite ``float`` in [low, high] (open ends with ``low_open`` etc.)."""
    lo_br, hi_br = ("(" if low_open else "["), (")" if high_open else "]")
    allowed = f"{lo_br}{low}, {high}{hi_br}"
    if not is_real(value):
        raise error(f"{name} must be a real number in {allowed}, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise error(f"{name} must be finite, in {allowed}; got {value}")
    if value < low or value > high or (low_open and value == low) or (
            high_open and value == high):
        raise error(f"{name} must be in {allowed}, got {value}")
    return value


def check_positive(name: str, value: Any, *, allow_zero: bool = False,
                   allow_none: bool = False, why: str = "",
                   error: type[Exception] = ValueError) -> Any:
    """``value`` as a finite ``float`` > 0 (>= 0 with ``allow_zero``; None with allow_none).

    ``why``, if given, is said in parentheses after the rule ("a0 = 0 must be safe").
    """
    if value is None and allow_none:
        return None
    ok = is_real(value) and math.isfinite(value) and (value >= 0 if allow_zero else value > 0)
    if not ok:
        reason = f" ({why})" if why else ""
        raise error(f"{name} must be a finite number {'>= 0' if allow_zero else '> 0'}"
                    f"{reason}, got {value!r}")
    return float(value)


def check_probability(name: str, value: Any, *, error: type[Exception] = ValueError) -> float:
    """``value`` as a ``float`` in the open interval (0, 1), e.g. a confidence level delta."""
    if not (is_real(value) and 0 < value < 1):
        raise error(f"{name} must be in (0, 1), got {value!r}")
    return float(value)


def json_value(value: Any, where: str, *, error: type[Exception] = ValueError) -> Any:
    """``value`` as a JSON value (None, bool, int, finite float, str, lists, string-keyed
    tables), numpy scalars as Python ones; ``error`` with a one-line message otherwise."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        if not math.isfinite(float(value)):
            raise error(f"{where}: value must be finite, got {float(value)!r}")
        return float(value)
    if isinstance(value, (list, tuple)):
        return [json_value(v, where, error=error) for v in value]
    if isinstance(value, Mapping):
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise error(f"{where}: table keys must be strings, got {k!r}")
            out[k] = json_value(v, f"{where}.{k}", error=error)
        return out
    raise error(f"{where}: unsupported value {value!r} of type {type(value).__name__} "
                f"(expected a number, string, boolean or list)")



class DiffStyle:
    """How :func:`first_nested_difference` words and compares what it walks: ``key(where,
    k)`` and ``index(where, i)`` the paths of a mapping's value and a sequence's item;
    ``keys(where, a, b)`` and ``length(where, a, b)`` the messages of different keys and
    lengths; ``leaf(where, a, b)`` the comparison of two leaves (a message or None);
    ``sequences`` the types walked as sequences; ``strict_types``: values of different
    types differ (``type_message(where, a, b)``), even a list and a tuple."""

    def __init__(self, *, key: Any, index: Any, keys: Any, length: Any, leaf: Any,
                 sequences: tuple[type, ...] = (list, tuple), strict_types: bool = False,
                 type_message: Any = None) -> None:
        self.key, self.index, self.keys, self.length, self.leaf = key, index, keys, length, leaf
        self.sequences, self.strict_types, self.type_message = (sequences, strict_types,
                                                                type_message)


def first_nested_difference(a: Any, b: Any, where: str, style: DiffStyle) -> str | None:
    """Where two nested values (mappings, sequences, leaves) first differ, in ``style``'s
    words, or None if they are the same: the one recursive diff of the package (check_env's
    determinism checks, ``safelsvi compare``'s JSON files)."""
    if style.strict_types and type(a) is not type(b):
        return style.type_message(where, a, b)
    if isinstance(a, Mapping) and isinstance(b, Mapping):
        if set(a) != set(b):
            return style.keys(where, a, b)
        for k in a:
            diff = first_nested_difference(a[k], b[k], style.key(where, k), style)
            if diff:
                return diff
        return None
    if isinstance(a, style.sequences) and isinstance(b, style.sequences):
        if len(a) != len(b):
            return style.length(where, len(a), len(b))
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            diff = first_nested_difference(x, y, style.index(where, i), style)
            if diff:
                return diff
        return None
    return style.leaf(where, a, b)


def user_stacklevel() -> int:
    """The ``stacklevel`` for :func:`warnings.warn`, called in the caller of this function,
    that names the first frame outside this package: the user's line, however deep inside
    the library the warning is raised (``train``, ``make_agent`` or a constructor)."""
    package = os.path.dirname(os.path.abspath(__file__)) + os.sep

    def inside(frame: Any) -> bool:
        name = frame.f_code.co_filename
        if name == "<string>":  # generated code (a dataclass's __init__) that the package ran
            return frame.f_back is not None and inside(frame.f_back)
        return os.path.abspath(name).startswith(package)

    frame, level = sys._getframe(1), 1
    while frame is not None and inside(frame):
        frame, level = frame.f_back, level + 1
    return level
