"""Weighted multinomial logistic regression with soft targets, solved by Newton's method.

Each of ``R`` independent rows has weights ``W_r (K, D)``; class ``reference[r]``
is pinned at zero so the softmax is identifiable. The objective of row r,

    sum_n sum_j counts[r, n, j] log softmax_j(W_r phi_n) - 1/2 sum_j sum_d precision_d W_rjd^2,

is concave; Newton steps with a backtracking line search run to convergence.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from .dispatch import use_compiled

# Rows of the Hessian accumulate over at most this many samples at a time (memory bound).
_CHUNK = 1 << 16
# The compiled Newton statistics are summed over this many chunks of samples (one per task).
_KERNEL_CHUNKS = 16
# A step may lower the objective by this much, relative, and still count as no worse: float64
# sums over n samples err by about log2(n) * 1.1e-16 relative (2e-15 at 10^6), so a step whose
# true gain lies below that would otherwise be rejected, and halved, at random.
_ROUND_OFF = 1e-13


class SoftmaxFit(NamedTuple):
    """Result of :func:`fit_softmax_regression`.

    Attributes:
        weights: ``(R, K, D)`` maximiser (zero on each row's reference class).
        objective: ``(R,)`` objective at the maximiser.
        iterations: Newton iterations taken.
        converged: whether every row met the tolerance.
        log_probabilities: ``(n, R, K)`` log softmax of every sample at the maximiser
            (what :func:`softmax_log_probabilities` would return there).
    """

    weights: Tensor
    objective: Tensor
    iterations: int
    converged: bool
    log_probabilities: Tensor


def softmax_objective(
    weights: Tensor, features: Tensor, counts: Tensor, precision: Tensor, allowed: Tensor | None = None
) -> Tensor:
    """``(R,)`` penalised expected log-likelihood of each row (classes outside ``allowed`` have probability 0)."""
    log_probs = softmax_log_probabilities(features, weights, allowed).transpose(0, 1)
    terms = counts * log_probs
    if allowed is not None:  # structural zeros: 0 * -inf is 0 here
        terms = torch.where(counts > 0, terms, torch.zeros_like(terms))
    return terms.sum((-2, -1)) - 0.5 * (precision * weights.square()).sum((-2, -1))


def softmax_log_probabilities(features: Tensor, weights: Tensor, allowed: Tensor | None = None) -> Tensor:
    """``(n, R, K)`` log softmax_k(W_r phi_n) of ``features (n, D)`` and ``weights (R, K, D)``.

    ``allowed (R, K)`` marks the classes each row can reach (default: all); the others
    get -inf. Differentiable; float64 CPU tensors that need no gradient take a compiled
    kernel, since torch's softmax over a handful of classes is slow.
    """
    if use_compiled(features.shape[0], features, weights):
        return _compiled_log_probabilities(features, weights, allowed)
    return masked_log_softmax(torch.einsum("nd,rkd->nrk", features, weights), allowed)


def masked_log_softmax(logits: Tensor, allowed: Tensor | None) -> Tensor:
    """Log-softmax over the last dimension with structural zeros where ``allowed`` (broadcast) is False."""
    if allowed is None or bool(allowed.all()):
        return torch.log_softmax(logits, -1)
    return torch.log_softmax(logits.masked_fill(~allowed, -torch.inf), -1)


def _compiled_log_probabilities(features: Tensor, weights: Tensor, allowed: Tensor | None) -> Tensor:
    """:func:`softmax_log_probabilities` by one compiled pass (:func:`inference.kernels.softmax_log_probabilities`)."""
    from .kernels import softmax_log_probabilities as kernel, use_torch_threads

    if allowed is None:
        allowed = torch.ones(weights.shape[:2], dtype=torch.bool, device=weights.device)
    classes, class_counts = _reached_classes(allowed.expand(weights.shape[:2]))
    out = features.new_empty(features.shape[0], *weights.shape[:2])
    use_torch_threads()
    kernel(features.numpy(), weights.contiguous().numpy(), classes.numpy(), class_counts.numpy(), out.numpy())
    return out


def fit_softmax_regression(
    features: Tensor,
    counts: Tensor,
    initial_weights: Tensor,
    reference: Tensor,
    precision: Tensor,
    allowed: Tensor | None = None,
    tol: float = 1e-10,
    max_iter: int = 100,
    log_probabilities: Tensor | None = None,
) -> SoftmaxFit:
    """Maximise :func:`softmax_objective` for every row.

    Args:
        features: ``(n, D)`` inputs phi_n.
        counts: ``(R, n, K)`` non-negative soft class counts (e.g. expected transitions);
            zero wherever a class is not allowed.
        initial_weights: ``(R, K, D)`` starting point (warm start from the last M-step).
        reference: ``(R,)`` long, the class of each row fixed at zero.
        precision: ``(D,)`` L2 prior precision per feature; positive keeps separable data finite.
        allowed: ``(R, K)`` bool, classes each row may reach (default all); the weights of
            the others stay zero.
        tol: stop when every row's Newton decrement is below ``tol * (1 + |objective|)``.
        max_iter: at most this many Newton steps.
        log_probabilities: ``(n, R, K)`` log softmax at ``initial_weights`` where the caller
            has them (an E-step computed them), which saves computing them again.
    """
    num_rows, num_classes, dim = initial_weights.shape
    if allowed is None:
        allowed = torch.ones(num_rows, num_classes, dtype=torch.bool, device=features.device)
    rows = torch.arange(num_rows, device=features.device)
    free = allowed.clone()
    free[rows, reference] = False
    counts = counts.transpose(0, 1)  # (n, R, K): one sample's counts together
    weights = initial_weights * free[..., None]
    free_flat = free[..., None].expand(-1, -1, dim).reshape(num_rows, -1)
    # Fixed entries get an identity block in the Hessian, so their step is exactly zero.
    fixed = ~free_flat
    fixed_block = fixed[:, :, None] | fixed[:, None, :]
    fixed_diagonal = torch.diag_embed(fixed.to(weights.dtype))

    def statistics(at: Tensor, log_probs: Tensor | None = None, out: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        objective, gradient, hessian, log_probs = _newton_statistics(at, features, counts, allowed, free, log_probs, out)
        objective = objective - 0.5 * (precision * at.square()).sum((-2, -1))
        gradient = (gradient - precision * at).reshape(num_rows, -1) * free_flat
        hessian = hessian + torch.diag(precision.repeat(num_classes))
        return objective, gradient, hessian.masked_fill(fixed_block, 0.0) + fixed_diagonal, log_probs

    if not torch.equal(weights, initial_weights):  # nonzero reference weights: the given values do not hold
        log_probabilities = None
    objective, gradient, hessian, log_probs = statistics(weights, log_probabilities)
    spare = None  # a log-probability buffer of ours that holds nothing needed: candidates reuse it
    converged = False
    iteration = 0
    for iteration in range(1, max_iter + 1):
        step = torch.cholesky_solve(gradient[..., None], torch.linalg.cholesky(hessian)).squeeze(-1)
        decrement = (gradient * step).sum(-1)
        if bool((decrement <= tol * (1 + objective.abs())).all()):
            converged = True
            break
        step_full = step.reshape(num_rows, num_classes, dim)
        size = torch.ones(num_rows, dtype=weights.dtype, device=weights.device)
        for _ in range(40):
            candidate = weights + size[:, None, None] * step_full
            new_objective, new_gradient, new_hessian, new_log_probs = statistics(candidate, out=spare)
            accepted = new_objective >= objective - _ROUND_OFF * (1 + objective.abs())
            if bool(accepted.all()):
                break
            spare = new_log_probs  # every row is evaluated again at its next size
            size = torch.where(accepted, size, 0.5 * size)
        weights = torch.where(accepted[:, None, None], candidate, weights)
        objective = torch.where(accepted, new_objective, objective)
        gradient = torch.where(accepted[:, None], new_gradient, gradient)
        hessian = torch.where(accepted[:, None, None], new_hessian, hessian)
        if bool(accepted.all()):
            released, log_probs = log_probs, new_log_probs
        else:
            released, log_probs = new_log_probs, torch.where(accepted[:, None], new_log_probs, log_probs)
        spare = None if released is log_probabilities else released  # the caller's values are never written
    return SoftmaxFit(weights, objective, iteration, converged, log_probs)


def _newton_statistics(
    weights: Tensor, features: Tensor, counts: Tensor, allowed: Tensor, free: Tensor,
    log_probs: Tensor | None = None, out: Tensor | None = None,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Expected log-likelihood ``(R,)``, its gradient ``(R, K, D)``, negative Hessian ``(R, K*D, K*D)``
    and the log probabilities ``(n, R, K)``, which the caller may already have (``log_probs``).
    The compiled pass writes log probabilities it computes into ``out`` where one is given.

    ``counts`` is ``(n, R, K)``. Unpenalised; Hessian entries of classes that are not
    ``free`` are meaningless (the caller masks them).
    """
    if use_compiled(features.shape[0], features, weights, counts, *([] if log_probs is None else [log_probs])):
        return _compiled_newton_statistics(weights, features, counts, allowed, free, log_probs, out)
    if log_probs is None:
        log_probs = masked_log_softmax(torch.einsum("nd,rkd->nrk", features, weights), allowed)
    terms = torch.where(counts > 0, counts * log_probs, torch.zeros_like(log_probs))
    probs = log_probs.exp()
    totals = counts.sum(-1)  # (n, R)
    gradient = torch.einsum("nrk,nd->rkd", counts - totals[..., None] * probs, features)
    return terms.sum((0, 2)), gradient, _negative_hessian(features, probs, totals), log_probs


def _compiled_newton_statistics(weights, features, counts, allowed, free, log_probs, out) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """:func:`_newton_statistics` by one compiled pass over the samples (:func:`inference.kernels.softmax_newton_sums`).

    The pass sums the objective, the gradient and the pair blocks of the Hessian
    per chunk of samples, without per-sample intermediate arrays.
    """
    from .kernels import softmax_newton_sums, use_torch_threads

    num_rows, num_classes, dim = weights.shape
    layout = [x.numpy() for x in (*_reached_classes(allowed), *_free_pairs(allowed, free))]
    objective = features.new_empty(_KERNEL_CHUNKS, num_rows)
    gradient = features.new_empty(_KERNEL_CHUNKS, num_rows, num_classes, dim)
    moments = features.new_empty(_KERNEL_CHUNKS, num_rows, num_classes * (num_classes + 1) // 2, dim * (dim + 1) // 2)
    given = log_probs is not None
    if given:
        log_probs = log_probs.contiguous()
    else:
        log_probs = out if out is not None else features.new_empty(features.shape[0], num_rows, num_classes)
    use_torch_threads()
    softmax_newton_sums(
        features.numpy(), counts.numpy(), weights.contiguous().numpy(), *layout, log_probs.numpy(), given,
        objective.numpy(), gradient.numpy(), moments.numpy(),
    )
    return objective.sum(0), gradient.sum(0), _hessian_from_pair_moments(moments.sum(0), num_classes, dim), log_probs


def _reached_classes(allowed: Tensor) -> tuple[Tensor, Tensor]:
    """``(R, K)`` each row's allowed classes first, and their number ``(R,)`` (what the kernels loop over)."""
    return torch.argsort((~allowed).to(torch.int8), dim=1, stable=True), allowed.sum(1)


def _free_pairs(allowed: Tensor, free: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """The pairs j <= j2 of free classes of each row, for the Newton kernel's Hessian blocks.

    Returns ``pairs (R, P, 2)`` with each row's pairs first, as positions in its
    :func:`_reached_classes` list, ``pair_columns (R, P)`` their index among all pairs
    in ``torch.triu_indices`` order, and their number ``(R,)``.
    """
    num_classes = allowed.shape[1]
    position = allowed.long().cumsum(1) - 1  # of each allowed class in its row's list
    first, second = torch.triu_indices(num_classes, num_classes, device=allowed.device)
    pair_free = free[:, first] & free[:, second]
    pair_columns = torch.argsort((~pair_free).to(torch.int8), dim=1, stable=True)
    pairs = torch.stack([position.gather(1, first[pair_columns]), position.gather(1, second[pair_columns])], -1)
    return pairs.contiguous(), pair_columns, pair_free.sum(1)


def _hessian_from_pair_moments(moments: Tensor, num_classes: int, dim: int) -> Tensor:
    """``(R, K*D, K*D)`` negative Hessian from ``moments (R, P, Q)``, one per class pair j <= j2 and d <= d2.

    Block (j, j2) is sum_n curvature_n(j, j2) phi_n phi_n^T: symmetric, and equal to block (j2, j).
    """
    def upper_index(size: int) -> Tensor:
        index = torch.zeros(size, size, dtype=torch.long, device=moments.device)
        first, second = torch.triu_indices(size, size, device=moments.device)
        index[first, second] = torch.arange(first.numel(), device=moments.device)
        return torch.maximum(index, index.T)

    pair, feature = upper_index(num_classes), upper_index(dim)
    blocks = moments[:, pair[:, None, :, None], feature[None, :, None, :]]  # (R, K, D, K, D)
    return blocks.reshape(moments.shape[0], num_classes * dim, num_classes * dim)


def _negative_hessian(features: Tensor, probs: Tensor, totals: Tensor) -> Tensor:
    """``(R, K*D, K*D)`` unpenalised negative Hessian from ``probs (n, R, K)``, in chunks of samples."""
    num_samples, num_rows, num_classes = probs.shape
    dim = features.shape[1]
    accumulated = torch.zeros(num_rows, num_classes * num_classes, dim * dim, dtype=features.dtype, device=features.device)
    for start in range(0, num_samples, _CHUNK):
        stop = min(start + _CHUNK, num_samples)
        p = probs[start:stop].transpose(0, 1)
        curvature = torch.diag_embed(p) - p[..., :, None] * p[..., None, :]
        curvature = (totals[start:stop].T[..., None, None] * curvature).reshape(num_rows, stop - start, -1)
        phi = features[start:stop]
        outer = (phi[:, :, None] * phi[:, None, :]).reshape(stop - start, -1)
        accumulated += curvature.transpose(1, 2) @ outer
    hessian = accumulated.reshape(num_rows, num_classes, num_classes, dim, dim).permute(0, 1, 3, 2, 4)
    return hessian.reshape(num_rows, num_classes * dim, num_classes * dim)
