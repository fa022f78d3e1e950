"""Unit quaternions <-> a continuous rotation-vector chart around a reference orientation.

The chart of an orientation ``q_t`` relative to a reference ``q_ref`` is the rotation
vector ``r_t = log(q_t * q_ref^{-1})`` in base-frame axes (radians), so that
``R_t = exp([r_t]) R_ref``. A rotation vector is only defined up to whole turns
about its own axis, ``r + 2 pi k r_hat``; along a trajectory the chart picks, sample
by sample, the representative closest to the previous one, so a rotation that
passes 180 degrees away from the reference stays continuous instead of jumping.
Quaternions are scalar last, ``(qx, qy, qz, qw)``; ``q`` and ``-q`` are the same
orientation and give the same chart.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

# Rotation angles below this (radians) have no usable axis of their own.
_AXIS_EPSILON = 1e-12
# Recorded quaternions carry sensor and rounding noise; beyond this the data are wrong
# (a zero, a swapped scalar convention, a corrupted column), not merely noisy.
QUATERNION_NORM_TOLERANCE = 1e-3

__all__ = [
    "QUATERNION_NORM_TOLERANCE",
    "as_orientation_reference",
    "chart_to_quaternions",
    "quaternions_to_chart",
]


def as_orientation_reference(value, name: str = "orientation_reference") -> np.ndarray:
    """``value`` as a normalised ``(4,)`` quaternion ``(qx, qy, qz, qw)``.

    Raises:
        ValueError: naming ``name``, unless ``value`` is 4 finite numbers whose norm
            is within ``QUATERNION_NORM_TOLERANCE`` of 1.
    """
    reference = np.asarray(value, dtype=np.float64)
    if reference.shape != (4,) or not np.all(np.isfinite(reference)):
        raise ValueError(f"{name} must be 4 finite numbers (qx, qy, qz, qw), got {value!r}")
    norm = np.linalg.norm(reference)
    if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
        raise ValueError(f"{name} has norm {norm:.6g}; expected a unit quaternion")
    return reference / norm


def quaternions_to_chart(quaternions: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Continuous rotation-vector chart of ``quaternions`` relative to ``reference``.

    Args:
        quaternions: ``(L, 4)`` orientations ``(qx, qy, qz, qw)``; normalised here.
        reference: ``(4,)`` reference orientation ``(qx, qy, qz, qw)``.

    Returns:
        ``(L, 3)`` rotation vectors ``r_t`` (radians, base frame) with
        ``R_t = exp([r_t]) R_ref``. The first row is the principal value (angle in
        ``[0, pi]``); every later row is the representative ``r + 2 pi k r_hat``
        nearest to the row before it.
    """
    quaternions = _quaternion_array(quaternions, "quaternions", ndim=2)
    reference_rotation = Rotation.from_quat(_quaternion_array(reference, "reference", ndim=1))
    principal = (Rotation.from_quat(quaternions) * reference_rotation.inv()).as_rotvec()
    return _unwrap_rotation_vectors(principal)


def chart_to_quaternions(chart: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Orientations ``(L, 4)`` (scalar last, ``qw >= 0``) of chart points ``(L, 3)``.

    The inverse of :func:`quaternions_to_chart` up to the sign of the quaternion:
    ``q_t = exp(r_t) * q_ref``.
    """
    chart = np.asarray(chart, dtype=np.float64)
    if chart.ndim != 2 or chart.shape[1] != 3:
        raise ValueError(f"chart must have shape (L, 3), got {chart.shape}")
    if not np.all(np.isfinite(chart)):
        raise ValueError("chart holds a non-finite value")
    reference_rotation = Rotation.from_quat(_quaternion_array(reference, "reference", ndim=1))
    return (Rotation.from_rotvec(chart) * reference_rotation).as_quat(canonical=True)


def _unwrap_rotation_vectors(principal: np.ndarray) -> np.ndarray:
    """Add whole turns ``2 pi k_t`` about each vector's axis to make ``(L, 3)`` continuous.

    With ``u_t`` the unit axis and ``theta_t`` the principal angle, the candidate
    ``u_t (theta_t + 2 pi k)`` closest to the previous unwrapped vector ``p`` has
    ``k = round((u_t . p - theta_t) / (2 pi))`` (the distance is quadratic in ``k``).
    Writing ``p = r_{t-1} + 2 pi k_{t-1} u_{t-1}`` turns that into a scalar recursion
    over precomputed dot products.
    """
    angle = np.linalg.norm(principal, axis=1)
    has_axis = angle > _AXIS_EPSILON
    axis = np.zeros_like(principal)
    axis[has_axis] = principal[has_axis] / angle[has_axis, None]
    # A (near-)identity rotation has no axis of its own: borrow the last defined one,
    # so that a chart that has wound up a whole turn keeps it.
    last_with_axis = np.maximum.accumulate(np.where(has_axis, np.arange(len(angle)), -1))
    axis = np.where((last_with_axis >= 0)[:, None], axis[np.maximum(last_with_axis, 0)], 0.0)
    axis_dot_previous_vector = np.einsum("ti,ti->t", axis[1:], principal[:-1])
    axis_dot_previous_axis = np.einsum("ti,ti->t", axis[1:], axis[:-1])
    two_pi = 2.0 * np.pi
    # The time recursion on plain floats (lists): several times faster than numpy scalars.
    turns = [0.0]
    for vector_dot, axis_dot, theta in zip(
        axis_dot_previous_vector.tolist(), axis_dot_previous_axis.tolist(), angle[1:].tolist()
    ):
        turns.append(float(round((vector_dot + two_pi * turns[-1] * axis_dot - theta) / two_pi)))
    return principal + (two_pi * np.array(turns))[:, None] * axis


def _quaternion_array(value, label: str, ndim: int) -> np.ndarray:
    """``value`` as float64 quaternion(s) with finite entries and non-zero norm."""
    array = np.asarray(value, dtype=np.float64)
    if array.ndim != ndim or array.shape[-1] != 4:
        expected = "(4,)" if ndim == 1 else "(L, 4)"
        raise ValueError(f"{label} must have shape {expected} (qx, qy, qz, qw), got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{label} holds a non-finite value")
    if np.any(np.linalg.norm(array, axis=-1) == 0.0):
        raise ValueError(f"{label} holds a zero quaternion, which is no orientation")
    return array
