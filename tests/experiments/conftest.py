"""Shared fixtures of the experiment tests: a tiny spec and its serial reference results.

(Helpers are fixtures, not imports: ``tests/conftest.py`` also exists, so the module name
``conftest`` is ambiguous.)
"""

from __future__ import annotations

import copy
import shutil
from pathlib import Path

import pytest

from safelsvi.running import run_experiment, spec_from_dict

#: Small but covering: two environments, three algorithms, a swept int (k_prime) and a
#: swept float (lam, null for the safe baseline), snapshots, two seeds.
TINY = {
    "name": "tiny",
    "root_seed": 7,
    "episodes": 20,
    "seeds": "0-1",
    "snapshot_episodes": [0, 10],
    "grid": [
        {"env": "Merge-v0", "algorithm": "ncs-lsvi",
         "hyperparameters": {"k_prime": [1, 5], "beta_2_form": "logdet", "lam": 0.5}},
        {"env": "LinearMDP-v0", "algorithm": ["lsvi-ucb", "safe-baseline"], "episodes": 30},
    ],
}


def _tiny_spec(**overrides):
    return spec_from_dict({**copy.deepcopy(TINY), **overrides}, "tiny")


def _snapshot_tree(root: Path) -> dict[str, bytes | None]:
    """Every path under ``root`` -> its bytes (None for directories)."""
    root = Path(root)
    if not root.exists():
        return {}
    return {str(p.relative_to(root)): (None if p.is_dir() else p.read_bytes())
            for p in sorted(root.rglob("*"))}


@pytest.fixture(scope="session")
def tiny_spec():
    """Factory: the tiny ExperimentSpec, with top-level keys of TINY overridden."""
    return _tiny_spec


@pytest.fixture(scope="session")
def tiny_data():
    return copy.deepcopy(TINY)


@pytest.fixture(scope="session")
def snapshot_tree():
    """Function: every path under a root -> its bytes (None for directories)."""
    return _snapshot_tree


@pytest.fixture(scope="session")
def reference_dir(tmp_path_factory) -> Path:
    """The tiny spec run serially, uninterrupted (read-only: copy it to modify)."""
    out = tmp_path_factory.mktemp("reference") / "results"
    run_experiment(_tiny_spec(), out, backend="serial", quiet=True)
    return out


@pytest.fixture
def reference_copy(reference_dir, tmp_path) -> Path:
    out = tmp_path / "copy"
    shutil.copytree(reference_dir, out)
    return out
