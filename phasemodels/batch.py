"""Demonstrations of different lengths padded into one batch of tensors."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch
from torch import Tensor

from .demonstration import Demonstration


@dataclass(frozen=True)
class DemoBatch:
    """``N`` demonstrations padded to ``L`` samples (``T = L - 1`` steps).

    Padding repeats each demonstration's last sample, so every entry is finite.

    Attributes:
        state: ``(N, L, m)``.
        wrench: ``(N, L, w)``.
        mask: ``(N, T)`` bool, the valid steps.
        goal: ``(N, m)`` final state of each demonstration.
        names: the demonstrations' names.
        state_names, wrench_names: column layout shared by all demonstrations.
    """

    state: Tensor
    wrench: Tensor
    mask: Tensor
    goal: Tensor
    names: tuple[str, ...]
    state_names: tuple[str, ...]
    wrench_names: tuple[str, ...]

    @classmethod
    def from_demonstrations(
        cls, demos: Sequence[Demonstration], dtype: torch.dtype = torch.float64, device: torch.device | str | None = None
    ) -> "DemoBatch":
        """Pad ``demos`` into a batch; raises ValueError when their layouts differ."""
        if isinstance(demos, Demonstration):
            demos = [demos]
        demos = list(demos)
        if not demos:
            raise ValueError("no demonstrations given")
        for demo in demos:
            if not isinstance(demo, Demonstration):
                raise TypeError(f"expected Demonstration objects, got {type(demo).__name__}")
        first = demos[0]
        for demo in demos[1:]:
            if demo.state_names != first.state_names or demo.wrench_names != first.wrench_names:
                raise ValueError(
                    f"{demo.name}: columns {demo.state_names + demo.wrench_names} differ from "
                    f"{first.name}'s {first.state_names + first.wrench_names}"
                )
        lengths = [demo.num_samples for demo in demos]
        longest = max(lengths)
        state = torch.stack([pad_rows(torch.as_tensor(d.state, dtype=dtype), longest) for d in demos]).to(device)
        wrench = torch.stack([pad_rows(torch.as_tensor(d.wrench, dtype=dtype), longest) for d in demos]).to(device)
        mask = torch.arange(longest - 1, device=state.device)[None] < (torch.tensor(lengths, device=state.device) - 1)[:, None]
        goal = torch.stack([torch.as_tensor(d.state[-1], dtype=dtype) for d in demos]).to(device)
        return cls(state, wrench, mask, goal, tuple(d.name for d in demos), first.state_names, first.wrench_names)

    @property
    def num_steps(self) -> Tensor:
        """``(N,)`` valid steps per demonstration."""
        return self.mask.sum(-1)


def pad_rows(values: Tensor, length: int) -> Tensor:
    """``values (L, d)`` extended to ``length`` rows by repeating its last row."""
    missing = length - values.shape[0]
    if missing == 0:
        return values
    return torch.cat([values, values[-1:].expand(missing, -1)], 0)
