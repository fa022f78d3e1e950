"""The errors that ``phasemodels`` and ``robot`` raise for their users, in one place.

Each is also importable where it is raised (``from phasemodels.io import
DemonstrationFileError`` and the like). This module imports nothing heavy, so the
command line can name these classes before torch is loaded.

What the ``phasemodels`` command line does with each (:func:`phasemodels.cli.main`):

==================================  ===========  ===============================================
class                               exit status  what
==================================  ===========  ===============================================
:class:`UsageError`                 2            bad arguments of a subcommand
:class:`DemonstrationFileError`     2            a demonstration file or bag that cannot be read
:class:`ModelFileError`             2            a model file that cannot be written or read
:class:`OutputExistsError`          2            an output that exists, without ``--force``
:class:`SameFileError`              2            an output that is also an input
:class:`CommandError`               2            bad input to ``reproduce`` or ``demo``
:class:`MalformedDatagram`          none         a bad FRI datagram: the client drops it; a link
                                                 that sends only those ends ``reproduce`` with 3
                                                 (silence)
==================================  ===========  ===============================================

Every one of them is a :class:`ValueError` or an :class:`OSError`, which the command
line reports as one line on stderr. The warnings of fitting
(:class:`inference.ConvergenceWarning`, :class:`inference.LikelihoodDecreaseWarning`)
live in :mod:`inference.warnings`, since ``inference`` imports no project package;
the command line prints them as one line and they leave the exit status as it is.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

__all__ = [
    "CommandError",
    "DemonstrationFileError",
    "MalformedDatagram",
    "ModelFileError",
    "OutputExistsError",
    "SameFileError",
    "UsageError",
]


class UsageError(ValueError):
    """Bad input on the command line (exit status 2)."""


class DemonstrationFileError(ValueError):
    """A demonstration file (or bag) that cannot be read, with where and why.

    The message always starts with the path, then the column and/or row when the
    problem has one. Rows count data rows from 1, as a spreadsheet user counts them
    below the header: ``row 5`` is the fifth sample (the sixth line of a CSV file).

    Attributes:
        path: the file.
        column: the offending column (several are joined by ", "), or ``None``.
        columns: the offending columns as a tuple (empty when none).
        row: the 1-based data row, or ``None``.
        problem: the description without the location.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        problem: str,
        column: str | Sequence[str] | None = None,
        row: int | None = None,
    ) -> None:
        self.path = str(path)
        self.columns = () if column is None else (column,) if isinstance(column, str) else tuple(column)
        self.column = ", ".join(self.columns) if self.columns else None
        self.row = row
        self.problem = problem
        where = []
        if len(self.columns) == 1:
            where.append(f"column {self.columns[0]!r}")
        elif self.columns:
            where.append(f"columns {', '.join(map(repr, self.columns))}")
        if row is not None:
            where.append(f"row {row}")
        location = f" ({', '.join(where)})" if where else ""
        super().__init__(f"{self.path}{location}: {problem}")


class ModelFileError(ValueError):
    """A model file that cannot be written or read; the message is one line and starts with the path.

    Attributes:
        path: the file.
        problem: the description without the path, its whitespace (also any newline of a
            library's message it quotes) collapsed to single spaces.
    """

    def __init__(self, path: str | os.PathLike, problem: str) -> None:
        self.path, self.problem = str(path), " ".join(problem.split())
        super().__init__(f"{self.path}: {self.problem}")


class OutputExistsError(FileExistsError):
    """The output file exists and replacing it was not asked for."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = str(path)
        super().__init__(f"{self.path}: exists already; pass --force (overwrite=True) to replace it")


class SameFileError(ValueError):
    """An output path names a file that the same command reads."""


class CommandError(ValueError):
    """Bad input to ``reproduce`` or ``demo`` (exit status 2)."""


class MalformedDatagram(ValueError):
    """A received datagram that must not be acted on (wrong size, id, length field, non-finite value)."""
