"""Mirror symmetry of a chamfer: make the two sides of a symmetric task look the same.

With ``mirror="x"`` every step is reflected about the plane through the goal that
is normal to the x axis, onto the side where ``x < goal_x``: positions and forces
flip their x component, rotation vectors and torques (pseudo-vectors) flip their
other two components. The reflection of step t depends only on ``s_t`` and is
orthogonal, so densities in the mirrored coordinates are exact densities of the
original data (the Jacobian is 1), and sliding down the left and the right plate
of a valley becomes the same dynamics.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor

AXES = ("x", "y", "z")
_VECTOR_PREFIX = {"": "position", "f": "force"}
_PSEUDO_PREFIX = {"r": "rotation", "t": "torque"}


def flip_mask(names: Sequence[str], axis: str) -> Tensor:
    """``(d,)`` bool: which of the named components change sign under the reflection."""
    if axis not in AXES:
        raise ValueError(f"mirror axis must be one of {AXES}, not {axis!r}")
    flips = []
    for name in names:
        prefix, letter = name[:-1], name[-1:]
        if letter not in AXES or (prefix not in _VECTOR_PREFIX and prefix not in _PSEUDO_PREFIX):
            raise ValueError(f"cannot mirror column {name!r}: mirroring needs x/y/z, rx/ry/rz, fx/fy/fz, tx/ty/tz columns")
        flips.append((letter == axis) if prefix in _VECTOR_PREFIX else (letter != axis))
    return torch.tensor(flips, dtype=torch.bool)
