"""Recordings in their own conventions (column names, quaternion order, wrench sign) read as the contract's,
and the check that warns when a recording's force looks inverted."""

from __future__ import annotations

import warnings

import numpy as np
import pandas as pd
import pytest

from helpers.processes import run_cli
from phasemodels.cli import main
from phasemodels.conventions import FileConventions, parse_column_map
from phasemodels.demonstration import Demonstration
from phasemodels.exceptions import DemonstrationFileError
from phasemodels.force_sign import MIN_STEPS, ForceSignWarning, force_sign_evidence
from phasemodels.io import load_demonstration, load_demonstrations, save_demonstration
from phasemodels.synthetic import reference_model, sample_demonstrations
from robot.sim import simulate_demonstrations, write_demonstrations

# A recorder's own names: positions and forces by other names, the quaternion as four numbered columns, scalar first.
FOREIGN_NAMES = {"t": "time", "pos x": "x", "pos y": "y", "pos z": "z", "q0": "qw", "q1": "qx", "q2": "qy", "q3": "qz",
                 "Fx": "fx", "Fy": "fy", "Fz": "fz", "Tx": "tx", "Ty": "ty", "Tz": "tz"}
# Read by the column map onto the contract's slots qx, qy, qz, qw in order; --quaternion wxyz says they hold w, x, y, z.
COLUMN_MAP = "t=time,pos x=x,pos y=y,pos z=z,q0=qx,q1=qy,q2=qz,q3=qw,Fx=fx,Fy=fy,Fz=fz,Tx=tx,Ty=ty,Tz=tz"


def _foreign(contract_path, path):
    """The contract file at ``contract_path`` rewritten as that recorder writes it, with the tool's wrench on the
    environment (the contract's wrench negated)."""
    table = pd.read_csv(contract_path)
    table[["fx", "fy", "fz", "tx", "ty", "tz"]] *= -1.0
    table = table.rename(columns={contract: own for own, contract in FOREIGN_NAMES.items()})
    table[list(FOREIGN_NAMES)].to_csv(path, index=False)  # q0 .. q3 in order, scalar first
    return path


FOREIGN = FileConventions(quaternion="wxyz", wrench_sign="tool", columns=parse_column_map(COLUMN_MAP))


@pytest.fixture(scope="module")
def hose(tmp_path_factory):
    """A simulated hose demonstration (pose with orientation, force and torque) in the contract and as that
    recorder writes it, and a model fitted on the contract file."""
    directory = tmp_path_factory.mktemp("conventions")
    (contract,) = write_demonstrations("hose", 1, 0, directory)
    foreign = _foreign(contract, directory / "recorder.csv")
    model = directory / "model.safetensors"
    fit = ["fit", str(contract), "--phases", "2", "--restarts", "1", "--max-iter", "10", "--preset", "paper",
           "--no-primitives", "--out", str(model)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a short fit's convergence is not what this module tests
        assert main(fit) == 0
    return directory, contract, foreign, model


def test_a_recording_in_its_own_conventions_reads_as_the_contract_file(hose):
    _, contract, foreign, _ = hose
    expected = load_demonstration(contract)
    demo = load_demonstration(foreign, conventions=FOREIGN)
    assert demo.state_names == expected.state_names and demo.wrench_names == expected.wrench_names
    np.testing.assert_array_equal(demo.time, expected.time)
    np.testing.assert_array_equal(demo.wrench, expected.wrench)
    np.testing.assert_array_equal(demo.orientation_reference, expected.orientation_reference)
    np.testing.assert_allclose(demo.state, expected.state, rtol=0, atol=1e-12)  # the same chart of the same numbers
    # Read as scalar last, the same columns are other orientations (the hose turns by 90 degrees about z).
    misread = load_demonstration(foreign, conventions=FileConventions(wrench_sign="tool", columns=FOREIGN.columns))
    assert np.abs(misread.state[:, 3:] - expected.state[:, 3:]).max() > 0.5


def test_segment_reads_the_recording_with_the_flags_as_it_reads_the_contract_file(hose):
    directory, contract, foreign, model = hose
    expected = run_cli("segment", model, contract, cwd=directory)
    assert expected.returncode == 0, expected.stderr
    flags = ["--quaternion", "wxyz", "--wrench-sign", "tool", "--columns", COLUMN_MAP]
    result = run_cli("segment", model, foreign, *flags, cwd=directory)
    assert result.returncode == 0, result.stderr
    assert result.stdout == expected.stdout and result.stderr == ""
    plain = run_cli("segment", model, foreign, cwd=directory)
    assert plain.returncode == 2 and "required column missing" in plain.stderr and len(plain.stderr.splitlines()) == 1


@pytest.mark.parametrize(
    "flags, words",
    [
        (["--quaternion", "zyxw"], "--quaternion 'zyxw': expected one of xyzw, wxyz"),
        (["--wrench-sign", "sensor"], "--wrench-sign 'sensor': expected one of environment, tool"),
        (["--columns", "Fx"], "--columns 'Fx': 'Fx' is not FILE_NAME=NAME"),
        (["--columns", "Fx=force"], "'force', which is not a contract column"),
        (["--columns", "a=fx", "--columns", "b=fx"], "two columns are mapped onto 'fx'"),
        (["--columns", "a=fx,a=fy"], "'a' is mapped twice"),
        (["--columns", "Fx=fx"], "the column map names 'Fx', which the file does not have"),
        (["--columns", "fz=fx"], "renames a column onto 'fx', which the file has already"),
        (["--pose-topic", "/pose", "--wrench-topic", "/wrench", "--quaternion", "wxyz"], "--quaternion: for CSV and Parquet"),
    ],
)
def test_bad_conventions_are_one_line_naming_the_flag(hose, capsys, flags, words):
    directory, contract, _, model = hose
    assert main(["segment", str(model), str(contract), *flags]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and len(captured.err.splitlines()) == 1 and words in captured.err, captured.err
    assert captured.err.startswith("phasemodels segment: error: ")


@pytest.mark.parametrize("text", ["", "x", "=x", "a=", "a=b=c"])
def test_column_maps_that_are_no_map_are_refused(text):
    with pytest.raises(ValueError):
        parse_column_map(text)


def test_a_file_name_may_hold_an_equals_sign():
    assert parse_column_map(" F=x (N) = fx , t=time") == {"F=x (N)": "fx", "t": "time"}


@pytest.fixture(scope="module")
def sliding():
    """Simulated demonstrations that slide: the valley at 100 Hz and 500 Hz, the corner at 100 Hz."""
    return [*simulate_demonstrations("valley", 2, seed=3), *simulate_demonstrations("valley", 1, seed=4, sample_period=0.002),
            *simulate_demonstrations("corner", 2, seed=3)]


def _flipped(demo: Demonstration) -> Demonstration:
    return Demonstration(time=demo.time, state=demo.state, wrench=-demo.wrench, name=demo.name,
                         state_names=demo.state_names, wrench_names=demo.wrench_names)


def test_friction_opposes_the_motion_in_simulated_demonstrations_and_not_when_the_wrench_is_flipped(sliding):
    for demo in sliding:
        evidence, flipped = force_sign_evidence(demo), force_sign_evidence(_flipped(demo))
        assert evidence.steps >= 5 * MIN_STEPS and evidence.share < 0.05, (demo.name, evidence)
        assert not evidence.looks_inverted
        assert flipped.steps == evidence.steps and flipped.looks_inverted, (demo.name, flipped)


def test_steps_without_clear_motion_or_clear_force_give_no_verdict():
    time = np.arange(400) * 0.01
    rng = np.random.default_rng(0)
    still = np.zeros((400, 3)) + rng.normal(0, 1e-4, (400, 3))
    pushing = np.column_stack([np.zeros(400), np.zeros(400), np.full(400, 10.0)]) + rng.normal(0, 0.1, (400, 3))
    assert force_sign_evidence(Demonstration(time=time, state=still, wrench=pushing)).steps == 0
    # Sliding along x with a force straight down (no friction): no clear tangential force.
    slide = np.column_stack([0.1 * time, np.zeros(400), np.zeros(400)])
    assert force_sign_evidence(Demonstration(time=time, state=slide, wrench=pushing)).steps == 0
    # The reference model's demonstrations are not sliding contacts with the contract's sign inverted.
    for demo in sample_demonstrations(reference_model(3), 3, 300, seed=0):
        assert not force_sign_evidence(demo).looks_inverted


def test_loading_warns_for_an_inverted_file_and_not_once_its_sign_is_given(sliding, tmp_path):
    demo = sliding[0]
    path = save_demonstration(_flipped(demo), tmp_path / "flipped.csv")
    with pytest.warns(ForceSignWarning, match=r"flipped\.csv: the force looks inverted: on (9\d|100)% of \d+ sliding steps"):
        load_demonstrations([path])
    with warnings.catch_warnings():
        warnings.simplefilter("error", ForceSignWarning)
        read = load_demonstrations([path], conventions=FileConventions(wrench_sign="tool"))[0]
    np.testing.assert_array_equal(read.wrench, demo.wrench)


@pytest.mark.filterwarnings("always::phasemodels.force_sign.ForceSignWarning")
def test_segment_warns_in_one_line_for_an_inverted_recording(sliding, tmp_path, capsys):
    paths = [save_demonstration(demo, tmp_path / f"demo_{i}.csv") for i, demo in enumerate(sliding[:2])]
    model = tmp_path / "model.safetensors"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(["fit", *map(str, paths), "--phases", "2", "--restarts", "1", "--max-iter", "5", "--preset", "paper",
                     "--no-primitives", "--out", str(model)]) == 0
    flipped = save_demonstration(_flipped(sliding[1]), tmp_path / "flipped.csv")
    capsys.readouterr()
    assert main(["segment", str(model), str(flipped), "--out", str(tmp_path / "labels.csv")]) == 0
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"phasemodels: warning: ForceSignWarning: {flipped}: the force looks inverted")
    assert "--wrench-sign tool" in lines[0]
    assert main(["segment", str(model), str(flipped), "--wrench-sign", "tool", "--out", str(tmp_path / "again.csv")]) == 0
    assert capsys.readouterr().err == ""
    pd.testing.assert_frame_equal(pd.read_csv(tmp_path / "again.csv"), _segmented(model, paths[1], tmp_path, capsys))


def _segmented(model, path, directory, capsys):
    out = directory / "reference.csv"
    assert main(["segment", str(model), str(path), "--out", str(out)]) == 0
    capsys.readouterr()
    return pd.read_csv(out)


def test_a_column_map_onto_a_contract_name_the_file_lacks_is_named_in_the_error(tmp_path):
    frame = pd.DataFrame({"time": [0.0, 0.01, 0.02], "x": 0.0, "y": 0.0, "z": 0.0, "fx": 0.0, "fy": 0.0, "force z": 1.0})
    frame.to_csv(tmp_path / "demo.csv", index=False)
    with pytest.raises(DemonstrationFileError, match="required column missing") as error:
        load_demonstrations([tmp_path / "demo.csv"])
    assert error.value.column == "fz"
    demo = load_demonstrations([tmp_path / "demo.csv"], conventions=FileConventions(columns={"force z": "fz"}))[0]
    np.testing.assert_array_equal(demo.wrench[:, 2], 1.0)
