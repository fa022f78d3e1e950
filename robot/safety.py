"""Safety limits of a reproduction run: what stops the sequencer, and why.

Two kinds of check, both here so that the sequencer and the FRI client apply the same ones:

- :meth:`SafetyLimits.implausible` judges one measurement on its own (finite, inside
  the workspace box, no jump faster than ``max_speed`` since the previous one, force
  and torque below their peak limits). It runs *before* the control law sees the
  measurement: a measurement that fails is never acted on, it is answered with a hold
  at the last plausible frame and the run ends as a safety stop.
- :meth:`SafetyLimits.violation` judges the run so far (the force averaged over a
  short window, the time limit) after the control law has run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from robot.backend import Ending, RobotReading

__all__ = ["DEFAULT_WORKSPACE_MARGIN", "SafetyLimits"]

# m added on every side of the demonstrations' bounding box (a model file's "workspace"): a
# reproduction starts up to a few cm from where the demonstrations did and its path differs by
# as much, while a measurement 10 cm outside everything demonstrated is a fault or a runaway.
DEFAULT_WORKSPACE_MARGIN = 0.1


@dataclass(frozen=True)
class SafetyLimits:
    """Limits that end a run cleanly (zero wrench sent, reason recorded).

    Attributes:
        max_force: largest measured contact force ``|f|`` in N, averaged over the
            last ``force_window`` seconds: an impact lasts a tick or two (a 2 kg tool
            meeting a plate at 0.15 m/s reads 50-90 N for 1-2 ms in the simulator),
            a force that keeps building up does not.
        force_window: s over which ``max_force`` averages (one tick when shorter).
            At FRI's 100 Hz an impact is one sample of up to 95 N among the 20-25 N
            of the pressing that follows: 30 ms (three samples) averaged it to 46-49 N
            in one valley run over a lossy link in three; 0.1 s averages it to about
            32 N, and a force that keeps building up still stops the run within 0.1 s.
        max_peak_force: largest single reading ``|f|`` in N (a plausibility check: a force
            no contact of the arm makes, beyond what an LWR4+ can exert and the range of
            the F/T sensors it carries; the sustained force is ``max_force``'s). The
            impact of a rigid tool on a stiff plate is one sample of 25-155 N at 100 Hz
            (the largest of some twenty simulated valley runs over FRI: 154 N), so 150 N
            stopped about one clean run in twenty; 500 N leaves a factor of three.
        max_peak_torque: largest single reading ``|tau|`` in N m (a plausibility check):
            the hose's couplings peak at 0.8 N m.
        max_speed: largest tool speed in m/s between two successive measurements (a
            plausibility check: a position that jumps is a fault, not a motion).
        workspace_low, workspace_high: ``(3,)`` corners of the allowed box in m,
            or ``None`` for no box (a plausibility check).
        max_time: seconds after the first tick, or ``None`` for no time limit.
    """

    max_force: float = 40.0
    force_window: float = 0.1
    max_peak_force: float = 500.0
    max_peak_torque: float = 20.0
    max_speed: float = 0.5
    workspace_low: tuple[float, float, float] | None = None
    workspace_high: tuple[float, float, float] | None = None
    max_time: float | None = 15.0

    def __post_init__(self) -> None:
        names = ["max_force", "force_window", "max_peak_force", "max_peak_torque", "max_speed"]
        for name in names + ([] if self.max_time is None else ["max_time"]):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and value > 0 and not math.isnan(value)):
                raise ValueError(f"safety limit {name} must be a positive number, got {value!r}")
        if (self.workspace_low is None) != (self.workspace_high is None):
            raise ValueError("safety limits: give both workspace_low and workspace_high, or neither")
        if self.workspace_low is not None:
            low, high = np.asarray(self.workspace_low, float), np.asarray(self.workspace_high, float)
            if low.shape != (3,) or high.shape != (3,) or not np.all(low < high):
                raise ValueError(
                    f"safety limits: workspace_low {self.workspace_low} must lie below workspace_high "
                    f"{self.workspace_high} on every axis"
                )

    @classmethod
    def around(cls, centre, half_size: float, **limits) -> "SafetyLimits":
        """Limits with a cubic workspace of ``half_size`` m around ``centre`` ``(3,)``."""
        centre = np.asarray(centre, dtype=np.float64)
        return cls.box(centre, centre, half_size, **limits)

    @classmethod
    def box(cls, low, high, margin: float = DEFAULT_WORKSPACE_MARGIN, **limits) -> "SafetyLimits":
        """Limits with the workspace box ``[low - margin, high + margin]`` (``(3,)`` corners in m)."""
        if not (math.isfinite(margin) and margin >= 0):
            raise ValueError(f"workspace margin must be a non-negative number of metres, got {margin!r}")
        low, high = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
        return cls(workspace_low=tuple((low - margin).tolist()), workspace_high=tuple((high + margin).tolist()), **limits)

    def implausible(self, reading: RobotReading, previous: RobotReading | None, period: float) -> str | None:
        """Why ``reading`` must not be acted on, as a sentence, or ``None`` if it is plausible.

        Args:
            reading: the new measurement.
            previous: the last plausible measurement before it, or ``None`` (the first).
            period: control period in s, used when the readings' times do not advance.
        """
        values = (reading.position, reading.orientation, reading.wrench)
        if not (math.isfinite(reading.time) and all(np.all(np.isfinite(v)) for v in values)):
            return f"implausible measurement: non-finite value at t = {reading.time:.2f} s"
        position, wrench = np.asarray(reading.position, float), np.asarray(reading.wrench, float)
        force, torque = float(np.linalg.norm(wrench[:3])), float(np.linalg.norm(wrench[3:]))
        if force > self.max_peak_force:
            return f"peak force limit: |f| = {force:.1f} N > {self.max_peak_force:g} N at t = {reading.time:.2f} s"
        if torque > self.max_peak_torque:
            return f"peak torque limit: |tau| = {torque:.1f} N m > {self.max_peak_torque:g} N m at t = {reading.time:.2f} s"
        if self.workspace_low is not None:
            outside = (position < np.asarray(self.workspace_low)) | (position > np.asarray(self.workspace_high))
            if outside.any():
                return f"workspace limit: position {np.round(position, 4).tolist()} left the box at t = {reading.time:.2f} s"
        if previous is not None:
            # Over the time between the readings: a lost measurement leaves a gap of two periods.
            elapsed = reading.time - previous.time
            speed = float(np.linalg.norm(position - previous.position)) / (elapsed if elapsed > 0 else period)
            if speed > self.max_speed:
                return f"speed limit: {speed:.3f} m/s > {self.max_speed:g} m/s at t = {reading.time:.2f} s"
        return None

    def violation(self, time: float, mean_force: float) -> tuple[Ending, str] | None:
        """The first run limit broken, ``(Ending.SAFETY or Ending.TIME, sentence)``, or ``None``.

        Args:
            time: s since the start; mean_force: ``|f|`` averaged over the last ``force_window`` s.
        """
        if mean_force > self.max_force:
            return Ending.SAFETY, (
                f"force limit: |f| = {mean_force:.1f} N over {self.force_window:g} s > {self.max_force:g} N "
                f"at t = {time:.2f} s"
            )
        if self.max_time is not None and time > self.max_time:
            return Ending.TIME, f"time limit: {self.max_time:g} s"
        return None
