"""Demonstration files: CSV and Parquet tables in the column contract of DESIGN.md section 4.

One row per sample, sorted by time:

=====================  ======================================  =====================
column                 meaning                                 required
=====================  ======================================  =====================
``time``               s                                       yes
``x, y, z``            tool position, m, base frame            yes
``qx, qy, qz, qw``     unit quaternion, scalar last            all four or none
``fx, fy, fz``         force on the tool, N, base frame        yes
``tx, ty, tz``         torque about the sensor point, N m      all three or none
``phase``              integer ground truth                    no
=====================  ======================================  =====================

Other columns are ignored. A :class:`~phasemodels.conventions.FileConventions` renames
columns onto these names, says which order the quaternion columns hold and whether
the wrench is the tool's on the environment (negated on reading). A demonstration's
state is ``x, y, z`` followed, when the file has quaternions, by the rotation-vector chart ``rx, ry, rz`` of
:mod:`phasemodels.orientation`; its wrench is ``fx, fy, fz`` (then ``tx, ty, tz``).

Every problem with a file raises one :class:`DemonstrationFileError` that starts with
the file's path and names the column and row. Loading warns
(:class:`~phasemodels.force_sign.ForceSignWarning`) for a demonstration whose force
looks inverted. Time stamps are kept as recorded;
:func:`phasemodels.resampling.regularise` puts demonstrations onto one rate.
"""

from __future__ import annotations

import dataclasses
import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from phasemodels.conventions import CONTRACT_NAMES, FileConventions
from phasemodels.exceptions import DemonstrationFileError
from phasemodels.files import write_atomically
from phasemodels.demonstration import (
    FORCE_NAMES,
    MIN_SAMPLES,
    PHASE_NAME,
    POSITION_NAMES,
    QUATERNION_NAMES,
    ROTATION_NAMES,
    TIME_NAME,
    TORQUE_NAMES,
    Demonstration,
)
from phasemodels.force_sign import check_force_sign
from phasemodels.orientation import (
    QUATERNION_NORM_TOLERANCE,
    as_orientation_reference,
    chart_to_quaternions,
    quaternions_to_chart,
)

__all__ = [
    "DemonstrationFileError",
    "check_magnitudes",
    "conform_wrench",
    "load_demonstration",
    "load_demonstrations",
    "save_demonstration",
    "save_demonstrations",
]

FORMATS = (".csv", ".parquet")
REQUIRED_NAMES = (TIME_NAME, *POSITION_NAMES, *FORCE_NAMES)
# A column's spread must lie within these bounds for fitting (check_magnitudes): its
# square, and sums of squares over millions of steps, stay finite and keep float64's
# full precision (the smallest normal float64 is 2.2e-308).
MAX_SPREAD = 1e150
MIN_SPREAD = 1e-150
# A spread below this fraction of the column's magnitude is rounding noise: float64
# resolves about 2.2e-16 of a value, and standardising loses a few digits more.
MIN_RELATIVE_SPREAD = 1e-12


def load_demonstration(
    path: str | os.PathLike,
    orientation_reference: np.ndarray | None = None,
    *,
    conventions: FileConventions | None = None,
) -> Demonstration:
    """Read one demonstration from a ``.csv`` or ``.parquet`` file.

    Args:
        path: the file; it becomes ``Demonstration.name``.
        orientation_reference: ``(4,)`` quaternion (scalar last) the rotation chart is
            relative to; by default the file's first quaternion. Ignored for files
            without quaternion columns.
        conventions: the file's column map, quaternion order and wrench sign (by
            default the contract's).

    Raises:
        DemonstrationFileError: for any problem with the file.

    Warns:
        ForceSignWarning: the force looks inverted (:mod:`phasemodels.force_sign`).
    """
    return load_demonstrations([path], orientation_reference, conventions=conventions)[0]


def load_demonstrations(
    paths: Sequence[str | os.PathLike],
    orientation_reference: np.ndarray | None = None,
    *,
    conventions: FileConventions | None = None,
) -> list[Demonstration]:
    """Read several demonstrations that share one state and wrench layout.

    The rotation chart of every file is relative to the same reference:
    ``orientation_reference`` when given, else the first quaternion of the first
    file, so charts of different files are comparable. ``conventions`` (by default
    the contract's) renames columns, orders the quaternion columns and signs the
    wrench of every file (:mod:`phasemodels.conventions`).

    Raises:
        DemonstrationFileError: for any problem with a file, including a file whose
            columns (orientation, torque) differ from the first file's.
        ValueError: for an empty ``paths`` or a bad ``orientation_reference``.

    Warns:
        ForceSignWarning: for each demonstration whose force looks inverted
            (:mod:`phasemodels.force_sign`).
    """
    if isinstance(paths, (str, os.PathLike)):
        raise ValueError("paths must be a sequence of paths, not a single path")
    if len(paths) == 0:
        raise ValueError("paths is empty: give at least one demonstration file")
    reference = None if orientation_reference is None else as_orientation_reference(orientation_reference)
    conventions = conventions or FileConventions()
    tables = [_read_contract_table(Path(path), conventions) for path in paths]
    first_path, first = Path(paths[0]), tables[0]
    for path, table in zip(paths[1:], tables[1:]):
        for label, names in (("quaternion", QUATERNION_NAMES), ("torque", TORQUE_NAMES)):
            if (names[0] in table) != (names[0] in first):
                has, lacks = (path, first_path) if names[0] in table else (first_path, path)
                raise DemonstrationFileError(
                    path,
                    f"{has} has {label} columns but {lacks} does not; "
                    "all files loaded together must have the same columns",
                    column=names,
                )
    if reference is None and QUATERNION_NAMES[0] in first:
        reference = _first_quaternion(first)
    return conform_wrench([_demonstration(Path(path), table, reference) for path, table in zip(paths, tables)], conventions)


def conform_wrench(demos: Sequence[Demonstration], conventions: FileConventions) -> list[Demonstration]:
    """``demos`` with the wrench the environment exerts on the tool, by ``conventions.wrench_sign``.

    Every loader ends here (files, and ROS bags on the command line).

    Warns:
        ForceSignWarning: for each demonstration whose force still looks inverted
            (:func:`~phasemodels.force_sign.check_force_sign`).
    """
    if conventions.wrench_sign == "tool":  # the reaction: forces and torques about the same point, negated
        demos = [dataclasses.replace(demo, wrench=-demo.wrench) for demo in demos]
    check_force_sign(demos)
    return list(demos)


def check_magnitudes(demos: Sequence[Demonstration]) -> None:
    """Refuse demonstrations whose numbers a fit cannot standardise in float64.

    Every state and wrench column of every demonstration (and its increments,
    which the dynamics model) must have a spread (standard deviation) of at most
    :data:`MAX_SPREAD` and, unless the column is exactly constant, at least
    :data:`MIN_SPREAD` and :data:`MIN_RELATIVE_SPREAD` of its largest magnitude:
    a cell of 1e300, or a file in units of 1e-300 m, fails here with the file and
    column named instead of deep inside the fit.

    Raises:
        DemonstrationFileError: naming the demonstration (its file), the column and the problem.
    """
    for demo in demos:
        for names, values in ((demo.state_names, demo.state), (demo.wrench_names, demo.wrench)):
            for name, column in zip(names, values.T):
                _check_column_magnitude(demo.name, name, column)


def _check_column_magnitude(path: str, name: str, column: np.ndarray) -> None:
    magnitude = float(np.max(np.abs(column)))
    if magnitude == 0.0:
        return
    with np.errstate(over="ignore"):  # an overflowing difference is reported below
        increments = np.diff(column)
    spread = magnitude * float(np.std(column / magnitude))  # scaled first, so it cannot overflow
    largest = int(np.argmax(np.abs(column)))
    if spread > MAX_SPREAD or not np.isfinite(increments).all():
        raise DemonstrationFileError(
            path,
            f"values too large to fit in float64 (spread {spread:.3g}, largest |value| {magnitude:.3g} "
            f"at row {largest + 1}; at most {MAX_SPREAD:g}): check the units and outliers",
            column=name,
        )
    if spread == 0.0:  # an exactly constant column carries no information and fits fine
        return
    if spread < MIN_SPREAD:
        raise DemonstrationFileError(
            path,
            f"values too small to fit in float64 (spread {spread:.3g}; at least {MIN_SPREAD:g}): "
            "check the units (metres, newtons, newton metres)",
            column=name,
        )
    if spread < MIN_RELATIVE_SPREAD * magnitude:
        raise DemonstrationFileError(
            path,
            f"spread {spread:.3g} is below what float64 resolves at magnitude {magnitude:.3g} "
            f"(at least {MIN_RELATIVE_SPREAD:g} of it): the column is constant but for rounding; "
            "subtract an offset or make it exactly constant",
            column=name,
        )


def save_demonstration(
    demo: Demonstration,
    path: str | os.PathLike,
    extra_columns: Mapping[str, np.ndarray] | None = None,
    overwrite: bool = False,
) -> Path:
    """Write ``demo`` to a ``.csv`` or ``.parquet`` file in the column contract.

    Columns: ``time, x, y, z``, then ``qx, qy, qz, qw`` (from the chart and
    ``demo.orientation_reference``) when the state has ``rx, ry, rz``, ``fx, fy, fz``,
    ``tx, ty, tz`` when present, ``phase`` when present, then ``extra_columns`` in
    their order (each ``(L,)``). CSV numbers are written at full ``repr`` precision,
    so reading the file back gives the same float64 values.

    The file is written to a temporary file in the same directory and renamed into
    place, so a failure leaves nothing behind.

    Returns:
        The written path.

    Raises:
        FileExistsError: ``path`` exists and ``overwrite`` is false.
        ValueError: an unknown extension, a demonstration whose state or wrench is
            not in the contract layout, or a bad extra column.
    """
    path = Path(path)
    file_format = path.suffix.lower()
    if file_format not in FORMATS:
        raise ValueError(f"{path}: unknown extension {path.suffix!r}; expected .csv or .parquet")
    table = _contract_columns(demo, path)
    for name, values in (extra_columns or {}).items():
        values = np.asarray(values)
        if name in table:
            raise ValueError(f"{path}: extra column {name!r} clashes with a column already written")
        if values.shape != (demo.num_samples,):
            raise ValueError(
                f"{path}: extra column {name!r} has shape {values.shape}, expected ({demo.num_samples},)"
            )
        table[name] = values
    frame = pd.DataFrame(table)
    def write(temporary: Path) -> None:
        if file_format == ".csv":
            # pandas writes float64 with repr, the shortest text that reads back exactly.
            frame.to_csv(temporary, index=False)
        else:
            frame.to_parquet(temporary, index=False)

    write_atomically(path, write, overwrite=overwrite)
    return path


def save_demonstrations(
    demos: Sequence[Demonstration],
    directory: str | os.PathLike,
    stem: str = "demo",
    fmt: str = "csv",
    overwrite: bool = False,
) -> list[Path]:
    """Write ``demos`` as ``directory/{stem}_{i:03d}.{fmt}`` (``fmt``: csv or parquet).

    The directory is created if needed. Without ``overwrite`` nothing is written when
    any of the target files exists already.
    """
    if fmt not in ("csv", "parquet"):
        raise ValueError(f"fmt must be 'csv' or 'parquet', got {fmt!r}")
    directory = Path(directory)
    paths = [directory / f"{stem}_{index:03d}.{fmt}" for index in range(len(demos))]
    if not overwrite:
        existing = [str(path) for path in paths if path.exists()]
        if existing:
            raise FileExistsError(
                f"{', '.join(existing)} exist(s) already; pass overwrite=True to replace"
            )
    directory.mkdir(parents=True, exist_ok=True)
    return [save_demonstration(demo, path, overwrite=overwrite) for demo, path in zip(demos, paths)]


def _first_quaternion(table: dict[str, np.ndarray]) -> np.ndarray:
    quaternion = np.array([table[name][0] for name in QUATERNION_NAMES])
    return quaternion / np.linalg.norm(quaternion)


def _read_contract_table(path: Path, conventions: FileConventions) -> dict[str, np.ndarray]:
    """The validated contract columns of one file: float64 ``(L,)`` arrays by name.

    The column map is applied to the header first, and the quaternion columns are
    returned scalar last. ``phase`` (when present) is int64. Optional column sets
    appear all or not at all.
    """
    frame = _read_frame(path)
    if len(frame) == 0:
        raise DemonstrationFileError(path, "has a header but no data rows")
    try:
        frame.columns = conventions.rename([str(name) for name in frame.columns])
    except ValueError as error:
        raise DemonstrationFileError(path, str(error)) from None
    columns = list(frame.columns)
    duplicated = sorted({name for name in columns if columns.count(name) > 1} & set(CONTRACT_NAMES))
    if duplicated:
        raise DemonstrationFileError(path, "column appears more than once", column=duplicated)
    missing = [name for name in REQUIRED_NAMES if name not in columns]
    if missing:
        found = ", ".join(map(str, columns))
        raise DemonstrationFileError(
            path, f"required column missing (the file has: {found})", column=missing
        )
    names = list(REQUIRED_NAMES)
    for label, group in (("quaternion", QUATERNION_NAMES), ("torque", TORQUE_NAMES)):
        present = [name for name in group if name in columns]
        if present and len(present) < len(group):
            absent = [name for name in group if name not in columns]
            raise DemonstrationFileError(
                path,
                f"partial {label}: has {', '.join(present)} but not {', '.join(absent)}; "
                f"give all of {', '.join(group)} or none",
                column=absent,
            )
        names.extend(present)
    table = {name: _numeric_column(path, frame[name], name) for name in names}
    if PHASE_NAME in columns:
        table[PHASE_NAME] = _integer_column(path, frame[PHASE_NAME], PHASE_NAME)
    length = len(frame)
    if length < MIN_SAMPLES:
        raise DemonstrationFileError(path, f"has {length} samples; at least {MIN_SAMPLES} are needed")
    _check_time(path, table[TIME_NAME])
    if QUATERNION_NAMES[0] in table:
        table.update(conventions.scalar_last(table))
        _check_quaternion_norms(path, np.stack([table[name] for name in QUATERNION_NAMES], axis=1))
    return table


def _read_frame(path: Path) -> pd.DataFrame:
    """The file as a DataFrame (CSV cells as text), or a DemonstrationFileError."""
    if not path.exists():
        raise DemonstrationFileError(path, "file does not exist")
    if not path.is_file():
        raise DemonstrationFileError(path, "is not a file")
    file_format = path.suffix.lower()
    if file_format not in FORMATS:
        raise DemonstrationFileError(
            path, f"unknown extension {path.suffix!r}; expected .csv or .parquet"
        )
    if path.stat().st_size == 0:
        raise DemonstrationFileError(path, "file is empty")
    try:
        if file_format == ".csv":
            # Text cells, parsed per column below, so that a bad cell can be located
            # and numbers convert exactly (numpy's float parsing round-trips repr).
            # The header is read as a row so that repeated names are not renamed away.
            cells = pd.read_csv(path, header=None, dtype=str, keep_default_na=False, na_filter=False)
            frame = cells.iloc[1:].reset_index(drop=True)
            frame.columns = [name.strip() for name in cells.iloc[0]]
            return frame
        return pd.read_parquet(path)
    except pd.errors.EmptyDataError:
        raise DemonstrationFileError(path, "file has no header and no data") from None
    except pd.errors.ParserError as error:
        raise _malformed_csv_error(path, error) from None
    except UnicodeDecodeError as error:
        raise DemonstrationFileError(path, f"is not a text CSV file ({error.reason})") from None
    except (OSError, ValueError) as error:
        # pyarrow's ArrowInvalid is a ValueError; a corrupt footer is an OSError.
        raise DemonstrationFileError(path, f"is not a readable Parquet file ({error})") from None


def _malformed_csv_error(path: Path, error: pd.errors.ParserError) -> DemonstrationFileError:
    """A tokenizer error with pandas' file line turned into our data row (header = line 1)."""
    fields = re.search(r"Expected (\d+) fields in line (\d+), saw (\d+)", str(error))
    if fields is None:
        return DemonstrationFileError(path, f"malformed CSV: {str(error).strip()}")
    expected, line, seen = (int(group) for group in fields.groups())
    return DemonstrationFileError(
        path, f"has {seen} fields where the header has {expected}", row=line - 1
    )


def _numeric_column(path: Path, series: pd.Series, name: str) -> np.ndarray:
    """``series`` as finite float64 ``(L,)``; the first bad cell is reported by row."""
    if pd.api.types.is_bool_dtype(series.dtype):
        raise DemonstrationFileError(path, "holds true/false values, not numbers", column=name)
    if pd.api.types.is_numeric_dtype(series.dtype):
        values = series.to_numpy(dtype=np.float64, na_value=np.nan)
    else:
        text = series.astype(str).str.strip()
        try:
            values = text.to_numpy(dtype=str).astype(np.float64)
        except ValueError:
            parsed = pd.to_numeric(text, errors="coerce")
            spelled_nan = text.str.lower().isin(("nan", "+nan", "-nan"))
            bad = np.flatnonzero((parsed.isna() & ~spelled_nan).to_numpy())
            if bad.size == 0:  # numpy refused what pandas read: report the first odd cell
                bad = np.flatnonzero(parsed.isna().to_numpy())
            row = int(bad[0])
            cell = text.iloc[row]
            problem = "empty cell" if cell == "" else f"text {cell!r} is not a number"
            raise DemonstrationFileError(path, problem, column=name, row=row + 1) from None
    finite = np.isfinite(values)
    if not finite.all():
        row = int(np.argmin(finite))
        raise DemonstrationFileError(
            path, f"non-finite value {float(values[row])!r}", column=name, row=row + 1
        )
    return values


def _integer_column(path: Path, series: pd.Series, name: str) -> np.ndarray:
    """``series`` as int64 ``(L,)``: every cell an integer (``2`` and ``2.0`` alike)."""
    values = _numeric_column(path, series, name)
    fractional = values != np.round(values)
    if fractional.any():
        row = int(np.argmax(fractional))
        raise DemonstrationFileError(
            path, f"phase must be an integer, got {float(values[row])!r}", column=name, row=row + 1
        )
    return values.astype(np.int64)


def _check_time(path: Path, time: np.ndarray) -> None:
    steps = np.diff(time)
    if np.any(steps <= 0):
        index = int(np.argmax(steps <= 0))
        row = index + 2  # the later sample of the pair, 1-based
        kind = "repeats" if steps[index] == 0 else "decreases"
        raise DemonstrationFileError(
            path,
            f"time {kind} ({float(time[index])!r} at row {row - 1}, then {float(time[index + 1])!r}); "
            "time must be strictly increasing",
            column=TIME_NAME,
            row=row,
        )


def _check_quaternion_norms(path: Path, quaternions: np.ndarray) -> None:
    norms = np.linalg.norm(quaternions, axis=1)
    off = np.abs(norms - 1.0) > QUATERNION_NORM_TOLERANCE
    if off.any():
        row = int(np.argmax(off))
        raise DemonstrationFileError(
            path,
            f"quaternion has norm {norms[row]:.6g}; expected a unit quaternion "
            f"(tolerance {QUATERNION_NORM_TOLERANCE:g})",
            column=QUATERNION_NAMES,
            row=row + 1,
        )


def _demonstration(path: Path, table: dict[str, np.ndarray], reference: np.ndarray | None) -> Demonstration:
    """Assemble a validated table into a Demonstration (state, wrench, chart)."""
    state_names = list(POSITION_NAMES)
    state = [np.stack([table[name] for name in POSITION_NAMES], axis=1)]
    if QUATERNION_NAMES[0] in table:
        quaternions = np.stack([table[name] for name in QUATERNION_NAMES], axis=1)
        state.append(quaternions_to_chart(quaternions, reference))
        state_names.extend(ROTATION_NAMES)
    else:
        reference = None
    wrench_names = list(FORCE_NAMES) + (list(TORQUE_NAMES) if TORQUE_NAMES[0] in table else [])
    try:
        return Demonstration(
            time=table[TIME_NAME],
            state=np.concatenate(state, axis=1),
            wrench=np.stack([table[name] for name in wrench_names], axis=1),
            phase=table.get(PHASE_NAME),
            name=str(path),
            state_names=tuple(state_names),
            wrench_names=tuple(wrench_names),
            orientation_reference=reference,
        )
    except ValueError as error:
        raise DemonstrationFileError(path, str(error).removeprefix(f"{path}: ")) from None


def _contract_columns(demo: Demonstration, path: Path) -> dict[str, np.ndarray]:
    """The contract columns of ``demo`` by name, in file order."""
    names = tuple(demo.state_names)
    if names not in (POSITION_NAMES, POSITION_NAMES + ROTATION_NAMES):
        raise ValueError(
            f"{path}: demonstration {demo.name!r} has state {names}; a file needs "
            f"{POSITION_NAMES} or {POSITION_NAMES + ROTATION_NAMES}"
        )
    if tuple(demo.wrench_names) not in (FORCE_NAMES, FORCE_NAMES + TORQUE_NAMES):
        raise ValueError(
            f"{path}: demonstration {demo.name!r} has wrench {demo.wrench_names}; a file needs "
            f"{FORCE_NAMES} or {FORCE_NAMES + TORQUE_NAMES}"
        )
    table = {TIME_NAME: demo.time}
    table.update(zip(POSITION_NAMES, demo.state[:, :3].T))
    if len(names) == 6:
        if demo.orientation_reference is None:
            raise ValueError(
                f"{path}: demonstration {demo.name!r} has a rotation chart but no "
                "orientation_reference to turn it back into quaternions"
            )
        quaternions = chart_to_quaternions(demo.state[:, 3:], demo.orientation_reference)
        table.update(zip(QUATERNION_NAMES, quaternions.T))
    table.update(zip(demo.wrench_names, demo.wrench.T))
    if demo.phase is not None:
        table[PHASE_NAME] = demo.phase
    return table
