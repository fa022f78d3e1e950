"""Recordings at any rate and with jittered time stamps are resampled onto the model's rate."""

from __future__ import annotations

import json
import re
import warnings
from io import StringIO

import numpy as np
import pandas as pd
import pytest
from safetensors import safe_open
from safetensors.torch import save_file
from scipy.spatial.transform import Rotation

from helpers.processes import run_cli
from phasemodels.cli import main
from phasemodels.demonstration import Demonstration
from phasemodels.exceptions import DemonstrationFileError
from phasemodels.io import load_demonstration, save_demonstration
from phasemodels.modelfile import ModelFileError, load_model
from phasemodels.orientation import quaternions_to_chart
from phasemodels.resampling import MAX_GAP, Resampling, regularise, resample
from robot.sim import simulate_demonstrations


def _jittered(period: float, samples: int, jitter: float, seed: int = 0) -> np.ndarray:
    """Time stamps ``k * period`` from 0, each but the first and the last moved by up to ``jitter`` periods."""
    time = np.arange(samples) * period
    time[1:-1] += np.random.default_rng(seed).uniform(-jitter, jitter, samples - 2) * period
    return time


def test_position_and_wrench_are_linear_and_the_orientation_is_slerped():
    # 20 Hz, jittered: a turn about z at a constant 2.5 rad/s (3.75 rad, past the chart's half turn) from an
    # orientation tilted away from the chart's reference, while moving at a constant velocity under a rising force.
    time = _jittered(0.05, 31, 0.3)
    rate, tilt = 2.5, Rotation.from_rotvec([0.8, 0.0, 0.0])

    def orientation(t):
        return (Rotation.from_rotvec(np.outer(rate * t, [0.0, 0.0, 1.0])) * tilt).as_quat()

    reference = np.array([0.0, 0.0, 0.0, 1.0])
    position = np.column_stack([0.1 * time, -0.05 * time, 0.2 + 0.0 * time])
    state = np.concatenate([position, quaternions_to_chart(orientation(time), reference)], axis=1)
    wrench = np.column_stack([1.0 + 2.0 * time, -time, 5.0 + 0 * time, 0.1 * time, 0 * time, 0 * time])
    phase = np.arange(len(time)) % 3
    demo = Demonstration(time=time, state=state, wrench=wrench, phase=phase, name="turn",
                         state_names=("x", "y", "z", "rx", "ry", "rz"), orientation_reference=reference)
    (resampled,), records = _regularised([demo], 0.01)
    np.testing.assert_allclose(resampled.time, np.arange(151) * 0.01, rtol=0, atol=1e-14)
    t = resampled.time
    np.testing.assert_allclose(resampled.state[:, :3], np.column_stack([0.1 * t, -0.05 * t, 0.2 + 0 * t]), atol=1e-15)
    np.testing.assert_allclose(resampled.wrench[:, :2], np.column_stack([1.0 + 2.0 * t, -t]), atol=1e-13)
    # Slerp between two samples of a constant-rate turn is that turn (interpolating the chart linearly is
    # not: off by 1.5e-3 rad here); the chart stays continuous past pi.
    expected = quaternions_to_chart(orientation(t), reference)
    np.testing.assert_allclose(resampled.state[:, 3:], expected, rtol=0, atol=1e-10)
    assert np.abs(np.diff(resampled.state[:, 3:], axis=0)).max() < 0.05
    nearest = np.abs(t[:, None] - time[None, :]).argmin(axis=1)
    np.testing.assert_array_equal(resampled.phase, phase[nearest])
    (record,) = records
    assert re.fullmatch(
        r"turn: resampled onto 100 Hz \(irregular time stamps, steps from [\d.]+ ms to [\d.]+ ms around 50 ms; "
        r"recorded at 20 Hz; linear interpolation, slerp for the orientation\)", str(record)
    ), str(record)
    np.testing.assert_array_equal(record.source_time, time)


def _regularised(demos, period):
    records: list[Resampling] = []
    return regularise(demos, period, records.append), records


def test_regular_recordings_at_the_rate_are_left_as_they_are():
    time = np.arange(50) * 0.01 + 3.0
    demo = Demonstration(time=time, state=np.outer(time, [1.0, 0.0, 0.0]), wrench=np.zeros((50, 3)))
    (same,), records = _regularised([demo], 0.01 * (1 + 1e-4))  # a clock 0.01 % off is the same rate
    assert same is demo and records == []
    (slow,), records = _regularised([demo], 0.005)
    assert len(records) == 1 and "recorded at 100 Hz" in records[0].reason and "irregular" not in records[0].reason
    np.testing.assert_allclose(slow.time, 3.0 + 0.005 * np.arange(99), rtol=0, atol=1e-12)
    np.testing.assert_allclose(slow.state[:, 0], slow.time, rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    "time, period, words",
    [
        (np.r_[np.arange(20) * 0.01, 0.19 + 0.01 * (MAX_GAP + 1)], 0.01, "a gap in the recording"),
        (np.arange(20) * 1.0, 0.001, "resampling up by more than"),
        (np.arange(20) * 0.001, 0.01, "too short for 3 samples at 100 Hz"),
    ],
    ids=["gap", "upsampling", "too short"],
)
def test_recordings_that_resampling_would_invent_are_refused(time, period, words):
    demo = Demonstration(time=time, state=np.zeros((len(time), 3)), wrench=np.zeros((len(time), 3)), name="a.csv")
    with pytest.raises(DemonstrationFileError, match=words) as error:
        resample(demo, period)
    assert str(error.value).startswith("a.csv (column 'time'")


def test_a_resampling_that_overflows_is_one_error_naming_the_file():
    time = np.array([0.0, 0.01, 0.02, 0.03])
    state = np.array([[1e308, 0.0, 0.0], [-1.7e308, 0.0, 0.0], [1e308, 0.0, 0.0], [0.0, 0.0, 0.0]])
    demo = Demonstration(time=time, state=state, wrench=np.zeros((4, 3)), name="huge.csv")
    with pytest.raises(DemonstrationFileError, match="huge.csv: resampling onto 200 Hz failed: state has a non-finite value"):
        resample(demo, 0.005)


@pytest.fixture(scope="module")
def valley(tmp_path_factory):
    """Simulated valley demonstrations at 100 Hz and 500 Hz as files, and a model fitted at 100 Hz."""
    directory = tmp_path_factory.mktemp("rates")
    slow = [save_demonstration(demo, directory / f"slow_{i}.csv") for i, demo in
            enumerate(simulate_demonstrations("valley", 2, seed=0))]
    (fast,) = simulate_demonstrations("valley", 1, seed=1, sample_period=0.002)
    fast_path = save_demonstration(fast, directory / "fast.csv")
    jittered = pd.read_csv(fast_path)
    jittered["time"] = _jittered(0.002, len(jittered), 0.25, seed=1)
    jittered.to_csv(directory / "jittered.csv", index=False)
    model = directory / "model.safetensors"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a short fit's convergence is not what this module tests
        assert main(["fit", *map(str, slow), "--phases", "2", "--restarts", "1", "--max-iter", "10", "--preset", "paper",
                     "--no-primitives", "--out", str(model)]) == 0
    return directory, slow, fast_path, directory / "jittered.csv", model


def test_fit_stores_the_sample_period_and_older_model_files_load_without_it(valley, tmp_path):
    directory, _, _, _, model = valley
    _, header = load_model(model)
    assert header.sample_period == pytest.approx(0.01, rel=1e-12)
    with safe_open(str(model), framework="pt") as handle:
        metadata, tensors = handle.metadata(), {name: handle.get_tensor(name) for name in handle.keys()}
    stored = json.loads(metadata["header"])
    for value, accepted in ((None, True), (0.0, False), (-0.01, False), ("0.01", False), (True, False), (1e400, False)):
        if value is None:
            del stored["sample_period"]  # as a file written before the entry existed
        else:
            stored["sample_period"] = value
        path = tmp_path / "edited.safetensors"
        path.unlink(missing_ok=True)
        save_file(tensors, str(path), metadata=dict(metadata, header=json.dumps(stored)))
        if accepted:
            assert load_model(path)[1].sample_period is None
        else:
            with pytest.raises(ModelFileError, match="the header's sample_period is .* it must be null or a number"):
                load_model(path)


def test_segment_resamples_a_faster_recording_onto_the_models_rate(valley):
    directory, _, fast, _, model = valley
    result = run_cli("segment", model, fast, "--out", directory / "fast_labels.csv", cwd=directory)
    assert result.returncode == 0, result.stderr
    assert result.stderr.splitlines() == [
        f"phasemodels segment: note: {fast}: resampled onto 100 Hz (recorded at 500 Hz; linear interpolation)"
    ]
    table = pd.read_csv(directory / "fast_labels.csv")
    recorded = load_demonstration(fast)
    np.testing.assert_allclose(table["time"], resample(recorded, 0.01).time, rtol=0, atol=1e-12)
    # The same labels as the recording resampled by the library and segmented at the model's rate.
    resampled = save_demonstration(resample(recorded, 0.01), directory / "fast_at_100.csv")
    direct = run_cli("segment", model, resampled, cwd=directory)
    assert direct.returncode == 0 and direct.stderr == "", direct.stderr
    pd.testing.assert_frame_equal(table, _read(direct.stdout))
    # --keep-rate: one row per sample of the file, each with the labels of the last model-rate sample at or before it.
    kept = run_cli("segment", model, fast, "--keep-rate", cwd=directory)
    assert kept.returncode == 0, kept.stderr
    kept_table = _read(kept.stdout)
    np.testing.assert_array_equal(kept_table["time"], recorded.time)
    held = np.searchsorted(table["time"].to_numpy(), recorded.time, side="right") - 1
    np.testing.assert_array_equal(kept_table["phase"], table["phase"].to_numpy()[held])
    assert (np.diff(held) >= 0).all() and held[-1] == len(table) - 1 and len(set(held)) == len(table)


def _read(text: str) -> pd.DataFrame:
    return pd.read_csv(StringIO(text))


def test_segment_resamples_jittered_time_stamps_and_not_regular_ones(valley):
    directory, slow, _, jittered, model = valley
    result = run_cli("segment", model, jittered, cwd=directory)
    assert result.returncode == 0, result.stderr
    (line,) = result.stderr.splitlines()
    assert line.startswith(f"phasemodels segment: note: {jittered}: resampled onto 100 Hz (irregular time stamps, steps from")
    assert np.allclose(np.diff(_read(result.stdout)["time"]), 0.01, rtol=0, atol=1e-12)
    regular = run_cli("segment", model, slow[0], cwd=directory)
    assert regular.returncode == 0 and regular.stderr == "", regular.stderr
    np.testing.assert_array_equal(_read(regular.stdout)["time"], load_demonstration(slow[0]).time)


def test_fit_resamples_files_onto_the_first_files_rate_or_rate(valley, tmp_path):
    directory, slow, fast, _, _ = valley
    cases = [([slow[0], fast], [], 0.01, [fast]), ([fast, slow[0]], [], 0.002, [slow[0]]),
             ([slow[0], fast], ["--rate", "200"], 0.005, [slow[0], fast])]
    for index, (files, flags, period, noted) in enumerate(cases):
        out = tmp_path / f"model_{index}.safetensors"
        result = run_cli("fit", *files, "--phases", "1", "--restarts", "1", "--max-iter", "3", "--preset", "paper",
                         "--no-primitives", *flags, "--out", out, cwd=tmp_path)
        assert result.returncode == 0, result.stderr
        notes = [line for line in result.stderr.splitlines() if ": note: " in line]
        assert [line.split(": note: ")[1].split(": resampled onto ")[0] for line in notes] == [str(path) for path in noted]
        assert load_model(out)[1].sample_period == pytest.approx(period, rel=1e-9)


@pytest.mark.parametrize("rate", ["0", "-10", "fast", "inf", "nan"])
def test_a_bad_rate_is_one_line_naming_the_flag(valley, tmp_path, capsys, rate):
    _, slow, _, _, _ = valley
    assert main(["fit", str(slow[0]), "--phases", "1", "--rate", rate, "--out", str(tmp_path / "model.safetensors")]) == 2
    err = capsys.readouterr().err
    assert err == f"phasemodels fit: error: --rate: expected a positive number, got {rate!r} (samples per second)\n"
    assert list(tmp_path.iterdir()) == []
