"""Torch-dynamics simulator: task scenes, a simulated demonstrator and a robot backend.

* :mod:`robot.sim.physics` -- batched rigid-tool dynamics, penalty contact, friction.
* :mod:`robot.sim.scenes` -- valley, corner and hose geometry, phase labels, success.
* :mod:`robot.sim.sensor` -- the F/T sensor model.
* :mod:`robot.sim.demonstrator` -- simulated kinesthetic demonstrations.
* :mod:`robot.sim.backend` -- ``Valley``, ``Corner``, ``Hose``: the ``Backend`` interface.
* :mod:`robot.sim.batch` -- many reproduction runs stepped as one physics batch.
* :mod:`robot.sim.model_options` -- model options that make the simulated tasks' phases identifiable.
* :mod:`robot.sim.plots` -- plots of demonstrations (imports matplotlib; not loaded here).
"""

from robot.sim.backend import Corner, Hose, SimulatedBackend, Valley
from robot.sim.batch import SimulatedBatch, run_batch
from robot.sim.demonstrator import (
    DemonstratorOptions,
    simulate_demonstration_sets,
    simulate_demonstrations,
    write_demonstrations,
)
from robot.sim.physics import ContactParameters, Plate, PlateSet, RobotParameters, Simulator, ToolState
from robot.sim.scenes import CornerScene, HoseScene, Scene, ValleyScene, make_scene
from robot.sim.sensor import SensorModel

__all__ = [
    "ContactParameters",
    "Corner",
    "CornerScene",
    "DemonstratorOptions",
    "Hose",
    "HoseScene",
    "Plate",
    "PlateSet",
    "RobotParameters",
    "Scene",
    "SensorModel",
    "SimulatedBackend",
    "SimulatedBatch",
    "Simulator",
    "ToolState",
    "Valley",
    "ValleyScene",
    "make_scene",
    "run_batch",
    "simulate_demonstration_sets",
    "simulate_demonstrations",
    "write_demonstrations",
]
