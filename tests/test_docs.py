"""The documentation site: it builds with warnings as errors, and its examples run.

Every ``python`` code block of a page under ``docs/`` is executed (from the repository
root, in a fresh namespace), unless an HTML comment ``<!-- fragment ... -->`` stands on the
line before it: a fragment of a file shown in place, which runs as part of that file.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
_BLOCK = re.compile(r"(?ms)^(<!-- fragment[^\n]*-->\n)?```python\n(.*?)^```")


def _examples() -> list[tuple[str, int, str]]:
    out = []
    for page in sorted(DOCS.glob("*.md")):
        for n, m in enumerate(_BLOCK.finditer(page.read_text(encoding="utf-8"))):
            if m.group(1) is None:
                out.append((page.name, n, m.group(2)))
    return out


EXAMPLES = _examples()


def test_the_pages_have_examples_to_run():
    assert {page for page, _, _ in EXAMPLES} >= {"concepts.md"}


@pytest.mark.parametrize(("page", "index", "code"), EXAMPLES,
                         ids=[f"{p}-{i}" for p, i, _ in EXAMPLES])
def test_a_documented_example_runs(page, index, code, monkeypatch):
    monkeypatch.chdir(ROOT)
    exec(compile(code, f"docs/{page} (example {index})", "exec"), {"__name__": "__doc__"})


def test_the_site_builds_with_warnings_as_errors(tmp_path):
    pytest.importorskip("sphinx")
    pytest.importorskip("myst_parser")
    pytest.importorskip("furo")
    res = subprocess.run([sys.executable, "-m", "sphinx", "-W", "--keep-going", "-q", "-b",
                          "html", str(DOCS), str(tmp_path / "html")],
                         capture_output=True, text=True, cwd=ROOT)
    assert res.returncode == 0, res.stderr[-3000:]
    index = (tmp_path / "html" / "index.html").read_text(encoding="utf-8")
    for page in ("getting-started", "concepts", "byo-env", "tuning", "reproducing",
                 "benchmarks", "architecture", "api"):
        assert f'href="{page}.html"' in index, page
    api = (tmp_path / "html" / "api.html").read_text(encoding="utf-8")
    for name in ("safelsvi.train", "safelsvi.check_env", "safelsvi.NCSLSVI",
                 "safelsvi.running.run_experiment", "safelsvi.NCSLSVIConfig"):
        assert f'id="{name}"' in api, name
