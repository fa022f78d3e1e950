"""The ``phasemodels`` command line, end to end through a real subprocess."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import save_file

import inference
from helpers.processes import run_cli
from phasemodels.io import load_demonstrations, save_demonstrations
from phasemodels.model import InputDrivenARHMM
from phasemodels.modelfile import load_model
from phasemodels.synthetic import reference_model, sample_demonstrations

@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    """Two 300-sample demonstrations of a 2-phase model, and a model fitted on them by the CLI."""
    directory = tmp_path_factory.mktemp("cli")
    paths = save_demonstrations(sample_demonstrations(reference_model(2), 2, 300, seed=0), directory)
    model_path = directory / "model.safetensors"
    fit = run_cli("fit", *paths, "--phases", 2, "--restarts", 1, "--seed", 0, "--out", model_path, cwd=directory)
    assert fit.returncode == 0, fit.stderr
    return directory, paths, model_path


def test_fit_save_load_segment_matches_the_python_api(workspace):
    directory, paths, model_path = workspace
    labels = directory / "labels.csv"
    result = run_cli("segment", model_path, paths[0], "--out", labels, cwd=directory)
    assert result.returncode == 0, result.stderr
    table = pd.read_csv(labels)
    assert list(table.columns) == ["time", "phase", "filtered_phase", "p_0", "p_1"]
    demos = load_demonstrations(paths)
    demo = demos[0]
    assert len(table) == demo.num_samples
    # The same fit done in Python: same data, seed and restarts, the default (contact) model on both sides.
    model = InputDrivenARHMM(2)
    inference.fit_em(model, demos, restarts=1, seed=0)
    loaded, header = load_model(model_path)
    assert header.fit["restarts"] == 1 and header.fit["method"] == "em" and header.config.preset_name() == "contact"
    for reference in (model, loaded):
        gamma = inference.posterior(reference, demo).gamma.numpy()
        expected = np.concatenate([gamma, gamma[-1:]])  # the last sample repeats the last step
        # CSV holds repr-exact floats; 1e-9 covers summation-order differences between processes.
        np.testing.assert_allclose(table[["p_0", "p_1"]].to_numpy(), expected, rtol=0, atol=1e-9)
    path = inference.viterbi(loaded, demo).numpy()
    np.testing.assert_array_equal(table["phase"].to_numpy(), np.append(path, path[-1]))
    online = inference.filtered(loaded, demo).filtered.numpy().argmax(-1)
    np.testing.assert_array_equal(table["filtered_phase"].to_numpy(), np.append(online, online[-1]))
    np.testing.assert_array_equal(table["time"].to_numpy(), demo.time)
    # Without --out the same CSV goes to standard output.
    printed = run_cli("segment", model_path, paths[0], cwd=directory)
    assert printed.returncode == 0 and printed.stdout == labels.read_text()


def test_select_prints_the_table_and_picks_the_true_k(workspace):
    directory, paths, _ = workspace
    plot = directory / "selection.png"
    # 30 iterations bound the time of the over-fitted K = 3, whose BIC is far behind either way.
    result = run_cli(
        "select", *paths, "--max-phases", 3, "--restarts", 1, "--max-iter", 30, "--plot", plot, cwd=directory
    )
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert lines[0].split() == ["K", "log_likelihood", "num_parameters", "bic", "aic", "converged"]
    assert [line.split()[0] for line in lines[1:4]] == ["1", "2", "3"]
    # BIC of K = 2 beats K = 1 and K = 3 by about 380 and 240 on these 598 steps.
    assert lines[-1] == "chosen K = 2 (by bic)"
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_fit_never_overwrites_without_force(workspace):
    directory, paths, model_path = workspace
    before = model_path.read_bytes()
    result = run_cli("fit", paths[0], "--phases", 1, "--out", model_path, cwd=directory)
    assert result.returncode == 2
    assert result.stderr.strip() == f"phasemodels fit: error: {model_path}: exists already; pass --force to replace it"
    assert model_path.read_bytes() == before


def test_robot_subcommands_are_imported_only_when_asked_for():
    code = (
        "import sys; from phasemodels.cli import build_parser; build_parser('fit'); "
        "sys.exit(1 if any(m.split('.')[0] == 'robot' for m in sys.modules) else 0)"
    )
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


@pytest.mark.parametrize("argv", [["--help"], ["fit", "--help"], ["segment", "--help"], ["nonsense"]])
def test_help_and_argument_errors_import_no_torch(argv):
    code = (
        "import sys; from phasemodels.cli import main\n"
        f"try:\n    main({argv!r})\nexcept SystemExit:\n    pass\n"
        "sys.exit(1 if 'torch' in sys.modules else 0)"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, "torch was imported"


def _write(directory, name, text):
    path = directory / name
    path.write_text(text)
    return path


def _demo_csv(rows=5, quaternion=False, torque=False):
    """A small valid demonstration file's text, as a DataFrame to spoil."""
    table = {"time": np.arange(rows) * 0.01, "x": np.linspace(0, 0.01, rows), "y": 0.0, "z": 0.1}
    if quaternion:
        table.update(qx=0.0, qy=0.0, qz=0.0, qw=1.0)
    table.update(fx=0.0, fy=0.0, fz=np.linspace(0, 5, rows))
    if torque:
        table.update(tx=0.0, ty=0.0, tz=0.0)
    return pd.DataFrame(table)


def _bad_demo(kind):
    """(file text, what the one error line must contain besides the file name)."""
    frame = _demo_csv()
    if kind == "missing column":
        return frame.drop(columns="fz").to_csv(index=False), "column 'fz'"
    if kind == "nan":
        frame.loc[2, "y"] = np.nan
        return frame.to_csv(index=False, na_rep="nan"), "column 'y' and row 3"
    if kind == "inf":
        frame.loc[3, "fx"] = np.inf
        return frame.to_csv(index=False), "column 'fx' and row 4"
    if kind == "time not increasing":
        frame.loc[3, "time"] = frame.loc[2, "time"]
        return frame.to_csv(index=False), "column 'time' and row 4"
    if kind == "empty":
        return "", "file is empty"
    if kind == "header only":
        return ",".join(frame.columns) + "\n", "no data rows"
    if kind == "text value":
        frame = frame.astype(object)
        frame.loc[1, "z"] = "ten"
        return frame.to_csv(index=False), "column 'z' and row 2"
    if kind == "non-unit quaternion":
        frame = _demo_csv(quaternion=True)
        frame.loc[2, "qw"] = 2.0
        return frame.to_csv(index=False), "row 3"
    if kind == "columns differ from the model's":
        return _demo_csv(torque=True).to_csv(index=False), "'tx', 'ty', 'tz'"
    raise AssertionError(kind)


DEMO_PROBLEMS = [
    "missing column", "nan", "inf", "time not increasing", "empty", "header only", "text value",
    "non-unit quaternion", "columns differ from the model's",
]


@pytest.mark.parametrize("kind", DEMO_PROBLEMS)
def test_bad_demonstration_gives_one_line_and_no_output(workspace, kind, tmp_path):
    directory, _, model_path = workspace
    text, where = _bad_demo(kind)
    bad = _write(tmp_path, "bad.csv", text)
    out = tmp_path / "labels.csv"
    result = run_cli("segment", model_path, bad, "--out", out, cwd=tmp_path)
    _assert_bad_input(result, str(bad), where.replace(" and ", ", "))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.csv"]  # no output, no temporary file


def _assert_bad_input(result, *fragments):
    """Exit status 2, nothing on stdout, exactly one stderr line holding every fragment, no traceback."""
    assert result.returncode == 2, (result.stdout, result.stderr)
    lines = result.stderr.splitlines()
    assert len(lines) == 1, result.stderr
    assert "Traceback" not in result.stderr
    for fragment in fragments:
        assert fragment in lines[0], (fragment, lines[0])


def test_bad_input_of_fit_leaves_no_model(workspace, tmp_path):
    _, paths, _ = workspace
    text, _ = _bad_demo("nan")
    bad = _write(tmp_path, "bad.csv", text)
    out = tmp_path / "model.safetensors"
    result = run_cli("fit", paths[0], bad, "--phases", 2, "--out", out, cwd=tmp_path)
    _assert_bad_input(result, str(bad), "column 'y', row 3")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.csv"]


@pytest.mark.parametrize("kind", ["truncated", "unknown version"])
def test_bad_model_file_gives_one_line_and_no_output(workspace, kind, tmp_path):
    directory, paths, model_path = workspace
    bad = tmp_path / "model.safetensors"
    if kind == "truncated":
        data = model_path.read_bytes()
        bad.write_bytes(data[: len(data) // 2])
        where = "not a readable safetensors model file"
    else:
        with safe_open(str(model_path), framework="pt") as handle:
            tensors = {name: handle.get_tensor(name) for name in handle.keys()}
            metadata = dict(handle.metadata(), format_version="2")
        save_file(tensors, str(bad), metadata=metadata)
        where = "version '2'"
    out = tmp_path / "labels.csv"
    result = run_cli("segment", bad, paths[0], "--out", out, cwd=tmp_path)
    _assert_bad_input(result, str(bad), where)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.safetensors"]


# -- in this process: bounds, magnitudes, numerical failures, bags ------------------------


@pytest.fixture(scope="module")
def small_demos(tmp_path_factory):
    """Two 120-sample demonstrations of a 2-phase model."""
    directory = tmp_path_factory.mktemp("small")
    return [str(path) for path in save_demonstrations(sample_demonstrations(reference_model(2), 2, 120, seed=0), directory)]


def _main_fails(argv, capsys, *fragments):
    """``phasemodels.cli.main(argv)`` exits 2 with one stderr line holding every fragment."""
    from phasemodels.cli import main

    status = main([str(word) for word in argv])
    err = capsys.readouterr().err
    assert status == 2 and len(err.splitlines()) == 1 and "Traceback" not in err, (status, err)
    for fragment in fragments:
        assert fragment in err, (fragment, err)
    return err


@pytest.mark.parametrize(
    "arguments, option",
    [(["fit", "--phases", 200], "--phases 200"), (["fit", "--phases", "auto", "--max-phases", 200], "--max-phases 200"),
     (["select", "--max-phases", 200], "--max-phases 200"), (["select", "--min-phases", 150, "--max-phases", 200], "200")],
    ids=["fit", "fit-auto", "select", "select-min"],
)
def test_phase_counts_beyond_what_the_data_support_are_refused(small_demos, tmp_path, capsys, arguments, option):
    command, *options = arguments
    out = ["--out", tmp_path / "model.safetensors"] if command == "fit" else []
    # The paper's model: 238 steps of 3 values observed: 714 values; 11 phases have 777 free parameters.
    _main_fails([command, *small_demos, "--preset", "paper", *options, *out], capsys, option, "support at most 10 phases", "777 free parameters")
    assert list(tmp_path.iterdir()) == []


def test_phase_bound_counts_memory_too(small_demos):
    from phasemodels.selection import max_supported_phases

    demos = load_demonstrations(small_demos)
    assert max_supported_phases(demos, preset="paper").phases == 10
    bound = max_supported_phases(demos, memory_bytes=10**6, preset="paper")
    assert bound.phases < 10 and "GB for the E-step's tensors" in bound.reason


def test_numbers_a_fit_cannot_standardise_are_refused_before_fitting(small_demos, tmp_path, capsys):
    frame = pd.read_csv(small_demos[0])
    frame.loc[10, "x"] = 1e300
    bad = tmp_path / "bad.csv"
    frame.to_csv(bad, index=False)
    _main_fails(["fit", small_demos[1], bad, "--phases", 1, "--out", tmp_path / "m.safetensors"], capsys,
                f"{bad} (column 'x'): values too large")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.csv"]


@pytest.mark.parametrize("failure", [torch.linalg.LinAlgError("linalg.cholesky: the input is not positive-definite"),
                                     FloatingPointError("EM objective became nan at iteration 0")], ids=["linalg", "nan"])
def test_numerical_failure_of_a_fit_is_one_line_naming_the_files(small_demos, tmp_path, capsys, monkeypatch, failure):
    def fail(*args, **kwargs):
        raise failure

    monkeypatch.setattr(inference, "fit_em", fail)
    _main_fails(["fit", *small_demos, "--phases", 1, "--out", tmp_path / "m.safetensors"], capsys,
                ", ".join(small_demos), "fitting failed numerically", str(failure).split(":")[0], "--ridge")
    assert list(tmp_path.iterdir()) == []


def test_select_force_replaces_only_its_plot(small_demos, tmp_path, capsys):
    from phasemodels.cli import main

    plot = tmp_path / "bic.png"
    plot.write_text("an old plot")
    argv = ["select", *small_demos, "--preset", "paper", "--max-phases", "1", "--restarts", "1", "--max-iter", "5",
            "--plot", str(plot)]
    _main_fails(argv, capsys, f"{plot}: exists already")
    assert plot.read_text() == "an old plot"
    assert main(argv + ["--force"]) == 0
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_garbage_bag_is_one_line_naming_it(tmp_path, capsys):
    bag = tmp_path / "junk"
    bag.mkdir()
    (bag / "metadata.yaml").write_bytes(bytes(range(128, 256)))
    _main_fails(["fit", bag, "--pose-topic", "/pose", "--wrench-topic", "/ft", "--out", tmp_path / "m.safetensors"],
                capsys, f"{bag}: cannot read the bag")
