"""The interface every robot backend (simulator, FRI) offers the sequencer."""

from __future__ import annotations

import enum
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


class Ending(str, enum.Enum):
    """How a run ended; ``robot.commands`` maps each to its own exit status.

    ``GOAL``: the backend's success test held (the simulator). ``LAST_PHASE``: the
    last phase of the task ran to its end (a backend without a success test: FRI;
    see :meth:`robot.Sequencer.finished`). ``SAFETY``: a safety limit broke or a
    measurement was implausible. ``TIME``: the run's time limit. ``SILENCE``: the
    link fell silent. ``STOPPED``: someone stopped the run (a signal). ``ENDED``:
    the backend ended on its own (the simulator's clock).
    """

    GOAL = "goal"
    LAST_PHASE = "last phase"
    SAFETY = "safety"
    TIME = "time"
    SILENCE = "silence"
    STOPPED = "stopped"
    ENDED = "ended"


@runtime_checkable
class Backend(Protocol):
    """Read state, send a command, tick: what the sequencer needs from a robot.

    The loop is ``while backend.tick(): reading = backend.read(); ...;
    backend.send(command)``. ``tick`` waits for (or simulates) the next control
    period and returns ``False`` once the link is lost or the backend has ended.
    ``send`` takes the additional Cartesian wrench ``(6,)`` the robot's own
    impedance controller adds (``F_FRI`` with zero Cartesian stiffness), in the
    base frame, ``(fx, fy, fz, tx, ty, tz)``; it never blocks.

    Optionally a backend has ``stop()`` (thread- and signal-safe: make a blocked
    ``tick`` return ``False``), ``success()`` (the task's own success test) and
    ``ending``: ``(Ending, sentence)`` saying why ``tick`` returned ``False``, or
    ``None``.
    """

    control_period: float

    def tick(self) -> bool: ...

    def read(self) -> RobotReading: ...

    def send(self, wrench: np.ndarray) -> None: ...

    def close(self) -> None: ...
