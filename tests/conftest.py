"""Test-suite settings shared by every test.

The whole suite runs in safelsvi's debug mode: at every step of every safe algorithm
whose configuration claims the safety guarantee, the estimated safe set is checked to
hold no truly unsafe candidate (``SAFELSVI_DEBUG_SAFETY=1``; subprocesses inherit it).
"""

import os

os.environ.setdefault("SAFELSVI_DEBUG_SAFETY", "1")

# The command line is the composition root that reads results directories against the
# paper's claims (safelsvi.cli.main sets the default provider); the suite composes the same
# way once, so that a test calling the readers directly does not depend on test order.
from safelsvi.analysis import provider as _provider
from safelsvi.studies import paper_report as _paper_report

_provider.set_default(_paper_report.PROVIDER)


def pytest_collection_modifyitems(config, items):
    """Tests of HighwayMerge-v0 (their node id names it or docs/highway.md, or they carry
    the ``highway`` marker) are skipped when highway-env, the ``highway`` extra, is not
    installed."""
    import pytest

    from safelsvi.envs.highway import highway_available

    if highway_available():
        return
    skip = pytest.mark.skip(reason="highway-env is not installed (pip install "
                                   "'safelsvi[highway]')")
    for item in items:
        if ("HighwayMerge" in item.nodeid or "highway.md" in item.nodeid
                or item.get_closest_marker("highway")):
            item.add_marker(skip)
