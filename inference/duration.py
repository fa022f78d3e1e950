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
from .potentials import HMMPotentials, Posterior


def check_min_duration(min_duration: int) -> int:
    """``min_duration`` as an int; ValueError unless it is a positive integer."""
    if isinstance(min_duration, bool) or int(min_duration) != min_duration or min_duration < 1:
        raise ValueError(f"min_duration must be a positive integer, got {min_duration!r}")
    return int(min_duration)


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


def composed_forward_backward(potentials: HMMPotentials, substates: int, min_duration: int) -> Posterior:
    """Exact posteriors over the model's ``K S`` states when phases of S sub-states last at least d steps.

    ``gamma`` is over the states (summed over counters), ``xi`` the expected counts of
    the free state transitions and ``forced`` those of the forced steps' sub-state moves
    (:mod:`inference.statespace`). Works on any device and float dtype.
    """
    potentials.validate()
    s, d = substates, check_min_duration(min_duration)
    log_initial, log_transition, log_likelihood, mask = (p.detach() for p in potentials[:4])
    forced = forced_substates(log_transition, s)
    with torch.enable_grad():
        leaves = [tensor.requires_grad_() for tensor in (log_likelihood.clone(), log_transition.clone(), forced)]
        log_z = _composed_recursion(log_initial, leaves[1], leaves[2], leaves[0], mask, s, d, _log_sum)
        if log_likelihood.shape[1] > 1:
            gamma, xi, forced_counts = torch.autograd.grad(log_z.sum(), leaves)
        else:
            (gamma,) = torch.autograd.grad(log_z.sum(), leaves[:1])
            xi, forced_counts = torch.zeros_like(log_transition), torch.zeros_like(forced)
    steps = mask[:, 1:, None, None]
    return Posterior(log_z.detach(), gamma * mask[..., None], xi * steps, mask, forced_counts * steps[..., None])


def composed_most_likely_path(potentials: HMMPotentials, substates: int, min_duration: int) -> tuple[Tensor, Tensor]:
    """Most probable state paths ``(N, T)`` over the model's ``K S`` states (``-1`` on padding) with their log joints."""
    potentials.validate()
    s, d = substates, check_min_duration(min_duration)
    log_initial, log_transition, log_likelihood, mask = (p.detach() for p in potentials[:4])
    log_likelihood = log_likelihood.clone().requires_grad_()
    with torch.enable_grad():
        score = _composed_recursion(log_initial, log_transition, forced_substates(log_transition, s), log_likelihood, mask, s, d, _max)
        (indicator,) = torch.autograd.grad(score.sum(), [log_likelihood])
    paths = indicator.argmax(-1)
    return torch.where(mask, paths, torch.full_like(paths, -1)), score.detach()


def _composed_recursion(
    log_initial: Tensor, free: Tensor, forced: Tensor, log_likelihood: Tensor, mask: Tensor, s: int, d: int, reduce
) -> Tensor:
    """``(N,)`` sum or maximum over the exact HMM's paths of (phase, sub-state, counter).

    ``free (N, T - 1, K S, K S)`` are the model's state transitions, ``forced (N, T - 1, K, S, S)``
    the sub-state moves of a forced step; ``alpha[n, state, c]`` scores being in state
    ``state`` at counter c after the current step.
    """
    num_chains, num_steps, num_states = log_likelihood.shape
    k = num_states // s
    same = torch.eye(k, dtype=torch.bool, device=mask.device).repeat_interleave(s, 0).repeat_interleave(s, 1)
    alpha = log_likelihood.new_full((num_chains, num_states, d), -torch.inf)
    alpha = torch.cat([(log_initial + log_likelihood[:, 0])[..., None], alpha[..., 1:]], -1)
    for t in range(1, num_steps):
        rows = alpha[..., d - 1, None] + free[:, t - 1]  # from the last counter, free
        enter = reduce(rows.masked_fill(same, -torch.inf), -2)
        stay = reduce(rows.masked_fill(~same, -torch.inf), -2)
        counting = alpha[..., : d - 1].unflatten(1, (k, s))  # (N, K, S, d - 1)
        moved = reduce(counting[:, :, :, None, :] + forced[:, t - 1, ..., None], 2).flatten(1, 2)  # counters 1 .. d - 1
        top = reduce(torch.stack([moved[..., -1], stay], -1), -1)
        new = torch.cat([enter[..., None], moved[..., :-1], top[..., None]], -1) + log_likelihood[:, t, :, None]
        alpha = torch.where(mask[:, t, None, None], new, alpha)
    return reduce(alpha.flatten(1), -1)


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


def expand_transition(log_transition: Tensor, min_duration: int, substates: int = 1) -> Tensor:
    """``(..., K S, K S)`` free state transitions to the ``(..., K S d, K S d)`` exact HMM's
    (:mod:`inference.statespace`: a forced step draws its sub-state conditioned on staying)."""
    d, s = min_duration, substates
    if d == 1:
        return log_transition
    k = log_transition.shape[-1] // s
    free = log_transition.unflatten(-1, (k, s)).unflatten(-3, (k, s))  # (..., K, S, K, S)
    same = torch.eye(k, dtype=torch.bool, device=free.device)[:, None, :, None]
    never = free.new_full((), -torch.inf)
    if s == 1:  # the phase stays with certainty
        forced = torch.where(same, free.new_zeros(()), never)
    else:
        forced = torch.where(same, free - _stay_normaliser(free)[..., None, None], never)
    expanded = free.new_full((*free.shape[:-4], k, s, d, k, s, d), -torch.inf)
    for c in range(d - 1):
        expanded[..., c, :, :, c + 1] = forced
    expanded[..., d - 1, :, :, d - 1] = torch.where(same, free, never)
    expanded[..., d - 1, :, :, 0] = torch.where(same, never, free)
    return expanded.reshape(*free.shape[:-4], k * s * d, k * s * d)


def forced_substates(log_transition: Tensor, substates: int) -> Tensor:
    """``(..., K, S, S)`` log p(sub-state b | sub-state a, phase k stays) from ``(..., K S, K S)``
    state transitions: what a step forced to stay in its phase draws (zero for S = 1)."""
    s = substates
    k = log_transition.shape[-1] // s
    free = log_transition.unflatten(-1, (k, s)).unflatten(-3, (k, s))
    blocks = free.diagonal(dim1=-4, dim2=-2).movedim(-1, -3)  # (..., K, S, S): phase k to itself
    if s == 1:
        return torch.zeros_like(blocks)
    return blocks - _stay_normaliser(free)[..., None]


def _stay_normaliser(free: Tensor) -> Tensor:
    """``(..., K, S)`` log p(phase k stays | k, a) from ``free (..., K, S, K, S)`` (-inf where it cannot)."""
    return _log_sum(free.diagonal(dim1=-4, dim2=-2).movedim(-1, -3), -1)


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
