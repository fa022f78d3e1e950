"""A second simulated benchmark, written independently of :mod:`robot.sim`: scenes, physics, person and
recorder drawn from wide ranges, so that the model's options (chosen on :mod:`robot.sim`) meet data they
were never tuned on.

* :mod:`robot.sim2.parameters` -- the records the compiled kernel reads.
* :mod:`robot.sim2.physics` -- the kernel: hand-guided tool, penalty contact, three friction laws.
* :mod:`robot.sim2.materials` -- draws of the tool, the contact law and the friction law.
* :mod:`robot.sim2.hand` -- the person: stiffness, pressing force, reaction delay, wander, tremor.
* :mod:`robot.sim2.sensor` -- sampling rate and time stamps, F/T bias, noise and spikes, pose noise.
* :mod:`robot.sim2.scene` -- what the scenes share: their interface, plans, ground truth from contact flags.
* :mod:`robot.sim2.scenes` -- chamfer (any orientation), corner (any yaw), funnel coupler; plans; labels.
* :mod:`robot.sim2.family` -- :func:`simulate_family`: demonstrations with ground-truth phases.

``experiments.generalisation`` scores the models on it; ``benchmarks/generalisation.py`` prints the table.
"""

from robot.sim2.family import (
    DURATION,
    RATE,
    TASKS,
    SimulatedDemonstration,
    draw_scene,
    simulate_demonstration,
    simulate_family,
)

__all__ = ["DURATION", "RATE", "TASKS", "SimulatedDemonstration", "draw_scene", "simulate_demonstration",
           "simulate_family"]
