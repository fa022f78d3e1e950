"""``phasemodels segment --plot``: the figure a person checks a segmentation with."""

from __future__ import annotations

import struct
import subprocess
import sys
import warnings

import pandas as pd
import pytest

from helpers.processes import child_environment, run_cli
from phasemodels.cli import main
from phasemodels.io import save_demonstration
from robot.sim import simulate_demonstrations

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def segmented(tmp_path_factory):
    """Two simulated corner demonstrations as files and a 3-phase model fitted on them."""
    directory = tmp_path_factory.mktemp("segment_plot")
    paths = [save_demonstration(demo, directory / f"corner_{i}.csv") for i, demo in
             enumerate(simulate_demonstrations("corner", 2, seed=0))]
    model = directory / "model.safetensors"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a short fit's convergence is not what this module tests
        assert main(["fit", *map(str, paths), "--phases", "3", "--restarts", "1", "--max-iter", "20",
                     "--no-primitives", "--out", str(model)]) == 0
    return directory, paths, model


def _png_size(path) -> tuple[int, int]:
    """Width and height from a PNG file's header chunk."""
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE and data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def test_segment_plot_writes_a_png_beside_the_labels(segmented, tmp_path):
    directory, paths, model = segmented
    figure, labels = tmp_path / "corner.png", tmp_path / "labels.csv"
    result = run_cli("segment", model, paths[1], "--out", labels, "--plot", figure, cwd=tmp_path)
    assert result.returncode == 0 and result.stderr == "", result.stderr
    width, height = _png_size(figure)
    # Four panels (position, force, smoothed, filtered) of 10 x 1.9 inches at 120 dpi.
    assert (width, height) == (1200, 912)
    assert figure.stat().st_size > 30_000  # curves and shading, not an empty canvas
    assert len(pd.read_csv(labels)) == len(pd.read_csv(paths[1]))
    assert sorted(path.name for path in tmp_path.iterdir()) == ["corner.png", "labels.csv"]  # no temporary left


def test_an_existing_figure_is_replaced_only_with_force(segmented, tmp_path, capsys):
    directory, paths, model = segmented
    figure = tmp_path / "corner.png"
    figure.write_text("keep me\n")
    assert main(["segment", str(model), str(paths[0]), "--plot", str(figure)]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err == f"phasemodels segment: error: {figure}: exists already; pass --force to replace it\n"
    assert figure.read_text() == "keep me\n"
    assert main(["segment", str(model), str(paths[0]), "--plot", str(figure), "--force"]) == 0
    assert figure.read_bytes()[:8] == PNG_SIGNATURE


@pytest.mark.parametrize(
    "plot, out, words",
    [("corner.xyz", None, "unknown figure format '.xyz'"), ("same.png", "same.png", "--plot same.png: is also --out"),
     ("MODEL", None, "is also an input")],
)
def test_a_figure_that_cannot_be_written_is_refused_before_the_work(segmented, tmp_path, capsys, monkeypatch, plot, out, words):
    directory, paths, model = segmented
    monkeypatch.chdir(tmp_path)
    argv = ["segment", str(model), str(paths[0]), "--plot", str(model) if plot == "MODEL" else plot]
    before = model.read_bytes()
    assert main([*argv, *(["--out", out] if out else []), "--force"]) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and words in err, err
    assert list(tmp_path.iterdir()) == [] and model.read_bytes() == before


def test_matplotlib_is_imported_only_when_a_figure_is_asked_for(segmented, tmp_path):
    directory, paths, model = segmented
    code = (
        "import sys\nfrom phasemodels.cli import main\n"
        f"assert main(['segment', {str(model)!r}, {str(paths[0])!r}, *sys.argv[1:], '--out', 'labels.csv']) == 0\n"
        "sys.exit(3 if 'matplotlib' in sys.modules else 0)"
    )
    for flags, status in (([], 0), (["--plot", "corner.png"], 3)):  # 3: matplotlib was imported
        result = subprocess.run([sys.executable, "-c", code, *flags], env=child_environment(), capture_output=True,
                                text=True, cwd=tmp_path, timeout=300)
        assert result.returncode == status, result.stderr
        (tmp_path / "labels.csv").unlink()
