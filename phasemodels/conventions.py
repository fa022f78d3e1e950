"""How a recording names and signs what it holds, and how that maps onto the file contract.

Real recordings come with their own conventions. Three are named by the user
(``phasemodels fit/select/segment --quaternion --wrench-sign --columns``, or a
:class:`FileConventions` passed to :func:`phasemodels.io.load_demonstrations`):

- **the column map** renames file columns onto the contract's names
  (``{"Force X": "fx"}``) before anything else reads the header;
- **the quaternion order** says what the four columns ``qx, qy, qz, qw`` (after
  the column map) hold, in that order: ``xyzw`` (the default) their components as
  named, scalar last; ``wxyz`` a scalar-first quaternion written under those four
  names, so ``qx`` holds the scalar;
- **the wrench sign**: ``environment`` (the default, the contract's) for the wrench
  the environment exerts on the tool, ``tool`` for the wrench the tool exerts on the
  environment, which is negated (forces and torques: the reaction about the same
  point) on reading.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from phasemodels.demonstration import (
    FORCE_NAMES,
    PHASE_NAME,
    POSITION_NAMES,
    QUATERNION_NAMES,
    TIME_NAME,
    TORQUE_NAMES,
)

__all__ = [
    "CONTRACT_NAMES",
    "QUATERNION_ORDERS",
    "WRENCH_SIGNS",
    "FileConventions",
    "parse_column_map",
]

QUATERNION_ORDERS = ("xyzw", "wxyz")
WRENCH_SIGNS = ("environment", "tool")
CONTRACT_NAMES = (TIME_NAME, *POSITION_NAMES, *QUATERNION_NAMES, *FORCE_NAMES, *TORQUE_NAMES, PHASE_NAME)


@dataclass(frozen=True)
class FileConventions:
    """The conventions of a set of recordings (the defaults are the file contract's own).

    Attributes:
        quaternion: ``"xyzw"`` or ``"wxyz"``, the components that the columns
            ``qx, qy, qz, qw`` hold, in that order.
        wrench_sign: ``"environment"`` (the wrench on the tool) or ``"tool"`` (the
            wrench the tool exerts, negated when read).
        columns: file column name -> contract name, applied to the header first.

    Raises:
        ValueError: naming the attribute, for a value outside those above.
    """

    quaternion: str = "xyzw"
    wrench_sign: str = "environment"
    columns: Mapping[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.quaternion not in QUATERNION_ORDERS:
            raise ValueError(f"quaternion order must be one of {', '.join(QUATERNION_ORDERS)}, got {self.quaternion!r}")
        if self.wrench_sign not in WRENCH_SIGNS:
            raise ValueError(f"wrench sign must be one of {', '.join(WRENCH_SIGNS)}, got {self.wrench_sign!r}")
        columns = {str(source).strip(): target for source, target in dict(self.columns).items()}
        _check_column_map(columns)
        object.__setattr__(self, "columns", columns)

    def rename(self, names: list[str]) -> list[str]:
        """The header ``names`` with the column map applied.

        Raises:
            ValueError: a mapped name that is not in ``names``, or a contract name the
                header has already besides the column mapped onto it.
        """
        missing = [source for source in self.columns if source not in names]
        if missing:
            raise ValueError(
                f"the column map names {', '.join(map(repr, missing))}, which the file does not have "
                f"(it has: {', '.join(names)})"
            )
        clashes = [target for source, target in self.columns.items() if target in names and target not in self.columns]
        if clashes:
            raise ValueError(
                f"the column map renames a column onto {', '.join(map(repr, clashes))}, which the file has already"
            )
        return [self.columns.get(name, name) for name in names]

    def scalar_last(self, columns: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The quaternion columns ``qx, qy, qz, qw`` as components named so, from the file's ``columns``."""
        return {f"q{component}": columns[QUATERNION_NAMES[self.quaternion.index(component)]] for component in "xyzw"}


def parse_column_map(text: str) -> dict[str, str]:
    """``"FILE_NAME=NAME,..."`` as a column map (each ``NAME`` one of :data:`CONTRACT_NAMES`).

    A file name may hold ``=`` (the last one separates), not ``,``; spaces around
    either name are dropped.

    Raises:
        ValueError: an item that is not ``FILE_NAME=NAME``, an unknown contract name,
            or a name mapped twice.
    """
    columns: dict[str, str] = {}
    for item in text.split(","):
        source, separator, target = item.rpartition("=")
        source, target = source.strip(), target.strip()
        if not separator or not source or not target:
            raise ValueError(f"{item.strip()!r} is not FILE_NAME=NAME")
        if source in columns:
            raise ValueError(f"{source!r} is mapped twice")
        columns[source] = target
    _check_column_map(columns)
    return columns


def _check_column_map(columns: Mapping[str, str]) -> None:
    """Every target a contract name, and none of them the target of two columns."""
    for source, target in columns.items():
        if target not in CONTRACT_NAMES:
            raise ValueError(f"{source!r} is mapped onto {target!r}, which is not a contract column ({', '.join(CONTRACT_NAMES)})")
    targets = list(columns.values())
    twice = sorted({target for target in targets if targets.count(target) > 1})
    if twice:
        raise ValueError(f"two columns are mapped onto {', '.join(map(repr, twice))}")
