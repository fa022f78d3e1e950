"""Exact message passing over padded batches: smoother, filter, Viterbi.

Everything takes :class:`~inference.potentials.HMMPotentials` and knows nothing
about the model that produced them. Two smoothers give the same answer:

* ``"kernel"``: a compiled scaled forward-backward (CPU, float64), the fast path,
  with a compiled log-space recursion for the chains it cannot keep exact
  (structural zeros, underflow);
* ``"scan"``: the log partition function by a pairwise (associative) reduction
  over time, with the posteriors obtained as its gradient with respect to the
  log potentials; it runs on any torch device and in any float dtype.
"""

from __future__ import annotations

from typing import Callable

import torch
from torch import Tensor

from .dispatch import use_compiled
from .potentials import Filtered, HMMPotentials, Posterior


def forward_backward(potentials: HMMPotentials, method: str = "auto") -> Posterior:
    """Smoothed posteriors and log marginal likelihoods of every chain.

    Args:
        potentials: log potentials of ``N`` chains padded to ``T`` steps.
        method: ``"kernel"``, ``"scan"`` or ``"auto"`` (kernel for float64 on CPU).

    Returns:
        :class:`Posterior` with ``gamma (N,T,K)``, ``xi (N,T-1,K,K)`` (zero on padding).
    """
    potentials.validate()
    if method == "auto":
        on_cpu = potentials.log_likelihood.device.type == "cpu"
        method = "kernel" if on_cpu and potentials.log_likelihood.dtype == torch.float64 else "scan"
    if method == "kernel":
        return _kernel_forward_backward(potentials)
    if method == "scan":
        return _scan_forward_backward(potentials)
    raise ValueError(f"method must be 'auto', 'kernel' or 'scan', not {method!r}")


def log_partition(potentials: HMMPotentials) -> Tensor:
    """``(N,)`` log marginal likelihoods by the pairwise reduction; differentiable."""
    num_states = potentials.log_likelihood.shape[-1]
    mask = potentials.mask
    identity = _log_identity(num_states, potentials.log_likelihood)
    steps = potentials.log_transition + potentials.log_likelihood[:, 1:, None, :]
    steps = torch.where(mask[:, 1:, None, None], steps, identity)
    while steps.shape[1] > 1:
        if steps.shape[1] % 2:
            steps = torch.cat([steps, identity.expand(steps.shape[0], 1, -1, -1)], dim=1)
        steps = _log_matmul_exp(steps[:, 0::2], steps[:, 1::2])
    start = potentials.log_initial + potentials.log_likelihood[:, 0]
    if steps.shape[1] == 0:
        return torch.logsumexp(start, -1)
    return torch.logsumexp(start[:, :, None] + steps[:, 0], dim=(-2, -1))


def forward_filter(potentials: HMMPotentials) -> Filtered:
    """Predicted and filtered phase probabilities, one step at a time.

    The time recursion is the only loop; it is vectorised over chains. Padded
    steps repeat the last valid probabilities.
    """
    potentials.validate()
    log_initial, log_transition, log_likelihood, mask, early = potentials
    if use_compiled(mask.numel(), *(p for p in potentials if p is not None and p.dtype != torch.bool), looped=True):
        return _kernel_forward_filter(potentials)
    late = log_likelihood if early is None else log_likelihood - early
    num_steps = log_likelihood.shape[1]
    predicted = torch.empty_like(log_likelihood)
    filtered = torch.empty_like(log_likelihood)
    log_norm = torch.zeros_like(log_likelihood[:, 0, 0])
    log_predicted = torch.log_softmax(log_initial, -1)
    for t in range(num_steps):
        if t > 0:
            step = filter_predict(log_filtered, log_transition[:, t - 1])
            log_predicted = torch.where(mask[:, t, None], step, log_filtered)
        increment = torch.zeros_like(log_norm)
        if early is not None:
            log_predicted, increment = filter_update(log_predicted, early[:, t])
        log_filtered_new, late_increment = filter_update(log_predicted, late[:, t])
        increment = increment + late_increment
        valid = mask[:, t]
        log_filtered = log_filtered_new if t == 0 else torch.where(valid[:, None], log_filtered_new, log_filtered)
        log_norm = log_norm + torch.where(valid, increment, torch.zeros_like(increment))
        predicted[:, t] = log_predicted.exp()
        filtered[:, t] = log_filtered.exp()
    return Filtered(log_norm, predicted, filtered, mask)


def filter_predict(log_filtered: Tensor, log_transition: Tensor) -> Tensor:
    """``log p(rho_t | past)`` from ``log p(rho_{t-1} | past)`` ``(..., K)`` and ``(..., K, K)``."""
    return torch.logsumexp(log_filtered[..., :, None] + log_transition, dim=-2)


def filter_update(log_predicted: Tensor, log_likelihood: Tensor) -> tuple[Tensor, Tensor]:
    """Condition ``log_predicted (..., K)`` on one observation; returns (log posterior, log evidence)."""
    joint = log_predicted + log_likelihood
    evidence = torch.logsumexp(joint, -1)
    return joint - evidence[..., None], evidence


def most_likely_path(potentials: HMMPotentials) -> tuple[Tensor, Tensor]:
    """Most probable phase paths.

    Returns:
        ``paths (N, T)`` long (``-1`` on padding) and ``log_joint (N,)``, the log
        probability of each path jointly with the observations.
    """
    potentials.validate()
    log_initial, log_transition, log_likelihood, mask, _ = potentials
    if use_compiled(mask.numel(), log_initial, log_transition, log_likelihood, looped=True):
        return _kernel_most_likely_path(potentials)
    num_chains, num_steps, num_states = log_likelihood.shape
    score = log_initial + log_likelihood[:, 0]
    backpointers = torch.zeros(num_chains, num_steps, num_states, dtype=torch.long, device=mask.device)
    for t in range(1, num_steps):
        candidates = score[:, :, None] + log_transition[:, t - 1]
        best, argbest = candidates.max(dim=-2)
        valid = mask[:, t, None]
        score = torch.where(valid, best + log_likelihood[:, t], score)
        arange = torch.arange(num_states, device=mask.device).expand(num_chains, -1)
        backpointers[:, t] = torch.where(valid, argbest, arange)
    log_joint, state = score.max(-1)
    paths = torch.empty(num_chains, num_steps, dtype=torch.long, device=mask.device)
    for t in range(num_steps - 1, -1, -1):
        paths[:, t] = state
        state = backpointers[:, t].gather(-1, state[:, None]).squeeze(-1)
    return torch.where(mask, paths, torch.full_like(paths, -1)), log_joint


def _kernel_forward_filter(potentials: HMMPotentials) -> Filtered:
    from .kernels import forward_filter, use_torch_threads

    log_initial, log_transition, log_likelihood, mask = (p.detach().contiguous() for p in potentials[:4])
    early = potentials.log_early_likelihood
    early = log_likelihood.new_zeros(1, 1, 1) if early is None else early.detach().contiguous()
    predicted, filtered = torch.empty_like(log_likelihood), torch.empty_like(log_likelihood)
    log_norm = torch.empty_like(log_initial[:, 0])
    use_torch_threads()
    forward_filter(
        log_initial.numpy(), log_transition.numpy(), log_likelihood.numpy(), early.numpy(),
        potentials.log_early_likelihood is not None, mask.sum(-1).numpy(), predicted.numpy(), filtered.numpy(),
        log_norm.numpy(),
    )
    return Filtered(log_norm, predicted, filtered, mask)


def _kernel_most_likely_path(potentials: HMMPotentials) -> tuple[Tensor, Tensor]:
    from .kernels import most_likely_paths, use_torch_threads

    log_initial, log_transition, log_likelihood, mask = (p.detach().contiguous() for p in potentials[:4])
    paths = torch.empty(mask.shape, dtype=torch.long)
    log_joint = torch.empty_like(log_initial[:, 0])
    use_torch_threads()
    most_likely_paths(
        log_initial.numpy(), log_transition.numpy(), log_likelihood.numpy(), mask.sum(-1).numpy(), paths.numpy(),
        log_joint.numpy(),
    )
    return paths, log_joint


def _kernel_forward_backward(potentials: HMMPotentials) -> Posterior:
    log_initial, log_transition, log_likelihood, mask = (p.detach().contiguous() for p in potentials[:4])
    if log_likelihood.device.type != "cpu" or log_likelihood.dtype != torch.float64:
        raise ValueError("the kernel smoother needs float64 tensors on the CPU; use method='scan'")
    from .kernels import log_forward_backward, scaled_forward_backward, use_torch_threads

    # Probability space drops a state whose relative probability underflows. That is
    # harmless while every transition has probability above e^-700 relative to its
    # step's largest, since the state is then refilled from the dominant one at a
    # cost no larger than that; with structural zeros (ordered phases, sticking
    # sub-states) it is not, so the kernel marks such chains, and any whose
    # normaliser underflows, and the log-space kernel computes them instead.
    gamma = torch.empty_like(log_likelihood)  # the kernels write every entry
    xi = torch.empty_like(log_transition)
    total = torch.empty_like(log_initial[:, 0])
    norms = log_likelihood.new_empty(log_likelihood.shape[:2])  # scratch: each step's normaliser
    lengths = mask.sum(-1).numpy()
    arrays = (log_initial.numpy(), log_transition.numpy(), log_likelihood.numpy(), lengths)
    use_torch_threads()
    scaled_forward_backward(*arrays, gamma.numpy(), xi.numpy(), total.numpy(), norms.numpy())
    exact = torch.isnan(total)
    if exact.any():
        log_forward_backward(*arrays, exact.nonzero().squeeze(-1).numpy(), gamma.numpy(), xi.numpy(), total.numpy())
    return Posterior(total, gamma, xi, mask)


def _scan_forward_backward(potentials: HMMPotentials) -> Posterior:
    return posterior_from_partition(potentials, log_partition)


def posterior_from_partition(potentials: HMMPotentials, partition: Callable[[HMMPotentials], Tensor]) -> Posterior:
    """Posteriors as the gradient of ``partition(potentials)``, a differentiable ``(N,)`` log partition.

    gamma is the gradient with respect to the log likelihoods and xi with respect to
    the log transitions (for a chain with constraints, the expected use of each
    transition entry).
    """
    log_initial, log_transition, log_likelihood, mask = (p.detach() for p in potentials[:4])
    with torch.enable_grad():
        log_transition = log_transition.requires_grad_()
        log_likelihood = log_likelihood.requires_grad_()
        log_z = partition(HMMPotentials(log_initial, log_transition, log_likelihood, mask))
        if log_transition.shape[1] == 0:
            (gamma,) = torch.autograd.grad(log_z.sum(), [log_likelihood])
            xi = torch.zeros_like(log_transition)
        else:
            gamma, xi = torch.autograd.grad(log_z.sum(), [log_likelihood, log_transition])
    return Posterior(log_z.detach(), gamma * mask[..., None], xi * mask[:, 1:, None, None], mask)


def _log_identity(num_states: int, like: Tensor) -> Tensor:
    eye = torch.eye(num_states, dtype=torch.bool, device=like.device)
    zeros = torch.zeros((), dtype=like.dtype, device=like.device)
    return torch.where(eye, zeros, torch.full_like(zeros, -torch.inf))


def _safe_amax(x: Tensor, dims: tuple[int, ...]) -> Tensor:
    """Maximum over ``dims``, detached, with -inf replaced by 0 so that shifting stays finite."""
    shift = x.detach().amax(dim=dims)
    return torch.where(torch.isfinite(shift), shift, torch.zeros_like(shift))


def _log_matmul_exp(a: Tensor, b: Tensor) -> Tensor:
    """``log(exp(a) @ exp(b))`` for ``(..., K, K)`` tensors.

    Each output entry is shifted by its own largest term, so nothing underflows
    unless the entry itself is below the float range, and -inf entries
    (structural zeros) give neither NaN values nor NaN gradients.
    """
    terms = a[..., :, :, None] + b[..., None, :, :]  # (..., K, K, K), summed over dim -2
    shift = _safe_amax(terms, (-2,))
    total = (terms - shift[..., None, :]).exp().sum(-2)
    positive = total > 0
    safe = torch.where(positive, total, torch.ones_like(total))
    return torch.where(positive, safe.log(), torch.full_like(total, -torch.inf)) + shift
