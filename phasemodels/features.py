"""Transition feature functions phi(z_t): what drives the phase transitions."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import torch
from torch import Tensor

FeatureFunction = Callable[[Tensor, Tensor, Tensor], Tensor]
"""``phi(state (..., L, m), wrench (..., L, w), goal (..., m)) -> (..., L, D)``."""


@dataclass(frozen=True)
class TransitionFeatures:
    """A named feature function; the constant 1 is always its last feature.

    Attributes:
        name: ``"force"``, ``"state"``, ``"force+state"``, ``"none"`` or a user label.
        function: the callable computing the features (without the constant).
        uses_goal: whether the features depend on the goal state.
    """

    name: str
    function: FeatureFunction
    uses_goal: bool = False

    def __call__(self, state: Tensor, wrench: Tensor, goal: Tensor) -> Tensor:
        """``(..., L, D)`` features of every sample, the constant last."""
        values = self.function(state, wrench, goal)
        ones = torch.ones(values.shape[:-1] + (1,), dtype=values.dtype, device=values.device)
        return torch.cat([values, ones], -1)

    def names(self, state_names: Sequence[str], wrench_names: Sequence[str], dim: int | None = None) -> list[str]:
        """Human-readable names of the features, for model files and plots."""
        builtin = {
            "force": list(wrench_names),
            "state": [f"{s}-goal" for s in state_names],
            "force+state": list(wrench_names) + [f"{s}-goal" for s in state_names],
            "none": [],
        }
        if self.name in builtin:
            return builtin[self.name] + ["1"]
        if dim is None:
            raise ValueError("the dimension of a custom feature function is needed to name its features")
        return [f"{self.name}[{i}]" for i in range(dim - 1)] + ["1"]


def _force(state: Tensor, wrench: Tensor, goal: Tensor) -> Tensor:
    return wrench


def _state(state: Tensor, wrench: Tensor, goal: Tensor) -> Tensor:
    return state - goal[..., None, :]


def _force_state(state: Tensor, wrench: Tensor, goal: Tensor) -> Tensor:
    return torch.cat([wrench, state - goal[..., None, :]], -1)


def _none(state: Tensor, wrench: Tensor, goal: Tensor) -> Tensor:
    return state[..., :0]


BUILTIN = {
    "force": TransitionFeatures("force", _force),
    "state": TransitionFeatures("state", _state, uses_goal=True),
    "force+state": TransitionFeatures("force+state", _force_state, uses_goal=True),
    "none": TransitionFeatures("none", _none),
}


def resolve_features(spec: str | FeatureFunction | TransitionFeatures, name: str | None = None) -> TransitionFeatures:
    """Resolve a feature specification: a built-in name, a callable, or ready features.

    A callable takes ``(state, wrench, goal)`` and returns ``(..., L, D')``; the
    constant feature is appended for it.
    """
    if isinstance(spec, TransitionFeatures):
        return spec
    if isinstance(spec, str):
        if spec not in BUILTIN:
            raise ValueError(f"unknown transition features {spec!r}; choose one of {sorted(BUILTIN)} or pass a callable")
        return BUILTIN[spec]
    if callable(spec):
        return TransitionFeatures(name or getattr(spec, "__name__", "custom"), spec, uses_goal=True)
    raise TypeError(f"transition features must be a name or a callable, not {type(spec).__name__}")
