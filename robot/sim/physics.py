"""Rigid-tool dynamics in contact with plates: penalty contact, regularised Coulomb friction.

The tool is the robot's end effector in Cartesian impedance mode with zero
translational stiffness (as ``k_FRI = 0`` on the LWR4+): gravity is compensated,
the controller adds the commanded wrench and its own damping, so

    m dv/dt = F_cmd + F_contact - D v
    I dw/dt = T_cmd + T_contact - D_r w - K_r e(q),   e(q) = 2 vec(q q_hold^-1)

with an isotropic inertia ``I`` and base-frame angular velocity ``w``. ``K_r`` is an
optional per-axis rotational stiffness about the start orientation (the robot holding
the tool's orientation; zero about an axis the task turns).

Contact. A plate is a plane with a normal ``n`` pointing to the free side, bounded
in its own coordinates ``(u, v)``. The tool touches it with its support point
``x - offset * n`` (``offset``: a sphere's radius, or a box's half-extent along
``n``), so the penetration is ``delta = offset - (x - origin) . n``; the plate acts
while ``0 < delta < thickness`` and the tool centre projects inside the bounds (plate
edges are not modelled). The normal force is a penalty spring-damper that only
pushes, ``f_n = max(0, k delta + c min(1, delta / delta_c) d(delta)/dt)``; the damper
fades in over the first ``delta_c`` of penetration (as in Hunt-Crossley models) so
that an impact does not start with a jump of ``c v``.

Friction: each (run, plate) pair carries a tangential spring stretch ``s``, which
grows with the tangential velocity of the tool's material contact point ``v_t``
(translation plus rotation, so a rolling tool does not stretch it). The trial
tangential force is that spring plus a small damper, ``f_t = -k_t s - c_t v_t``. If
``|f_t| <= mu f_n`` the contact sticks (creep is bounded by the spring stretch
``mu f_n / k_t``); otherwise it slips: ``f_t`` is scaled onto the cone,
``|f_t| = mu f_n``, and the stretch is turned along ``-f_t`` and shortened to at most
``mu f_n / k_t`` (never lengthened, so slipping cannot create spring energy). The
cone therefore holds exactly at every step. Out of contact the stretch is zero.

Integration: semi-implicit (symplectic) Euler at ``physics_period``. Contact forces
are evaluated at the current state, the velocity update treats the robot's own
(linear) damping implicitly, ``v+ = (v + dt (F_cmd + F_c)/m) / (1 + dt D/m)``, and
the position uses the new velocity, ``x+ = x + dt v+``; the orientation
``q+ = normalise((w+ dt / 2, 1) q)`` (the exponential to second order; ``|w| dt``
stays below 1e-2 rad here); the friction stretch ``s+ = s + dt v_t(v+, w+)``.

All runs of a batch ``(B, ...)`` advance in one tensor step with elementwise
operations only, so a run's trajectory does not depend on the batch it is in
(bit for bit on the CPU). Any torch device works: the state lives where the start
positions do.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, NamedTuple, Sequence

import torch

from robot.sim.rotations import quaternion_conjugate, quaternion_multiply

INF = math.inf
# Force (N) below which a friction trial counts as zero (avoids 0 / 0).
_TINY_FORCE = 1e-300


@dataclass(frozen=True)
class RobotParameters:
    """The robot's Cartesian impedance controller as the tool feels it.

    Attributes:
        mass: effective Cartesian mass in kg.
        inertia: isotropic rotational inertia in kg m^2.
        damping: translational damping ``D`` in N s/m.
        rotational_damping: ``D_r`` in N m s/rad.
        rotational_stiffness: ``K_r`` per base axis in N m/rad about the start
            orientation (zero: the commanded torque alone turns the tool).
    """

    mass: float = 2.0
    inertia: float = 0.02
    damping: float = 20.0
    rotational_damping: float = 0.5
    rotational_stiffness: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if not (self.mass > 0 and self.inertia > 0):
            raise ValueError(f"robot mass ({self.mass}) and inertia ({self.inertia}) must be positive")
        if self.damping < 0 or self.rotational_damping < 0 or min(self.rotational_stiffness) < 0:
            raise ValueError("robot damping and rotational stiffness must be non-negative")
        if len(self.rotational_stiffness) != 3:
            raise ValueError(f"rotational_stiffness needs 3 entries, got {len(self.rotational_stiffness)}")


@dataclass(frozen=True)
class ContactParameters:
    """Penalty and friction constants shared by all plates of a scene.

    Attributes:
        stiffness: normal penalty stiffness ``k`` in N/m; a tool pressed with force
            ``F`` sinks ``F / k`` into the surface.
        damping: normal damper ``c`` in N s/m (about critical for a 2 kg tool).
        tangential_stiffness: stick spring ``k_t`` in N/m.
        tangential_damping: tangential damper ``c_t`` in N s/m.
        damping_depth: penetration ``delta_c`` in m over which the normal damper
            fades in.
    """

    stiffness: float = 5.0e4
    damping: float = 400.0
    tangential_stiffness: float = 2.0e4
    tangential_damping: float = 150.0
    damping_depth: float = 2.0e-4

    def __post_init__(self) -> None:
        for name in ("stiffness", "tangential_stiffness", "damping_depth"):
            if not getattr(self, name) > 0:
                raise ValueError(f"contact {name} must be positive, got {getattr(self, name)}")
        for name in ("damping", "tangential_damping"):
            if getattr(self, name) < 0:
                raise ValueError(f"contact {name} must be non-negative, got {getattr(self, name)}")


@dataclass(frozen=True)
class Plate:
    """A bounded plane the tool can touch (see the module docstring).

    Attributes:
        name: label used by scenes (``"left"``, ``"table"``, ...).
        origin: ``(3,)`` a point of the surface.
        normal: ``(3,)`` normal towards the free side (normalised here).
        axis_u: ``(3,)`` an in-plane direction (made orthogonal to ``normal``);
            ``axis_v = normal x axis_u``.
        u_range, v_range: bounds of the tool centre's plate coordinates in m.
        offset: the tool's support distance along ``-normal`` in m.
        friction: Coulomb coefficient ``mu``.
        thickness: penetration beyond which the plate stops acting, in m.
    """

    name: str
    origin: tuple[float, float, float]
    normal: tuple[float, float, float]
    axis_u: tuple[float, float, float]
    u_range: tuple[float, float] = (-INF, INF)
    v_range: tuple[float, float] = (-INF, INF)
    offset: float = 0.0
    friction: float = 0.3
    thickness: float = 0.02


class PlateSet:
    """``P`` plates as tensors ``(P, ...)`` on one device and dtype."""

    def __init__(self, plates: Sequence[Plate], dtype: torch.dtype, device: torch.device | str | None):
        if not plates:
            raise ValueError("plates: a scene needs at least one plate")
        as_tensor = lambda values: torch.tensor(values, dtype=dtype, device=device)  # noqa: E731
        normal = as_tensor([p.normal for p in plates])
        normal = normal / torch.linalg.vector_norm(normal, dim=-1, keepdim=True)
        axis_u = as_tensor([p.axis_u for p in plates])
        axis_u = axis_u - (axis_u * normal).sum(-1, keepdim=True) * normal
        axis_u = axis_u / torch.linalg.vector_norm(axis_u, dim=-1, keepdim=True)
        self.names = tuple(p.name for p in plates)
        self.origin = as_tensor([p.origin for p in plates])
        self.normal = normal
        self.axis_u = axis_u
        self.axis_v = torch.linalg.cross(normal, axis_u, dim=-1)
        self.bounds = as_tensor([(*p.u_range, *p.v_range) for p in plates])
        self.offset = as_tensor([p.offset for p in plates])
        self.friction = as_tensor([p.friction for p in plates])
        self.thickness = as_tensor([p.thickness for p in plates])
        # Rows normal, axis_u, axis_v per plate, (P, 3, 3); bounds as (P, 2) lows and highs.
        self.frame = torch.stack((normal, axis_u, self.axis_v), dim=1)
        self.low = self.bounds[:, 0::2]
        self.high = self.bounds[:, 1::2]
        self.lever = -self.offset[:, None] * normal  # contact point relative to the tool, (P, 3)

    def __len__(self) -> int:
        return len(self.names)

    def gap(self, position: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Signed gap ``(B, P)`` (``-delta``, negative when penetrating) and in-bounds mask ``(B, P)``."""
        relative = position[:, None, None, :] - self.origin[:, None, :]
        coordinates = (relative * self.frame).sum(-1)  # (B, P, 3): height, u, v
        in_plane = coordinates[..., 1:]
        inside = ((in_plane >= self.low) & (in_plane <= self.high)).all(-1)
        return coordinates[..., 0] - self.offset, inside


class ToolState(NamedTuple):
    """State of ``B`` runs: position ``(B, 3)``, velocity ``(B, 3)``, orientation ``(B, 4)``,
    angular velocity ``(B, 3)`` and friction spring stretches ``(B, P, 3)``."""

    position: torch.Tensor
    velocity: torch.Tensor
    orientation: torch.Tensor
    angular_velocity: torch.Tensor
    stretch: torch.Tensor


class Contact(NamedTuple):
    """Contact evaluated at one state.

    ``force``/``torque`` ``(B, 3)``: total wrench of the environment on the tool
    (torque about the tool position, the sensor point); ``touching`` ``(B, P)``;
    ``normal_force`` ``(B, P)``; ``friction`` ``(B, P, 3)``; ``penetration`` ``(B, P)``
    (zero where not touching); ``stretch`` ``(B, P, 3)``: the friction stretches after
    this evaluation (kept on stick, shortened on slip, zero out of contact).
    """

    force: torch.Tensor
    torque: torch.Tensor
    touching: torch.Tensor
    normal_force: torch.Tensor
    friction: torch.Tensor
    penetration: torch.Tensor
    stretch: torch.Tensor


# A scene's extra wrench (couplings such as the hose lock): (state, touching) -> (force, torque).
ExtraWrench = Callable[[ToolState, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]


def evaluate_contact(
    plates: PlateSet,
    contact: ContactParameters,
    state: ToolState,
    extra: ExtraWrench | None = None,
) -> Contact:
    """Penalty normal force and regularised Coulomb friction of every plate at ``state``."""
    position, velocity, _, angular_velocity, stretch = state
    normal = plates.normal
    gap, inside = plates.gap(position)
    penetration = -gap
    touching = inside & (penetration > 0) & (penetration < plates.thickness)
    contact_velocity = _material_velocity(velocity, angular_velocity, plates.lever)
    normal_speed = (contact_velocity * normal).sum(-1)
    fade = torch.clamp(penetration / contact.damping_depth, 0.0, 1.0)
    normal_force = torch.clamp(contact.stiffness * penetration - contact.damping * fade * normal_speed, min=0.0)
    normal_force = normal_force * touching

    tangential_velocity = contact_velocity - normal_speed[..., None] * normal
    trial = -contact.tangential_stiffness * stretch - contact.tangential_damping * tangential_velocity
    limit = plates.friction * normal_force
    magnitude = torch.linalg.vector_norm(trial, dim=-1)
    # limit / |trial| below one means slipping; the floor keeps 0 / 0 at 0.
    scale = torch.clamp(limit / magnitude.clamp_min(_TINY_FORCE), max=1.0)
    slipping = scale < 1.0
    friction = trial * scale[..., None]
    # On slip the stretch turns along -friction, never longer than it was (so slipping
    # cannot add spring energy) nor than the cone allows.
    kept = torch.minimum(torch.linalg.vector_norm(stretch, dim=-1), limit / contact.tangential_stiffness)
    slipped = friction * (-kept / limit.clamp_min(_TINY_FORCE))[..., None]
    new_stretch = torch.where(slipping[..., None], slipped, stretch) * touching[..., None]

    plate_force = normal_force[..., None] * normal + friction
    force = plate_force.sum(1)
    torque = torch.linalg.cross(plates.lever.expand_as(plate_force), plate_force, dim=-1).sum(1)
    if extra is not None:
        extra_force, extra_torque = extra(state, touching)
        force = force + extra_force
        torque = torque + extra_torque
    return Contact(
        force=force,
        torque=torque,
        touching=touching,
        normal_force=normal_force,
        friction=friction,
        penetration=penetration * touching,
        stretch=new_stretch,
    )


def _material_velocity(velocity: torch.Tensor, angular_velocity: torch.Tensor, lever: torch.Tensor) -> torch.Tensor:
    """Velocity ``(B, P, 3)`` of the tool's material points at ``lever`` ``(P, 3)``."""
    spin = angular_velocity[:, None, :].expand(-1, lever.shape[0], -1)
    return velocity[:, None, :] + torch.linalg.cross(spin, lever.expand_as(spin), dim=-1)


def orientation_error(orientation: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    """The robot's rotational error ``(B, 3)``: ``2 vec(q q_ref^-1)`` on the short way round.

    Equal to the rotation vector ``log(q q_ref^-1)`` to second order (and the form
    Cartesian impedance controllers commonly use); the holding torque is ``-K_r`` times it.
    """
    difference = quaternion_multiply(orientation, quaternion_conjugate(reference))
    return 2.0 * difference[:, :3] * torch.where(difference[:, 3:] < 0, -1.0, 1.0)


class Simulator:
    """``B`` independent tools in one scene, stepped together at ``physics_period``.

    Args:
        plates: the scene's plates.
        position: ``(B, 3)`` start positions in m.
        orientation: ``(B, 4)`` start orientations (default identity); also the
            orientation the rotational stiffness holds.
        robot, contact: parameters (defaults: :class:`RobotParameters`,
            :class:`ContactParameters`).
        extra: optional extra contact wrench of the scene (see :data:`ExtraWrench`).
        physics_period: integration step in s (default 1 ms).
    """

    def __init__(
        self,
        plates: PlateSet,
        position: torch.Tensor,
        orientation: torch.Tensor | None = None,
        *,
        robot: RobotParameters | None = None,
        contact: ContactParameters | None = None,
        extra: ExtraWrench | None = None,
        physics_period: float = 1e-3,
    ):
        if physics_period <= 0:
            raise ValueError(f"physics_period must be positive, got {physics_period}")
        if position.ndim != 2 or position.shape[1] != 3:
            raise ValueError(f"position must have shape (B, 3), got {tuple(position.shape)}")
        batch = position.shape[0]
        if orientation is None:
            orientation = position.new_zeros(batch, 4)
            orientation[:, 3] = 1.0
        if orientation.shape != (batch, 4):
            raise ValueError(f"orientation must have shape ({batch}, 4), got {tuple(orientation.shape)}")
        orientation = orientation / torch.linalg.vector_norm(orientation, dim=-1, keepdim=True)
        self.plates = plates
        self.robot = robot or RobotParameters()
        self.contact = contact or ContactParameters()
        self.extra = extra
        self.physics_period = float(physics_period)
        self.hold_orientation = orientation.clone()
        self._rotational_stiffness = position.new_tensor(self.robot.rotational_stiffness)
        self._holds_orientation = any(self.robot.rotational_stiffness)
        self.state = ToolState(
            position=position.clone(),
            velocity=torch.zeros_like(position),
            orientation=orientation.clone(),
            angular_velocity=torch.zeros_like(position),
            stretch=position.new_zeros(batch, len(plates), 3),
        )
        self.time = 0.0
        self.steps = 0

    @property
    def batch_size(self) -> int:
        return int(self.state.position.shape[0])

    def contact_now(self) -> Contact:
        """Contact at the current state (what the F/T sensor sees), without stepping."""
        return evaluate_contact(self.plates, self.contact, self.state, self.extra)

    def step(self, command: torch.Tensor) -> Contact:
        """Advance one physics step under the commanded wrench ``(B, 6)`` (or ``(6,)``).

        Returns the contact evaluated at the state before the step (the one that acted).
        """
        command = torch.as_tensor(command, dtype=self.state.position.dtype, device=self.state.position.device)
        command = command.expand(self.batch_size, 6)
        robot = self.robot
        dt = self.physics_period
        contact = evaluate_contact(self.plates, self.contact, self.state, self.extra)
        position, velocity, orientation, angular_velocity, _ = self.state
        force = command[:, :3] + contact.force
        velocity = (velocity + (dt / robot.mass) * force) / (1.0 + dt * robot.damping / robot.mass)
        torque = command[:, 3:] + contact.torque
        if self._holds_orientation:
            torque = torque - self._rotational_stiffness * orientation_error(orientation, self.hold_orientation)
        angular_velocity = (angular_velocity + (dt / robot.inertia) * torque) / (
            1.0 + dt * robot.rotational_damping / robot.inertia
        )
        position = position + dt * velocity
        increment = torch.cat((0.5 * dt * angular_velocity, torch.ones_like(angular_velocity[:, :1])), dim=-1)
        orientation = quaternion_multiply(increment, orientation)
        orientation = orientation / torch.linalg.vector_norm(orientation, dim=-1, keepdim=True)
        normal = self.plates.normal
        slide = _material_velocity(velocity, angular_velocity, self.plates.lever)
        slide = slide - (slide * normal).sum(-1, keepdim=True) * normal
        stretch = contact.stretch + (dt * slide) * contact.touching[..., None]
        self.state = ToolState(position, velocity, orientation, angular_velocity, stretch)
        self.steps += 1
        self.time = self.steps * dt
        return contact
