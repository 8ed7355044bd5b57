"""Static check of the whole tree with pyflakes (pinned in requirements-test.txt)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_pyflakes_is_clean() -> None:
    proc = subprocess.run([sys.executable, "-m", "pyflakes", "eqdrive_ros", "test", "bench", "setup.py"],
                          cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr
