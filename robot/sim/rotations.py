"""Batched unit-quaternion helpers for the simulator, scalar last ``(qx, qy, qz, qw)``.

Conventions match :mod:`phasemodels.orientation`: angular velocities and rotation
vectors are in base-frame axes, and integrating ``omega`` over ``dt`` maps
``q -> exp(omega dt) * q`` (left multiplication).
"""

from __future__ import annotations

import torch

# Below this angle (radians) the series expansions replace sin(a)/a.
_SMALL_ANGLE = 1e-6


def quaternion_multiply(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product ``a * b`` of ``(..., 4)`` quaternions (scalar last)."""
    a_vector, a_scalar = a[..., :3], a[..., 3:]
    b_vector, b_scalar = b[..., :3], b[..., 3:]
    vector = a_scalar * b_vector + b_scalar * a_vector + torch.linalg.cross(a_vector, b_vector, dim=-1)
    scalar = a_scalar * b_scalar - (a_vector * b_vector).sum(-1, keepdim=True)
    return torch.cat((vector, scalar), dim=-1)


def quaternion_conjugate(q: torch.Tensor) -> torch.Tensor:
    """Inverse of ``(..., 4)`` unit quaternions."""
    return torch.cat((-q[..., :3], q[..., 3:]), dim=-1)


def quaternion_from_rotation_vector(rotation: torch.Tensor) -> torch.Tensor:
    """``exp`` of ``(..., 3)`` rotation vectors (radians) as ``(..., 4)`` unit quaternions."""
    angle = torch.linalg.vector_norm(rotation, dim=-1, keepdim=True)
    half = 0.5 * angle
    small = angle < _SMALL_ANGLE
    safe = torch.where(small, torch.ones_like(angle), angle)
    # sin(a/2)/a, with its Taylor series 1/2 - a^2/48 near zero.
    scale = torch.where(small, 0.5 - angle * angle / 48.0, torch.sin(half) / safe)
    return torch.cat((rotation * scale, torch.cos(half)), dim=-1)


def rotation_vector_from_quaternion(q: torch.Tensor) -> torch.Tensor:
    """Principal ``log`` (angle in ``[0, pi]``) of ``(..., 4)`` unit quaternions, ``(..., 3)``."""
    q = torch.where(q[..., 3:] < 0, -q, q)
    vector = q[..., :3]
    sine = torch.linalg.vector_norm(vector, dim=-1, keepdim=True)
    angle = 2.0 * torch.atan2(sine, q[..., 3:])
    small = sine < _SMALL_ANGLE
    safe = torch.where(small, torch.ones_like(sine), sine)
    scale = torch.where(small, 2.0 / q[..., 3:], angle / safe)
    return vector * scale


def twist_angle_z(q: torch.Tensor) -> torch.Tensor:
    """Signed rotation about base ``z`` of ``(..., 4)`` quaternions (swing-twist), radians in ``[-pi, pi]``."""
    q = torch.where(q[..., 3:] < 0, -q, q)
    return 2.0 * torch.atan2(q[..., 2], q[..., 3])
