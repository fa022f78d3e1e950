"""Resampling demonstrations onto one regular sample period.

The model steps from sample to sample, so every demonstration it sees must be
sampled at one rate, the rate it was fitted at. A demonstration is resampled
(:func:`regularise`) when its time stamps are irregular (a step more than
:data:`JITTER_TOLERANCE` off its average step, :func:`recorded_period`) or its
average step differs from the target period by more than :data:`RATE_TOLERANCE`.
The new samples lie at
``t_0 + k T`` from the first time stamp ``t_0`` to the last; position, the other
state coordinates and the wrench are linearly interpolated, the orientation is
interpolated on the sphere (slerp, through the quaternions of the rotation chart),
and the ground-truth phase is the nearest sample's. Downsampling interpolates too
(no low-pass filter).

Refused, with a :class:`~phasemodels.exceptions.DemonstrationFileError`: a step
longer than :data:`MAX_GAP` median steps (a gap in the recording, which
interpolation would fill with invented samples), resampling up by more than
:data:`MAX_UPSAMPLING` times, and a recording too short to hold 3 samples at the
target period.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from phasemodels.demonstration import MIN_SAMPLES, ROTATION_NAMES, TIME_NAME, Demonstration
from phasemodels.exceptions import DemonstrationFileError
from phasemodels.orientation import chart_to_quaternions, quaternions_to_chart

__all__ = [
    "JITTER_TOLERANCE",
    "MAX_GAP",
    "MAX_UPSAMPLING",
    "RATE_TOLERANCE",
    "Resampling",
    "rate_text",
    "recorded_period",
    "regularise",
    "resample",
    "resampling_reason",
]

# A step more than 5 % off the average step is jitter worth resampling: the model's
# dynamics take every step as one period, so such a step reads as a 5 % change of speed.
JITTER_TOLERANCE = 0.05
# Periods within 0.1 % are one rate (a 100 Hz recording stamped by a clock 0.1 % off).
RATE_TOLERANCE = 1e-3
# A step of more than 10 median steps is a dropout, not jitter.
MAX_GAP = 10.0
# 10 Hz onto 1 kHz is 100 times; beyond twice that, interpolation invents the motion.
MAX_UPSAMPLING = 200.0


@dataclass(frozen=True)
class Resampling:
    """What :func:`regularise` did to one demonstration.

    Attributes:
        name: the demonstration's name (its file).
        source_time: ``(L,)`` its time stamps before resampling.
        sample_period: the period it was resampled onto, in seconds.
        reason: why (irregular time stamps, another rate).
        slerp: whether an orientation was interpolated on the sphere.
    """

    name: str
    source_time: np.ndarray = field(repr=False)
    sample_period: float
    reason: str
    slerp: bool

    def __str__(self) -> str:
        method = "linear interpolation, slerp for the orientation" if self.slerp else "linear interpolation"
        return f"{self.name}: resampled onto {rate_text(self.sample_period)} ({self.reason}; {method})"


def rate_text(sample_period: float) -> str:
    """A sample period as a rate, e.g. ``"100 Hz"``."""
    return f"{1.0 / sample_period:.4g} Hz"


def recorded_period(time: np.ndarray) -> float:
    """The average step of time stamps ``time``: the recording's rate, also under jitter."""
    return float((time[-1] - time[0]) / (len(time) - 1))


def resampling_reason(time: np.ndarray, sample_period: float) -> str | None:
    """Why time stamps ``time`` need resampling onto ``sample_period``, or ``None`` when they do not.

    They do when a step is more than :data:`JITTER_TOLERANCE` off their average step
    (:func:`recorded_period`), or when that differs from ``sample_period`` by more than
    :data:`RATE_TOLERANCE`.
    """
    steps, period = np.diff(time), recorded_period(time)
    reasons = []
    if np.max(np.abs(steps - period)) > JITTER_TOLERANCE * period:
        reasons.append(f"irregular time stamps, steps from {_ms(steps.min())} to {_ms(steps.max())} around {_ms(period)}")
    if abs(period - sample_period) > RATE_TOLERANCE * sample_period:
        reasons.append(f"recorded at {rate_text(period)}")
    return "; ".join(reasons) or None


def regularise(
    demos: Sequence[Demonstration],
    sample_period: float,
    on_resample: Callable[[Resampling], None] | None = None,
) -> list[Demonstration]:
    """``demos`` on one regular ``sample_period``: each that needs it (:func:`resampling_reason`) resampled.

    Args:
        demos: the demonstrations.
        sample_period: the target period, in seconds.
        on_resample: called with a :class:`Resampling` for each demonstration resampled.

    Raises:
        DemonstrationFileError: a demonstration that cannot be resampled (see :func:`resample`).
    """
    result = []
    for demo in demos:
        reason = resampling_reason(demo.time, sample_period)
        if reason is None:
            result.append(demo)
            continue
        resampled = resample(demo, sample_period)
        if on_resample is not None:
            on_resample(Resampling(demo.name, demo.time, sample_period, reason, _has_orientation(demo)))
        result.append(resampled)
    return result


def resample(demo: Demonstration, sample_period: float) -> Demonstration:
    """``demo`` sampled at ``t_0 + k * sample_period`` (see the module docstring for how).

    Raises:
        DemonstrationFileError: naming the demonstration, for a gap of more than
            :data:`MAX_GAP` median steps, resampling up by more than
            :data:`MAX_UPSAMPLING` times, fewer than 3 samples at ``sample_period``,
            or values whose interpolation overflows.
        ValueError: a ``sample_period`` that is not a positive finite number.
    """
    if not 0.0 < sample_period < np.inf:
        raise ValueError(f"sample_period must be a positive number of seconds, got {sample_period!r}")
    time = demo.time
    grid = _grid(demo, sample_period)
    with np.errstate(all="ignore"):  # an overflow shows as a non-finite value, refused below
        state = _interpolate(grid, time, demo.state)
        if _has_orientation(demo):
            rotations = Rotation.from_quat(chart_to_quaternions(demo.state[:, 3:6], demo.orientation_reference))
            state[:, 3:6] = quaternions_to_chart(Slerp(time, rotations)(grid).as_quat(), demo.orientation_reference)
        wrench = _interpolate(grid, time, demo.wrench)
    nearest = None if demo.phase is None else demo.phase[np.rint(np.interp(grid, time, np.arange(len(time)))).astype(int)]
    try:
        return Demonstration(
            time=grid,
            state=state,
            wrench=wrench,
            phase=nearest,
            name=demo.name,
            state_names=demo.state_names,
            wrench_names=demo.wrench_names,
            orientation_reference=demo.orientation_reference,
        )
    except ValueError as error:
        problem = str(error).removeprefix(f"{demo.name}: ")
        raise DemonstrationFileError(demo.name, f"resampling onto {rate_text(sample_period)} failed: {problem}") from None


def _grid(demo: Demonstration, sample_period: float) -> np.ndarray:
    """The new time stamps ``t_0 + k T`` within the recording, after the checks of :func:`resample`."""
    time, steps = demo.time, np.diff(demo.time)
    median = float(np.median(steps))
    longest = int(np.argmax(steps))
    if steps[longest] > MAX_GAP * median:
        raise DemonstrationFileError(
            demo.name,
            f"time jumps by {steps[longest]:.3g} s, more than {MAX_GAP:g} times the median step {median:.3g} s: "
            "a gap in the recording, which resampling would fill with invented samples; split the file there",
            column=TIME_NAME,
            row=longest + 2,
        )
    period = recorded_period(time)
    if period > MAX_UPSAMPLING * sample_period:
        raise DemonstrationFileError(
            demo.name,
            f"recorded at {rate_text(period)}, {period / sample_period:.3g} times slower than {rate_text(sample_period)}; "
            f"resampling up by more than {MAX_UPSAMPLING:g} times would invent what lies between the samples",
            column=TIME_NAME,
        )
    count = int(np.floor((time[-1] - time[0]) / sample_period * (1.0 + 1e-12))) + 1
    if count < MIN_SAMPLES:
        raise DemonstrationFileError(
            demo.name,
            f"spans {time[-1] - time[0]:.3g} s, too short for {MIN_SAMPLES} samples at {rate_text(sample_period)}",
            column=TIME_NAME,
        )
    return np.minimum(time[0] + np.arange(count) * sample_period, time[-1])


def _interpolate(grid: np.ndarray, time: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Each column of ``values`` (``(L, n)`` at ``time``) linearly interpolated at ``grid``."""
    return np.stack([np.interp(grid, time, column) for column in values.T], axis=1)


def _has_orientation(demo: Demonstration) -> bool:
    """Whether ``demo``'s state holds a rotation chart (``rx, ry, rz`` after the position) with its reference."""
    return demo.orientation_reference is not None and tuple(demo.state_names[3:6]) == ROTATION_NAMES


def _ms(seconds: float) -> str:
    return f"{seconds * 1e3:.3g} ms"
