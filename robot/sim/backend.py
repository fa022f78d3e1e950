"""The simulator behind the :class:`robot.backend.Backend` interface: one simulated run per object.

``Valley``, ``Corner`` and ``Hose`` start the tool at rest at ``start`` (default: the
scene's nominal start, the same one the demonstrator jitters around), hold the
commanded wrench of :meth:`send` for each control period of physics, and read the
F/T sensor model with the ground-truth phase::

    run = Valley(side="right", seed=3)
    while run.tick():
        reading = run.read()
        run.send(command_for(reading))
    run.success()
"""

from __future__ import annotations

import math
from typing import ClassVar

import numpy as np
import torch

from robot.backend import RobotReading
from robot.sim.physics import ContactParameters, RobotParameters, Simulator
from robot.sim.scenes import CornerScene, HoseScene, Scene, ValleyScene
from robot.sim.sensor import SensorModel

# Sensor torque noise per unit force noise: forces acting about 3 cm from the sensor.
TORQUE_NOISE_LEVER = 0.03


class SimulatedBackend:
    """One simulated run of a scene, driven through ``tick``/``read``/``send``/``close``.

    Args:
        scene: the task scene.
        start: ``(3,)`` start position in m; ``None`` for ``scene.default_start(side)``.
        side: which nominal start (valley: ``"left"`` or ``"right"``).
        orientation: ``(4,)`` start orientation (default identity).
        seed: seed of the sensor noise.
        control_period: seconds per ``tick`` (a whole number of physics steps).
        physics_period: integration step in s.
        time_limit: simulated seconds after which ``tick`` returns ``False``.
        sensor_noise: standard deviation of the force noise in N (torque noise is
            3 cm times it); mutually exclusive with ``sensor``.
        sensor: a full :class:`SensorModel` (bias, spikes); default noise 0.1 N.
        robot, contact: physics parameters (default: the scene's robot, default contact).
        device: torch device of the simulation (float64).
    """

    scene_type: ClassVar[type[Scene]]

    def __init__(
        self,
        scene: Scene,
        start=None,
        *,
        side: str | None = None,
        orientation=None,
        seed: int = 0,
        control_period: float = 0.01,
        physics_period: float = 0.001,
        time_limit: float = 20.0,
        sensor_noise: float | None = None,
        sensor: SensorModel | None = None,
        robot: RobotParameters | None = None,
        contact: ContactParameters | None = None,
        device: torch.device | str | None = None,
    ):
        if control_period <= 0 or physics_period <= 0:
            raise ValueError(f"control_period ({control_period}) and physics_period ({physics_period}) must be positive")
        substeps = control_period / physics_period
        if abs(substeps - round(substeps)) > 1e-9:
            raise ValueError(
                f"control_period ({control_period}) must be a whole multiple of physics_period ({physics_period})"
            )
        if time_limit <= 0:
            raise ValueError(f"time_limit must be positive, got {time_limit}")
        if sensor is not None and sensor_noise is not None:
            raise ValueError("pass either sensor_noise or sensor, not both")
        if sensor is None:
            sensor = SensorModel() if sensor_noise is None else SensorModel(
                force_noise=sensor_noise, torque_noise=TORQUE_NOISE_LEVER * sensor_noise
            )
        side = scene.check_side(side)
        start = scene.default_start(side) if start is None else np.asarray(start, dtype=np.float64)
        if start.shape != (3,) or not np.all(np.isfinite(start)):
            raise ValueError(f"start must be a finite (x, y, z), got {start!r}")
        orientation = np.array([0.0, 0.0, 0.0, 1.0]) if orientation is None else np.asarray(orientation, float)
        if orientation.shape != (4,) or not math.isclose(np.linalg.norm(orientation), 1.0, abs_tol=1e-6):
            raise ValueError(f"orientation must be a unit quaternion (qx, qy, qz, qw), got {orientation!r}")
        dtype = torch.float64
        self.scene = scene
        self.side = side
        self.control_period = float(control_period)
        self.time_limit = float(time_limit)
        self.sensor = sensor
        self._substeps = int(round(substeps))
        self._rng = np.random.default_rng(seed)
        self._sim = Simulator(
            scene.plate_set(dtype, device),
            torch.tensor(start[None], dtype=dtype, device=device),
            torch.tensor(orientation[None], dtype=dtype, device=device),
            robot=robot or scene.robot_parameters(),
            contact=contact,
            extra=scene.extra_wrench(),
            physics_period=physics_period,
        )
        self._command = torch.zeros(1, 6, dtype=dtype, device=device)
        self._ticks = 0
        self._closed = False
        self._reading: RobotReading | None = None
        self._succeeded = False
        self._update_success()

    @classmethod
    def default_start(cls, side: str | None = None) -> np.ndarray:
        """The scene's nominal start ``(3,)`` for ``side`` (what ``start=None`` uses)."""
        return cls.scene_type().default_start(side)

    @property
    def time(self) -> float:
        """Simulated seconds since the start."""
        return self._ticks * self.control_period

    @property
    def simulator(self) -> Simulator:
        """The underlying one-run :class:`Simulator` (state, contact)."""
        return self._sim

    @torch.inference_mode()  # a plant is not differentiated: no autograd bookkeeping of its operations
    def tick(self) -> bool:
        """Simulate one control period under the last command; ``False`` once closed or past the time limit."""
        if self._closed or self.time >= self.time_limit - 1e-9:
            return False
        for _ in range(self._substeps):
            self._sim.step(self._command)
        self._ticks += 1
        self._reading = None
        self._update_success()
        return True

    def read(self) -> RobotReading:
        """The current pose, the sensor's reading of the contact wrench and the ground-truth phase."""
        if self._reading is None:
            contact = self._sim.contact_now()
            exact = torch.cat((contact.force, contact.torque), dim=-1)[0].cpu().numpy()
            state = self._sim.state
            self._reading = RobotReading(
                time=self.time,
                position=self.sensor.measure_position(state.position[0].cpu().numpy(), self._rng),
                orientation=state.orientation[0].cpu().numpy().copy(),
                wrench=self.sensor.measure(exact, self._rng),
                phase=int(self.scene.phase(contact.touching)[0]),
            )
        return self._reading

    def send(self, wrench) -> None:
        """Set the commanded wrench ``(6,)`` ``(fx, fy, fz, tx, ty, tz)`` in N and N m, base frame."""
        wrench = np.asarray(wrench, dtype=np.float64)
        if wrench.shape != (6,) or not np.all(np.isfinite(wrench)):
            raise ValueError(f"wrench must be a finite array of shape (6,), got {wrench!r}")
        self._command = torch.as_tensor(wrench, dtype=self._command.dtype, device=self._command.device)[None]

    def close(self) -> None:
        """End the run; later ``tick`` calls return ``False``."""
        self._closed = True

    def success(self) -> bool:
        """Whether the scene's success test held at the start or after any tick so far."""
        return self._succeeded

    def _update_success(self) -> None:
        state = self._sim.state
        if not self._succeeded:
            self._succeeded = bool(self.scene.success(state.position, state.orientation)[0])


class Valley(SimulatedBackend):
    """The valley scene (:class:`ValleyScene`); ``side`` picks the nominal start (default left)."""

    scene_type = ValleyScene

    def __init__(self, start=None, *, scene: ValleyScene | None = None, **options):
        super().__init__(scene or ValleyScene(), start, **options)


class Corner(SimulatedBackend):
    """The table-corner scene (:class:`CornerScene`)."""

    scene_type = CornerScene

    def __init__(self, start=None, *, scene: CornerScene | None = None, **options):
        super().__init__(scene or CornerScene(), start, **options)


class Hose(SimulatedBackend):
    """The hose-coupler scene (:class:`HoseScene`)."""

    scene_type = HoseScene

    def __init__(self, start=None, *, scene: HoseScene | None = None, **options):
        super().__init__(scene or HoseScene(), start, **options)
