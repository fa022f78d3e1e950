"""Safety limits of a reproduction run: what stops the sequencer, and why."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["SafetyLimits"]


@dataclass(frozen=True)
class SafetyLimits:
    """Limits that end a run cleanly (zero wrench sent, reason recorded).

    Attributes:
        max_force: largest measured contact force ``|f|`` in N, averaged over the
            last ``force_window`` seconds: an impact lasts a tick or two (a 2 kg tool
            meeting a plate at 0.15 m/s reads 50-90 N for 1-2 ms in the simulator),
            a force that keeps building up does not.
        force_window: s over which ``max_force`` averages (one tick when shorter).
        max_peak_force: largest single reading ``|f|`` in N.
        max_speed: largest tool speed in m/s (from successive positions).
        workspace_low, workspace_high: ``(3,)`` corners of the allowed box in m,
            or ``None`` for no box.
        max_time: seconds after the first tick.
    """

    max_force: float = 40.0
    force_window: float = 0.03
    max_peak_force: float = 150.0
    max_speed: float = 0.5
    workspace_low: tuple[float, float, float] | None = None
    workspace_high: tuple[float, float, float] | None = None
    max_time: float = 15.0

    def __post_init__(self) -> None:
        for name in ("max_force", "force_window", "max_peak_force", "max_speed", "max_time"):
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
        return cls(
            workspace_low=tuple((centre - half_size).tolist()),
            workspace_high=tuple((centre + half_size).tolist()),
            **limits,
        )

    def violation(self, time: float, position: np.ndarray, force: np.ndarray, mean_force: float, speed: float) -> str | None:
        """The first limit broken, as a sentence, or ``None``.

        Args:
            time: s since the start; position: ``(3,)`` m; force: ``(3,)`` N now;
            mean_force: ``|f|`` averaged over the last ``force_window`` s; speed: m/s.
        """
        magnitude = float(np.linalg.norm(force))
        if magnitude > self.max_peak_force:
            return f"peak force limit: |f| = {magnitude:.1f} N > {self.max_peak_force:g} N at t = {time:.2f} s"
        if mean_force > self.max_force:
            return (
                f"force limit: |f| = {mean_force:.1f} N over {self.force_window:g} s > {self.max_force:g} N "
                f"at t = {time:.2f} s"
            )
        if speed > self.max_speed:
            return f"speed limit: {speed:.3f} m/s > {self.max_speed:g} m/s at t = {time:.2f} s"
        if self.workspace_low is not None:
            outside = (position < np.asarray(self.workspace_low)) | (position > np.asarray(self.workspace_high))
            if outside.any():
                return f"workspace limit: position {np.round(position, 4).tolist()} left the box at t = {time:.2f} s"
        if time > self.max_time:
            return f"time limit: {self.max_time:g} s"
        return None
