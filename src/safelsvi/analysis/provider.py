"""What a results directory is read against: the one place where the generic readers (the
loader, the figures and the report) meet a study's own knowledge.

A :class:`Provider` holds what is particular to a study and not to its files: named
hyperparameter families (e.g. the paper's radii), figures of its own, the claims the report
decides and the report sections that go with them.  The generic modules never import a
study: :func:`resolve` takes a :class:`Provider`, or an entry-point string
``"package.module:NAME"`` resolved with :mod:`importlib` (as Gymnasium resolves its
environments' entry points), or None for :data:`DEFAULT_PROVIDER`.

The default: the readers never name a study.  :func:`set_default` chooses what a
directory is read against when no provider is given: :data:`NO_PROVIDER` until a caller
sets another.  The command line (:func:`safelsvi.cli.main`, the composition root) sets the
paper's (:data:`safelsvi.studies.paper_report.PROVIDER`), because safelsvi is the library
of one paper and its directories record no provider of their own; importing a module
never does.  :data:`NO_PROVIDER` (or
``"none"``, ``safelsvi plot --provider none``) reads a directory with nothing but its files;
another study passes its own, or an entry point ``"module:NAME"``.  Adding an environment or
a study needs no edit to the loader, the figures or the report.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

__all__ = ["NO_PROVIDER", "Provider", "default", "resolve", "set_default"]


@dataclass(frozen=True)
class Provider:
    """A study's reading of its results directories (every part optional).

    Attributes:
        name: shown nowhere; for messages.
        families: display name -> the hyperparameter values that define a named family
            (a group whose run config has all of them is "<name> radii").
        figures: ``(after, function)``: the figure function ``function(data, fig_dir)``
            drawn right after the generic figure function named ``after`` ("" first).
        claims: ``claims(data)`` -> the report's claims (``safelsvi.analysis.report.
            Claim``), in order.
        sections: ``sections(data, claims)`` -> Markdown lines placed after the key numbers.
    """

    name: str
    families: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    figures: Sequence[tuple[str, Callable[..., Any]]] = ()
    claims: Callable[[Any], list[Any]] | None = None
    sections: Callable[[Any, list[Any]], list[str]] | None = None


#: Nothing but the files.
NO_PROVIDER = Provider("none")

_default: list[Provider] = [NO_PROVIDER]


def set_default(provider: Provider) -> None:
    """The provider :func:`resolve` returns for None (see the module docstring)."""
    if not isinstance(provider, Provider):
        raise TypeError(f"the default provider must be a Provider, got {provider!r}")
    _default[0] = provider


def default() -> Provider:
    """The provider used when none is given."""
    return _default[0]


def resolve(provider: Provider | str | None = None) -> Provider:
    """A :class:`Provider` from itself, an entry point ``"module:NAME"``, ``"none"`` or None
    (:func:`default`); ValueError with a one-line message otherwise."""
    if provider is None:
        return default()
    if isinstance(provider, Provider):
        return provider
    if provider == "none":
        return NO_PROVIDER
    if not isinstance(provider, str) or ":" not in provider:
        raise ValueError(f"provider must be a Provider or an entry point 'module:NAME', "
                         f"got {provider!r}")
    module, _, name = provider.partition(":")
    try:
        obj = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as exc:
        raise ValueError(f"provider {provider!r} cannot be loaded: {exc}") from None
    if not isinstance(obj, Provider):
        raise ValueError(f"provider {provider!r} is a {type(obj).__name__}, not a Provider")
    return obj
