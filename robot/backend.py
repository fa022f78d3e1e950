"""The interface every robot backend (simulator, FRI) offers the sequencer."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class RobotReading:
    """One measurement of the tool, in the robot's base frame.

    Attributes:
        time: seconds since the backend started.
        position: ``(3,)`` tool position in metres.
        orientation: ``(4,)`` unit quaternion ``(qx, qy, qz, qw)``.
        wrench: ``(6,)`` wrench the environment exerts on the tool,
            ``(fx, fy, fz, tx, ty, tz)`` in N and N m (torques about the sensor point).
        phase: ground-truth phase when the backend knows it (the simulator), else ``None``.
    """

    time: float
    position: np.ndarray
    orientation: np.ndarray
    wrench: np.ndarray
    phase: int | None = None


@runtime_checkable
class Backend(Protocol):
    """Read state, send a command, tick: what the sequencer needs from a robot.

    The loop is ``while backend.tick(): reading = backend.read(); ...;
    backend.send(command)``. ``tick`` waits for (or simulates) the next control
    period and returns ``False`` once the link is lost or the backend has ended.
    ``send`` takes the additional Cartesian wrench ``(6,)`` the robot's own
    impedance controller adds (``F_FRI`` with zero Cartesian stiffness), in the
    base frame, ``(fx, fy, fz, tx, ty, tz)``; it never blocks.
    """

    control_period: float

    def tick(self) -> bool: ...

    def read(self) -> RobotReading: ...

    def send(self, wrench: np.ndarray) -> None: ...

    def close(self) -> None: ...
