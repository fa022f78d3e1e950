"""Every notebook in notebooks/ executes at its small size (jupytext + nbclient, python3 kernel)."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

jupytext = pytest.importorskip("jupytext")
nbclient = pytest.importorskip("nbclient")

NOTEBOOKS = sorted((Path(__file__).parent.parent / "notebooks").glob("*.py"))
CELL_TIMEOUT = 300  # s: a generous cap per cell on a loaded 2-core CI machine


def test_the_python3_kernel_is_found():
    from jupyter_client.kernelspec import KernelSpecManager

    assert "python3" in KernelSpecManager().find_kernel_specs()  # ipykernel alone provides it


def test_notebooks_are_present():
    assert {path.stem for path in NOTEBOOKS} >= {"model_comparison", "force_vs_state", "paper_figures"}


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[path.stem for path in NOTEBOOKS])
def test_notebook_runs(path, tmp_path, monkeypatch):
    monkeypatch.delenv("PHASEMODELS_FULL", raising=False)
    monkeypatch.setenv("PHASEMODELS_FIGURES", str(tmp_path))  # leave docs/figures alone
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    notebook = jupytext.read(path)
    client = nbclient.NotebookClient(
        notebook, timeout=CELL_TIMEOUT, kernel_name="python3", resources={"metadata": {"path": str(path.parent)}}
    )
    started = time.perf_counter()
    client.execute()  # raises CellExecutionError naming the failing cell
    print(f"{path.name}: {time.perf_counter() - started:.1f} s")
    assert list(tmp_path.glob("*.png")), f"{path.name} saved no figure"
