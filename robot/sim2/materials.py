"""Draws of the tool, the penalty contact and the friction law from wide ranges.

Per scene: the friction law and its nominal coefficients. Per demonstration: the
tool (mass, the robot's damping, inertia), the normal-force law with its
stiffness and damping, and a +-15 % factor on the scene's friction coefficients
(the surface is not equally clean everywhere). The ranges (``U`` uniform, ``logU``
log-uniform):

* tool: mass U(0.5, 3) kg, damping U(5, 30) N s/m, inertia U(0.003, 0.02) kg m^2,
  rotational damping U(0.02, 0.2) N m s/rad;
* normal law: Kelvin-Voigt or Hunt-Crossley with equal chance; stiffness such that
  the contact stiffness at 15 N is logU(5e3, 2e5) N/m; Kelvin-Voigt damping at a
  damping ratio U(0.05, 1.2) of the tool's mass on that spring; Hunt-Crossley
  exponent U(1.2, 1.8) and damping U(0.05, 1.5) s/m;
* friction: Coulomb with a Stribeck drop, viscous plus Coulomb, or LuGre with
  equal chance; ``mu_k`` U(0.1, 0.6); ``mu_s / mu_k`` U(1.15, 1.8) (Stribeck, LuGre);
  Stribeck speed logU(1, 20) mm/s; viscous U(5, 40) N s/m (viscous law), U(0, 5)
  (LuGre), 0 (Stribeck); LuGre ``sigma_0`` logU(5e3, 3e4) 1/m and ``sigma_1`` at a
  bristle damping ratio U(0.2, 1) for 1 kg under 10 N.

With the physics step of :data:`robot.sim2.family.PHYSICS_PERIOD` (0.25 ms) the
stiffest draws keep ``omega dt`` below 0.5.
"""

from __future__ import annotations

import math

import numpy as np

from robot.sim2.parameters import HUNT_CROSSLEY, KELVIN_VOIGT, LUGRE, STRIBECK, VISCOUS, FrictionLaw, NormalLaw, Tool

__all__ = ["draw_friction", "draw_normal_law", "draw_tool", "jitter_friction"]

# Force (N) at which a Hunt-Crossley law has the drawn contact stiffness.
_REFERENCE_FORCE = 15.0


def _log_uniform(rng: np.random.Generator, low: float, high: float) -> float:
    return float(math.exp(rng.uniform(math.log(low), math.log(high))))


def draw_tool(rng: np.random.Generator) -> Tool:
    """A tool and the robot's damping (see the module docstring for the ranges)."""
    return Tool(
        mass=float(rng.uniform(0.5, 3.0)),
        damping=float(rng.uniform(5.0, 30.0)),
        inertia=float(rng.uniform(0.003, 0.02)),
        rotational_damping=float(rng.uniform(0.02, 0.2)),
    )


def draw_normal_law(rng: np.random.Generator, mass: float) -> NormalLaw:
    """A Kelvin-Voigt or Hunt-Crossley penalty law for a tool of ``mass`` kg."""
    stiffness = _log_uniform(rng, 5e3, 2e5)
    if rng.random() < 0.5:
        damping = rng.uniform(0.05, 1.2) * 2.0 * math.sqrt(stiffness * mass)
        return NormalLaw(KELVIN_VOIGT, stiffness, float(damping), 1.0)
    exponent = float(rng.uniform(1.2, 1.8))
    # k d^p has slope p F / d at force F: put the drawn stiffness at the reference force.
    reference_depth = exponent * _REFERENCE_FORCE / stiffness
    return NormalLaw(HUNT_CROSSLEY, _REFERENCE_FORCE / reference_depth**exponent, float(rng.uniform(0.05, 1.5)), exponent)


def draw_friction(rng: np.random.Generator) -> FrictionLaw:
    """A scene's friction law and nominal coefficients."""
    law = int(rng.integers(3))
    kinetic = float(rng.uniform(0.1, 0.6))
    static = kinetic if law == VISCOUS else kinetic * float(rng.uniform(1.15, 1.8))
    stribeck_speed = _log_uniform(rng, 1e-3, 2e-2)
    viscous = {STRIBECK: 0.0, VISCOUS: float(rng.uniform(5.0, 40.0)), LUGRE: float(rng.uniform(0.0, 5.0))}[law]
    bristle_stiffness = _log_uniform(rng, 5e3, 3e4)
    bristle_damping = float(rng.uniform(0.2, 1.0)) * 2.0 * math.sqrt(bristle_stiffness * 1.0 / 10.0)
    return FrictionLaw(law, static, kinetic, stribeck_speed, viscous, bristle_stiffness, bristle_damping)


def jitter_friction(law: FrictionLaw, rng: np.random.Generator) -> FrictionLaw:
    """``law`` with both coefficients scaled by one U(0.85, 1.15) factor."""
    factor = float(rng.uniform(0.85, 1.15))
    return law._replace(static=law.static * factor, kinetic=law.kinetic * factor)
