"""The README's main job, `phasemodels demo`, runs end to end and writes its report."""

import subprocess
import sys

import pytest

from phasemodels.modelheader import read_header
from robot.commands import DEMO_FILES
from robot.sim import DemonstratorOptions

pytestmark = pytest.mark.slow


def test_demo_writes_the_report(tmp_path):
    out = tmp_path / "demo-output"
    completed = subprocess.run(
        [sys.executable, "-m", "phasemodels.cli", "demo", "--out", str(out)], capture_output=True, text=True, timeout=600
    )
    assert completed.returncode == 0, completed.stderr
    assert "reached the end of the valley" in completed.stdout
    for name in DEMO_FILES:
        assert (out / name).stat().st_size > 0, name
    # The model file says the rate it was fitted at, which segment resamples recordings onto.
    assert read_header(out / "model.safetensors")["sample_period"] == pytest.approx(DemonstratorOptions().sample_period)
    again = subprocess.run([sys.executable, "-m", "phasemodels.cli", "demo", "--out", str(out)], capture_output=True, text=True)
    assert again.returncode == 2 and "exists already" in again.stderr  # nothing is overwritten without --force
