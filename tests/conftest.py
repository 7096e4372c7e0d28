"""Test-suite settings shared by every test.

The whole suite runs in safelsvi's debug mode: at every step of every safe algorithm
whose configuration claims the safety guarantee, the estimated safe set is checked to
hold no truly unsafe candidate (``SAFELSVI_DEBUG_SAFETY=1``; subprocesses inherit it).
"""

import os

os.environ.setdefault("SAFELSVI_DEBUG_SAFETY", "1")
