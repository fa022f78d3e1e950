"""What every scene of the second family shares: its interface, the plan builder, the geometry
builder and the ground truth's clean-up of contact flags (:func:`steady_contacts`).

The scenes themselves are in :mod:`robot.sim2.scenes`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Sequence

import numpy as np

from robot.sim2.hand import Person
from robot.sim2.parameters import FRICTION_LAWS, Coupler, FrictionLaw, Geometry, Plan

__all__ = ["MIN_CONTACT", "NO_COUPLER", "THICKNESS", "Z", "Planner", "Scene", "begin_plan", "make_geometry", "steady_contacts",
           "unit"]

NO_COUPLER = Coupler(enabled=0, direction=1.0, free_play=1.0, seat_tolerance=0.0, pull_gain=0.0, preload=0.0,
                     lead=0.0, lug_radius=0.0, friction_scale=0.0, detent_angle=0.0, detent_width=1.0,
                     detent_torque=0.0, stop_angle=0.0, stop_stiffness=0.0, stop_damping=0.0)
# Depth (m) below a surface beyond which it stops acting.
THICKNESS = 0.03
# Shortest contact, and shortest gap in a contact, that the ground truth counts (s).
MIN_CONTACT = 0.1
Z = np.array([0.0, 0.0, 1.0])


def unit(vector: np.ndarray) -> np.ndarray:
    """``vector`` over its length."""
    return vector / np.linalg.norm(vector)


def make_geometry(
    planes: list[tuple], profile: tuple[np.ndarray, list[tuple]] | None, radius: float,
    friction_scale: Sequence[float],
) -> Geometry:
    """A :class:`Geometry` from ``(origin, normal, u, v, bounds, offset)`` planes and a profile
    ``(origin, rows)``: rows ``rho0, z0, rho1, z1, clamped`` about the vertical axis through ``origin``;
    ``friction_scale`` has one factor per plane, then per profile row."""
    stack = lambda index, shape: np.array([p[index] for p in planes], dtype=np.float64).reshape(shape)  # noqa: E731
    count = len(planes)
    rows = np.zeros((0, 5)) if profile is None else np.asarray(profile[1], dtype=np.float64)
    direction = rows[:, 2:4] - rows[:, 0:2]
    length = np.linalg.norm(direction, axis=1, keepdims=True)
    # The free side is on the right of each segment's direction: (d_z, -d_rho).
    normal = np.stack((direction[:, 1], -direction[:, 0]), axis=1) / np.where(length > 0, length, 1.0)
    return Geometry(
        plane_origin=stack(0, (count, 3)),
        plane_normal=stack(1, (count, 3)),
        plane_u=stack(2, (count, 3)),
        plane_v=stack(3, (count, 3)),
        plane_bounds=stack(4, (count, 4)),
        plane_offset=stack(5, (count,)),
        axis_origin=np.zeros(3) if profile is None else np.asarray(profile[0], dtype=np.float64),
        axis=Z.copy(),
        profile=np.ascontiguousarray(rows[:, :4]),
        profile_normal=np.ascontiguousarray(normal),
        profile_clamped=rows[:, 4] > 0,
        tool_radius=float(radius),
        friction_scale=np.asarray(friction_scale, dtype=np.float64),
        thickness=THICKNESS,
    )


class Planner:
    """Collects the moves of a plan (see :class:`~robot.sim2.parameters.Plan`)."""

    def __init__(self, start: np.ndarray, person: Person, rng: np.random.Generator):
        self.start = start
        self.person = person
        self.rng = rng
        self.rows: list[tuple] = []

    def move(
        self, goal: np.ndarray, duration: float, trigger: int = 0, hold: float = 0.0, twist: float | None = None
    ) -> None:
        """A minimum-jerk move to ``goal``; with a ``trigger`` it ends a reaction after that contact
        (creeping on past ``goal`` until then, or until a generous timeout), without one ``hold``
        seconds after it arrives."""
        if twist is None:
            twist = self.rows[-1][1] if self.rows else 0.0
        timeout = 1.5 * duration + 4.0 if trigger else duration + hold
        creep = self.person.creep if trigger else 0.0
        self.rows.append((np.asarray(goal, dtype=np.float64), float(twist), float(duration), float(timeout), int(trigger),
                          self.person.reaction(self.rng), creep))

    def plan(self) -> Plan:
        goal, twist, duration, timeout, trigger, delay, creep = zip(*self.rows)
        return Plan(self.start, np.array(goal), np.array(twist), np.array(duration), np.array(timeout),
                    np.array(trigger, dtype=np.int64), np.array(delay), np.array(creep))


def begin_plan(
    above: np.ndarray, away: np.ndarray, person: Person, duration: float, rng: np.random.Generator
) -> tuple[Planner, float]:
    """A planner whose first move transports the tool from U(10, 25) cm along ``away`` to ``above``,
    and the recording's start, U(0.2, 0.7) of the way through that move."""
    start = above + rng.uniform(0.10, 0.25) * unit(away)
    planner = Planner(start, person, rng)
    transport = rng.uniform(0.1, 0.2) * duration
    planner.move(above, transport, hold=rng.uniform(0.0, 0.05) * duration)
    return planner, float(rng.uniform(0.2, 0.7) * transport)


@dataclass(frozen=True, eq=False)
class Scene:
    """Common interface of the family's scenes (see :mod:`robot.sim2.scenes`)."""

    friction: FrictionLaw

    name: ClassVar[str]
    phase_names: ClassVar[tuple[str, ...]]
    sides: ClassVar[tuple[str, ...]] = ("default",)
    rotational: ClassVar[bool] = False

    @property
    def num_phases(self) -> int:
        """Number of ground-truth phases."""
        return len(self.phase_names)

    def geometry(self) -> Geometry:
        """The scene's surfaces for the physics kernel."""
        raise NotImplementedError

    def coupler(self) -> Coupler:
        """The scene's bayonet coupler (none but the funnel's)."""
        return NO_COUPLER

    def plan(self, side: str, person: Person, duration: float, rng: np.random.Generator) -> tuple[Plan, float]:
        """A demonstration's plan from ``side`` and the time (s) its recording starts."""
        raise NotImplementedError

    def check_side(self, side: str) -> None:
        """Refuse a side the scene does not have."""
        if side not in self.sides:
            raise ValueError(f"side: the {self.name} scene has sides {self.sides}, got {side!r}")

    def label(self, flags: np.ndarray) -> np.ndarray:
        """Ground-truth phases ``(L,)`` from the kernel's contact flags ``(L, bits)``."""
        raise NotImplementedError

    def summary(self) -> dict:
        """The scene's draws that matter to a reader of a benchmark (JSON-able)."""
        return {"friction_law": FRICTION_LAWS[self.friction.law], "mu_kinetic": round(self.friction.kinetic, 3),
                "mu_static": round(self.friction.static, 3)}



def steady_contacts(flags: np.ndarray, time: np.ndarray, shortest: float = MIN_CONTACT) -> np.ndarray:
    """``flags (L, bits)`` without contacts (grazes) and then gaps (bounces) shorter than ``shortest`` seconds.

    A run of equal flags lasts from its first sample's time to the next run's; the
    first and last runs of a demonstration are kept whatever their length.
    """
    steady = flags.copy()
    for value in (True, False):
        for bit in range(steady.shape[1]):
            column = steady[:, bit]
            starts = np.flatnonzero(np.diff(column.astype(np.int8), prepend=np.int8(2)))
            ends = np.append(starts[1:], len(column))
            lasts = time[np.minimum(ends, len(column) - 1)] - time[starts]
            for start, end, duration in zip(starts[1:-1], ends[1:-1], lasts[1:-1]):
                if column[start] == value and duration < shortest:
                    column[start:end] = not value
    return steady

