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

# Rows of the Hessian accumulate over at most this many samples at a time (memory bound).
_CHUNK = 1 << 16


class SoftmaxFit(NamedTuple):
    """Result of :func:`fit_softmax_regression`.

    Attributes:
        weights: ``(R, K, D)`` maximiser (zero on each row's reference class).
        objective: ``(R,)`` objective at the maximiser.
        iterations: Newton iterations taken.
        converged: whether every row met the tolerance.
    """

    weights: Tensor
    objective: Tensor
    iterations: int
    converged: bool


def softmax_objective(
    weights: Tensor, features: Tensor, counts: Tensor, precision: Tensor, allowed: Tensor | None = None
) -> Tensor:
    """``(R,)`` penalised expected log-likelihood of each row (classes outside ``allowed`` have probability 0)."""
    return _objective(weights, features, counts, precision, allowed)[0]


def _objective(weights, features, counts, precision, allowed) -> tuple[Tensor, Tensor]:
    """The objective and the ``(R, n, K)`` log-probabilities it was computed from."""
    if allowed is not None and bool(allowed.all()):
        allowed = None
    log_probs = masked_log_softmax(torch.einsum("rkd,nd->rnk", weights, features), allowed)
    terms = counts * log_probs
    if allowed is not None:  # structural zeros: 0 * -inf is 0 here
        terms = torch.where(counts > 0, terms, torch.zeros_like(terms))
    return terms.sum((-2, -1)) - 0.5 * (precision * weights.square()).sum((-2, -1)), log_probs


def masked_log_softmax(logits: Tensor, allowed: Tensor | None) -> Tensor:
    """Log-softmax over the last dimension with structural zeros where ``allowed`` (broadcast) is False."""
    if allowed is None:
        return torch.log_softmax(logits, -1)
    return torch.log_softmax(logits.masked_fill(~allowed, -torch.inf), -1)


def fit_softmax_regression(
    features: Tensor,
    counts: Tensor,
    initial_weights: Tensor,
    reference: Tensor,
    precision: Tensor,
    allowed: Tensor | None = None,
    tol: float = 1e-10,
    max_iter: int = 100,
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
    """
    num_rows, num_classes, dim = initial_weights.shape
    if allowed is None:
        allowed = torch.ones(num_rows, num_classes, dtype=torch.bool, device=features.device)
    rows = torch.arange(num_rows, device=features.device)
    free = allowed.clone()
    free[rows, reference] = False
    row_mask = allowed[:, None, :]
    weights = initial_weights * free[..., None]
    objective, log_probs = _objective(weights, features, counts, precision, row_mask)
    totals = counts.sum(-1)  # (R, n)
    free_flat = free[..., None].expand(-1, -1, dim).reshape(num_rows, -1)
    converged = False
    iteration = 0
    for iteration in range(1, max_iter + 1):
        probs = log_probs.exp()
        residual = counts - totals[..., None] * probs
        gradient = (torch.einsum("rnk,nd->rkd", residual, features) - precision * weights).reshape(num_rows, -1)
        gradient = gradient * free_flat
        hessian = _negative_hessian(features, probs, totals, precision)
        # Fixed entries get an identity block, so their step is exactly zero.
        fixed = ~free_flat
        hessian = hessian.masked_fill(fixed[:, :, None] | fixed[:, None, :], 0.0) + torch.diag_embed(fixed.to(hessian.dtype))
        step = torch.cholesky_solve(gradient[..., None], torch.linalg.cholesky(hessian)).squeeze(-1)
        decrement = (gradient * step).sum(-1)
        if bool((decrement <= tol * (1 + objective.abs())).all()):
            converged = True
            break
        step_full = step.reshape(num_rows, num_classes, dim)
        size = torch.ones(num_rows, dtype=weights.dtype, device=weights.device)
        accepted = torch.zeros(num_rows, dtype=torch.bool, device=weights.device)
        candidate_objective, candidate_log_probs = objective, log_probs
        for _ in range(40):
            candidate = weights + size[:, None, None] * step_full
            candidate_objective, candidate_log_probs = _objective(candidate, features, counts, precision, row_mask)
            accepted = candidate_objective >= objective
            if bool(accepted.all()):
                break
            size = torch.where(accepted, size, 0.5 * size)
        weights = torch.where(accepted[:, None, None], weights + size[:, None, None] * step_full, weights)
        objective = torch.where(accepted, candidate_objective, objective)
        log_probs = torch.where(accepted[:, None, None], candidate_log_probs, log_probs)
    return SoftmaxFit(weights, objective, iteration, converged)


def _negative_hessian(features: Tensor, probs: Tensor, totals: Tensor, precision: Tensor) -> Tensor:
    """``(R, K*D, K*D)`` negative Hessian of the objective, accumulated in chunks of samples."""
    num_rows, num_samples, num_classes = probs.shape
    dim = features.shape[1]
    accumulated = torch.zeros(num_rows, num_classes * num_classes, dim * dim, dtype=features.dtype, device=features.device)
    for start in range(0, num_samples, _CHUNK):
        stop = min(start + _CHUNK, num_samples)
        p = probs[:, start:stop]
        curvature = torch.diag_embed(p) - p[..., :, None] * p[..., None, :]
        curvature = (totals[:, start:stop, None, None] * curvature).reshape(num_rows, stop - start, -1)
        phi = features[start:stop]
        outer = (phi[:, :, None] * phi[:, None, :]).reshape(stop - start, -1)
        accumulated += curvature.transpose(1, 2) @ outer
    hessian = accumulated.reshape(num_rows, num_classes, num_classes, dim, dim).permute(0, 1, 3, 2, 4)
    hessian = hessian.reshape(num_rows, num_classes * dim, num_classes * dim)
    return hessian + torch.diag(precision.repeat(num_classes))
