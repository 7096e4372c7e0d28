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
