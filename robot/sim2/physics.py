"""The second simulator's physics: a hand-guided tool against penalty surfaces, compiled.

Written from first principles, independently of :mod:`robot.sim.physics`. The
tool is a point mass ``m`` (the robot in gravity compensation, with its own
damping ``D``) with one rotational degree of freedom, the twist ``theta`` about
the scene's axis (inertia ``I``, damping ``D_r``). The person's hand pulls it
towards a moving target with a spring-damper,

    m v' = K_h (x*(t) + w(t) - x) + D_h (v*(t) - v) + n(t) - D v + F_contact,
    I omega' = K_r (theta*(t) - theta) + D_r,h (omega*(t) - omega) + n_z(t) - D_r omega + T_contact,

where ``x*``, ``theta*`` follow the :class:`~robot.sim2.parameters.Plan`, ``w`` is
the hand's slow wander and ``n`` its tremor. The plan is closed-loop: a segment
ends a reaction delay after the tool first touches the surface it was aiming
for, as a person who feels the contact and then moves on.

Contact: every surface (bounded planes, the segments of an axisymmetric funnel
profile) pushes along its normal with a penalty law
(:func:`normal_force`), evaluated at the state before the step,
and rubs with the scene's friction law (:func:`friction_force`),
solved implicitly in the new velocity contact by contact (one Gauss-Seidel sweep).
Friction acts on the translation only: a sphere spinning on a point contact
does not slide there, and the twist meets resistance at the coupler's lugs
(:class:`~robot.sim2.parameters.Coupler`). The wrench is what the environment
exerts on the tool, with the torque about the tool centre: ``lever x force``
for each contact point, plus the coupler's torque about its axis.

Integration: semi-implicit Euler at a fixed step ``dt`` (the robot's damping and
friction implicit, the penalty forces explicit): ``v+ = (v + dt F / m) / (1 + dt
D / m)`` plus the friction's change, then ``x+ = x + dt v+``. Contact flags are
debounced: a surface counts as touched until it has been free for ``debounce``
seconds (50 ms), so an impact's bounces are not phases of their own.

Friction is solved at the velocity level, implicitly in the tool's velocity, so
that the step stays stable for the stiff laws: a law gets the tangential
velocity the contact point would have after the step without this contact's
friction, and a friction force ``f`` changes it by ``beta * f`` (``beta = dt /
(m + dt D)`` for the translation):

* Coulomb with a Stribeck drop (``STRIBECK``): the contact sticks while the force
  that stops the sliding within the step, ``-velocity / beta``, is at most ``mu_s
  N``; otherwise it slides against ``mu(v) N`` with ``mu(v) = mu_k + (mu_s - mu_k)
  exp(-(v / v_s)^2)``.
* Viscous plus Coulomb (``VISCOUS``): the same with ``mu_s = mu_k`` and a viscous
  force ``c v`` proportional to the sliding speed after the step.
* LuGre (``LUGRE``): a bristle deflection ``z`` with ``z' = v - sigma_0 |v| z / g(v)``,
  ``g`` the Stribeck curve, and ``f = -N (sigma_0 z + sigma_1 z') - sigma_2 v``.
  ``z`` is advanced exactly for the velocity after the step (a fixed-point
  iteration finds it: it contracts by about ``(omega dt)^2``, ``omega^2 = N
  sigma_0 / m`` the bristles' stiffness over the mass, below 0.25 for the drawn
  ranges); the damping ``N sigma_1 + sigma_2`` acts implicitly.
  Sticking is the bristles' elastic pre-sliding.

Vectors inside the kernel are 3-tuples, so that nothing is allocated per step.
The contact laws live in this module with the kernel because numba's on-disk
cache of a compiled function does not notice a change in a callee of another module.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from inference.kernels import _CACHE
from robot.sim2.parameters import (
    KELVIN_VOIGT,
    LUGRE,
    VISCOUS,
    Coupler,
    FrictionLaw,
    Geometry,
    Hand,
    NormalLaw,
    Plan,
    Recording,
    Tool,
    Tremor,
)

__all__ = ["friction_force", "normal_force", "simulate"]

Vector = tuple[float, float, float]

# Speed (m/s) below which a contact counts as not sliding (avoids 0 / 0).
_TINY_SPEED = 1e-12
# Fixed-point iterations of the LuGre step.
_LUGRE_ITERATIONS = 3


@numba.njit(cache=_CACHE)
def normal_force(law: int, stiffness: float, damping: float, exponent: float, depth: float, rate: float) -> float:
    """Normal force (N, >= 0) at penetration ``depth`` (m) growing at ``rate`` (m/s)."""
    if law == KELVIN_VOIGT:
        force = stiffness * depth + damping * rate
    else:
        force = stiffness * depth**exponent * (1.0 + damping * rate)
    return max(force, 0.0)


@numba.njit(cache=_CACHE)
def stribeck(law: FrictionLaw, scale: float, speed: float) -> float:
    """The friction coefficient at sliding ``speed`` (m/s), times the surface's ``scale``."""
    drop = (law.static - law.kinetic) * math.exp(-((speed / law.stribeck_speed) ** 2))
    return scale * (law.kinetic + drop)


@numba.njit(cache=_CACHE)
def friction_force(
    law: FrictionLaw, scale: float, normal: float, velocity: Vector, beta: float, bristles: np.ndarray, row: int, dt: float
) -> Vector:
    """Friction force of one contact (see the module docstring).

    Args:
        law: the scene's friction law.
        scale: the surface's factor on the coefficients.
        normal: normal force, N.
        velocity: tangential velocity after the step without this friction, m/s.
        beta: velocity change per newton of friction over the step, s/kg.
        bristles: ``(C, 3)`` LuGre deflections; row ``row`` is this contact's, updated
            in place (unused by the other laws).
        dt: the step, s.
    """
    vx, vy, vz = velocity
    speed = math.sqrt(vx * vx + vy * vy + vz * vz)
    if law.law == LUGRE:
        return _lugre(law, scale, normal, velocity, speed, beta, bristles, row, dt)
    if law.law == VISCOUS:
        static = coefficient = scale * law.kinetic
    else:
        static, coefficient = scale * law.static, stribeck(law, scale, speed)
    if speed / beta <= static * normal or speed < _TINY_SPEED:
        return (-vx / beta, -vy / beta, -vz / beta)
    after = (speed - beta * coefficient * normal) / (1.0 + beta * law.viscous)
    magnitude = (coefficient * normal + law.viscous * after) / speed
    return (-magnitude * vx, -magnitude * vy, -magnitude * vz)


@numba.njit(cache=_CACHE)
def _lugre(
    law: FrictionLaw, scale: float, normal: float, velocity: Vector, speed: float, beta: float,
    bristles: np.ndarray, row: int, dt: float,
) -> Vector:
    """LuGre bristle friction (see the module docstring).

    The bristles advance at the velocity after the step, found by a fixed-point
    iteration (see the module docstring).
    """
    sigma0, sigma1 = law.bristle_stiffness, law.bristle_damping
    damping = normal * sigma1 + law.viscous
    z = (bristles[row, 0], bristles[row, 1], bristles[row, 2])
    after, moving = velocity, speed
    bent, force = z, (0.0, 0.0, 0.0)
    for _ in range(_LUGRE_ITERATIONS):
        decay, steady = 1.0, 0.0
        if moving > _TINY_SPEED:
            curve = stribeck(law, scale, moving)
            decay = math.exp(-sigma0 * moving / curve * dt)
            steady = curve / (sigma0 * moving)
        bent = (_advance(z[0], after[0], steady, decay), _advance(z[1], after[1], steady, decay),
                _advance(z[2], after[2], steady, decay))
        force = (
            _bristle(z[0], bent[0], after[0], velocity[0], normal, sigma0, sigma1, damping, beta, dt),
            _bristle(z[1], bent[1], after[1], velocity[1], normal, sigma0, sigma1, damping, beta, dt),
            _bristle(z[2], bent[2], after[2], velocity[2], normal, sigma0, sigma1, damping, beta, dt),
        )
        after = (velocity[0] + beta * force[0], velocity[1] + beta * force[1], velocity[2] + beta * force[2])
        moving = math.sqrt(after[0] ** 2 + after[1] ** 2 + after[2] ** 2)
    bristles[row, 0], bristles[row, 1], bristles[row, 2] = bent
    return force


@numba.njit(cache=_CACHE)
def _advance(deflection: float, velocity: float, steady: float, decay: float) -> float:
    """A bristle deflection component after the step at a constant ``velocity`` (exact)."""
    return steady * velocity + (deflection - steady * velocity) * decay


@numba.njit(cache=_CACHE)
def _bristle(deflection, bent, after, before, normal, sigma0, sigma1, damping, beta, dt) -> float:
    """One component of the LuGre force for the bristle ``deflection -> bent`` over the step at the
    velocity ``after`` it, the damping implicit in that velocity (``before``: the velocity without this friction)."""
    relaxing = after - (bent - deflection) / dt  # sigma_0 |v| z / g(v): the part of z' that is not v
    return (-normal * (sigma0 * bent - sigma1 * relaxing) - damping * before) / (1.0 + beta * damping)


def simulate(
    tool: Tool,
    normal: NormalLaw,
    friction: FrictionLaw,
    geometry: Geometry,
    coupler: Coupler,
    hand: Hand,
    plan: Plan,
    wander: np.ndarray,
    tremor: Tremor,
    dt: float,
    record: np.ndarray,
    debounce: float = 0.05,
) -> Recording:
    """Integrate one demonstration from rest at ``plan.start`` and record it.

    Args:
        tool, normal, friction, geometry, coupler, hand, plan, tremor: the records
            of :mod:`robot.sim2.parameters`.
        wander: ``(N, 3)`` offset of the hand's target at every physics step, m.
        dt: the physics step, s.
        record: ``(L,)`` increasing physics steps to record, the last below ``N``.
        debounce: how long a contact flag outlasts the contact, s.
    """
    record = np.ascontiguousarray(record, dtype=np.int64)
    if record.ndim != 1 or record.size == 0 or np.any(np.diff(record) <= 0) or record[0] < 0:
        raise ValueError("record must hold increasing non-negative physics steps")
    surfaces = geometry.plane_origin.shape[0] + geometry.profile.shape[0]
    if geometry.friction_scale.shape != (surfaces,):
        raise ValueError(f"geometry.friction_scale must have one entry per surface ({surfaces}), "
                         f"got shape {geometry.friction_scale.shape}")
    if plan.goal.shape[0] < 1 or any(np.shape(part)[0] != plan.goal.shape[0] for part in plan[2:]):
        raise ValueError("plan: every per-segment array needs one entry per segment")
    if wander.shape != (int(record[-1]) + 1, 3):
        raise ValueError(f"wander must have shape ({record[-1] + 1}, 3), got {wander.shape}")
    return Recording(*_integrate(tool, normal, friction, geometry, coupler, hand, plan, np.ascontiguousarray(wander),
                                 tremor, float(dt), record, float(debounce)))


@numba.njit(cache=_CACHE)
def _row(array: np.ndarray, index: int):
    return (array[index, 0], array[index, 1], array[index, 2])


@numba.njit(cache=_CACHE)
def _add(a, b):
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


@numba.njit(cache=_CACHE)
def _sub(a, b):
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


@numba.njit(cache=_CACHE)
def _mul(a, scale: float):
    return (a[0] * scale, a[1] * scale, a[2] * scale)


@numba.njit(cache=_CACHE)
def _dot(a, b) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@numba.njit(cache=_CACHE)
def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


@numba.njit(cache=_CACHE)
def _plane_contacts(geometry, law, x, v, normals, push, depth, touching) -> None:
    """Penetration, normal and normal force of every plane at ``x``, ``v`` (in place)."""
    for i in range(geometry.plane_origin.shape[0]):
        n = _row(geometry.plane_normal, i)
        relative = _sub(x, _row(geometry.plane_origin, i))
        penetration = geometry.plane_offset[i] - _dot(relative, n)
        u = _dot(relative, _row(geometry.plane_u, i))
        w = _dot(relative, _row(geometry.plane_v, i))
        bounds = geometry.plane_bounds[i]
        inside = bounds[0] <= u <= bounds[1] and bounds[2] <= w <= bounds[3]
        touching[i] = inside and 0.0 < penetration < geometry.thickness
        depth[i] = penetration if touching[i] else 0.0
        normals[i, 0], normals[i, 1], normals[i, 2] = n
        push[i] = 0.0
        if touching[i]:
            push[i] = normal_force(law.law, law.stiffness, law.damping, law.exponent, penetration, -_dot(v, n))


@numba.njit(cache=_CACHE)
def _profile_contacts(geometry, law, x, v, normals, push, depth, touching, fallback) -> float:
    """The same for the profile's segments (after the planes); returns the centre's height along the axis
    and its distance from the axis."""
    first = geometry.plane_origin.shape[0]
    axis = (geometry.axis[0], geometry.axis[1], geometry.axis[2])
    relative = _sub(x, (geometry.axis_origin[0], geometry.axis_origin[1], geometry.axis_origin[2]))
    height = _dot(relative, axis)
    radial = _sub(relative, _mul(axis, height))
    rho = math.sqrt(_dot(radial, radial))
    outward = _mul(radial, 1.0 / rho) if rho > 1e-12 else fallback
    radius = geometry.tool_radius
    for j in range(geometry.profile.shape[0]):
        i = first + j
        touching[i] = False
        depth[i] = 0.0
        push[i] = 0.0
        rho0, z0, rho1, z1 = geometry.profile[j, 0], geometry.profile[j, 1], geometry.profile[j, 2], geometry.profile[j, 3]
        d_rho, d_z = rho1 - rho0, z1 - z0
        s = ((rho - rho0) * d_rho + (height - z0) * d_z) / (d_rho * d_rho + d_z * d_z)
        if s < 0.0 or s > 1.0:
            if not geometry.profile_clamped[j]:
                continue
            s = min(max(s, 0.0), 1.0)
        w_rho = rho - (rho0 + s * d_rho)
        w_z = height - (z0 + s * d_z)
        distance = math.sqrt(w_rho * w_rho + w_z * w_z)
        free_side = w_rho * geometry.profile_normal[j, 0] + w_z * geometry.profile_normal[j, 1] > 0.0
        penetration = radius - distance
        if distance > 0.0 and free_side and 0.0 < penetration < geometry.thickness:
            n = _add(_mul(outward, w_rho / distance), _mul(axis, w_z / distance))
            touching[i] = True
            depth[i] = penetration
            normals[i, 0], normals[i, 1], normals[i, 2] = n
            push[i] = normal_force(law.law, law.stiffness, law.damping, law.exponent, penetration, -_dot(v, n))
    return height, rho


@numba.njit(cache=_CACHE)
def _coupler_torque(coupler, angle: float, rate: float):
    """The lugs' pull (N), torque (N m, in the twist's direction, friction excluded) and whether the stop acts."""
    pull = coupler.pull_gain * (angle - coupler.free_play) + coupler.preload
    torque = -pull * coupler.lead
    u = (angle - coupler.detent_angle) / coupler.detent_width
    torque -= coupler.detent_torque * u * math.exp(0.5 * (1.0 - u * u))
    stopped = angle > coupler.stop_angle
    if stopped:
        torque += min(-coupler.stop_stiffness * (angle - coupler.stop_angle) - coupler.stop_damping * rate, 0.0)
    return pull, torque, stopped


@numba.njit(cache=_CACHE)
def _perpendicular(axis):
    """A unit vector perpendicular to ``axis`` (the outward direction on the axis itself)."""
    other = (1.0, 0.0, 0.0) if abs(axis[0]) < 0.9 else (0.0, 1.0, 0.0)
    perpendicular = _cross(axis, other)
    return _mul(perpendicular, 1.0 / math.sqrt(_dot(perpendicular, perpendicular)))


@numba.njit(cache=_CACHE)
def _integrate(tool, law, friction, geometry, coupler, hand, plan, wander, tremor, dt, record, debounce):
    planes = geometry.plane_origin.shape[0]
    surfaces = planes + geometry.profile.shape[0]
    lug_bit, stop_bit = surfaces, surfaces + 1
    samples = record.shape[0]
    position_out = np.zeros((samples, 3))
    twist_out = np.zeros(samples)
    wrench_out = np.zeros((samples, 6))
    flags_out = np.zeros((samples, surfaces + 2), dtype=np.bool_)
    depth_out = np.zeros((samples, surfaces))

    normals = np.zeros((surfaces, 3))
    push = np.zeros(surfaces)
    depth = np.zeros(surfaces)
    touching = np.zeros(surfaces, dtype=np.bool_)
    bristles = np.zeros((surfaces, 3))
    lug_bristle = np.zeros((1, 3))
    last_touch = np.full(surfaces + 2, -np.inf)
    axis = (geometry.axis[0], geometry.axis[1], geometry.axis[2])
    fallback = _perpendicular(axis)
    # The tremor's sinusoids as phasors, turned by one step's angle each step.
    sine, cosine = np.sin(tremor.phase), np.cos(tremor.phase)
    turn_sine, turn_cosine = np.sin(2.0 * math.pi * tremor.frequency * dt), np.cos(2.0 * math.pi * tremor.frequency * dt)
    shake = np.zeros(4)

    x = (plan.start[0], plan.start[1], plan.start[2])
    v = (0.0, 0.0, 0.0)
    theta = 0.0
    omega = 0.0
    segment = 0
    began = 0.0
    fires = np.inf
    origin = x
    origin_twist = 0.0
    last_segment = plan.goal.shape[0] - 1
    beta = dt / (tool.mass + dt * tool.damping)
    rotational_beta = dt / (tool.inertia + dt * tool.rotational_damping)
    lugre = friction.law == LUGRE
    sample = 0
    for step in range(record[-1] + 1):
        t = step * dt
        _plane_contacts(geometry, law, x, v, normals, push, depth, touching)
        height, rho = _profile_contacts(geometry, law, x, v, normals, push, depth, touching, fallback)

        engaged = False
        stopped = False
        pull = 0.0
        coupler_torque = 0.0
        if coupler.enabled == 1:
            angle = coupler.direction * theta
            seated = 0.0 < height <= geometry.tool_radius + coupler.seat_tolerance and rho < coupler.lug_radius
            engaged = seated and angle >= coupler.free_play
            if engaged:
                pull, coupler_torque, stopped = _coupler_torque(coupler, angle, coupler.direction * omega)

        contact_mask = 0
        for i in range(surfaces):
            if touching[i]:
                contact_mask |= 1 << i
        if engaged:
            contact_mask |= 1 << lug_bit
        if stopped:
            contact_mask |= 1 << stop_bit

        # The hand's target, then the person's reaction to what the tool touches.
        elapsed = t - began
        duration = plan.duration[segment]
        tau = min(max(elapsed / duration, 0.0), 1.0)
        shape = tau * tau * tau * (10.0 - 15.0 * tau + 6.0 * tau * tau)
        speed = 30.0 * tau * tau * (1.0 - tau) * (1.0 - tau) / duration
        span = _sub(_row(plan.goal, segment), origin)
        target = _add(origin, _mul(span, shape))
        target_velocity = _mul(span, speed)
        twist_target = origin_twist + shape * (plan.twist[segment] - origin_twist)
        twist_rate = speed * (plan.twist[segment] - origin_twist)
        if elapsed > duration and plan.creep[segment] > 0.0:
            heading = _mul(span, plan.creep[segment] / max(math.sqrt(_dot(span, span)), 1e-12))
            target = _add(target, _mul(heading, elapsed - duration))
            target_velocity = heading
        if segment < last_segment:
            if fires == np.inf and (plan.trigger[segment] & contact_mask) != 0:
                fires = t + plan.delay[segment]
            if t >= fires or elapsed >= plan.timeout[segment]:
                origin = target
                origin_twist = twist_target
                target_velocity = (0.0, 0.0, 0.0)
                twist_rate = 0.0
                segment += 1
                began = t
                fires = np.inf

        for a in range(4):
            shake[a] = 0.0
            for k in range(sine.shape[1]):
                shake[a] += tremor.amplitude[a] * sine[a, k]
                sine[a, k], cosine[a, k] = (sine[a, k] * turn_cosine[a, k] + cosine[a, k] * turn_sine[a, k],
                                            cosine[a, k] * turn_cosine[a, k] - sine[a, k] * turn_sine[a, k])
        pulled = _add(target, _row(wander, step))
        hand_force = _add(_add(_mul(_sub(pulled, x), hand.stiffness), _mul(_sub(target_velocity, v), hand.damping)),
                          (shake[0], shake[1], shake[2]))
        force = (0.0, 0.0, 0.0)
        for i in range(surfaces):
            if touching[i]:
                force = _add(force, _mul(_row(normals, i), push[i]))
        if engaged:
            force = _sub(force, _mul(axis, pull))
        v_new = _mul(_add(v, _mul(_add(hand_force, force), dt / tool.mass)), 1.0 / (1.0 + dt * tool.damping / tool.mass))
        torque = (0.0, 0.0, 0.0)
        for i in range(surfaces):
            if not touching[i]:
                bristles[i, 0], bristles[i, 1], bristles[i, 2] = 0.0, 0.0, 0.0
                continue
            n = _row(normals, i)
            if lugre:
                bent = _row(bristles, i)
                bristles[i, 0], bristles[i, 1], bristles[i, 2] = _sub(bent, _mul(n, _dot(bent, n)))
            tangential = _sub(v_new, _mul(n, _dot(v_new, n)))
            rub = friction_force(friction, geometry.friction_scale[i], push[i], tangential, beta, bristles, i, dt)
            v_new = _add(v_new, _mul(rub, beta))
            force = _add(force, rub)
            lever = _mul(n, -(geometry.plane_offset[i] if i < planes else geometry.tool_radius))
            torque = _add(torque, _cross(lever, _add(_mul(n, push[i]), rub)))

        hand_torque = (hand.rotational_stiffness * (twist_target - theta)
                       + hand.rotational_damping * (twist_rate - omega) + shake[3])
        omega_new = (omega + (dt / tool.inertia) * (hand_torque + coupler.direction * coupler_torque)) / (
            1.0 + dt * tool.rotational_damping / tool.inertia)
        if engaged:
            lug_speed = (coupler.direction * omega_new * coupler.lug_radius, 0.0, 0.0)
            lug_beta = rotational_beta * coupler.lug_radius * coupler.lug_radius
            rub = friction_force(friction, coupler.friction_scale, pull, lug_speed, lug_beta, lug_bristle, 0, dt)
            coupler_torque += coupler.lug_radius * rub[0]
            omega_new += rotational_beta * coupler.direction * coupler.lug_radius * rub[0]
        else:
            lug_bristle[0, 0], lug_bristle[0, 1], lug_bristle[0, 2] = 0.0, 0.0, 0.0
        torque = _add(torque, _mul(axis, coupler.direction * coupler_torque))

        for bit in range(surfaces + 2):
            if (contact_mask >> bit) & 1:
                last_touch[bit] = t
        if sample < samples and step == record[sample]:
            position_out[sample, 0], position_out[sample, 1], position_out[sample, 2] = x
            twist_out[sample] = theta
            wrench_out[sample, 0], wrench_out[sample, 1], wrench_out[sample, 2] = force
            wrench_out[sample, 3], wrench_out[sample, 4], wrench_out[sample, 5] = torque
            for bit in range(surfaces + 2):
                flags_out[sample, bit] = t - last_touch[bit] <= debounce
            depth_out[sample] = depth
            sample += 1

        x = _add(x, _mul(v_new, dt))
        v = v_new
        theta += dt * omega_new
        omega = omega_new
    return position_out, twist_out, wrench_out, flags_out, depth_out
