"""Weighted linear-Gaussian regression, one fit per component, exact MAP in closed form.

Each component k has ``y = C_k x + c_k + e``, ``e ~ N(0, S_k)``. The prior is the
conjugate matrix-normal / inverse-Wishart form with a flat intercept,

    log p(C_k, S_k) = -1/2 tr(S_k^{-1} (C_k diag(precision) C_k^T + scale)),

an improper prior whose mode is the ridge estimate with covariance floor
``scale / total_weight``. Its log density is exact, so EM that adds it to the
objective increases that objective at every step.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor


class LinearGaussianFit(NamedTuple):
    """Result of :func:`weighted_linear_regression`.

    Attributes:
        coefficients: ``(K, m, p)`` regression matrices ``C_k``.
        intercepts: ``(K, m)`` offsets ``c_k``.
        covariances: ``(K, m, m)`` MAP residual covariances.
        total_weight: ``(K,)`` sum of the weights of each component.
    """

    coefficients: Tensor
    intercepts: Tensor
    covariances: Tensor
    total_weight: Tensor


def weighted_linear_regression(
    inputs: Tensor, targets: Tensor, weights: Tensor, precision: Tensor, scale: Tensor
) -> LinearGaussianFit:
    """MAP of ``sum_n w_kn log N(y_n; C_k x_n + c_k, S_k) + log p(C_k, S_k)`` for every k.

    Args:
        inputs: ``(n, p)`` regressors (no constant column; the intercept is separate).
        targets: ``(n, m)`` responses.
        weights: ``(K, n)`` non-negative weights (posterior phase probabilities).
        precision: ``(p,)`` prior precision of each regressor's coefficients (ridge).
        scale: ``(m, m)`` positive-definite inverse-Wishart scale (covariance floor times weight).
    """
    dtype = inputs.dtype
    total = weights.sum(-1)
    safe_total = total.clamp_min(torch.finfo(dtype).tiny)
    # Centre globally first so that the per-component sums do not cancel.
    x = inputs - inputs.mean(0)
    y = targets - targets.mean(0)
    x_mean = (weights @ x) / safe_total[:, None]
    y_mean = (weights @ y) / safe_total[:, None]
    centred_x = x[None] - x_mean[:, None, :]  # (K, n, p); centring per component keeps the scatter PSD
    weighted_x = weights[:, :, None] * centred_x
    sxx = weighted_x.transpose(1, 2) @ centred_x
    syx = (weighted_x.transpose(1, 2) @ (y[None] - y_mean[:, None, :])).transpose(1, 2)
    factor = torch.linalg.cholesky(sxx + torch.diag(precision))
    coefficients = torch.cholesky_solve(syx.transpose(1, 2), factor).transpose(1, 2)
    intercepts_centred = y_mean - torch.einsum("kmp,kp->km", coefficients, x_mean)
    residuals = y[None] - torch.einsum("kmp,np->knm", coefficients, x) - intercepts_centred[:, None, :]
    scatter = (weights[:, :, None] * residuals).transpose(1, 2) @ residuals
    penalty = torch.einsum("kmp,p,kqp->kmq", coefficients, precision, coefficients)
    covariances = (scatter + penalty + scale) / safe_total[:, None, None]
    covariances = 0.5 * (covariances + covariances.transpose(1, 2))
    intercepts = intercepts_centred + targets.mean(0) - torch.einsum("kmp,p->km", coefficients, inputs.mean(0))
    return LinearGaussianFit(coefficients, intercepts, covariances, total)


def linear_gaussian_log_prior(coefficients: Tensor, covariances: Tensor, precision: Tensor, scale: Tensor) -> Tensor:
    """``(K,)`` log prior density of :func:`weighted_linear_regression` (up to a constant)."""
    inner = torch.einsum("kmp,p,kqp->kmq", coefficients, precision, coefficients) + scale
    return -0.5 * torch.diagonal(torch.linalg.solve(covariances, inner), dim1=-2, dim2=-1).sum(-1)
