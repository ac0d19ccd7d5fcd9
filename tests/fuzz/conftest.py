"""The fuzz tests drive the robustness suite's own targets (bench/extremes/fuzz.py)."""

import sys

from tests.conftest import REPO

if str(REPO / "bench") not in sys.path:
    sys.path.insert(0, str(REPO / "bench"))
