"""The repository root and the ``phasemodels`` command line run in a child process."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def child_environment(**variables: str) -> dict[str, str]:
    """This process's environment for a child that imports the working tree, single-threaded."""
    return dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT), **variables)


def run_cli(*arguments, cwd) -> subprocess.CompletedProcess:
    """Run ``python -m phasemodels.cli ARGUMENTS`` and return the completed process."""
    return subprocess.run(
        [sys.executable, "-m", "phasemodels.cli", *map(str, arguments)],
        cwd=cwd, env=child_environment(), capture_output=True, text=True, timeout=300,
    )
