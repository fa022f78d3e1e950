"""Property-based fuzzing of the demonstration reader: hostile files never give a traceback.

Random tables (cells that are NaN, inf, 1e308, subnormal, text or empty; missing,
extra and duplicated columns; unsorted and repeated time) written as CSV and
Parquet, random bytes and empty files. ``load_demonstrations`` either reads a
file or raises its documented :class:`DemonstrationFileError`, and ``phasemodels
segment`` (in this process) exits 0 or 2 with one line on stderr.
"""

from __future__ import annotations

import csv
import io
from datetime import timedelta
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from phasemodels.cli import main
from phasemodels.io import DemonstrationFileError, load_demonstrations, save_demonstrations
from phasemodels.synthetic import reference_model, sample_demonstrations

CONTRACT = ["time", "x", "y", "z", "qx", "qy", "qz", "qw", "fx", "fy", "fz", "tx", "ty", "tz", "phase"]
EDGE_NUMBERS = [float("nan"), float("inf"), -float("inf"), 1e308, -1.7e308, 5e-324, 1e-300, 0.0, -0.0, 1.0]
# Bounded in time: few examples, each with a deadline (a loaded machine reads a file in milliseconds).
FUZZ = settings(max_examples=60, deadline=timedelta(seconds=5), derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])

cells = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from(EDGE_NUMBERS),
    st.integers(-10, 10),
    st.sampled_from(["", "nan", "ten", "1e999", "0x10", " 1 ", "TRUE", "1,5", '"', "é"]),
)
# Mostly the contract's own columns (so that files get past the header checks), some others, some twice.
column_names = st.lists(st.one_of(st.sampled_from(CONTRACT), st.sampled_from(["extra", "Time", " x"])), min_size=0, max_size=18)


@st.composite
def tables(draw) -> tuple[list[str], list[list]]:
    names = draw(st.one_of(column_names, st.just(["time", "x", "y", "z", "fx", "fy", "fz"])))
    rows = draw(st.integers(0, 8))
    body = [[draw(cells) for _ in names] for _ in range(rows)]
    if "time" in names and rows and draw(st.booleans()):  # mostly sorted time, sometimes repeated or not
        column = names.index("time")
        times = sorted(draw(st.lists(st.floats(-1e3, 1e3), min_size=rows, max_size=rows)))
        for row, value in zip(body, times):
            row[column] = value
    return names, body


@pytest.fixture(scope="module")
def model_file(tmp_path_factory) -> Path:
    """A one-phase model of position and force, fitted by the command line."""
    directory = tmp_path_factory.mktemp("fuzz")
    paths = save_demonstrations(sample_demonstrations(reference_model(2), 2, 60, seed=0), directory)
    model = directory / "model.safetensors"
    assert main(["fit", *map(str, paths), "--phases", "1", "--restarts", "1", "--max-iter", "5", "--preset", "paper", "--no-primitives",
                 "--out", str(model)]) == 0
    return model


def _write_csv(path: Path, names: list[str], body: list[list]) -> None:
    text = io.StringIO()
    writer = csv.writer(text)
    writer.writerow(names)
    writer.writerows([[repr(cell) if isinstance(cell, float) else cell for cell in row] for row in body])
    path.write_text(text.getvalue())


def _write_parquet(path: Path, names: list[str], body: list[list]) -> None:
    if len(set(names)) != len(names):  # a Parquet file has unique column names
        names = list(dict.fromkeys(names))
        body = [row[: len(names)] for row in body]
    columns = {name: [row[i] for row in body] for i, name in enumerate(names)}
    frame = pd.DataFrame({name: _parquet_column(values) for name, values in columns.items()})
    frame.to_parquet(path, index=False)


def _parquet_column(values: list) -> pd.Series:
    """Numbers as float64 where every cell is one, else all cells as text (Parquet columns have one type)."""
    if all(isinstance(value, (int, float)) for value in values):
        return pd.Series(values, dtype=np.float64)
    return pd.Series([str(value) for value in values], dtype=object)


def _check(path: Path, model_file: Path, capsys) -> None:
    """The reader's documented error or a demonstration; segment exits 0 or 2 with one error line."""
    try:
        load_demonstrations([path])
    except DemonstrationFileError as error:
        assert str(error).startswith(str(path)) and "\n" not in str(error)
    capsys.readouterr()
    status = main(["segment", str(model_file), str(path)])
    err = capsys.readouterr().err
    assert status in (0, 2), err
    if status == 2:
        assert len(err.splitlines()) == 1 and str(path) in err, err


@FUZZ
@given(table=tables(), fmt=st.sampled_from(["csv", "parquet"]))
def test_random_tables_never_give_a_traceback(tmp_path, model_file, capsys, table, fmt):
    path = tmp_path / f"demo.{fmt}"
    (_write_csv if fmt == "csv" else _write_parquet)(path, *table)
    _check(path, model_file, capsys)


@FUZZ
@given(data=st.one_of(st.binary(max_size=400), st.just(b""), st.just(b"time,x\n\xff\xfe")), fmt=st.sampled_from(["csv", "parquet"]))
def test_random_bytes_never_give_a_traceback(tmp_path, model_file, capsys, data, fmt):
    path = tmp_path / f"demo.{fmt}"
    path.write_bytes(data)
    _check(path, model_file, capsys)
