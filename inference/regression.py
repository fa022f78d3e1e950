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

from .dispatch import use_compiled

# Second moments accumulate over at most this many samples at a time (memory bound).
_CHUNK = 1 << 16
# The compiled second moments are summed over this many chunks of steps (one per task).
_MOMENT_CHUNKS = 16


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
    # Centre globally first so that the per-component sums below do not cancel.
    x_shift, y_shift = inputs.mean(0), targets.mean(0)
    stacked = torch.cat([inputs - x_shift, inputs.new_ones(inputs.shape[0], 1), targets - y_shift], -1)
    return _fit_from_moments(_weighted_second_moments(stacked, weights), x_shift, y_shift, precision, scale)


def padded_weighted_linear_regression(
    regressors: Tensor,
    inputs: Tensor,
    targets: Tensor,
    weights: Tensor,
    mask: Tensor,
    precision: Tensor,
    scale: Tensor,
    shift: Tensor,
) -> LinearGaussianFit:
    """:func:`weighted_linear_regression` of the valid steps of padded chains, without gathering them.

    The regressors of the fit are ``[regressors, inputs]``. Float64 CPU tensors outside
    autograd take a compiled kernel that reads the strided columns in place.

    Args:
        regressors: ``(N, T, a)``; inputs: ``(N, T, b)``; targets: ``(N, T, m)``.
        weights: ``(N, T, K)`` weight of every step for every component.
        mask: ``(N, T)`` valid steps (the others are left out, whatever their weights).
        precision: ``(a + b,)``; scale: ``(m, m)``, as in :func:`weighted_linear_regression`.
        shift: ``(a + b + m,)`` centre of the columns ``[regressors, inputs, targets]``; the
            fit does not depend on it, but sums about the data's mean do not cancel.
    """
    num_inputs = regressors.shape[-1] + inputs.shape[-1]
    x_shift, y_shift = shift[:num_inputs], shift[num_inputs:]
    centre = torch.cat([x_shift, shift.new_zeros(1), y_shift])
    if use_compiled(mask.numel(), regressors, inputs, targets, weights, shift):
        from .kernels import use_torch_threads, weighted_stacked_moments

        moments = regressors.new_empty(_MOMENT_CHUNKS, weights.shape[-1], centre.shape[0], centre.shape[0])
        use_torch_threads()
        weighted_stacked_moments(
            regressors.numpy(), inputs.numpy(), targets.numpy(), centre.numpy(), weights.numpy(), mask.numpy(), moments.numpy()
        )
        moments = moments.sum(0)
    else:
        columns = torch.cat([regressors, inputs, regressors.new_ones(*regressors.shape[:-1], 1), targets], -1) - centre
        valid_weights = torch.where(mask[..., None], weights, torch.zeros_like(weights))
        moments = _weighted_second_moments(columns.reshape(-1, centre.shape[0]), valid_weights.reshape(-1, weights.shape[-1]).T)
    return _fit_from_moments(moments, x_shift, y_shift, precision, scale)


def _fit_from_moments(moments: Tensor, x_shift: Tensor, y_shift: Tensor, precision: Tensor, scale: Tensor) -> LinearGaussianFit:
    """The MAP fit from ``moments (K, q, q)`` = sum_n w_kn z_n z_n^T of ``z = [x - x_shift, 1, y - y_shift]``."""
    dtype = moments.dtype
    num_inputs = x_shift.shape[0]
    total = moments[:, num_inputs, num_inputs]
    safe_total = total.clamp_min(torch.finfo(dtype).tiny)
    sums = moments[:, num_inputs]  # (K, q): weighted sums of every column
    means = sums / safe_total[:, None]
    # Scatter about each component's own mean, from the moments of the globally centred columns.
    scatter = moments - sums[:, :, None] * means[:, None, :]
    x_cols, y_cols = slice(0, num_inputs), slice(num_inputs + 1, None)
    sxx, syx, syy = scatter[:, x_cols, x_cols], scatter[:, y_cols, x_cols], scatter[:, y_cols, y_cols]
    factor = torch.linalg.cholesky(sxx + torch.diag(precision))
    coefficients = torch.cholesky_solve(syx.transpose(1, 2), factor).transpose(1, 2)
    # At the MAP coefficients, residual scatter plus the prior's C P C^T is Syy - C Sxy.
    covariances = (syy - coefficients @ syx.transpose(1, 2) + scale) / safe_total[:, None, None]
    covariances = 0.5 * (covariances + covariances.transpose(1, 2))
    x_mean, y_mean = means[:, x_cols], means[:, y_cols]
    intercepts = y_mean + y_shift - torch.einsum("kmp,kp->km", coefficients, x_mean + x_shift)
    return LinearGaussianFit(coefficients, intercepts, covariances, total)


def _weighted_second_moments(columns: Tensor, weights: Tensor) -> Tensor:
    """``(K, q, q)`` sum_n w_kn z_n z_n^T of ``columns (n, q)``, in chunks of samples (memory bound)."""
    moments = columns.new_zeros(weights.shape[0], columns.shape[1], columns.shape[1])
    for start in range(0, columns.shape[0], _CHUNK):
        block = columns[start : start + _CHUNK]
        moments += (weights[:, start : start + _CHUNK, None] * block).transpose(1, 2) @ block
    return moments


def whitened_residual_log_density(
    regressors: Tensor, inputs: Tensor, targets: Tensor, whitening: Tensor, constant: Tensor
) -> Tensor:
    """``(N, T, K)`` ``constant_k - |G_k z|^2 / 2`` for ``z = [regressors, inputs, 1, targets]``.

    With ``G_k = L_k^{-1} [-C_k, I]`` (L_k the Cholesky factor of the residual covariance)
    and ``constant_k = -log|L_k| - m/2 log 2 pi`` this is the log density of every
    step under every component of a linear-Gaussian regression. Differentiable; float64
    CPU tensors outside autograd take a compiled kernel that never stacks the columns.

    Args:
        regressors: ``(N, T, a)``; inputs: ``(N, T, b)``; targets: ``(N, T, m)``.
        whitening: ``(K, r, a + b + 1 + m)``; constant: ``(K,)``.
    """
    if use_compiled(regressors.shape[:-1].numel(), regressors, inputs, targets, whitening, constant):
        from .kernels import use_torch_threads, whitened_residual_log_density as kernel

        out = regressors.new_empty(*regressors.shape[:2], whitening.shape[0])
        use_torch_threads()
        kernel(regressors.numpy(), inputs.numpy(), targets.numpy(), whitening.contiguous().numpy(), constant.contiguous().numpy(), out.numpy())
        return out
    columns = torch.cat([regressors, inputs, regressors.new_ones(*regressors.shape[:-1], 1), targets], -1)
    whitened = columns @ whitening.reshape(-1, whitening.shape[-1]).T
    squares = whitened.square().reshape(*whitened.shape[:-1], whitening.shape[0], whitening.shape[1]).sum(-1)
    return constant - 0.5 * squares


def linear_gaussian_log_prior(coefficients: Tensor, covariances: Tensor, precision: Tensor, scale: Tensor) -> Tensor:
    """``(K,)`` log prior density of :func:`weighted_linear_regression` (up to a constant)."""
    inner = torch.einsum("kmp,p,kqp->kmq", coefficients, precision, coefficients) + scale
    return -0.5 * torch.diagonal(torch.linalg.solve(covariances, inner), dim1=-2, dim2=-1).sum(-1)
