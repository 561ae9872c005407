"""The repository root on ``sys.path``, for the benchmarks that reuse the test suite's tools.

``python benchmarks/NAME.py`` puts ``benchmarks/`` on ``sys.path``, not the repository root,
so ``tests.helpers`` (the fuzz kit and campaigns of ``tests/fuzz``) would not import. A
benchmark that needs them imports this module first (``import _repo``), before any
``tests.helpers`` import; the project's own packages come from the installed project.
"""

from __future__ import annotations

import sys
from pathlib import Path

#: The repository root (the folder above ``benchmarks/``).
ROOT = Path(__file__).resolve().parents[1]

if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
