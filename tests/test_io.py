"""Demonstration files (CSV, Parquet) and the orientation chart they use."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

from phasemodels.demonstration import Demonstration
from phasemodels.io import (
    DemonstrationFileError,
    check_magnitudes,
    load_demonstration,
    load_demonstrations,
    save_demonstration,
    save_demonstrations,
)
from phasemodels.orientation import chart_to_quaternions, quaternions_to_chart

# Chart -> quaternion -> chart passes through a handful of float64 trigonometric
# operations on angles of a few radians; each loses a few ulps (~1e-15 rad), so 1e-12
# bounds the round trip with a wide margin while catching any real convention error.
CHART_ROUND_TRIP_TOLERANCE = 1e-12


# ----------------------------------------------------------------------------- chart


def test_quarter_turn_about_z_has_chart_pi_over_two():
    quarter_turn = Rotation.from_euler("z", 90, degrees=True).as_quat()
    chart = quaternions_to_chart(quarter_turn[None], np.array([0.0, 0.0, 0.0, 1.0]))
    # scipy's quaternion -> rotation vector is exact to about one ulp of pi / 2.
    np.testing.assert_allclose(chart, [[0.0, 0.0, np.pi / 2]], atol=1e-15)


def test_chart_is_relative_to_the_reference_in_the_base_frame():
    reference = Rotation.from_euler("xyz", [0.4, -0.3, 1.2])
    offset = np.array([0.2, -0.1, 0.3])
    orientation = Rotation.from_rotvec(offset) * reference  # R_t = exp([r]) R_ref
    chart = quaternions_to_chart(orientation.as_quat()[None], reference.as_quat())
    np.testing.assert_allclose(chart[0], offset, atol=CHART_ROUND_TRIP_TOLERANCE)


def test_chart_is_continuous_through_half_turns_and_ignores_quaternion_signs():
    rng = np.random.default_rng(0)
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    angle = np.linspace(0.0, 4.0 * np.pi, 401)  # two whole turns: passes 180 degrees twice
    reference = Rotation.from_euler("xyz", [0.3, -0.2, 1.0]).as_quat()
    quaternions = (Rotation.from_rotvec(angle[:, None] * axis) * Rotation.from_quat(reference)).as_quat()
    quaternions *= rng.choice([-1.0, 1.0], size=(len(angle), 1))  # q and -q: same orientation
    chart = quaternions_to_chart(quaternions, reference)
    np.testing.assert_allclose(chart, angle[:, None] * axis, atol=CHART_ROUND_TRIP_TOLERANCE)
    largest_step = np.linalg.norm(np.diff(chart, axis=0), axis=1).max()
    assert largest_step < 1.01 * (angle[1] - angle[0])  # no jump of 2 pi anywhere


def test_chart_round_trips_through_quaternions():
    rng = np.random.default_rng(1)
    reference = Rotation.random(random_state=2).as_quat()
    steps = rng.normal(scale=0.2, size=(300, 3))  # a random walk that winds past pi
    chart = np.cumsum(steps, axis=0)
    quaternions = chart_to_quaternions(chart, reference)
    assert np.all(quaternions[:, 3] >= 0.0)
    np.testing.assert_allclose(np.linalg.norm(quaternions, axis=1), 1.0, atol=1e-15)
    # The chart starts at its principal value, so compare from a start inside the ball.
    start = chart - chart[0] + rng.normal(scale=0.1, size=3)
    back = quaternions_to_chart(chart_to_quaternions(start, reference), reference)
    np.testing.assert_allclose(back, start, atol=CHART_ROUND_TRIP_TOLERANCE)


@pytest.mark.parametrize(
    "quaternions, reference, message",
    [
        (np.zeros((2, 3)), [0, 0, 0, 1], "shape"),
        (np.zeros((2, 4)), [0, 0, 0, 1], "zero quaternion"),
        (np.full((2, 4), np.nan), [0, 0, 0, 1], "non-finite"),
        (np.tile([0, 0, 0, 1.0], (2, 1)), [0, 0, 1], "reference must have shape"),
    ],
    ids=["three-columns", "zero", "nan", "short-reference"],
)
def test_chart_rejects_bad_quaternions(quaternions, reference, message):
    with pytest.raises(ValueError, match=message):
        quaternions_to_chart(quaternions, np.asarray(reference, dtype=float))


# ----------------------------------------------------------------------------- files


def make_demo(rng, num_samples=50, rotation=True, torque=True, phase=True, name="demo"):
    """A random demonstration in the file layout (chart far from zero, through pi)."""
    time = np.cumsum(rng.uniform(0.005, 0.015, num_samples))
    state = rng.normal(size=(num_samples, 3))
    state_names = ("x", "y", "z")
    reference = None
    if rotation:
        chart = np.linspace(0.0, 4.0, num_samples)[:, None] * np.array([0.6, 0.0, 0.8])
        state = np.concatenate([state, chart + rng.normal(scale=0.01, size=chart.shape)], axis=1)
        state_names += ("rx", "ry", "rz")
        reference = Rotation.random(random_state=3).as_quat()
    wrench = rng.normal(scale=10.0, size=(num_samples, 6 if torque else 3))
    return Demonstration(
        time=time,
        state=state,
        wrench=wrench,
        phase=rng.integers(0, 3, num_samples) if phase else None,
        name=name,
        state_names=state_names,
        wrench_names=("fx", "fy", "fz", "tx", "ty", "tz")[: wrench.shape[1]],
        orientation_reference=reference,
    )


@pytest.mark.parametrize("fmt", ["csv", "parquet"])
@pytest.mark.parametrize(
    "rotation, torque, phase",
    [(True, True, True), (False, False, False), (True, False, True), (False, True, False)],
    ids=["pose-torque-phase", "position-force", "pose-force-phase", "position-torque"],
)
def test_round_trip(tmp_path, fmt, rotation, torque, phase):
    rng = np.random.default_rng(4)
    demo = make_demo(rng, rotation=rotation, torque=torque, phase=phase)
    # Extreme magnitudes make a precision loss in writing visible.
    extra = rng.normal(size=demo.num_samples) * 10.0 ** rng.integers(-300, 300, demo.num_samples)
    path = save_demonstration(demo, tmp_path / f"run.{fmt}", extra_columns={"note": extra})
    back = load_demonstration(path, orientation_reference=demo.orientation_reference)
    assert back.name == str(path)
    assert back.state_names == demo.state_names and back.wrench_names == demo.wrench_names
    np.testing.assert_array_equal(back.time, demo.time)
    np.testing.assert_array_equal(back.state[:, :3], demo.state[:, :3])
    np.testing.assert_array_equal(back.wrench, demo.wrench)
    if phase:
        np.testing.assert_array_equal(back.phase, demo.phase)
    else:
        assert back.phase is None
    if rotation:
        np.testing.assert_allclose(
            back.state[:, 3:], demo.state[:, 3:], rtol=0, atol=CHART_ROUND_TRIP_TOLERANCE
        )
        # The reference is renormalised on loading, which may move it by an ulp.
        np.testing.assert_allclose(back.orientation_reference, demo.orientation_reference, atol=1e-15)
    else:
        assert back.orientation_reference is None
    raw = pd.read_csv(path) if fmt == "csv" else pd.read_parquet(path)
    np.testing.assert_array_equal(raw["note"].to_numpy(), extra)  # written exactly
    expected = ["time", "x", "y", "z"]
    expected += ["qx", "qy", "qz", "qw"] * rotation + ["fx", "fy", "fz"]
    expected += ["tx", "ty", "tz"] * torque + ["phase"] * phase + ["note"]
    assert list(raw.columns) == expected


def test_default_reference_is_the_first_files_first_quaternion(tmp_path):
    rng = np.random.default_rng(5)
    first, second = make_demo(rng, name="a"), make_demo(rng, name="b")
    paths = save_demonstrations([first, second], tmp_path, fmt="parquet")
    quaternions = [pd.read_parquet(path)[["qx", "qy", "qz", "qw"]].to_numpy() for path in paths]
    loaded = load_demonstrations(paths)
    for demo in loaded:
        np.testing.assert_allclose(demo.orientation_reference, quaternions[0][0], atol=1e-15)
    np.testing.assert_allclose(loaded[0].state[0, 3:], 0.0, atol=CHART_ROUND_TRIP_TOLERANCE)
    # The second file's chart is relative to the first file's reference, not its own.
    offset = Rotation.from_quat(quaternions[1][0]) * Rotation.from_quat(quaternions[0][0]).inv()
    np.testing.assert_allclose(loaded[1].state[0, 3:], offset.as_rotvec(), atol=CHART_ROUND_TRIP_TOLERANCE)


def test_files_loaded_together_must_share_columns(tmp_path):
    rng = np.random.default_rng(6)
    save_demonstration(make_demo(rng), tmp_path / "pose.csv")
    save_demonstration(make_demo(rng, rotation=False), tmp_path / "position.csv")
    with pytest.raises(DemonstrationFileError, match="quaternion columns") as error:
        load_demonstrations([tmp_path / "pose.csv", tmp_path / "position.csv"])
    assert str(error.value).startswith(str(tmp_path / "position.csv"))


def test_save_refuses_to_overwrite(tmp_path):
    rng = np.random.default_rng(7)
    path = save_demonstration(make_demo(rng), tmp_path / "run.csv")
    before = path.read_bytes()
    with pytest.raises(FileExistsError, match="overwrite=True"):
        save_demonstration(make_demo(rng), path)
    assert path.read_bytes() == before
    save_demonstration(make_demo(rng), path, overwrite=True)
    assert path.read_bytes() != before


def test_failed_save_leaves_nothing_behind(tmp_path):
    rng = np.random.default_rng(8)
    demo = make_demo(rng)
    mixed = np.array([1.0, "text"] * (demo.num_samples // 2), dtype=object)  # Parquet cannot store it
    with pytest.raises(Exception):
        save_demonstration(demo, tmp_path / "run.parquet", extra_columns={"mixed": mixed})
    assert list(tmp_path.iterdir()) == []


def test_save_demonstrations_names_files_and_writes_none_when_one_exists(tmp_path):
    rng = np.random.default_rng(9)
    demos = [make_demo(rng) for _ in range(3)]
    paths = save_demonstrations(demos, tmp_path / "out", stem="valley")
    assert [path.name for path in paths] == ["valley_000.csv", "valley_001.csv", "valley_002.csv"]
    paths[1].unlink()
    with pytest.raises(FileExistsError, match="valley_000.csv"):
        save_demonstrations(demos, tmp_path / "out", stem="valley")
    assert not paths[1].exists()


def with_foreign_state(demo):
    return Demonstration(time=demo.time, state=demo.state[:, :3], wrench=demo.wrench, state_names=("a", "b", "c"))


def with_chart_but_no_reference(demo):
    return Demonstration(time=demo.time, state=demo.state, wrench=demo.wrench, state_names=demo.state_names)


@pytest.mark.parametrize(
    "make, message",
    [(with_foreign_state, "a file needs"), (with_chart_but_no_reference, "no orientation_reference")],
    ids=["foreign-state", "chart-without-reference"],
)
def test_save_rejects_demonstrations_outside_the_contract(tmp_path, make, message):
    demo = make(make_demo(np.random.default_rng(10)))
    with pytest.raises(ValueError, match=message):
        save_demonstration(demo, tmp_path / "run.csv")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "paths, message",
    [("demo.csv", "not a single path"), ([], "paths is empty")],
    ids=["single-string", "empty"],
)
def test_load_demonstrations_wants_a_list_of_paths(paths, message):
    with pytest.raises(ValueError, match=message):
        load_demonstrations(paths)


# ------------------------------------------------------------------ bad input table


def good_columns(num_samples=6) -> dict[str, list]:
    """A valid demonstration as columns of Python values (rows are easy to edit)."""
    quaternions = Rotation.from_rotvec(np.linspace(0, 0.5, num_samples)[:, None] * [0, 0, 1.0]).as_quat()
    columns = {"time": [0.01 * i for i in range(num_samples)]}
    for axis, name in enumerate("xyz"):
        columns[name] = [0.1 * i + axis for i in range(num_samples)]
    columns.update({name: list(quaternions[:, i]) for i, name in enumerate(("qx", "qy", "qz", "qw"))})
    for name in ("fx", "fy", "fz", "tx", "ty", "tz"):
        columns[name] = [1.0 + i for i in range(num_samples)]
    columns["phase"] = [i // 2 for i in range(num_samples)]
    columns["comment"] = ["ignored"] * num_samples
    return columns


def set_cell(column, row, value):
    """An edit that puts ``value`` in 1-based data ``row`` of ``column``."""
    def edit(columns):
        columns[column][row - 1] = value
        return columns
    return edit


def drop(*names):
    return lambda columns: {key: value for key, value in columns.items() if key not in names}


def scale_quaternion(row, factor):
    def edit(columns):
        for name in ("qx", "qy", "qz", "qw"):
            columns[name][row - 1] *= factor
        return columns
    return edit


def text_column_with(column, row, value):
    """An edit that stores ``column`` as text (as a Parquet writer might) with one bad cell."""
    def edit(columns):
        columns[column] = [str(cell) for cell in columns[column]]
        return set_cell(column, row, value)(columns)
    return edit


def keep_rows(count):
    return lambda columns: {key: value[:count] for key, value in columns.items()}


def write_csv(path: Path, columns: dict[str, list]) -> None:
    pd.DataFrame(columns).to_csv(path, index=False)


def write_parquet(path: Path, columns: dict[str, list]) -> None:
    pd.DataFrame(columns).to_parquet(path, index=False)


def write_text(text):
    return lambda path, columns: path.write_text(text)


def write_csv_with_extra_field(row):
    def write(path, columns):
        write_csv(path, columns)
        lines = path.read_text().splitlines()
        lines[row] += ",surplus"  # line 0 is the header, so lines[row] is data row `row`
        path.write_text("\n".join(lines) + "\n")
    return write


def write_csv_with_duplicate_x(path, columns):
    write_csv(path, columns)
    lines = path.read_text().splitlines()
    lines[0] = lines[0].replace("comment", "x")
    path.write_text("\n".join(lines) + "\n")


def write_header_only(path, columns):
    write_csv(path, keep_rows(0)(columns))


BAD_INPUTS = [
    # id, file name, writer, edit, column named, row named, words in the message
    ("missing-file", "absent.csv", None, None, None, None, "does not exist"),
    ("unknown-extension", "demo.txt", write_csv, None, None, None, "unknown extension"),
    ("empty-file", "demo.csv", write_text(""), None, None, None, "empty"),
    ("blank-lines", "demo.csv", write_text("\n\n"), None, None, None, "no header"),
    ("header-only", "demo.csv", write_header_only, None, None, None, "no data rows"),
    ("header-only-parquet", "demo.parquet", write_parquet, keep_rows(0), None, None, "no data rows"),
    ("missing-fx", "demo.csv", write_csv, drop("fx"), "fx", None, "required column"),
    ("missing-time", "demo.parquet", write_parquet, drop("time"), "time", None, "required column"),
    ("duplicate-column", "demo.csv", write_csv_with_duplicate_x, None, "x", None, "more than once"),
    ("text-in-y", "demo.csv", write_csv, set_cell("y", 3, "abc"), "y", 3, "'abc' is not a number"),
    ("text-in-parquet", "demo.parquet", write_parquet, text_column_with("x", 4, "1,5"), "x", 4,
     "not a number"),
    ("empty-cell", "demo.csv", write_csv, set_cell("z", 2, ""), "z", 2, "empty cell"),
    ("nan", "demo.csv", write_csv, set_cell("fx", 4, "nan"), "fx", 4, "non-finite"),
    ("inf", "demo.csv", write_csv, set_cell("ty", 5, "-inf"), "ty", 5, "non-finite"),
    ("nan-parquet", "demo.parquet", write_parquet, set_cell("fz", 6, float("nan")), "fz", 6, "non-finite"),
    ("time-decreases", "demo.csv", write_csv, set_cell("time", 4, 0.015), "time", 4, "decreases"),
    ("time-repeats", "demo.csv", write_csv, set_cell("time", 5, 0.03), "time", 5, "repeats"),
    ("two-samples", "demo.csv", write_csv, keep_rows(2), None, None, "at least 3"),
    ("quaternion-norm", "demo.csv", write_csv, scale_quaternion(3, 1.01), "qx, qy, qz, qw", 3, "norm"),
    ("partial-quaternion", "demo.csv", write_csv, drop("qz", "qw"), "qz, qw", None, "partial quaternion"),
    ("partial-torque", "demo.parquet", write_parquet, drop("tz"), "tz", None, "partial torque"),
    ("fractional-phase", "demo.csv", write_csv, set_cell("phase", 2, 1.5), "phase", 2, "integer"),
    ("text-phase", "demo.csv", write_csv, set_cell("phase", 6, "two"), "phase", 6, "not a number"),
    ("extra-field", "demo.csv", write_csv_with_extra_field(3), None, None, 3, "fields"),
    ("corrupt-parquet", "demo.parquet", write_text("PAR1 not really"), None, None, None, "Parquet"),
]


@pytest.mark.parametrize(
    "file_name, writer, edit, column, row, words",
    [case[1:] for case in BAD_INPUTS],
    ids=[case[0] for case in BAD_INPUTS],
)
def test_bad_file_raises_one_clear_error(tmp_path, file_name, writer, edit, column, row, words):
    path = tmp_path / file_name
    if writer is not None:
        columns = good_columns()
        writer(path, edit(columns) if edit else columns)
    with pytest.raises(DemonstrationFileError) as caught:
        load_demonstrations([path])
    error = caught.value
    message = str(error)
    assert message.startswith(str(path)), message
    assert words in message, message
    assert error.column == column, message
    assert error.row == row, message
    if column is not None:
        names = column.split(", ")
        named = f"column {column!r}" if len(names) == 1 else "columns " + ", ".join(map(repr, names))
        assert named in message
    if row is not None:
        assert f"row {row}" in message
    assert error.__cause__ is None  # raised `from None`: no pandas traceback attached
    assert error.__context__ is None or error.__suppress_context__


def test_the_good_table_itself_loads(tmp_path):
    """The bad-input table edits this file; unedited it must load (else the table proves nothing)."""
    for writer, name in ((write_csv, "demo.csv"), (write_parquet, "demo.parquet")):
        writer(tmp_path / name, good_columns())
        demo = load_demonstration(tmp_path / name)
        assert demo.state_names == ("x", "y", "z", "rx", "ry", "rz")
        assert demo.wrench_names == ("fx", "fy", "fz", "tx", "ty", "tz")
        np.testing.assert_array_equal(demo.phase, [0, 0, 1, 1, 2, 2])
        np.testing.assert_allclose(demo.state[:, 5], np.linspace(0, 0.5, 6), atol=CHART_ROUND_TRIP_TOLERANCE)


def test_bad_orientation_reference_names_the_argument(tmp_path):
    write_csv(tmp_path / "demo.csv", good_columns())
    with pytest.raises(ValueError, match="orientation_reference"):
        load_demonstration(tmp_path / "demo.csv", orientation_reference=[0.0, 0.0, 0.0, 2.0])


# ----------------------------------------------------------------------------- magnitudes for fitting


def _valley_like(num_samples=200):
    """Columns of a plausible demonstration: metres and newtons with noise."""
    rng = np.random.default_rng(0)
    time = np.arange(num_samples) * 0.01
    columns = {"time": time, "x": 0.1 * time, "y": 0.02 * np.sin(time), "z": 0.1 - 0.05 * time}
    columns.update(fx=rng.normal(0, 1, num_samples), fy=rng.normal(0, 1, num_samples), fz=5 + rng.normal(0, 1, num_samples))
    return columns


def _one_cell(name, value):
    def edit(columns):
        columns[name][10] = value
    return edit


def _scaled(names, factor):
    def edit(columns):
        for name in names:
            columns[name] = columns[name] * factor
    return edit


def _rounding_noise(columns):
    columns["z"] = 0.1 + np.random.default_rng(1).normal(0, 1e-17, len(columns["z"]))


@pytest.mark.parametrize("fmt", ["csv", "parquet"])
@pytest.mark.parametrize(
    "edit, column, words",
    [
        (_one_cell("x", 1e300), "x", "values too large"),
        (_one_cell("fx", 1.7e308), "fx", "values too large"),
        (_one_cell("fz", -1.7e308), "fz", "values too large"),
        (_scaled(("x", "y", "z"), 1e-300), "x", "values too small"),
        (_rounding_noise, "z", "below what float64 resolves"),
    ],
    ids=["1e300-in-x", "1.7e308-in-fx", "-1.7e308-in-fz", "units-of-1e-300-m", "rounding-noise-only"],
)
def test_magnitudes_a_fit_cannot_standardise_name_file_and_column(tmp_path, fmt, edit, column, words):
    columns = _valley_like()
    edit(columns)
    path = tmp_path / f"demo.{fmt}"
    frame = pd.DataFrame(columns)
    if fmt == "csv":
        frame.to_csv(path, index=False)
    else:
        frame.to_parquet(path, index=False)
    demos = load_demonstrations([path])  # the file itself is readable
    with pytest.raises(DemonstrationFileError) as caught:
        check_magnitudes(demos)
    assert caught.value.path == str(path) and caught.value.column == column, str(caught.value)
    assert words in str(caught.value)


def test_ordinary_and_exactly_constant_columns_pass_the_magnitude_check(tmp_path):
    columns = _valley_like()
    columns["y"] = np.zeros_like(columns["y"])  # a planar task: y never moves
    columns["fy"] = np.full_like(columns["fy"], 3.0)
    path = tmp_path / "demo.csv"
    pd.DataFrame(columns).to_csv(path, index=False)
    check_magnitudes(load_demonstrations([path]))
