"""One recorded demonstration: time, tool state, measured wrench, optional ground truth."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

TIME_NAME = "time"
PHASE_NAME = "phase"
POSITION_NAMES = ("x", "y", "z")
ROTATION_NAMES = ("rx", "ry", "rz")
QUATERNION_NAMES = ("qx", "qy", "qz", "qw")
FORCE_NAMES = ("fx", "fy", "fz")
TORQUE_NAMES = ("tx", "ty", "tz")
MIN_SAMPLES = 3


@dataclass(frozen=True, eq=False)
class Demonstration:
    """A demonstration of an in-contact task, sampled at times ``time``.

    Attributes:
        time: ``(L,)`` seconds, strictly increasing.
        state: ``(L, m)`` tool state. For files this is the position ``x, y, z`` in
            metres, followed by the rotation-vector chart ``rx, ry, rz`` (radians,
            relative to ``orientation_reference``) for rotational tasks.
        wrench: ``(L, w)`` wrench the environment exerts on the tool, base frame:
            ``fx, fy, fz`` in N, then optionally ``tx, ty, tz`` in N m.
        phase: optional ``(L,)`` integer ground-truth phase (fitting ignores it).
        name: where the demonstration came from; used in every error message.
        state_names, wrench_names: column names of ``state`` and ``wrench``.
        orientation_reference: ``(4,)`` quaternion (scalar last) that the rotation
            chart is relative to, or ``None`` for position-only states.

    Construction validates everything and raises one ``ValueError`` naming the
    demonstration and what is wrong.
    """

    time: np.ndarray
    state: np.ndarray
    wrench: np.ndarray
    phase: np.ndarray | None = None
    name: str = "demonstration"
    state_names: tuple[str, ...] = field(default=())
    wrench_names: tuple[str, ...] = field(default=())
    orientation_reference: np.ndarray | None = None

    def __post_init__(self) -> None:
        time = _as_float_array(self.time, self.name, "time", ndim=1)
        state = _as_float_array(self.state, self.name, "state", ndim=2)
        wrench = _as_float_array(self.wrench, self.name, "wrench", ndim=2)
        length = time.shape[0]
        if length < MIN_SAMPLES:
            raise ValueError(
                f"{self.name}: has {length} samples; at least {MIN_SAMPLES} are needed"
            )
        for label, array in (("state", state), ("wrench", wrench)):
            if array.shape[0] != length:
                raise ValueError(
                    f"{self.name}: {label} has {array.shape[0]} rows but time has {length}"
                )
        steps = np.diff(time)
        if np.any(steps <= 0):
            row = int(np.argmax(steps <= 0)) + 1
            raise ValueError(
                f"{self.name}: time is not strictly increasing at row {row} "
                f"({time[row - 1]!r} then {time[row]!r})"
            )
        phase = self.phase
        if phase is not None:
            phase = np.asarray(phase)
            if phase.shape != (length,):
                raise ValueError(
                    f"{self.name}: phase has shape {phase.shape}, expected ({length},)"
                )
            if not np.issubdtype(phase.dtype, np.integer):
                if not np.all(np.isfinite(phase)) or np.any(phase != np.round(phase)):
                    raise ValueError(f"{self.name}: phase must hold integers")
                phase = phase.astype(np.int64)
        state_names = tuple(self.state_names) or _default_names("s", state.shape[1])
        wrench_names = tuple(self.wrench_names) or _default_names("w", wrench.shape[1])
        if len(state_names) != state.shape[1]:
            raise ValueError(
                f"{self.name}: {len(state_names)} state names for {state.shape[1]} state columns"
            )
        if len(wrench_names) != wrench.shape[1]:
            raise ValueError(
                f"{self.name}: {len(wrench_names)} wrench names for {wrench.shape[1]} wrench columns"
            )
        reference = self.orientation_reference
        if reference is not None:
            reference = _as_float_array(reference, self.name, "orientation_reference", ndim=1)
            if reference.shape != (4,) or abs(np.linalg.norm(reference) - 1.0) > 1e-6:
                raise ValueError(
                    f"{self.name}: orientation_reference must be a unit quaternion (qx, qy, qz, qw)"
                )
        for attribute, value in (
            ("time", time),
            ("state", state),
            ("wrench", wrench),
            ("phase", phase),
            ("state_names", state_names),
            ("wrench_names", wrench_names),
            ("orientation_reference", reference),
        ):
            object.__setattr__(self, attribute, value)

    @property
    def num_samples(self) -> int:
        """Number of samples ``L`` (the model sees ``L - 1`` steps)."""
        return int(self.time.shape[0])

    @property
    def state_dim(self) -> int:
        """Dimension ``m`` of the tool state."""
        return int(self.state.shape[1])

    @property
    def wrench_dim(self) -> int:
        """Dimension of the wrench (3 for force, 6 for force and torque)."""
        return int(self.wrench.shape[1])

    @property
    def sample_period(self) -> float:
        """Median time between samples, in seconds."""
        return float(np.median(np.diff(self.time)))


def _default_names(prefix: str, count: int) -> tuple[str, ...]:
    if prefix == "s" and count in (3, 6):
        return (POSITION_NAMES + ROTATION_NAMES)[:count]
    if prefix == "w" and count in (3, 6):
        return (FORCE_NAMES + TORQUE_NAMES)[:count]
    return tuple(f"{prefix}{i}" for i in range(count))


def _as_float_array(value, name: str, label: str, ndim: int) -> np.ndarray:
    """``value`` as a float64 array of rank ``ndim`` with finite entries, or a ValueError."""
    try:
        array = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name}: {label} is not numeric ({error})") from None
    if array.ndim == 1 and ndim == 2:
        array = array[:, None]
    if array.ndim != ndim:
        raise ValueError(f"{name}: {label} has {array.ndim} dimensions, expected {ndim}")
    bad = ~np.isfinite(array)
    if bad.any():
        index = np.argwhere(bad)[0]
        where = f"row {index[0]}" + (f", column {index[1]}" if ndim == 2 else "")
        raise ValueError(f"{name}: {label} has a non-finite value ({array[tuple(index)]}) at {where}")
    return array
