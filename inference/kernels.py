"""Compiled CPU kernels (numba) for the loops over steps that dominate EM.

They run for float64 CPU tensors outside autograd (:func:`inference.dispatch.use_compiled`);
the torch code they stand in for is what gradients and other devices use, and the
tests check that both agree. Each kernel is parallel over chains or chunks of
samples on as many threads as torch uses (:func:`use_torch_threads`), so a
process-pool worker limited to one torch thread stays on one core. They take no
transcendental functions they can leave to torch, whose vectorised ``exp`` is
several times faster than a scalar one.

The forward-backward kernel runs in probability space with per-step
normalisation. It takes the transitions as probabilities (``exp`` of the log
transitions; normalised transitions lie in [0, 1]) and shifts the likelihoods by
their per-step maxima, so nothing overflows. A chain whose normaliser underflows
(every path less likely than 1e-308 relative to the step's best entries), or whose
transitions hold entries below e^-700 relative to the step's largest (structural
zeros among them) or overflow, is marked, and the caller recomputes it in log
space (see ``inference.messages._kernel_forward_backward``).
"""

from __future__ import annotations

import math
import os

import numba
import numpy as np
import torch

# The workqueue layer starts plain threads: it neither competes with torch's OpenMP
# pool nor needs TBB. An explicit NUMBA_THREADING_LAYER wins.
if "NUMBA_THREADING_LAYER" not in os.environ:
    numba.config.THREADING_LAYER = "workqueue"

_SPARSE_RATIO = math.exp(-700.0)  # smallest transition probability, relative to its step's largest, kept in probability space


def use_torch_threads() -> None:
    """Run the kernels on as many threads as torch's intra-op pool."""
    numba.set_num_threads(max(1, min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS)))


@numba.njit(parallel=True, cache=True)
def scaled_forward_backward(log_initial, transition, log_likelihood, lengths, gamma, xi, log_norm):
    """Fill ``gamma (N,T,K)``, ``xi (N,T-1,K,K)`` and ``log_norm (N,)``.

    ``transition`` holds exp(log transition) (in [0, 1] for normalised transitions);
    the initial and likelihood terms come in log space and are shifted by their
    per-step maxima here. ``log_norm[n]`` receives chain n's log marginal likelihood,
    or NaN when the chain must be recomputed in log space. ``gamma`` holds the scaled
    likelihoods during the forward pass.
    """
    num_chains, _, num_states = log_likelihood.shape
    for n in numba.prange(num_chains):
        length = lengths[n]
        alpha = np.empty((length, num_states))
        norms = np.empty(length)
        failed = False
        log_total = 0.0
        shift = -np.inf
        for j in range(num_states):
            shift = max(shift, log_initial[n, j] + log_likelihood[n, 0, j])
        if not np.isfinite(shift):
            failed = True
        else:
            log_total += shift
            total = 0.0
            for j in range(num_states):
                value = math.exp(log_initial[n, j] + log_likelihood[n, 0, j] - shift)
                alpha[0, j] = value
                total += value
            norms[0] = total
            for j in range(num_states):
                alpha[0, j] /= total
        for t in range(1, length):
            if failed:
                break
            largest = 0.0
            smallest = np.inf
            for i in range(num_states):
                for j in range(num_states):
                    value = transition[n, t - 1, i, j]
                    largest = max(largest, value)
                    smallest = min(smallest, value)
            l_shift = -np.inf
            for j in range(num_states):
                l_shift = max(l_shift, log_likelihood[n, t, j])
            # A zero or underflowing entry, or an overflowing one, sends the chain to log space.
            if not (smallest >= _SPARSE_RATIO * largest and largest < np.inf and smallest > 0.0 and np.isfinite(l_shift)):
                failed = True
                break
            log_total += l_shift
            total = 0.0
            for j in range(num_states):
                lik = math.exp(log_likelihood[n, t, j] - l_shift)
                gamma[n, t, j] = lik
                acc = 0.0
                for i in range(num_states):
                    acc += alpha[t - 1, i] * transition[n, t - 1, i, j]
                value = acc * lik
                alpha[t, j] = value
                total += value
            if not (total > 0.0 and total < np.inf):
                failed = True
                break
            norms[t] = total
            inverse = 1.0 / total
            for j in range(num_states):
                alpha[t, j] *= inverse
        if failed:
            log_norm[n] = np.nan
            continue
        beta = np.ones(num_states)
        previous = np.empty(num_states)
        for t in range(length - 1, 0, -1):
            for i in range(num_states):
                previous[i] = 0.0
            inverse = 1.0 / norms[t]
            for j in range(num_states):
                gamma_weight = gamma[n, t, j] * beta[j] * inverse
                for i in range(num_states):
                    weight = transition[n, t - 1, i, j] * gamma_weight
                    xi[n, t - 1, i, j] = alpha[t - 1, i] * weight
                    previous[i] += weight
            for j in range(num_states):
                gamma[n, t, j] = alpha[t, j] * beta[j]
            for i in range(num_states):
                beta[i] = previous[i]
        for j in range(num_states):
            gamma[n, 0, j] = alpha[0, j] * beta[j]
        for t in range(length):
            log_total += math.log(norms[t])
        log_norm[n] = log_total


@numba.njit(parallel=True, cache=True)
def shifted_logits(features, weights, offsets, out):
    """``out[t, r, j] = W_rj . phi_t + offsets[r, j]`` minus its maximum over j.

    ``offsets`` is 0 for allowed classes and -inf for structural zeros (written without
    branches, which keeps the loop fast).
    """
    num_samples, dim = features.shape
    num_rows, num_classes, _ = weights.shape
    for t in numba.prange(num_samples):
        for r in range(num_rows):
            largest = -np.inf
            for j in range(num_classes):
                value = offsets[r, j]
                for d in range(dim):
                    value += weights[r, j, d] * features[t, d]
                out[t, r, j] = value
                largest = max(largest, value)
            for j in range(num_classes):
                out[t, r, j] -= largest


@numba.njit(parallel=True, cache=True)
def normalise_softmax(log_probs, probs):
    """Turn shifted logits and their exponentials ``(n, R, K)`` into log-probabilities and probabilities."""
    num_samples, num_rows, num_classes = probs.shape
    for t in numba.prange(num_samples):
        for r in range(num_rows):
            total = 0.0
            for j in range(num_classes):
                total += probs[t, r, j]
            log_total, inverse = math.log(total), 1.0 / total
            for j in range(num_classes):
                log_probs[t, r, j] -= log_total
                probs[t, r, j] *= inverse


@numba.njit(parallel=True, cache=True)
def softmax_newton_terms(log_probs, probs, counts, free, pairs, objective, residual, curvature):
    """Per-sample terms of the softmax regression's expected log-likelihood and its derivatives.

    For counts ``(n, R, K)``: ``objective (C, R)`` accumulates sum_j counts log p over C
    chunks of samples; ``residual (n, R, K)`` = counts - total p on free classes (the
    gradient is residual^T phi); ``curvature (n, R, P)`` = total p_j (delta_jj2 - p_j2)
    for the class pairs ``pairs (P, 2)`` with both classes free (the negative Hessian
    block of a pair is curvature^T phi phi^T). ``free`` is 1.0 or 0.0 per (row, class).
    """
    num_samples, num_rows, num_classes = probs.shape
    num_chunks = objective.shape[0]
    size = (num_samples + num_chunks - 1) // num_chunks
    for c in numba.prange(num_chunks):
        for r in range(num_rows):
            accumulated = 0.0
            for t in range(c * size, min(num_samples, (c + 1) * size)):
                total = 0.0
                for j in range(num_classes):
                    count = counts[t, r, j]
                    total += count
                    accumulated += count * log_probs[t, r, j] if count > 0.0 else 0.0
                for j in range(num_classes):
                    residual[t, r, j] = free[r, j] * (counts[t, r, j] - total * probs[t, r, j])
                for q in range(pairs.shape[0]):
                    j, j2 = pairs[q, 0], pairs[q, 1]
                    same = 1.0 if j == j2 else 0.0
                    curvature[t, r, q] = free[r, j] * free[r, j2] * total * probs[t, r, j] * (same - probs[t, r, j2])
            objective[c, r] += accumulated


@numba.njit(parallel=True, cache=True)
def whitened_residual_log_density(regressors, inputs, targets, whitening, constant, out):
    """``out[n, t, k] = constant[k] - |G_k z_nt|^2 / 2`` with ``z = [regressors, inputs, 1, targets]``.

    ``regressors (N, T, a)``, ``inputs (N, T, b)``, ``targets (N, T, m)`` may be strided
    views; ``whitening (K, m, a + b + 1 + m)`` maps z to a whitened residual. This is a
    linear-Gaussian log density without concatenating its columns.
    """
    num_chains, num_steps, dim_a = regressors.shape
    dim_b, dim_m = inputs.shape[2], targets.shape[2]
    num_components, rows = whitening.shape[0], whitening.shape[1]
    z = np.empty((num_chains, dim_a + dim_b + 1 + dim_m))
    for n in numba.prange(num_chains):
        for t in range(num_steps):
            for c in range(dim_a):
                z[n, c] = regressors[n, t, c]
            for c in range(dim_b):
                z[n, dim_a + c] = inputs[n, t, c]
            z[n, dim_a + dim_b] = 1.0
            for c in range(dim_m):
                z[n, dim_a + dim_b + 1 + c] = targets[n, t, c]
            for k in range(num_components):
                squares = 0.0
                for i in range(rows):
                    value = 0.0
                    for c in range(z.shape[1]):
                        value += whitening[k, i, c] * z[n, c]
                    squares += value * value
                out[n, t, k] = constant[k] - 0.5 * squares
