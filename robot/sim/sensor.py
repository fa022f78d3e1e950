"""The measurement model: the F/T sensor (bias, white noise, spikes) and the pose reading's noise."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SensorModel:
    """What the F/T sensor adds to the contact wrench it measures.

    The default noise is that of a small six-axis sensor (an ATI Mini45 resolves
    about 1/16 N); with all fields at zero the reading is the exact contact wrench.

    Attributes:
        force_noise: standard deviation of the white force noise in N.
        torque_noise: standard deviation of the white torque noise in N m.
        bias: constant offset ``(6,)`` ``(fx, fy, fz, tx, ty, tz)``.
        spike_probability: chance per sample and axis of a spike.
        spike_magnitude: spike amplitude in N (torque spikes are this times
            ``torque_noise / force_noise``, or a hundredth of it without noise), random sign.
        position_noise: standard deviation in m of the white noise on the measured
            tool position (the robot's forward kinematics from its joint encoders; a
            few hundredths of a millimetre on an LWR4+). Without it a recorded path
            is smoother than any real one.
    """

    force_noise: float = 0.1
    torque_noise: float = 0.003
    bias: tuple[float, float, float, float, float, float] = (0.0,) * 6
    spike_probability: float = 0.0
    spike_magnitude: float = 5.0
    position_noise: float = 5e-5

    def __post_init__(self) -> None:
        for name in ("force_noise", "torque_noise", "spike_magnitude", "position_noise"):
            if getattr(self, name) < 0:
                raise ValueError(f"sensor {name} must be non-negative, got {getattr(self, name)}")
        if not 0.0 <= self.spike_probability <= 1.0:
            raise ValueError(f"sensor spike_probability must lie in [0, 1], got {self.spike_probability}")
        if len(self.bias) != 6:
            raise ValueError(f"sensor bias must have 6 entries, got {len(self.bias)}")

    @property
    def exact(self) -> bool:
        """Whether readings are the exact contact wrench."""
        return (
            self.force_noise == 0.0
            and self.torque_noise == 0.0
            and self.spike_probability == 0.0
            and not any(self.bias)
        )

    def measure_position(self, position: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Readings ``(..., 3)`` of the exact tool positions ``(..., 3)``, drawing from ``rng``."""
        position = np.asarray(position, dtype=np.float64)
        if self.position_noise == 0.0:
            return position.copy()
        return position + self.position_noise * rng.standard_normal(position.shape)

    def measure(self, wrench: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Readings ``(..., 6)`` of the exact contact wrenches ``(..., 6)``, drawing from ``rng``."""
        wrench = np.asarray(wrench, dtype=np.float64)
        if self.exact:
            return wrench.copy()
        scale = np.array([self.force_noise] * 3 + [self.torque_noise] * 3)
        ratio = self.torque_noise / self.force_noise if self.force_noise > 0 else 0.01
        spike_size = self.spike_magnitude * np.array([1.0] * 3 + [ratio] * 3)
        noise = rng.standard_normal(wrench.shape) * scale
        spikes = rng.random(wrench.shape) < self.spike_probability
        signs = np.where(rng.random(wrench.shape) < 0.5, -1.0, 1.0)
        return wrench + np.asarray(self.bias) + noise + spikes * signs * spike_size
