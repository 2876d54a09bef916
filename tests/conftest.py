"""Test-suite set-up: the shared helpers in tests/helpers/ (toy environments and sources, tiny
configs) import as plain modules from any test folder."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent / "helpers"))
