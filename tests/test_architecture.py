"""The package's import structure: no cycle, no import hidden in a function, layers respected.

Every module under ``src/safelsvi`` is parsed with :mod:`ast` (nothing is imported), and
every import of a safelsvi module is collected, at module level and inside functions.
``from safelsvi.x import y`` counts as an import of the module ``safelsvi.x.y`` when ``y``
is a submodule, else of ``safelsvi.x`` (the package's ``__init__``).  Three rules:

(a) the module graph has no cycle: no two modules import each other, directly or through
    others.  A package's ``__init__`` importing its own submodules is an ordinary edge and
    needs no exception: a submodule that imports a sibling (``from safelsvi.checks.core
    import ...``) makes an edge to the sibling, not to the package, so the edge from the
    package to its submodules only closes a cycle if a submodule imports the package's
    ``__init__`` itself, which is a real cycle.
(b) no import of a safelsvi module sits inside a function (lazy imports of optional
    third-party packages, matplotlib, pyarrow, ray, tqdm, numba, are not affected);
(c) imports run only downward in the layer order, bottom to top:
    problem, estimators, kernels, theory, validation, version -> envs, checks -> agents
    -> analysis (reading) -> running -> studies -> cli -> the package's ``__init__`` and
    ``__main__`` (which re-export or start the layers and are imported by none of them).
"""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"
PACKAGE = "safelsvi"

#: layer of a module: its name or the longest prefix of its name listed here
LAYERS = {
    "safelsvi.problem": 0,
    "safelsvi.estimators": 0,
    "safelsvi.kernels": 0,
    "safelsvi.kernels_numba": 0,
    "safelsvi.theory": 0,
    "safelsvi.validation": 0,
    "safelsvi.version": 0,
    "safelsvi.envs": 1,
    "safelsvi.checks": 1,
    "safelsvi.agents": 2,
    "safelsvi.analysis": 3,  # reading results directories: imports nothing of running
    "safelsvi.running": 4,
    "safelsvi.studies": 5,
    "safelsvi.cli": 6,
    "safelsvi": 7,  # the package's __init__ (re-exports) and __main__
}

#: The deliberate imports at call time: the command line looks the figures and the report
#: up when it writes them, so that a missing plotting extra (or a module replaced in
#: sys.modules) is skipped with a message instead of failing the run; cli is the top layer,
#: so this dodges no circle (the edges still count in the search for cycles).  And the
#: kernels import their compiled twin when a run first needs it.
AT_CALL_TIME = {("safelsvi.cli", "safelsvi.analysis.plots"),
                ("safelsvi.cli", "safelsvi.analysis.report"),
                # numba's import and the load of its compiled kernel (about a second) are
                # paid only by the runs that do enough work to win them back
                ("safelsvi.kernels", "safelsvi.kernels_numba")}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(SRC).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in sorted((SRC / PACKAGE).rglob("*.py"))}


MODULES = _modules()


class _Imports(ast.NodeVisitor):
    """(imported module, inside a function?) of every import of a safelsvi module."""

    def __init__(self, name: str, is_package: bool) -> None:
        self.name, self.is_package = name, is_package
        self.depth = 0
        self.found: list[tuple[str, bool, int]] = []
        self.dynamic: list[tuple[str, int]] = []

    def _function(self, node: ast.AST) -> None:
        self.depth += 1
        self.generic_visit(node)
        self.depth -= 1

    visit_FunctionDef = visit_AsyncFunctionDef = visit_Lambda = _function

    def _add(self, module: str, node: ast.AST) -> None:
        if module == PACKAGE or module.startswith(PACKAGE + "."):
            self.found.append((module, self.depth > 0, node.lineno))

    def visit_Constant(self, node: ast.Constant) -> None:
        """A string that is a safelsvi module's name, or an entry point "module:NAME", is
        a dynamic import (importlib, a plug-in default): an edge like any other."""
        text = node.value if isinstance(node.value, str) else ""
        module = text.partition(":")[0]
        if module in MODULES and (":" in text or text == module) and module != PACKAGE:
            self._add(module, node)
            self.dynamic.append((module, node.lineno))

    def visit_Import(self, node: ast.Import) -> None:
        for alias in node.names:
            self._add(alias.name, node)

    def visit_ImportFrom(self, node: ast.ImportFrom) -> None:
        base = node.module or ""
        if node.level:  # relative: from the importing module's package
            package = self.name.split(".")
            if not self.is_package:
                package.pop()
            package = package[: len(package) - (node.level - 1)]
            base = ".".join(package + ([base] if base else []))
        for alias in node.names:
            sub = f"{base}.{alias.name}"
            self._add(sub if sub in MODULES else base, node)


def _imports() -> list[tuple[str, str, bool, int]]:
    """(importer, imported, inside a function?, line) over the whole package."""
    out = []
    for name, path in MODULES.items():
        visitor = _Imports(name, path.name == "__init__.py")
        visitor.visit(ast.parse(path.read_text(encoding="utf-8"), filename=str(path)))
        out += [(name, imported, inside, line) for imported, inside, line in visitor.found
                if imported != name]
    return out


IMPORTS = _imports()


def _layer(module: str) -> int:
    if module == "safelsvi.__main__":
        return LAYERS[PACKAGE]
    parts = module.split(".")
    for n in range(len(parts), 0, -1):
        prefix = ".".join(parts[:n])
        if prefix in LAYERS:
            return LAYERS[prefix]
    raise AssertionError(f"{module} has no layer: add it to LAYERS in {__file__}")


def _violations() -> dict[str, list[tuple[str, str, int]]]:
    found: dict[str, list[tuple[str, str, int]]] = defaultdict(list)
    for importer, imported, inside, line in IMPORTS:
        if inside:
            found["function"].append((importer, imported, line))
        if _layer(importer) < _layer(imported):
            found["upward"].append((importer, imported, line))
    return found


def test_every_module_is_parsed_and_has_a_layer():
    assert "safelsvi.running.worker" in MODULES and "safelsvi.checks.protocol" in MODULES
    for name in MODULES:
        _layer(name)
    # the collector sees the imports the package is made of
    assert ("safelsvi.running.runner", "safelsvi.running.backends", False) in {
        (a, b, inside) for a, b, inside, _ in IMPORTS}


def test_no_import_cycle():
    graph: dict[str, set[str]] = defaultdict(set)
    for importer, imported, _, _ in IMPORTS:
        graph[importer].add(imported)
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []
    cycles: list[list[str]] = []

    def visit(node: str) -> None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                cycles.append([*path[path.index(nxt):], nxt])
            elif nxt not in state:
                visit(nxt)
        path.pop()
        state[node] = 2

    for node in sorted(MODULES):
        if node not in state:
            visit(node)
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c) for c in cycles)


def test_no_import_of_safelsvi_inside_a_function():
    found = [(a, b, line) for a, b, line in _violations()["function"]
             if (a, b) not in AT_CALL_TIME]
    assert AT_CALL_TIME <= {(a, b) for a, b, _ in _violations()["function"]}  # still needed
    assert not found, "imports of safelsvi modules inside functions (move them to the " \
                      "module top): " + ", ".join(f"{a}:{line} imports {b}" for a, b, line in found)


def test_imports_run_only_downward():
    found = _violations()["upward"]
    assert not found, "imports against the layer order: " + ", ".join(
        f"{a} (layer {_layer(a)}):{line} imports {b} (layer {_layer(b)})" for a, b, line in found)


def test_the_protocol_members_are_listed_once_in_problem():
    from safelsvi.problem import PROTOCOL_ATTRIBUTES, PROTOCOL_METHODS, SafeLinearMDP

    tree = ast.parse(MODULES["safelsvi.problem"].read_text(encoding="utf-8"))
    cls = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "SafeLinearMDP")
    attributes = [n.target.id for n in cls.body if isinstance(n, ast.AnnAssign)]
    methods = [n.name for n in cls.body if isinstance(n, ast.FunctionDef)]
    assert SafeLinearMDP.__name__ == "SafeLinearMDP"
    assert list(PROTOCOL_ATTRIBUTES) == attributes
    assert list(PROTOCOL_METHODS) == methods
