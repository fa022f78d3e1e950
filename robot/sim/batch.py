"""Many simulated reproduction runs stepped as one physics batch.

:class:`robot.sim.SimulatedBackend` simulates one run per object; a statistical test
of reproduction needs dozens. The simulator advances a batch of runs with
elementwise tensor operations only, so a run's trajectory does not depend on the
batch it is in; :class:`SimulatedBatch` uses that to step ``B`` runs with one
physics call per substep, while each run keeps its own sensor noise stream
(``numpy.random.default_rng(seed)``, drawn in the same order as the single backend).
Each run therefore reads exactly what :class:`robot.sim.SimulatedBackend` with the
same ``start`` and ``seed`` would, and :func:`run_batch` gives the same
:class:`robot.sequencer.RunLog` as :meth:`robot.Sequencer.run` on that backend.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from robot.backend import RobotReading
from robot.sequencer import RunLog, Sequencer, single_threaded_torch

__all__ = ["SimulatedBatch", "run_batch"]


class SimulatedBatch:
    """``B`` runs of one scene, ticked together.

    Args:
        scene: a :class:`robot.sim.Scene`.
        starts: ``(B, 3)`` start positions in m.
        seeds: ``B`` seeds of the sensor noise.
        control_period, physics_period, time_limit, sensor: as for
            :class:`robot.sim.SimulatedBackend` (same defaults).
    """

    def __init__(self, scene, starts, seeds: Sequence[int], *, control_period: float = 0.01,
                 physics_period: float = 0.001, time_limit: float = 20.0, sensor=None):
        from robot.sim import SensorModel, Simulator

        starts = np.asarray(starts, dtype=np.float64)
        if starts.ndim != 2 or starts.shape[1] != 3 or not np.all(np.isfinite(starts)):
            raise ValueError(f"starts must be finite (B, 3) positions, got shape {starts.shape}")
        if len(seeds) != len(starts):
            raise ValueError(f"seeds: got {len(seeds)} seeds for {len(starts)} starts")
        substeps = control_period / physics_period
        if abs(substeps - round(substeps)) > 1e-9:
            raise ValueError(f"control_period ({control_period}) must be a whole multiple of physics_period ({physics_period})")
        dtype = torch.float64
        self.scene = scene
        self.control_period = float(control_period)
        self.time_limit = float(time_limit)
        self.sensor = sensor or SensorModel()
        self.size = len(starts)
        self._substeps = int(round(substeps))
        self._rngs = [np.random.default_rng(seed) for seed in seeds]
        orientation = torch.zeros(self.size, 4, dtype=dtype)
        orientation[:, 3] = 1.0
        self._sim = Simulator(
            scene.plate_set(dtype), torch.tensor(starts, dtype=dtype), orientation,
            robot=scene.robot_parameters(), extra=scene.extra_wrench(), physics_period=physics_period,
        )
        self._command = torch.zeros(self.size, 6, dtype=dtype)
        self._ticks = 0
        self._succeeded = np.zeros(self.size, dtype=bool)
        self._update_success()

    @property
    def time(self) -> float:
        return self._ticks * self.control_period

    def tick(self) -> bool:
        """One control period of physics for all runs; ``False`` past the time limit."""
        if self.time >= self.time_limit - 1e-9:
            return False
        for _ in range(self._substeps):
            self._sim.step(self._command)
        self._ticks += 1
        self._update_success()
        return True

    def readings(self, runs: Sequence[int]) -> list[RobotReading]:
        """The readings of ``runs`` (indices) now, each drawing its own sensor noise."""
        contact = self._sim.contact_now()
        exact = torch.cat((contact.force, contact.torque), dim=-1).cpu().numpy()
        state = self._sim.state
        position, orientation = state.position.cpu().numpy(), state.orientation.cpu().numpy()
        phase = self.scene.phase(contact.touching).cpu().numpy()
        # Position noise first, then the wrench: the order SimulatedBackend.read draws in.
        return [
            RobotReading(time=self.time, position=self.sensor.measure_position(position[i], self._rngs[i]),
                         orientation=orientation[i].copy(), wrench=self.sensor.measure(exact[i], self._rngs[i]),
                         phase=int(phase[i]))
            for i in runs
        ]

    def send(self, run: int, wrench: np.ndarray) -> None:
        """Set run ``run``'s commanded wrench ``(6,)``."""
        self._command[run] = torch.as_tensor(np.asarray(wrench, dtype=np.float64))

    def success(self, run: int) -> bool:
        """Whether run ``run``'s success test held at the start or after any tick."""
        return bool(self._succeeded[run])

    def _update_success(self) -> None:
        state = self._sim.state
        self._succeeded |= self.scene.success(state.position, state.orientation).cpu().numpy()


def run_batch(sequencers: Sequence[Sequencer], batch: SimulatedBatch) -> list[RunLog]:
    """Run one :class:`Sequencer` per run of ``batch`` (their own backends are ignored)."""
    if len(sequencers) != batch.size:
        raise ValueError(f"sequencers: got {len(sequencers)} for a batch of {batch.size} runs")
    for sequencer in sequencers:
        sequencer.reset()
    reasons: list[str | None] = [None] * batch.size
    period = batch.control_period
    with single_threaded_torch():
        while any(reason is None for reason in reasons) and batch.tick():
            running = [i for i, reason in enumerate(reasons) if reason is None]
            for i, reading in zip(running, batch.readings(running)):
                command, violation = sequencers[i].control(reading, period)
                batch.send(i, command)
                if violation:
                    reasons[i] = violation
                elif sequencers[i].succeeded(reading.time, batch.success(i)):
                    reasons[i] = "success"
                if reasons[i] is not None:
                    batch.send(i, np.zeros(6))
    return [
        sequencer.log(reason or "backend ended", batch.success(i))
        for i, (sequencer, reason) in enumerate(zip(sequencers, reasons))
    ]
