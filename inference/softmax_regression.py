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


def softmax_objective(weights: Tensor, features: Tensor, counts: Tensor, precision: Tensor) -> Tensor:
    """``(R,)`` penalised expected log-likelihood of each row."""
    log_probs = torch.log_softmax(torch.einsum("rkd,nd->rnk", weights, features), -1)
    fit = torch.where(counts > 0, counts * log_probs, torch.zeros_like(log_probs)).sum((-2, -1))
    return fit - 0.5 * (precision * weights.square()).sum((-2, -1))


def fit_softmax_regression(
    features: Tensor,
    counts: Tensor,
    initial_weights: Tensor,
    reference: Tensor,
    precision: Tensor,
    tol: float = 1e-10,
    max_iter: int = 100,
) -> SoftmaxFit:
    """Maximise :func:`softmax_objective` for every row.

    Args:
        features: ``(n, D)`` inputs phi_n.
        counts: ``(R, n, K)`` non-negative soft class counts (e.g. expected transitions).
        initial_weights: ``(R, K, D)`` starting point (warm start from the last M-step).
        reference: ``(R,)`` long, the class of each row fixed at zero.
        precision: ``(D,)`` L2 prior precision per feature; positive keeps separable data finite.
        tol: stop when every row's Newton decrement is below ``tol * (1 + |objective|)``.
        max_iter: at most this many Newton steps.
    """
    num_rows, num_classes, dim = initial_weights.shape
    classes = torch.arange(num_classes, device=features.device)
    free = (classes[None, :] != reference[:, None]).nonzero()[:, 1].reshape(num_rows, num_classes - 1)
    weights = initial_weights.clone()
    weights[torch.arange(num_rows), reference] = 0.0
    objective = softmax_objective(weights, features, counts, precision)
    totals = counts.sum(-1)  # (R, n)
    converged = False
    iteration = 0
    for iteration in range(1, max_iter + 1):
        probs = torch.softmax(torch.einsum("rkd,nd->rnk", weights, features), -1)
        residual = counts - totals[..., None] * probs
        gradient = torch.einsum("rnk,nd->rkd", residual, features) - precision * weights
        gradient_free = gradient.gather(1, free[..., None].expand(-1, -1, dim)).reshape(num_rows, -1)
        hessian = _negative_hessian(features, probs.gather(2, free[:, None, :].expand(-1, features.shape[0], -1)), totals, precision)
        step = torch.cholesky_solve(gradient_free[..., None], torch.linalg.cholesky(hessian)).squeeze(-1)
        decrement = (gradient_free * step).sum(-1)
        if bool((decrement <= tol * (1 + objective.abs())).all()):
            converged = True
            break
        step_full = torch.zeros_like(weights)
        step_full.scatter_(1, free[..., None].expand(-1, -1, dim), step.reshape(num_rows, -1, dim))
        size = torch.ones(num_rows, dtype=weights.dtype, device=weights.device)
        accepted = torch.zeros(num_rows, dtype=torch.bool, device=weights.device)
        candidate_objective = objective
        for _ in range(40):
            candidate = weights + size[:, None, None] * step_full
            candidate_objective = softmax_objective(candidate, features, counts, precision)
            accepted = candidate_objective >= objective
            if bool(accepted.all()):
                break
            size = torch.where(accepted, size, 0.5 * size)
        weights = torch.where(accepted[:, None, None], weights + size[:, None, None] * step_full, weights)
        objective = torch.where(accepted, candidate_objective, objective)
    return SoftmaxFit(weights, objective, iteration, converged)


def _negative_hessian(features: Tensor, free_probs: Tensor, totals: Tensor, precision: Tensor) -> Tensor:
    """``(R, F*D, F*D)`` negative Hessian over the free classes, accumulated in chunks of samples."""
    num_rows, num_samples, num_free = free_probs.shape
    dim = features.shape[1]
    accumulated = torch.zeros(num_rows, num_free * num_free, dim * dim, dtype=features.dtype, device=features.device)
    for start in range(0, num_samples, _CHUNK):
        stop = min(start + _CHUNK, num_samples)
        p = free_probs[:, start:stop]
        curvature = torch.diag_embed(p) - p[..., :, None] * p[..., None, :]
        curvature = (totals[:, start:stop, None, None] * curvature).reshape(num_rows, stop - start, -1)
        phi = features[start:stop]
        outer = (phi[:, :, None] * phi[:, None, :]).reshape(stop - start, -1)
        accumulated += curvature.transpose(1, 2) @ outer
    hessian = accumulated.reshape(num_rows, num_free, num_free, dim, dim).permute(0, 1, 3, 2, 4)
    hessian = hessian.reshape(num_rows, num_free * dim, num_free * dim)
    return hessian + torch.diag(precision.repeat(num_free))
