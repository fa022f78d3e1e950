"""Rigid-tool dynamics in contact with plates: penalty contact, regularised Coulomb friction.

The tool is the robot's end effector in Cartesian impedance mode with zero
translational stiffness (as ``k_FRI = 0`` on the LWR4+): gravity is compensated,
the controller adds the commanded wrench and its own damping, so

    m dv/dt = F_cmd + F_contact - D v
    I dw/dt = T_cmd + T_contact - D_r w - K_r log(q q_hold^-1)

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

Friction: each (run, plate) pair has an anchor point on the surface. The trial
tangential force is a spring to the anchor plus a small damper,
``f_t = -k_t P(p_c - a) - c_t v_t`` (``P`` projects on the plate, ``p_c`` the contact
point, ``v_t`` its tangential velocity). If ``|f_t| <= mu f_n`` the contact sticks
(anchor kept; creep is bounded by the spring stretch ``mu f_n / k_t``); otherwise it
slips: ``f_t`` is scaled onto the cone, ``|f_t| = mu f_n``, and the anchor is moved
along ``f_t`` so that the spring alone gives at most that force (and is never
stretched further than before, so re-anchoring cannot create energy). The cone therefore holds exactly at every
step. Out of contact the anchor follows the contact point.

Integration: semi-implicit (symplectic) Euler at ``physics_period``. Contact forces
are evaluated at the current state, the velocity update treats the robot's own
(linear) damping implicitly, ``v+ = (v + dt (F_cmd + F_c)/m) / (1 + dt D/m)``, and
the position uses the new velocity, ``x+ = x + dt v+``; the orientation
``q+ = exp(w+ dt) q``. All runs of a batch ``(B, ...)`` advance in one tensor step,
with elementwise operations only, so a run's trajectory does not depend on the batch
it is in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, NamedTuple, Sequence

import torch

from robot.sim.rotations import (
    quaternion_conjugate,
    quaternion_from_rotation_vector,
    quaternion_multiply,
    rotation_vector_from_quaternion,
)

INF = math.inf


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

    def __len__(self) -> int:
        return len(self.names)

    def gap(self, position: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Signed gap ``(B, P)`` (``-delta``, negative when penetrating) and in-bounds mask ``(B, P)``."""
        relative = position[:, None, :] - self.origin
        height = (relative * self.normal).sum(-1)
        u = (relative * self.axis_u).sum(-1)
        v = (relative * self.axis_v).sum(-1)
        lo_u, hi_u, lo_v, hi_v = self.bounds.unbind(-1)
        inside = (u >= lo_u) & (u <= hi_u) & (v >= lo_v) & (v <= hi_v)
        return height - self.offset, inside


class ToolState(NamedTuple):
    """State of ``B`` runs: position ``(B, 3)``, velocity ``(B, 3)``, orientation ``(B, 4)``,
    angular velocity ``(B, 3)`` and friction anchors ``(B, P, 3)``."""

    position: torch.Tensor
    velocity: torch.Tensor
    orientation: torch.Tensor
    angular_velocity: torch.Tensor
    anchor: torch.Tensor


class Contact(NamedTuple):
    """Contact evaluated at one state.

    ``force``/``torque`` ``(B, 3)``: total wrench of the environment on the tool
    (torque about the tool position, the sensor point); ``touching`` ``(B, P)``;
    ``normal_force`` ``(B, P)``; ``friction`` ``(B, P, 3)``; ``penetration`` ``(B, P)``
    (zero where not touching); ``anchor`` ``(B, P, 3)``: the anchors after this
    evaluation (stick or slip).
    """

    force: torch.Tensor
    torque: torch.Tensor
    touching: torch.Tensor
    normal_force: torch.Tensor
    friction: torch.Tensor
    penetration: torch.Tensor
    anchor: torch.Tensor


# A scene's extra wrench (couplings such as the hose lock): (state, touching) -> (force, torque).
ExtraWrench = Callable[[ToolState, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]


def evaluate_contact(
    plates: PlateSet,
    contact: ContactParameters,
    state: ToolState,
    extra: ExtraWrench | None = None,
) -> Contact:
    """Penalty normal force and regularised Coulomb friction of every plate at ``state``."""
    position, velocity, _, angular_velocity, anchor = state
    normal = plates.normal
    gap, inside = plates.gap(position)
    penetration = -gap
    touching = inside & (penetration > 0) & (penetration < plates.thickness)
    lever = -plates.offset[:, None] * normal  # contact point relative to the tool, (P, 3)
    contact_velocity = velocity[:, None, :] + torch.linalg.cross(
        angular_velocity[:, None, :].expand(-1, len(plates), -1), lever.expand(position.shape[0], -1, -1), dim=-1
    )
    normal_speed = (contact_velocity * normal).sum(-1)
    fade = torch.clamp(penetration / contact.damping_depth, 0.0, 1.0)
    normal_force = torch.clamp(contact.stiffness * penetration - contact.damping * fade * normal_speed, min=0.0)
    normal_force = torch.where(touching, normal_force, torch.zeros_like(normal_force))

    contact_point = position[:, None, :] + lever
    stretch = contact_point - anchor
    stretch = stretch - (stretch * normal).sum(-1, keepdim=True) * normal
    tangential_velocity = contact_velocity - normal_speed[..., None] * normal
    trial = -contact.tangential_stiffness * stretch - contact.tangential_damping * tangential_velocity
    limit = plates.friction * normal_force
    magnitude = torch.linalg.vector_norm(trial, dim=-1)
    slipping = magnitude > limit
    scale = torch.where(slipping, limit / torch.where(slipping, magnitude, torch.ones_like(magnitude)), 1.0)
    friction = trial * scale[..., None]
    # On slip the spring is re-anchored along -friction, never stretched further than it
    # was (so re-anchoring cannot add spring energy) nor beyond the cone.
    stretch_length = torch.linalg.vector_norm(stretch, dim=-1)
    friction_length = torch.where(slipping, limit, magnitude)
    kept = torch.minimum(stretch_length, friction_length / contact.tangential_stiffness)
    direction = friction / torch.where(friction_length > 0, friction_length, torch.ones_like(friction_length))[..., None]
    slipped_anchor = contact_point + kept[..., None] * direction
    new_anchor = torch.where(slipping[..., None], slipped_anchor, anchor)
    new_anchor = torch.where(touching[..., None], new_anchor, contact_point)

    plate_force = normal_force[..., None] * normal + friction
    force = plate_force.sum(1)
    torque = torch.linalg.cross(lever.expand_as(plate_force), plate_force, dim=-1).sum(1)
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
        penetration=torch.where(touching, penetration, torch.zeros_like(penetration)),
        anchor=new_anchor,
    )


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
        anchor = position[:, None, :] - plates.offset[:, None] * plates.normal
        self.state = ToolState(
            position=position.clone(),
            velocity=torch.zeros_like(position),
            orientation=orientation.clone(),
            angular_velocity=torch.zeros_like(position),
            anchor=anchor,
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
        holding = rotation_vector_from_quaternion(
            quaternion_multiply(orientation, quaternion_conjugate(self.hold_orientation))
        )
        torque = command[:, 3:] + contact.torque - self._rotational_stiffness * holding
        angular_velocity = (angular_velocity + (dt / robot.inertia) * torque) / (
            1.0 + dt * robot.rotational_damping / robot.inertia
        )
        position = position + dt * velocity
        orientation = quaternion_multiply(quaternion_from_rotation_vector(angular_velocity * dt), orientation)
        orientation = orientation / torch.linalg.vector_norm(orientation, dim=-1, keepdim=True)
        self.state = ToolState(position, velocity, orientation, angular_velocity, contact.anchor)
        self.steps += 1
        self.time = self.steps * dt
        return contact
