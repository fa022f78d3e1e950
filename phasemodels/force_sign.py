"""Does a recording's force have the contract's sign? Friction says.

The contract's wrench is what the environment exerts on the tool. While the tool
slides on a surface, friction opposes the sliding velocity ``v``, and the normal
force is perpendicular to it, so the force's component along the motion,
``F . v / |v|``, is the tangential force and points against the motion. A
recording of the opposite wrench (the tool's on the environment, or a sensor
mounted the other way round) has it pointing along the motion.

:func:`force_sign_evidence` counts, over the steps with clear motion and a clear
tangential force, those where it points along the motion; :func:`check_force_sign`
warns (:class:`ForceSignWarning`) for a demonstration where most of them do. The
statistic is made robust and rate independent:

- the velocity is the displacement over a fixed window of ``2 WINDOW`` seconds
  (whatever the sample rate), at the window's centre sample;
- clear motion: a speed above a quarter of the recording's 95th-percentile speed
  and above 3 times the speed that the position's noise alone gives (that noise
  from the median absolute second difference of the position);
- a clear tangential force: ``|F . v / |v||`` above 3 times the force's noise (the
  median absolute first difference) and above 5 % of ``|F|`` (friction, not a
  normal force seen at a slant);
- a verdict needs at least :data:`MIN_STEPS` such steps, and warns when at least
  :data:`INVERTED_SHARE` of them point along the motion.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from phasemodels.demonstration import FORCE_NAMES, POSITION_NAMES, Demonstration

__all__ = ["INVERTED_SHARE", "MIN_STEPS", "ForceSignEvidence", "ForceSignWarning", "check_force_sign", "force_sign_evidence"]

WINDOW = 0.025  # s: the velocity is the displacement over twice this
MIN_STEPS = 20
INVERTED_SHARE = 0.75
MOTION_QUANTILE, MOTION_SHARE = 0.95, 0.25
NOISE_MULTIPLE = 3.0
FRICTION_SHARE = 0.05
# The median absolute deviation of Gaussian noise is 0.6745 standard deviations.
MAD_PER_STD = 0.6745


class ForceSignWarning(UserWarning):
    """A demonstration's tangential force points along its sliding motion: its wrench's sign looks inverted."""


@dataclass(frozen=True)
class ForceSignEvidence:
    """What the sliding steps of one demonstration say about its force's sign.

    Attributes:
        steps: steps with clear motion and a clear tangential force.
        along: of those, the steps whose tangential force points along the motion.
    """

    steps: int
    along: int

    @property
    def share(self) -> float:
        """The share of the steps whose tangential force points along the motion (NaN without steps)."""
        return self.along / self.steps if self.steps else float("nan")

    @property
    def looks_inverted(self) -> bool:
        """At least :data:`MIN_STEPS` steps, and at least :data:`INVERTED_SHARE` of them along the motion."""
        return self.steps >= MIN_STEPS and self.along >= INVERTED_SHARE * self.steps


def force_sign_evidence(demo: Demonstration) -> ForceSignEvidence:
    """Count the sliding steps of ``demo`` and those whose tangential force points along the motion.

    A demonstration whose state does not start with ``x, y, z`` or whose wrench does
    not start with ``fx, fy, fz`` has no steps.
    """
    if demo.state_names[:3] != POSITION_NAMES or demo.wrench_names[:3] != FORCE_NAMES:
        return ForceSignEvidence(0, 0)
    position, force, time = demo.state[:, :3], demo.wrench[:, :3], demo.time
    half = max(1, int(round(WINDOW / demo.sample_period)))
    if len(time) <= 2 * half + 2:
        return ForceSignEvidence(0, 0)
    # Values too large to square (a unit error) overflow to inf or NaN, which no comparison below takes.
    with np.errstate(all="ignore"):
        velocity = (position[2 * half:] - position[: -2 * half]) / (time[2 * half:] - time[: -2 * half])[:, None]
        centre = force[half:-half]
        speed = np.linalg.norm(velocity, axis=1)
        position_noise = _noise(np.diff(position, 2, axis=0)) / np.sqrt(6.0)  # a second difference adds 6 variances
        # The speed of pure noise: the norm of three axes, each a difference of two samples over the window.
        speed_noise = np.sqrt(3.0) * np.sqrt(2.0) * position_noise / (2 * half * demo.sample_period)
        force_noise = _noise(np.diff(force, axis=0)) / np.sqrt(2.0)
        fast = speed > MOTION_SHARE * np.quantile(speed, MOTION_QUANTILE)
        moving = (speed > NOISE_MULTIPLE * speed_noise) & fast
        tangential = np.einsum("ti,ti->t", centre, velocity) / np.where(moving, speed, 1.0)
        clear = (np.abs(tangential) > NOISE_MULTIPLE * force_noise) & (
            np.abs(tangential) > FRICTION_SHARE * np.linalg.norm(centre, axis=1)
        )
        used = moving & clear
    return ForceSignEvidence(int(used.sum()), int((tangential[used] > 0).sum()))


def check_force_sign(demos: Sequence[Demonstration]) -> None:
    """Warn (:class:`ForceSignWarning`, one line naming the demonstration) for each demonstration whose
    force looks inverted (:attr:`ForceSignEvidence.looks_inverted`)."""
    for demo in demos:
        evidence = force_sign_evidence(demo)
        if evidence.looks_inverted:
            warnings.warn(
                f"{demo.name}: the force looks inverted: on {evidence.share:.0%} of {evidence.steps} sliding steps "
                "the tangential force points along the motion, where friction from the environment opposes it; "
                "the wrench must be what the environment exerts on the tool (a recording of the tool's wrench on "
                "the environment reads with wrench sign 'tool', --wrench-sign tool)",
                ForceSignWarning,
                stacklevel=2,
            )


def _noise(differences: np.ndarray) -> float:
    """The root mean square over axes of each axis's robust spread (median absolute value) of ``differences``."""
    spread = np.median(np.abs(differences), axis=0) / MAD_PER_STD
    return float(np.sqrt(np.mean(spread**2)))
