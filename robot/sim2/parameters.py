"""The records the physics kernel reads: plain named tuples of floats and arrays.

Every record is a :class:`typing.NamedTuple`, so the compiled kernel
(:mod:`robot.sim2.physics`) takes it as it is. Units are SI throughout: metres,
seconds, newtons, radians. Vectors are in the base frame.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

# Normal-force laws (:func:`robot.sim2.physics.normal_force`).
KELVIN_VOIGT = 0
HUNT_CROSSLEY = 1

# Friction laws (:func:`robot.sim2.physics.friction_force`).
STRIBECK = 0
VISCOUS = 1
LUGRE = 2
FRICTION_LAWS = ("stribeck", "viscous", "lugre")


class Tool(NamedTuple):
    """The tool held by the robot in gravity compensation.

    Attributes:
        mass: effective translational mass in kg.
        damping: the robot's translational damping in N s/m.
        inertia: rotational inertia about the twist axis in kg m^2.
        rotational_damping: the robot's damping of the twist in N m s/rad.
    """

    mass: float
    damping: float
    inertia: float
    rotational_damping: float


class NormalLaw(NamedTuple):
    """Penalty contact along the surface normal, for penetration ``d`` and its rate ``d'``.

    Kelvin-Voigt: ``f = k d + c d'``; Hunt-Crossley: ``f = k d^p (1 + c d')``;
    both clipped at zero (a surface only pushes).

    Attributes:
        law: :data:`KELVIN_VOIGT` or :data:`HUNT_CROSSLEY`.
        stiffness: ``k`` in N/m (Kelvin-Voigt) or N/m^p (Hunt-Crossley).
        damping: ``c`` in N s/m (Kelvin-Voigt) or s/m (Hunt-Crossley).
        exponent: ``p`` (Hunt-Crossley only).
    """

    law: int
    stiffness: float
    damping: float
    exponent: float


class FrictionLaw(NamedTuple):
    """Tangential friction of one scene (see :func:`robot.sim2.physics.friction_force`).

    Attributes:
        law: :data:`STRIBECK`, :data:`VISCOUS` or :data:`LUGRE`.
        static: static (breakaway) coefficient ``mu_s``.
        kinetic: Coulomb (sliding) coefficient ``mu_k``.
        stribeck_speed: speed ``v_s`` in m/s over which ``mu`` drops from ``mu_s`` to ``mu_k``.
        viscous: viscous coefficient in N s/m (the ``sigma_2`` of LuGre).
        bristle_stiffness: LuGre ``sigma_0`` in 1/m (force per normal force per metre of bristle).
        bristle_damping: LuGre ``sigma_1`` in s/m.
    """

    law: int
    static: float
    kinetic: float
    stribeck_speed: float
    viscous: float
    bristle_stiffness: float
    bristle_damping: float


class Geometry(NamedTuple):
    """The surfaces of a scene and the tool's shape against them.

    ``P`` bounded planes and ``S`` segments of an axisymmetric profile (a funnel).
    A plane acts on the tool centre ``x`` when its height ``(x - origin) . normal``
    is below ``offset`` (the tool's extent along ``-normal``), by less than
    ``thickness``, and ``x`` projects inside ``bounds``. A profile segment is a
    line from ``(rho0, z0)`` to ``(rho1, z1)`` in the half-plane of (distance from
    the axis, height along it); the tool (a sphere of ``tool_radius``) touches it
    when its centre is closer than that radius on the segment's free side.

    Attributes:
        plane_origin, plane_normal, plane_u, plane_v: ``(P, 3)`` a point, the unit
            normal towards the free side and two unit in-plane axes.
        plane_bounds: ``(P, 4)`` ``u_low, u_high, v_low, v_high`` of the tool centre.
        plane_offset: ``(P,)`` the tool's support distance, m.
        axis_origin: ``(3,)`` the profile's origin (the funnel floor's centre).
        axis: ``(3,)`` unit axis of the profile.
        profile: ``(S, 4)`` segments ``rho0, z0, rho1, z1``.
        profile_normal: ``(S, 2)`` unit normals ``(rho, z)`` towards the free side.
        profile_clamped: ``(S,)`` whether the segment's end points count (a convex
            rim); otherwise only points that project inside the segment do.
        tool_radius: the sphere's radius against the profile, m.
        friction_scale: ``(P + S,)`` each surface's factor on the scene's friction.
        thickness: depth below a surface beyond which it stops acting, m.
    """

    plane_origin: np.ndarray
    plane_normal: np.ndarray
    plane_u: np.ndarray
    plane_v: np.ndarray
    plane_bounds: np.ndarray
    plane_offset: np.ndarray
    axis_origin: np.ndarray
    axis: np.ndarray
    profile: np.ndarray
    profile_normal: np.ndarray
    profile_clamped: np.ndarray
    tool_radius: float
    friction_scale: np.ndarray
    thickness: float


class Coupler(NamedTuple):
    """The bayonet of the funnel coupler: lugs, ramp, detent and stop about the profile's axis.

    Angles are the tool's twist ``direction * theta`` from the start. The lugs
    engage when the tool is seated (its centre inside the lugs' radius, above the
    floor and within ``seat_tolerance`` of resting on it) and turned past ``free_play``. Engaged, the ramp pulls the tool
    onto its seat with ``pull_gain * (angle - free_play) + preload`` newtons, which
    costs a torque ``pull * lead``; the lugs rub with the scene's friction law
    (times ``friction_scale``) at ``lug_radius`` under that pull; a detent adds the
    torque ``-detent_torque * u * exp((1 - u^2) / 2)``, ``u = (angle -
    detent_angle) / detent_width`` (a bump of peak ``detent_torque``); beyond
    ``stop_angle`` a stiff stop pushes back.

    Attributes:
        enabled: 1 for the coupler scene, 0 elsewhere (the twist then only follows the hand).
    """

    enabled: int
    direction: float
    free_play: float
    seat_tolerance: float
    pull_gain: float
    preload: float
    lead: float
    lug_radius: float
    friction_scale: float
    detent_angle: float
    detent_width: float
    detent_torque: float
    stop_angle: float
    stop_stiffness: float
    stop_damping: float


class Hand(NamedTuple):
    """The person's hand: a spring-damper from the tool to the moving target.

    Attributes:
        stiffness: N/m. damping: N s/m.
        rotational_stiffness: N m/rad about the twist axis. rotational_damping: N m s/rad.
    """

    stiffness: float
    damping: float
    rotational_stiffness: float
    rotational_damping: float


class Plan(NamedTuple):
    """The hand's planned path: ``G`` segments, each a minimum-jerk move from where
    the target is when the segment begins to ``goal`` (and ``twist``) over ``duration``.

    A segment ends ``delay`` seconds after the tool first touches a surface in its
    ``trigger`` bit mask (the person's reaction), or ``timeout`` seconds after it
    began, whichever comes first; the last segment never ends. A move that has
    arrived before its segment ends keeps going the same way at ``creep`` m/s
    (the person pushes on until the tool gets there, and through the reaction
    delay after it: the target never jumps). Bits ``0 .. P+S-1``
    are the surfaces of :class:`Geometry`, bit ``P+S`` the engaged lugs and bit
    ``P+S+1`` the coupler's stop.

    Attributes:
        start: ``(3,)`` the tool's (and the target's) position at time 0, at rest.
        goal: ``(G, 3)``. twist: ``(G,)`` radians. duration, timeout, delay: ``(G,)`` s.
        trigger: ``(G,)`` int64 bit masks (0: the segment ends on its timeout).
        creep: ``(G,)`` m/s.
    """

    start: np.ndarray
    goal: np.ndarray
    twist: np.ndarray
    duration: np.ndarray
    timeout: np.ndarray
    trigger: np.ndarray
    delay: np.ndarray
    creep: np.ndarray


class Tremor(NamedTuple):
    """The hand's tremor: per axis (force x, y, z and the twist's torque) a sum of sinusoids.

    Attributes:
        frequency: ``(4, W)`` Hz. phase: ``(4, W)`` rad at time 0.
        amplitude: ``(4,)`` each sinusoid's amplitude on that axis, N (N m for the twist).
    """

    frequency: np.ndarray
    phase: np.ndarray
    amplitude: np.ndarray


class Recording(NamedTuple):
    """Exact readings at the recorded physics steps (``L`` of them).

    Attributes:
        position: ``(L, 3)`` tool centre, m.
        twist: ``(L,)`` tool twist about the coupler axis, rad (0 where there is none).
        wrench: ``(L, 6)`` the environment's force and torque on the tool (about its centre).
        flags: ``(L, P+S+2)`` debounced contact of every surface, the lugs and the stop.
        penetration: ``(L, P+S)`` penetration of every surface, m (0 where it does not act).
    """

    position: np.ndarray
    twist: np.ndarray
    wrench: np.ndarray
    flags: np.ndarray
    penetration: np.ndarray
