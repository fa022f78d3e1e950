"""When the compiled CPU kernels (:mod:`inference.kernels`) replace plain torch code."""

from __future__ import annotations

from contextlib import contextmanager
from typing import Iterator

import torch
from torch import Tensor

_enabled = True


# Below this many samples a kernel's launch costs more than it saves (online filtering
# evaluates one sample per control cycle).
MIN_SAMPLES = 4096
# The kernels of recursions that torch runs as a Python loop over steps (the filter,
# Viterbi) pay off from this many: one torch step costs about as much as a launch.
MIN_LOOPED_STEPS = 16


def use_compiled(num_samples: int, *tensors: Tensor, looped: bool = False) -> bool:
    """Whether the kernels apply: ``num_samples`` of work on float64 CPU tensors, none recorded by autograd.

    ``looped``: the torch code loops over the samples in Python, so the kernel pays off
    from :data:`MIN_LOOPED_STEPS` samples rather than :data:`MIN_SAMPLES`. Everything else
    (small inputs, other devices and dtypes, gradients for SVI) takes the torch code,
    which computes the same values.
    """
    if not _enabled or num_samples < min(MIN_SAMPLES, MIN_LOOPED_STEPS if looped else MIN_SAMPLES):
        return False
    if not all(x.device.type == "cpu" and x.dtype == torch.float64 for x in tensors):
        return False
    return not (torch.is_grad_enabled() and any(x.requires_grad for x in tensors))


@contextmanager
def torch_only() -> Iterator[None]:
    """Run the torch code even where the kernels apply (to compare the two, or to time them)."""
    global _enabled
    previous, _enabled = _enabled, False
    try:
        yield
    finally:
        _enabled = previous
