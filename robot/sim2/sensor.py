"""The recorder: sampling rate and time stamps, the F/T sensor, the pose's noise.

Per demonstration (``U`` uniform, ``logU`` log-uniform):

* rate logU(10, 1000) Hz (or the range asked for); every time stamp jittered by
  U(-j, j) periods, j U(0, 0.25) per demonstration, then put on the physics grid
  (so the readings are exact at their stamps, and the stamps stay strictly increasing);
* F/T bias U(-2, 2) N per force axis and U(-0.03, 0.03) N m per torque axis;
  white noise logU(0.02, 0.4) N, the torque's that times a lever U(5, 20) mm;
  spikes at logU(0.02, 0.5) per second and axis (whatever the rate), U(3, 20) N
  (torque: times a lever U(1, 3) cm), random sign;
* pose noise: position logU(10, 200) um, orientation logU(0.1, 2) mrad (white, per axis).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

__all__ = ["Sensor", "draw_sensor", "draw_time_steps"]


def _log_uniform(rng: np.random.Generator, low: float, high: float) -> float:
    return float(math.exp(rng.uniform(math.log(low), math.log(high))))


class Sensor(NamedTuple):
    """One demonstration's recorder (see the module docstring for the ranges)."""

    bias: np.ndarray
    force_noise: float
    torque_noise: float
    spike_rate: float
    spike_force: float
    spike_lever: float
    position_noise: float
    orientation_noise: float

    def measure_wrench(self, wrench: np.ndarray, time: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Readings ``(L, 6)`` of the exact wrenches ``(L, 6)`` sampled at ``time`` ``(L,)``."""
        scale = np.array([self.force_noise] * 3 + [self.torque_noise] * 3)
        chance = self.spike_rate * (time[-1] - time[0]) / max(len(time) - 1, 1)
        spikes = (rng.random(wrench.shape) < chance) * np.where(rng.random(wrench.shape) < 0.5, -1.0, 1.0)
        spike_size = self.spike_force * np.array([1.0] * 3 + [self.spike_lever] * 3)
        return wrench + self.bias + rng.standard_normal(wrench.shape) * scale + spikes * spike_size

    def measure_position(self, position: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Readings ``(L, 3)`` of the exact positions."""
        return position + self.position_noise * rng.standard_normal(position.shape)

    def orientation_error(self, rng: np.random.Generator, samples: int) -> np.ndarray:
        """``(L, 3)`` rotation vectors of the orientation reading's error."""
        return self.orientation_noise * rng.standard_normal((samples, 3))


def draw_sensor(rng: np.random.Generator, noise: bool = True) -> Sensor:
    """A recorder (see the module docstring); ``noise=False`` reads everything exactly."""
    if not noise:
        return Sensor(np.zeros(6), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    force_noise = _log_uniform(rng, 0.02, 0.4)
    return Sensor(
        bias=np.concatenate((rng.uniform(-2.0, 2.0, 3), rng.uniform(-0.03, 0.03, 3))),
        force_noise=force_noise,
        torque_noise=force_noise * float(rng.uniform(0.005, 0.02)),
        spike_rate=_log_uniform(rng, 0.02, 0.5),
        spike_force=float(rng.uniform(3.0, 20.0)),
        spike_lever=float(rng.uniform(0.01, 0.03)),
        position_noise=_log_uniform(rng, 1e-5, 2e-4),
        orientation_noise=_log_uniform(rng, 1e-4, 2e-3),
    )


def draw_time_steps(
    rng: np.random.Generator, start: float, duration: float, dt: float, rate: tuple[float, float]
) -> np.ndarray:
    """Increasing physics steps ``(L,)`` of the samples recorded from ``start`` for ``duration`` s.

    The rate is drawn log-uniformly from ``rate`` (Hz; equal bounds fix it), at
    most ``1 / (2 dt)`` so that the jitter keeps every stamp on its own step.
    """
    low, high = rate
    if not 0.0 < low <= high:
        raise ValueError(f"rate must be a range 0 < low <= high in Hz, got {rate}")
    if high > 0.5 / dt:
        raise ValueError(f"rate: at most {0.5 / dt:g} Hz with a physics step of {dt:g} s, got {high:g}")
    period = 1.0 / _log_uniform(rng, low, high) if low < high else 1.0 / low
    count = int(math.floor(duration / period)) + 1
    jitter = rng.uniform(0.0, 0.25)
    times = start + period * (np.arange(count) + rng.uniform(-jitter, jitter, count))
    times[0] = start
    return np.round(times / dt).astype(np.int64)
