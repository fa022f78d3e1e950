"""How the model acts: impedance primitives, their learning, the online sequencer, backends.

``robot.sim`` (the torch simulator) and ``robot.fri`` (the FRI client) are imported
on first use, so ``import robot`` stays light.
"""

from __future__ import annotations

import importlib
from typing import Any

from robot.backend import Backend, RobotReading
from robot.fast_filter import FastPhaseFilter
from robot.learning import learn_primitive, learn_primitives, phase_order
from robot.primitives import (
    ImpedancePrimitive,
    PrimitiveExecutor,
    compliant_stiffness,
    primitives_from_dict,
    primitives_to_dict,
)
from robot.safety import SafetyLimits
from robot.sequencer import PhaseDecider, RunLog, Sequencer

__all__ = [
    "Backend",
    "FastPhaseFilter",
    "ImpedancePrimitive",
    "PhaseDecider",
    "PrimitiveExecutor",
    "RobotReading",
    "RunLog",
    "SafetyLimits",
    "Sequencer",
    "compliant_stiffness",
    "fri",
    "learn_primitive",
    "learn_primitives",
    "phase_order",
    "primitives_from_dict",
    "primitives_to_dict",
    "sim",
]

_LAZY_SUBMODULES = ("sim", "fri")


def __getattr__(name: str) -> Any:
    if name in _LAZY_SUBMODULES:
        module = importlib.import_module(f"robot.{name}")
        globals()[name] = module
        return module
    raise AttributeError(f"module 'robot' has no attribute {name!r}")
