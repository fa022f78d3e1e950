"""The three task scenes of the paper: geometry, ground-truth phase labels, success tests.

Each scene lists its plates (see :mod:`robot.sim.physics`), labels the phase of a
batch of runs from which plates the tool touches, tests success from a pose, and
names a nominal start. Coordinates are metres in the robot's base frame, relative to
the scene's ``origin``; orientations are quaternions ``(qx, qy, qz, qw)``.

* ``valley`` -- two 45-degree plates meeting in a bottom line along +y at ``origin``
  (``y`` in ``[0, length]``); the tool is a sphere of radius ``tool_radius`` (a pen
  tip). Phases: 0 free motion, 1 on one plate (left or right: the same phase),
  2 on both plates, i.e. sliding along the bottom line. The end of the bottom line is
  ``bottom_end``, the tool centre resting in the groove at ``y = length``.
* ``corner`` -- a table (``z = 0``), wall A at ``x = wall_x`` (normal -x) and wall B at
  ``y = wall_y`` (normal -y). The tool is an axis-aligned box of half-sizes
  ``half_size`` whose faces touch the plates (its contact geometry ignores the small
  tilts the robot's rotational stiffness allows). Phases: 0 free, 1 on the table,
  2 on the table and against wall A (sliding along it), 3 also against wall B: the
  static push into the corner. Wall B without wall A counts as phase 1.
* ``hose`` -- a coupler face (``z = 0``, a square of half-size ``face_half_size``) that
  the hose end, a sphere of radius ``tool_radius``, is pressed onto. While pressed,
  the coupler's geometry locks the position (a stiff lateral spring towards its axis)
  and resists the twist about z with a viscous plus regularised Coulomb torque, up
  to a stop at ``stop_angle``. Phases: 0 free approach, 1 engaged (pressed onto the
  coupler, rotating). The lock, the resisting torque and the stop are part of the
  contact wrench the F/T sensor measures.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import torch

from robot.sim.physics import ExtraWrench, Plate, PlateSet, RobotParameters, ToolState
from robot.sim.rotations import twist_angle_z

SQRT_HALF = math.sqrt(0.5)
# Gap (m) within which a success test counts a plate as touched: the penetration of a
# tool pressed with tens of newtons is below 1 mm at the default stiffness.
TOUCH_TOLERANCE = 1e-3


class Scene:
    """Common interface of the task scenes (see the module docstring)."""

    name: ClassVar[str]
    phase_names: ClassVar[tuple[str, ...]]
    sides: ClassVar[tuple[str, ...]] = ("default",)
    rotational: ClassVar[bool] = False

    @property
    def num_phases(self) -> int:
        return len(self.phase_names)

    def plates(self) -> list[Plate]:
        raise NotImplementedError

    def plate_set(self, dtype: torch.dtype = torch.float64, device=None) -> PlateSet:
        return PlateSet(self.plates(), dtype, device)

    def robot_parameters(self) -> RobotParameters:
        """The robot controller the scene is run with (holds orientation about every axis)."""
        return RobotParameters(rotational_stiffness=(20.0, 20.0, 20.0))

    def extra_wrench(self) -> ExtraWrench | None:
        """Additional contact wrench of the scene (the hose coupler), or ``None``."""
        return None

    def phase(self, touching: torch.Tensor) -> torch.Tensor:
        """Ground-truth phase ``(B,)`` (int64) from the touching mask ``(B, P)`` of :meth:`plates`."""
        raise NotImplementedError

    def success(self, position, orientation=None) -> torch.Tensor:
        """Whether the pose(s) ``position (..., 3)``, ``orientation (..., 4)`` complete the task."""
        raise NotImplementedError

    def default_start(self, side: str | None = None) -> np.ndarray:
        """Nominal start position ``(3,)`` of the demonstrator (and of the backend) for ``side``."""
        raise NotImplementedError

    def check_side(self, side: str | None) -> str:
        side = self.sides[0] if side is None else side
        if side not in self.sides:
            raise ValueError(f"side: the {self.name} scene has sides {self.sides}, got {side!r}")
        return side

    def _touches(self, position: torch.Tensor) -> torch.Tensor:
        """``(..., P)`` mask: within ``TOUCH_TOLERANCE`` of each plate and inside its bounds."""
        flat = position.reshape(-1, 3)
        gap, inside = self.plate_set(flat.dtype, flat.device).gap(flat)
        return (inside & (gap < TOUCH_TOLERANCE)).reshape(*position.shape[:-1], -1)


def _as_position(position) -> torch.Tensor:
    position = torch.as_tensor(position, dtype=torch.float64) if not torch.is_tensor(position) else position
    if position.shape[-1] != 3:
        raise ValueError(f"position must have shape (..., 3), got {tuple(position.shape)}")
    return position


@dataclass(frozen=True)
class ValleyScene(Scene):
    """Two 45-degree plates forming a V along +y (see the module docstring)."""

    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    length: float = 0.3
    width: float = 0.12
    tool_radius: float = 0.005
    friction: float = 0.3

    name: ClassVar[str] = "valley"
    phase_names: ClassVar[tuple[str, ...]] = ("free", "plate", "bottom")
    sides: ClassVar[tuple[str, ...]] = ("left", "right")

    def plates(self) -> list[Plate]:
        slope = self.width / SQRT_HALF  # plate extent up the slope
        common = dict(origin=self.origin, axis_u=(0.0, 1.0, 0.0), u_range=(0.0, self.length),
                      offset=self.tool_radius, friction=self.friction)
        # axis_v = normal x axis_u points up the left plate and down the right one.
        return [
            Plate("left", normal=(SQRT_HALF, 0.0, SQRT_HALF), v_range=(0.0, slope), **common),
            Plate("right", normal=(-SQRT_HALF, 0.0, SQRT_HALF), v_range=(-slope, 0.0), **common),
        ]

    @property
    def groove_height(self) -> float:
        """Height of the tool centre above the bottom line when it touches both plates."""
        return self.tool_radius / SQRT_HALF

    @property
    def bottom_end(self) -> np.ndarray:
        """Tool-centre position at the end of the bottom line, ``(3,)``."""
        return np.asarray(self.origin) + (0.0, self.length, self.groove_height)

    def phase(self, touching: torch.Tensor) -> torch.Tensor:
        return touching.sum(-1).to(torch.int64)

    def success(self, position, orientation=None) -> torch.Tensor:
        """Within 1 cm of :attr:`bottom_end` while touching both plates."""
        position = _as_position(position)
        end = position.new_tensor(self.bottom_end)
        near = torch.linalg.vector_norm(position - end, dim=-1) <= 0.01
        return near & self._touches(position).all(-1)

    def default_start(self, side: str | None = None) -> np.ndarray:
        """6 cm beside the bottom line (left: -x, right: +x), 6 cm above the plate below."""
        side = self.check_side(side)
        lateral = -0.06 if side == "left" else 0.06
        return np.asarray(self.origin) + (lateral, 0.06, 0.12)


@dataclass(frozen=True)
class CornerScene(Scene):
    """A table with two walls meeting in a corner (see the module docstring)."""

    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    wall_x: float = 0.2
    wall_y: float = 0.2
    table_half_size: float = 0.3
    wall_height: float = 0.1
    half_size: tuple[float, float, float] = (0.025, 0.025, 0.025)
    table_friction: float = 0.3
    wall_friction: float = 0.2

    name: ClassVar[str] = "corner"
    phase_names: ClassVar[tuple[str, ...]] = ("free", "table", "wall", "corner")

    def plates(self) -> list[Plate]:
        ox, oy, oz = self.origin
        hx, hy, hz = self.half_size
        low = -self.table_half_size
        return [
            Plate("table", origin=self.origin, normal=(0.0, 0.0, 1.0), axis_u=(1.0, 0.0, 0.0),
                  u_range=(low, self.wall_x), v_range=(low, self.wall_y), offset=hz,
                  friction=self.table_friction),
            # axis_v = normal x axis_u is -z for wall A and +z for wall B.
            Plate("wall_a", origin=(ox + self.wall_x, oy, oz), normal=(-1.0, 0.0, 0.0),
                  axis_u=(0.0, 1.0, 0.0), u_range=(low, self.wall_y), v_range=(-self.wall_height, 0.0),
                  offset=hx, friction=self.wall_friction),
            Plate("wall_b", origin=(ox, oy + self.wall_y, oz), normal=(0.0, -1.0, 0.0),
                  axis_u=(1.0, 0.0, 0.0), u_range=(low, self.wall_x), v_range=(0.0, self.wall_height),
                  offset=hy, friction=self.wall_friction),
        ]

    @property
    def corner_position(self) -> np.ndarray:
        """Box-centre position resting in the corner, ``(3,)``."""
        hx, hy, hz = self.half_size
        return np.asarray(self.origin) + (self.wall_x - hx, self.wall_y - hy, hz)

    def phase(self, touching: torch.Tensor) -> torch.Tensor:
        table, wall_a, wall_b = touching.unbind(-1)
        phase = table.to(torch.int64)
        phase = torch.where(table & wall_a, 2, phase)
        return torch.where(table & wall_a & wall_b, 3, phase)

    def success(self, position, orientation=None) -> torch.Tensor:
        """Touching the table and both walls."""
        return self._touches(_as_position(position)).all(-1)

    def default_start(self, side: str | None = None) -> np.ndarray:
        self.check_side(side)
        return np.asarray(self.origin) + (0.04, 0.05, 0.12)


@dataclass(frozen=True)
class HoseScene(Scene):
    """A hose coupler engaged by pressing and a quarter turn about z (see the module docstring)."""

    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    face_half_size: float = 0.03
    tool_radius: float = 0.01
    friction: float = 0.3
    lock_stiffness: float = 3000.0
    lock_damping: float = 100.0
    twist_damping: float = 0.3
    twist_friction: float = 0.3
    twist_friction_speed: float = 0.05
    stop_angle: float = math.pi / 2
    stop_stiffness: float = 50.0
    stop_damping: float = 2.0

    name: ClassVar[str] = "hose"
    phase_names: ClassVar[tuple[str, ...]] = ("free", "engaged")
    rotational: ClassVar[bool] = True

    def plates(self) -> list[Plate]:
        half = self.face_half_size
        return [
            Plate("coupler", origin=self.origin, normal=(0.0, 0.0, 1.0), axis_u=(1.0, 0.0, 0.0),
                  u_range=(-half, half), v_range=(-half, half), offset=self.tool_radius,
                  friction=self.friction)
        ]

    def robot_parameters(self) -> RobotParameters:
        """The robot holds the tilt (x, y) but leaves the twist about z to the command."""
        return RobotParameters(rotational_stiffness=(20.0, 20.0, 0.0))

    def extra_wrench(self) -> ExtraWrench:
        axis = self.origin

        def coupler(state: ToolState, touching: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            engaged = touching[:, 0:1]
            offset = state.position[:, :2] - state.position.new_tensor(axis[:2])
            lateral = -self.lock_stiffness * offset - self.lock_damping * state.velocity[:, :2]
            force = torch.cat((lateral, torch.zeros_like(lateral[:, :1])), dim=-1)
            spin = state.angular_velocity[:, 2]
            twist = -self.twist_damping * spin - self.twist_friction * torch.tanh(spin / self.twist_friction_speed)
            beyond = twist_angle_z(state.orientation) - self.stop_angle
            stop = torch.where(beyond > 0, -self.stop_stiffness * beyond - self.stop_damping * spin, 0.0)
            torque = torch.zeros_like(force)
            torque[:, 2] = twist + stop
            return force * engaged, torque * engaged

        return coupler

    def phase(self, touching: torch.Tensor) -> torch.Tensor:
        return touching[..., 0].to(torch.int64)

    def success(self, position, orientation=None) -> torch.Tensor:
        """Pressed onto the coupler within 5 mm of its axis and turned at least 85 degrees."""
        position = _as_position(position)
        if orientation is None:
            raise ValueError("orientation: the hose success test needs the tool orientation")
        orientation = torch.as_tensor(orientation, dtype=position.dtype, device=position.device)
        axis = position.new_tensor(self.origin)
        centred = torch.linalg.vector_norm(position[..., :2] - axis[:2], dim=-1) <= 0.005
        turned = twist_angle_z(orientation) >= math.radians(85.0)
        return centred & turned & self._touches(position)[..., 0]

    def default_start(self, side: str | None = None) -> np.ndarray:
        self.check_side(side)
        return np.asarray(self.origin) + (0.0, 0.0, 0.08)


SCENES: dict[str, type[Scene]] = {"valley": ValleyScene, "corner": CornerScene, "hose": HoseScene}


def make_scene(task: str) -> Scene:
    """The scene named ``task`` (``"valley"``, ``"corner"`` or ``"hose"``) with default geometry."""
    if task not in SCENES:
        raise ValueError(f"task must be one of {sorted(SCENES)}, got {task!r}")
    return SCENES[task]()
