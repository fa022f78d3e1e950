"""Phases with a minimum duration: an exact HMM on expanded states, queried in phases.

A chain whose phases last at least ``d`` steps is the HMM on ``K * d`` states
``(k, c)``, numbered ``k * d + c`` (``c = 0 .. d - 1``): ``(k, c) -> (k, c + 1)``
with probability 1 for ``c < d - 1``; from the last sub-state ``(k, d - 1)`` the
phase's own transition row applies (stay in ``(k, d - 1)``, or enter ``(j, 0)``
for ``j != k``); the initial distribution enters ``(j, 0)``. Every sub-state has
its phase's observation density. Each phase path maps to one expanded path, so
the expanded chain is exactly the phase chain with every run of a phase at least
``d`` steps long, except the last run of a chain, which the end of the data may
cut short.

The phase-level potentials (:class:`HMMPotentials` on K phases) stay the input:
``log_transition[n, t, i, j]`` is the transition the phase's row gives when the
phase may change. The smoother here runs the recursion in ``O(T K (K + d))``,
not ``O(T (K d)^3)`` like the generic scan on the expanded chain, and returns the
phase marginals with, in ``xi``, the expected counts of those transitions: for
``i != j`` this is p(rho_{t-1} = i, rho_t = j); for ``i = j`` it counts only the
stays once the minimum duration is reached (the forced stays use no transition).
These are exactly the expected counts an M-step of the transition rows needs.
"""

from __future__ import annotations

import torch
from torch import Tensor

from . import messages
from .potentials import Filtered, HMMPotentials, Posterior


def model_min_duration(model: object) -> int:
    """A model's minimum phase duration: its optional ``min_duration`` attribute, 1 without one."""
    return check_min_duration(getattr(model, "min_duration", 1))


def check_min_duration(min_duration: int) -> int:
    """``min_duration`` as an int; ValueError unless it is a positive integer."""
    if isinstance(min_duration, bool) or int(min_duration) != min_duration or min_duration < 1:
        raise ValueError(f"min_duration must be a positive integer, got {min_duration!r}")
    return int(min_duration)


def smooth(potentials: HMMPotentials, min_duration: int = 1, method: str = "auto") -> Posterior:
    """:func:`inference.forward_backward` (with ``method``) for 1, else :func:`forward_backward`."""
    if check_min_duration(min_duration) == 1:
        return messages.forward_backward(potentials, method=method)
    if method not in ("auto", "kernel", "scan"):
        raise ValueError(f"method must be 'auto', 'kernel' or 'scan', not {method!r}")
    return forward_backward(potentials, min_duration)


def forward_backward(potentials: HMMPotentials, min_duration: int) -> Posterior:
    """Exact phase posteriors of the chain with minimum phase duration ``min_duration``.

    Returns a :class:`Posterior` over K phases whose ``xi`` holds the expected
    transition counts described in the module docstring (the pairwise marginals
    when ``min_duration`` is 1). Works on any device and float dtype.
    """
    potentials.validate()
    d = check_min_duration(min_duration)
    return messages.posterior_from_partition(potentials, lambda detached: _recursion(detached, d, _log_sum))


def most_likely_path(potentials: HMMPotentials, min_duration: int) -> tuple[Tensor, Tensor]:
    """Most probable phase paths with minimum duration: ``paths (N, T)`` (``-1`` on padding), ``log_joint (N,)``.

    The path is the gradient of the max-product recursion with respect to the log
    likelihoods, which back-propagation routes along the maximising choices (the
    back-pointers of Viterbi's algorithm). ``min_duration`` 1 is :func:`inference.most_likely_path`.
    """
    if check_min_duration(min_duration) == 1:
        return messages.most_likely_path(potentials)
    potentials.validate()
    log_likelihood = potentials.log_likelihood.detach().requires_grad_()
    with torch.enable_grad():
        detached = HMMPotentials(potentials.log_initial.detach(), potentials.log_transition.detach(), log_likelihood, potentials.mask)
        score = _recursion(detached, check_min_duration(min_duration), _max)
        (indicator,) = torch.autograd.grad(score.sum(), [log_likelihood])
    paths = indicator.argmax(-1)
    return torch.where(potentials.mask, paths, torch.full_like(paths, -1)), score.detach()


def filtered(potentials: HMMPotentials, min_duration: int) -> Filtered:
    """Predicted and filtered phase probabilities: the expanded chain's filter, summed over sub-states."""
    if check_min_duration(min_duration) == 1:
        return messages.forward_filter(potentials)
    result = messages.forward_filter(expand(potentials, min_duration))
    return Filtered(result.log_likelihood, collapse(result.predicted, min_duration), collapse(result.filtered, min_duration), result.mask)


def expand(potentials: HMMPotentials, min_duration: int) -> HMMPotentials:
    """The potentials of the exact HMM on ``K * min_duration`` expanded states."""
    d = check_min_duration(min_duration)
    early = potentials.log_early_likelihood
    return HMMPotentials(
        expand_initial(potentials.log_initial, d),
        expand_transition(potentials.log_transition, d),
        expand_likelihood(potentials.log_likelihood, d),
        potentials.mask,
        None if early is None else expand_likelihood(early, d),
    )


def expand_initial(log_initial: Tensor, min_duration: int) -> Tensor:
    """``(..., K)`` log initial phase probabilities to ``(..., K d)``: only first sub-states can start."""
    if min_duration == 1:
        return log_initial
    expanded = torch.full((*log_initial.shape, min_duration), -torch.inf, dtype=log_initial.dtype, device=log_initial.device)
    expanded[..., 0] = log_initial
    return expanded.flatten(-2)


def expand_likelihood(log_likelihood: Tensor, min_duration: int) -> Tensor:
    """``(..., K)`` log densities to ``(..., K d)``: every sub-state has its phase's density."""
    return log_likelihood[..., None].expand(*log_likelihood.shape, min_duration).flatten(-2)


def expand_transition(log_transition: Tensor, min_duration: int) -> Tensor:
    """``(..., K, K)`` log transition rows to the ``(..., K d, K d)`` expanded transitions."""
    d = min_duration
    k = log_transition.shape[-1]
    if d == 1:
        return log_transition
    expanded = torch.full((*log_transition.shape[:-2], k, d, k, d), -torch.inf, dtype=log_transition.dtype, device=log_transition.device)
    phases = torch.arange(k, device=log_transition.device)
    counters = torch.arange(d - 1, device=log_transition.device)
    expanded[..., phases[:, None], counters, phases[:, None], counters + 1] = 0.0  # forced progress
    off_diagonal = ~torch.eye(k, dtype=torch.bool, device=log_transition.device)
    expanded[..., :, d - 1, :, 0] = log_transition.masked_fill(~off_diagonal, -torch.inf)
    expanded[..., phases, d - 1, phases, d - 1] = log_transition.diagonal(dim1=-2, dim2=-1)
    return expanded.reshape(*log_transition.shape[:-2], k * d, k * d)


def collapse(probabilities: Tensor, min_duration: int) -> Tensor:
    """``(..., K d)`` expanded-state probabilities to ``(..., K)`` phase probabilities."""
    if min_duration == 1:
        return probabilities
    return probabilities.unflatten(-1, (-1, min_duration)).sum(-1)


def _recursion(potentials: HMMPotentials, d: int, reduce) -> Tensor:
    """``(N,)`` sum (``_log_sum``) or maximum (``_max``) over expanded paths of their log scores."""
    log_initial, log_transition, log_likelihood, mask = potentials[:4]
    num_steps, k = log_likelihood.shape[1], log_likelihood.shape[-1]
    off_diagonal = ~torch.eye(k, dtype=torch.bool, device=mask.device)
    # alpha[n, k, c]: log score of being in sub-state c of phase k after the current step.
    alpha = torch.full((*log_initial.shape, d), -torch.inf, dtype=log_likelihood.dtype, device=mask.device)
    alpha = torch.cat([(log_initial + log_likelihood[:, 0])[..., None], alpha[..., 1:]], -1)
    for t in range(1, num_steps):
        last = alpha[..., d - 1]
        rows = last[:, :, None] + log_transition[:, t - 1]
        if d == 1:
            new = reduce(rows, -2)[..., None]
        else:
            enter = reduce(rows.masked_fill(~off_diagonal, -torch.inf), -2)
            stay = reduce(torch.stack([alpha[..., d - 2], rows.diagonal(dim1=-2, dim2=-1)], -1), -1)
            new = torch.cat([enter[..., None], alpha[..., : d - 2], stay[..., None]], -1)
        new = new + log_likelihood[:, t, :, None]
        alpha = torch.where(mask[:, t, None, None], new, alpha)
    return reduce(alpha.flatten(1), -1)


def _log_sum(x: Tensor, dim: int) -> Tensor:
    """logsumexp whose value is -inf and gradient zero where every term is -inf (structural zeros)."""
    shift = x.detach().amax(dim, keepdim=True)
    shift = torch.where(torch.isfinite(shift), shift, torch.zeros_like(shift))
    total = (x - shift).exp().sum(dim)
    positive = total > 0
    safe = torch.where(positive, total, torch.ones_like(total))
    return torch.where(positive, safe.log(), torch.full_like(total, -torch.inf)) + shift.squeeze(dim)


def _max(x: Tensor, dim: int) -> Tensor:
    return x.max(dim).values
