"""The second family's scenes: geometry drawn per scene, the person's plan, labels from contact.

Every scene is drawn once per (task, seed) and shared by all its demonstrations;
it owns its friction law (:func:`robot.sim2.materials.draw_friction`). A plan
starts far from the surfaces (the recording begins mid-way through that
transport), and every move that ends on a surface aims ``press_depth`` inside
it. Durations are fractions of the demonstration's duration ``D`` (15-40 s)
except the approach (0.5-2 s, so that the tool arrives with some speed: an
impact) and the reaction delays. Ground truth is the contact state, from the
kernel's debounced contact flags, without the contacts and the gaps in a contact
that last less than 0.1 s (:func:`steady_contacts`): a graze is not a phase, nor
is the flight of a bounce.

* ``chamfer``: two plates meeting in a groove, the whole fixture at a uniformly
  random orientation. Plate slope U(30, 55) degrees from the plane normal to the
  V's opening (a V of 70-120 degrees), groove length U(0.2, 0.4) m, plate width
  U(8, 15) cm, tool a sphere of U(3, 8) mm; friction of each plate times U(0.8, 1.2).
  The person lands on plate ``a`` or ``b`` (the demonstration's side), slides
  down it into the groove and along the groove. Phases: 0 free, 1 one plate
  (either: the same phase), 2 both plates (in the groove).
* ``corner``: a table and two perpendicular walls at a uniformly random yaw, a
  box tool of half-sizes U(1.5, 4) cm, walls U(6, 12) cm high, wall friction
  U(0.5, 1.2) times the table's. Down onto the table, into wall A, along wall A
  into wall B, a static push into the corner (twice as hard). Phases: 0 free,
  1 table (or wall B alone), 2 against wall A, 3 against both walls.
* ``funnel``: a hose end (a sphere of U(6, 15) mm) slides down a funnel (mouth
  radius U(1.5, 4) cm beyond the bore, half-angle U(20, 45) degrees) into a bore
  U(0.3, 1.5) mm wider than it, U(1, 2) radii deep, seats on its floor, and is
  twisted (either sense) until its lugs engage after U(3, 10) degrees of free play
  and the bayonet turns against a detent to its stop at U(60, 100) degrees.
  Phases: 0 free, 1 funnel (cone or bore wall, or the funnel's flat top), 2
  seated (on the floor, lugs not engaged: the reaction delay plus the free play,
  a fraction of a second), 3 twist (lugs engaged).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
from scipy.spatial.transform import Rotation

from robot.sim2.hand import Person
from robot.sim2.materials import draw_friction
from robot.sim2.parameters import Coupler, Geometry, Plan
from robot.sim2.scene import NO_COUPLER, Z, Scene, begin_plan, make_geometry, steady_contacts

__all__ = ["NO_COUPLER", "ChamferScene", "CornerScene", "FunnelScene", "SCENES", "Scene", "steady_contacts"]

# Width (m) of the funnel's flat top face around its mouth.
TOP_FACE = 0.05
# The corner's contact flags (its planes).
TABLE, WALL_A, WALL_B = range(3)
# The funnel's contact flags: its profile's segments, then the coupler's lugs and stop.
TOP, CONE, BORE, FLOOR, LUGS, STOP = range(6)


@dataclass(frozen=True, eq=False)
class ChamferScene(Scene):
    """Two plates meeting in a groove at any orientation (see the module docstring).

    ``frame`` holds the groove's direction, the side axis and the V's opening
    (the bisector, towards the free side) as columns; ``origin`` is the groove's start.
    """

    frame: np.ndarray = field(default_factory=lambda: np.eye(3))
    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))
    slope: float = math.radians(45.0)
    length: float = 0.3
    width: float = 0.12
    tool_radius: float = 0.005
    friction_scale: tuple[float, float] = (1.0, 1.0)

    name: ClassVar[str] = "chamfer"
    phase_names: ClassVar[tuple[str, ...]] = ("free", "plate", "groove")
    sides: ClassVar[tuple[str, ...]] = ("a", "b")

    @classmethod
    def draw(cls, rng: np.random.Generator) -> "ChamferScene":
        """A chamfer of random orientation and shape."""
        return cls(
            friction=draw_friction(rng),
            frame=Rotation.random(random_state=rng).as_matrix(),
            origin=np.array([0.5, 0.0, 0.3]) + rng.uniform(-0.1, 0.1, 3),
            slope=math.radians(rng.uniform(30.0, 55.0)),
            length=float(rng.uniform(0.2, 0.4)),
            width=float(rng.uniform(0.08, 0.15)),
            tool_radius=float(rng.uniform(0.003, 0.008)),
            friction_scale=tuple(rng.uniform(0.8, 1.2, 2)),
        )

    def _plates(self) -> tuple[np.ndarray, np.ndarray]:
        """Unit normals ``(2, 3)`` and across-the-plate directions ``(2, 3)`` of plates a and b."""
        _, side, opening = self.frame.T
        cos, sin = math.cos(self.slope), math.sin(self.slope)
        across = np.stack((cos * side + sin * opening, -cos * side + sin * opening))
        normal = np.stack((-sin * side + cos * opening, sin * side + cos * opening))
        return normal, across

    def geometry(self) -> Geometry:
        groove = self.frame[:, 0]
        normal, across = self._plates()
        # Beyond the groove line a plate lies inside the other plate's solid: it extends there.
        bounds = (0.0, self.length, -self.width, self.width)
        planes = [(self.origin, normal[k], groove, across[k], bounds, self.tool_radius) for k in range(2)]
        return make_geometry(planes, None, self.tool_radius, self.friction_scale)

    def groove_centre(self, along: float) -> np.ndarray:
        """The tool centre touching both plates ``along`` metres down the groove."""
        return self.origin + along * self.frame[:, 0] + self.tool_radius / math.cos(self.slope) * self.frame[:, 2]

    def plan(self, side: str, person: Person, duration: float, rng: np.random.Generator) -> tuple[Plan, float]:
        self.check_side(side)
        groove, _, opening = self.frame.T
        normal, across = self._plates()
        k = self.sides.index(side)
        along = rng.uniform(0.1, 0.3) * self.length
        touch = (self.origin + along * groove + rng.uniform(0.45, 0.85) * self.width * across[k]
                 + self.tool_radius * normal[k])
        above = touch + rng.uniform(0.03, 0.08) * normal[k]
        away = normal[k] + opening + rng.uniform(-0.5, 0.5) * groove + rng.uniform(0.0, 0.5) * across[k]
        planner, start = begin_plan(above, away, person, duration, rng)
        press = person.press_depth(rng)
        planner.move(touch - (press + rng.uniform(0.0, 0.03)) * normal[k], rng.uniform(0.5, 2.0), trigger=1 << k)
        planner.move(touch - press * normal[k], rng.uniform(0.3, 0.8), hold=rng.uniform(0.02, 0.08) * duration)
        along += rng.uniform(0.005, 0.03)
        # The push down the plate makes an angle with the plate's normal whose tangent beats the
        # static friction, yet stays between both plates' normals (at most 2 slope), so that the
        # tool slides down and, in the groove, presses onto both plates.
        angle = max(self.slope, min(math.atan(1.3 * self.friction.static), 2.0 * self.slope - math.radians(8.0)))
        press = person.press_depth(rng)
        down = math.cos(angle) * normal[k] + math.sin(angle) * across[k]
        planner.move(self.groove_centre(along) - press * down, rng.uniform(0.15, 0.3) * duration, trigger=1 << (1 - k))
        planner.move(self.groove_centre(along) - press * opening, rng.uniform(0.3, 0.8),
                     hold=rng.uniform(0.02, 0.08) * duration)
        end = self.groove_centre(rng.uniform(0.75, 0.95) * self.length) - person.press_depth(rng) * opening
        planner.move(end, rng.uniform(0.25, 0.45) * duration)
        planner.move(end, 1.0)
        return planner.plan(), start

    def label(self, flags: np.ndarray) -> np.ndarray:
        return flags[:, 0].astype(np.int64) + flags[:, 1].astype(np.int64)

    def summary(self) -> dict:
        return {**super().summary(), "groove": np.round(self.frame[:, 0], 3).tolist(),
                "opening": np.round(self.frame[:, 2], 3).tolist(),
                "v_degrees": round(180.0 - 2.0 * math.degrees(self.slope), 1)}


@dataclass(frozen=True, eq=False)
class CornerScene(Scene):
    """A table and two walls at a random yaw (see the module docstring).

    ``corner`` is where both walls meet the table; wall A's normal is ``-a``,
    wall B's ``-b``, with ``a = (cos yaw, sin yaw, 0)`` and ``b = z x a``.
    """

    corner: np.ndarray = field(default_factory=lambda: np.zeros(3))
    yaw: float = 0.0
    half_size: tuple[float, float, float] = (0.025, 0.025, 0.025)
    wall_height: float = 0.1
    extent: float = 0.4
    friction_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)

    name: ClassVar[str] = "corner"
    phase_names: ClassVar[tuple[str, ...]] = ("free", "table", "wall", "corner")

    @classmethod
    def draw(cls, rng: np.random.Generator) -> "CornerScene":
        """A corner of random yaw, box and friction."""
        return cls(
            friction=draw_friction(rng),
            corner=np.array([0.5, 0.0, 0.0]) + rng.uniform(-0.1, 0.1, 3),
            yaw=float(rng.uniform(-math.pi, math.pi)),
            half_size=tuple(rng.uniform(0.015, 0.04, 3)),
            wall_height=float(rng.uniform(0.06, 0.12)),
            friction_scale=(1.0, *rng.uniform(0.5, 1.2, 2)),
        )

    def _axes(self) -> tuple[np.ndarray, np.ndarray]:
        a = np.array([math.cos(self.yaw), math.sin(self.yaw), 0.0])
        return a, np.cross(Z, a)

    def point(self, along_a: float, along_b: float, height: float) -> np.ndarray:
        """The point at these coordinates from the corner."""
        a, b = self._axes()
        return self.corner + along_a * a + along_b * b + height * Z

    def geometry(self) -> Geometry:
        a, b = self._axes()
        hx, hy, hz = self.half_size
        # Each surface extends into the others' solid, so that no gap opens at an edge.
        extent = self.extent
        wall = (-extent, extent, -extent, self.wall_height)
        planes = [  # in the order TABLE, WALL_A, WALL_B
            (self.corner, Z, a, b, (-extent, extent, -extent, extent), hz),
            (self.corner, -a, b, Z, wall, hx),
            (self.corner, -b, a, Z, wall, hy),
        ]
        return make_geometry(planes, None, 0.0, self.friction_scale)

    def plan(self, side: str, person: Person, duration: float, rng: np.random.Generator) -> tuple[Plan, float]:
        self.check_side(side)
        a, b = self._axes()
        hx, hy, hz = self.half_size
        along_a = -hx - rng.uniform(0.06, 0.15)
        along_b = -hy - rng.uniform(0.08, 0.18)
        touch = self.point(along_a, along_b, hz)
        above = touch + rng.uniform(0.03, 0.08) * Z
        planner, start = begin_plan(above, Z + rng.uniform(-0.7, 0.0) * a + rng.uniform(-0.7, 0.0) * b, person, duration, rng)
        press = person.press_depth(rng)
        planner.move(touch - (press + rng.uniform(0.0, 0.03)) * Z, rng.uniform(0.5, 2.0), trigger=1 << TABLE)
        planner.move(touch - press * Z, rng.uniform(0.3, 0.8), hold=rng.uniform(0.02, 0.08) * duration)
        into_a = -hx + person.press_depth(rng)
        along_b += rng.uniform(-0.005, 0.01)
        planner.move(self.point(into_a, along_b, hz - press), rng.uniform(0.15, 0.3) * duration, trigger=1 << WALL_A)
        planner.move(self.point(into_a, along_b, hz - press), rng.uniform(0.3, 0.8), hold=rng.uniform(0.02, 0.08) * duration)
        planner.move(self.point(into_a, -hy + person.press_depth(rng), hz - press), rng.uniform(0.15, 0.3) * duration,
                     trigger=1 << WALL_B)
        # The push into the corner presses each wall twice as hard as the moves before.
        push = self.point(-hx + 2.0 * person.press_depth(rng), -hy + 2.0 * person.press_depth(rng), hz - press)
        planner.move(push, rng.uniform(0.5, 1.5))
        return planner.plan(), start

    def label(self, flags: np.ndarray) -> np.ndarray:
        table, wall_a, wall_b = flags[:, TABLE], flags[:, WALL_A], flags[:, WALL_B]
        return np.where(wall_a & wall_b, 3, np.where(wall_a, 2, np.where(table | wall_b, 1, 0))).astype(np.int64)

    def summary(self) -> dict:
        return {**super().summary(), "yaw_degrees": round(math.degrees(self.yaw), 1)}


@dataclass(frozen=True, eq=False)
class FunnelScene(Scene):
    """A funnel, a bore with a seat and a bayonet coupler about the vertical axis (see the module docstring).

    ``floor`` is the centre of the seat's floor; heights are above it.
    """

    floor: np.ndarray = field(default_factory=lambda: np.zeros(3))
    tool_radius: float = 0.01
    bore_radius: float = 0.011
    bore_depth: float = 0.015
    mouth_radius: float = 0.035
    cone_height: float = 0.04
    lugs: Coupler = NO_COUPLER

    name: ClassVar[str] = "funnel"
    phase_names: ClassVar[tuple[str, ...]] = ("free", "funnel", "seat", "twist")
    rotational: ClassVar[bool] = True

    @classmethod
    def draw(cls, rng: np.random.Generator) -> "FunnelScene":
        """A funnel coupler of random shape, bayonet and friction."""
        radius = float(rng.uniform(0.006, 0.015))
        bore = radius + float(rng.uniform(3e-4, 1.5e-3))
        mouth = bore + float(rng.uniform(0.015, 0.04))
        free_play = math.radians(rng.uniform(3.0, 10.0))
        stop = math.radians(rng.uniform(60.0, 100.0))
        lug_radius = bore + float(rng.uniform(1e-3, 4e-3))
        lugs = Coupler(
            enabled=1,
            direction=float(rng.choice([-1.0, 1.0])),
            free_play=free_play,
            seat_tolerance=1e-3,
            pull_gain=float(rng.uniform(3.0, 15.0)),
            preload=float(rng.uniform(0.0, 5.0)),
            lead=lug_radius * math.tan(math.radians(rng.uniform(3.0, 12.0))),
            lug_radius=lug_radius,
            friction_scale=float(rng.uniform(0.5, 1.2)),
            detent_angle=free_play + float(rng.uniform(0.3, 0.7)) * (stop - free_play),
            detent_width=math.radians(rng.uniform(2.0, 5.0)),
            detent_torque=float(rng.uniform(0.03, 0.2)),
            stop_angle=stop,
            stop_stiffness=float(rng.uniform(10.0, 60.0)),
            stop_damping=float(rng.uniform(0.2, 1.0)),
        )
        return cls(
            friction=draw_friction(rng),
            floor=np.array([0.5, 0.0, 0.0]) + rng.uniform(-0.1, 0.1, 3),
            tool_radius=radius,
            bore_radius=bore,
            bore_depth=radius * float(rng.uniform(1.0, 2.0)),
            mouth_radius=mouth,
            cone_height=(mouth - bore) / math.tan(math.radians(rng.uniform(20.0, 45.0))),
            lugs=lugs,
        )

    def geometry(self) -> Geometry:
        throat = self.bore_depth
        mouth = throat + self.cone_height
        profile = [  # in the order TOP, CONE, BORE, FLOOR
            (self.mouth_radius + TOP_FACE, mouth, self.mouth_radius, mouth, 0.0),
            (self.mouth_radius, mouth, self.bore_radius, throat, 1.0),  # its rims count
            (self.bore_radius, throat, self.bore_radius, 0.0, 0.0),
            (self.bore_radius, 0.0, 0.0, 0.0, 0.0),
        ]
        return make_geometry([], (self.floor, profile), self.tool_radius, np.ones(len(profile)))

    def coupler(self) -> Coupler:
        return self.lugs

    def _cone_height_at(self, rho: float) -> float:
        """Height of the tool centre touching the cone at distance ``rho`` from the axis."""
        run = self.mouth_radius - self.bore_radius
        wall = self.bore_depth + (rho - self.bore_radius) * self.cone_height / run
        return wall + self.tool_radius * math.hypot(run, self.cone_height) / run

    def plan(self, side: str, person: Person, duration: float, rng: np.random.Generator) -> tuple[Plan, float]:
        self.check_side(side)
        azimuth = rng.uniform(0.0, 2.0 * math.pi)
        outward = np.array([math.cos(azimuth), math.sin(azimuth), 0.0])
        rho = self.bore_radius + rng.uniform(0.3, 0.8) * (self.mouth_radius - self.bore_radius)
        touch = self.floor + rho * outward + self._cone_height_at(rho) * Z
        above = self.floor + rho * outward + (self.bore_depth + self.cone_height + rng.uniform(0.02, 0.06)) * Z
        planner, start = begin_plan(above, Z + rng.uniform(-0.7, 0.7, 3) * (1.0, 1.0, 0.0), person, duration, rng)
        press = person.press_depth(rng)
        planner.move(touch - (press + rng.uniform(0.0, 0.03)) * Z, rng.uniform(0.8, 2.0), trigger=1 << CONE | 1 << BORE)
        planner.move(touch - press * Z, rng.uniform(0.2, 0.5), hold=rng.uniform(0.0, 0.04) * duration)
        seat = self.floor + (self.tool_radius - person.press_depth(rng)) * Z
        planner.move(seat, rng.uniform(0.04, 0.1) * duration, trigger=1 << FLOOR)
        planner.move(seat, 0.05, hold=rng.uniform(0.0, 0.15))
        lugs = self.lugs
        pull = lugs.pull_gain * (lugs.stop_angle - lugs.free_play) + lugs.preload
        resistance = pull * (lugs.lead + 1.25 * lugs.friction_scale * lugs.lug_radius) + lugs.detent_torque
        overshoot = max(math.radians(rng.uniform(10.0, 25.0)), 1.5 * resistance / person.hand.rotational_stiffness)
        # A quick turn through the free play, then the turn against the bayonet to its stop.
        quick = rng.uniform(0.1, 0.3)
        planner.move(seat, quick, twist=lugs.direction * (lugs.free_play + math.radians(rng.uniform(5.0, 10.0))))
        twist = lugs.direction * (lugs.stop_angle + overshoot)
        planner.move(seat, rng.uniform(1.0, 3.0), trigger=1 << STOP, twist=twist)
        planner.move(seat, 1.0)
        return planner.plan(), start

    def label(self, flags: np.ndarray) -> np.ndarray:
        funnel = flags[:, TOP] | flags[:, CONE] | flags[:, BORE]
        return np.where(flags[:, LUGS], 3, np.where(flags[:, FLOOR], 2, np.where(funnel, 1, 0))).astype(np.int64)

    def summary(self) -> dict:
        return {**super().summary(), "twist_sense": int(self.lugs.direction),
                "stop_degrees": round(math.degrees(self.lugs.stop_angle), 1)}


SCENES: dict[str, type[Scene]] = {"chamfer": ChamferScene, "corner": CornerScene, "funnel": FunnelScene}
