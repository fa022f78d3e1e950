"""The simulated person: hand stiffness, pressing force, reaction delay, wander and tremor.

Per demonstration (``U`` uniform, ``logU`` log-uniform):

* hand stiffness logU(250, 1500) N/m, damping at a ratio U(0.2, 0.8) for the tool's
  mass; twist stiffness U(1.5, 6) N m/rad, damping at a ratio U(0.3, 1) for its inertia;
* pressing force U(4, 25) N (each pressing move another U(0.8, 1.2) times it);
* reaction delay U(50, 200) ms, each reaction another U(0.8, 1.2) times it within
  50-200 ms; a move that arrives without the contact it aims for pushes on at
  U(1, 3) cm/s until the tool gets there;
* wander: the target drifts as an Ornstein-Uhlenbeck process per axis of standard
  deviation U(1, 4) mm (at most 0.2 times the pressing depth, the pressing force
  over the hand's stiffness: a person keeps a contact) and time constant U(0.3, 2) s;
* tremor: per axis a sum of three sinusoids of U(8, 12) Hz, random phases, RMS
  logU(0.05, 0.5) N in all (at most 5 % of the pressing force); the twist gets
  the same times a lever U(1, 3) cm;
* tilt wobble of rotational tasks: the wrist's tilt about x and y as an
  Ornstein-Uhlenbeck process of U(0.2, 1.5) degrees, time constant U(0.5, 2) s
  (the robot holds the tilt; it does not enter the contact).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from scipy.signal import lfilter

from robot.sim2.parameters import Hand, Tool, Tremor

__all__ = ["Person", "draw_person", "hand_signals", "tilt_wobble"]

MIN_DELAY, MAX_DELAY = 0.05, 0.2


class Person(NamedTuple):
    """One demonstration's person (see the module docstring for the ranges).

    Attributes:
        hand: the hand's spring-damper.
        press_force: nominal pressing force, N.
        delay: nominal reaction delay, s.
        wander_std: m. wander_time: s. tremor_rms: N. tremor_lever: m.
        creep: how fast (m/s) the hand pushes on past a move's goal until it feels the contact.
    """

    hand: Hand
    press_force: float
    delay: float
    wander_std: float
    wander_time: float
    tremor_rms: float
    tremor_lever: float
    creep: float

    def press_depth(self, rng: np.random.Generator) -> float:
        """How far inside a surface (m) a pressing move puts the target: its force over the hand's stiffness."""
        return self.press_force * float(rng.uniform(0.8, 1.2)) / self.hand.stiffness

    def reaction(self, rng: np.random.Generator) -> float:
        """One reaction delay, s."""
        return float(np.clip(self.delay * rng.uniform(0.8, 1.2), MIN_DELAY, MAX_DELAY))


def draw_person(rng: np.random.Generator, tool: Tool) -> Person:
    """A person guiding ``tool`` (see the module docstring)."""
    stiffness = float(math.exp(rng.uniform(math.log(250.0), math.log(1500.0))))
    twist_stiffness = float(rng.uniform(1.5, 6.0))
    hand = Hand(
        stiffness=stiffness,
        damping=float(rng.uniform(0.2, 0.8) * 2.0 * math.sqrt(stiffness * tool.mass)),
        rotational_stiffness=twist_stiffness,
        rotational_damping=float(rng.uniform(0.3, 1.0) * 2.0 * math.sqrt(twist_stiffness * tool.inertia)),
    )
    press_force = float(rng.uniform(4.0, 25.0))
    return Person(
        hand=hand,
        press_force=press_force,
        delay=float(rng.uniform(MIN_DELAY, MAX_DELAY)),
        wander_std=min(float(rng.uniform(1e-3, 4e-3)), 0.2 * press_force / stiffness),
        wander_time=float(rng.uniform(0.3, 2.0)),
        tremor_rms=min(float(math.exp(rng.uniform(math.log(0.05), math.log(0.5)))), 0.05 * press_force),
        tremor_lever=float(rng.uniform(0.01, 0.03)),
        creep=float(rng.uniform(0.01, 0.03)),
    )


def _ornstein_uhlenbeck(
    rng: np.random.Generator, steps: int, dt: float, std: float, time_constant: float, axes: int
) -> np.ndarray:
    """``(steps, axes)`` stationary Ornstein-Uhlenbeck paths sampled every ``dt``."""
    decay = math.exp(-dt / time_constant)
    shocks = rng.standard_normal((steps, axes)) * (std * math.sqrt(1.0 - decay * decay))
    shocks[0] = rng.standard_normal(axes) * std
    return lfilter([1.0], [1.0, -decay], shocks, axis=0)


def hand_signals(
    person: Person, rng: np.random.Generator, steps: int, dt: float, noise: bool = True
) -> tuple[np.ndarray, Tremor]:
    """The target's wander ``(steps, 3)`` (m, every ``dt``) and the tremor.

    ``noise=False`` gives a steady hand: no wander, no tremor.
    """
    frequency = rng.uniform(8.0, 12.0, (4, 3))
    phase = rng.uniform(0.0, 2.0 * math.pi, (4, 3))
    if not noise:
        return np.zeros((steps, 3)), Tremor(frequency, phase, np.zeros(4))
    wander = _ornstein_uhlenbeck(rng, steps, dt, person.wander_std, person.wander_time, 3)
    # Three sinusoids of amplitude sqrt(2/3) have RMS 1 together.
    amplitude = person.tremor_rms * math.sqrt(2.0 / 3.0) * np.array([1.0, 1.0, 1.0, person.tremor_lever])
    return wander, Tremor(frequency, phase, amplitude)


def tilt_wobble(rng: np.random.Generator, steps: int, dt: float, noise: bool = True) -> np.ndarray:
    """``(steps, 3)`` rotation vectors of the wrist's tilt (about x and y) every ``dt`` (see the module docstring)."""
    wobble = np.zeros((steps, 3))
    if noise:
        std = math.radians(rng.uniform(0.2, 1.5))
        wobble[:, :2] = _ornstein_uhlenbeck(rng, steps, dt, std, float(rng.uniform(0.5, 2.0)), 2)
    return wobble
