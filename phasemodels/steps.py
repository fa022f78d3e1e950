"""From samples to the steps the model's densities are written on: lags and the mirror, in one place.

Step t goes from sample t to sample t + 1: its regressors are s_t and the wrench
w_t, its outcome the increment s_{t+1} - s_t, and with dynamics of order p the
p - 1 increments before it (zero before a demonstration's first sample: the tool
taken at rest). With a mirror (:mod:`phasemodels.symmetry`) every vector of step t
is reflected about the plane through the goal by the side s_t lies on; the
reflection is orthogonal and its own inverse, so sampling maps a drawn increment
back with the same factors.

Fitting, the torch filter and sampling go through :meth:`StepTransform.steps` and
:meth:`StepTransform.restore`; the numpy fast filter takes :meth:`StepTransform.factors`,
written with array operators only, so that one formula serves torch tensors and
numpy arrays alike.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import Tensor


class Steps(NamedTuple):
    """Per-step tensors of ``N`` chains of ``L`` samples (``L - 1`` steps), mirrored if the model mirrors.

    Attributes:
        state: ``(N, L - 1, m)`` s_t.
        wrench: ``(N, L - 1, w)`` w_t.
        increment: ``(N, L - 1, m)`` s_{t+1} - s_t.
        lags: ``(N, L - 1, (p - 1) m)`` the increments before step t, the latest first.
    """

    state: Tensor
    wrench: Tensor
    increment: Tensor
    lags: Tensor


@dataclass(frozen=True)
class StepTransform:
    """The lags of dynamics of order ``lag_count + 1`` and the optional mirror of every step.

    Attributes:
        lag_count: p - 1, the increments before a step that its density depends on.
        mirror_axis: index of the mirror axis in the state, or None without a mirror.
        state_flips, wrench_flips: ``(m,)``, ``(w,)`` 0/1 (or bool): the components the reflection flips.
    """

    lag_count: int = 0
    mirror_axis: int | None = None
    state_flips: Any = None
    wrench_flips: Any = None

    def factors(self, current: Any, goal: Any) -> tuple[Any, Any]:
        """``(..., m)`` and ``(..., w)`` factors (+1 or -1) of the reflection of the steps from ``current (..., m)``.

        +1 everywhere on the reference side (``s_axis <= goal_axis``); on the other side -1
        on the flipped components. Operators only: torch tensors and numpy arrays alike.
        """
        other_side = current[..., self.mirror_axis : self.mirror_axis + 1] > goal[..., self.mirror_axis : self.mirror_axis + 1]
        return 1 - 2 * (other_side * self.state_flips), 1 - 2 * (other_side * self.wrench_flips)

    def numpy(self) -> "StepTransform":
        """The same transform with numpy flips, for :meth:`factors` on numpy arrays (the fast filter)."""
        if self.mirror_axis is None:
            return self
        as_array = lambda flips: np.asarray(flips.cpu() if isinstance(flips, Tensor) else flips, dtype=bool)  # noqa: E731
        return StepTransform(self.lag_count, self.mirror_axis, as_array(self.state_flips), as_array(self.wrench_flips))

    def steps(self, state: Tensor, wrench: Tensor, goal: Tensor) -> Steps:
        """The steps of samples ``state (N, L, m)`` and ``wrench (N, L, w)`` towards ``goal (N, m)``."""
        current, following, force = state[:, :-1], state[:, 1:], wrench[:, :-1]
        lags = _lagged_increments(state, self.lag_count)
        if self.mirror_axis is None:
            return Steps(current, force, following - current, lags)
        state_factor, wrench_factor = self.factors(current, goal[:, None, :])
        state_factor, wrench_factor = state_factor.to(state.dtype), wrench_factor.to(state.dtype)
        offset = goal[:, None, :]
        mirrored = offset + (current - offset) * state_factor
        increment = (following - current) * state_factor  # = mirrored s_{t+1} - mirrored s_t
        if self.lag_count:
            lags = (lags.unflatten(-1, (self.lag_count, -1)) * state_factor[..., None, :]).flatten(-2)
        return Steps(mirrored, force * wrench_factor, increment, lags)

    def restore(self, increment: Tensor, current: Tensor, goal: Tensor) -> Tensor:
        """A step's increment ``(N, m)`` drawn in mirrored coordinates, back in the data's, from ``current (N, m)``."""
        if self.mirror_axis is None:
            return increment
        return increment * self.factors(current, goal)[0].to(increment.dtype)


def _lagged_increments(state: Tensor, count: int) -> Tensor:
    """``(N, L - 1, count m)``: for step t of ``state (N, L, m)`` the increments s_{t-j+1} - s_{t-j},
    j = 1..count, zero before the first sample (the tool taken at rest)."""
    increments = state[:, 1:] - state[:, :-1]
    num, num_steps, dim = increments.shape
    padded = torch.cat([increments.new_zeros(num, count, dim), increments], 1)  # padded[count + t] = increment t
    lagged = [padded[:, count - j : count - j + num_steps] for j in range(1, count + 1)]
    return torch.cat(lagged, -1) if lagged else increments.new_zeros(num, num_steps, 0)
