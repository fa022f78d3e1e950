"""Compiled CPU kernel for the scaled forward-backward recursion (numba).

The recursion runs in probability space with per-step normalisation, on inputs
that were exponentiated after subtracting their per-step maxima, so nothing
overflows. When a step's normaliser underflows to zero (a chain whose every path
is less likely than 1e-308 relative to the step's best entries) the kernel marks
the chain and the caller recomputes it in log space; the caller also sends chains
with structural zeros in their transitions to log space (see
``inference.messages._kernel_forward_backward``).
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True)
def scaled_forward_backward(initial, transition, likelihood, lengths, gamma, xi, log_scale):
    """Fill ``gamma (N,T,K)``, ``xi (N,T-1,K,K)`` and ``log_scale (N,)`` in place.

    ``initial (N,K)``, ``transition (N,T-1,K,K)`` and ``likelihood (N,T,K)`` hold
    non-negative scaled potentials. ``log_scale[n]`` receives the sum of the log
    normalisers, or NaN when chain ``n`` underflowed.
    """
    num_chains, _, num_states = likelihood.shape
    for n in range(num_chains):
        length = lengths[n]
        alpha = np.empty((length, num_states))
        norms = np.empty(length)
        total = 0.0
        for j in range(num_states):
            value = initial[n, j] * likelihood[n, 0, j]
            alpha[0, j] = value
            total += value
        failed = not (total > 0.0 and total < np.inf)
        if not failed:
            norms[0] = total
            for j in range(num_states):
                alpha[0, j] /= total
        for t in range(1, length):
            if failed:
                break
            total = 0.0
            for j in range(num_states):
                acc = 0.0
                for i in range(num_states):
                    acc += alpha[t - 1, i] * transition[n, t - 1, i, j]
                value = acc * likelihood[n, t, j]
                alpha[t, j] = value
                total += value
            if not (total > 0.0 and total < np.inf):
                failed = True
                break
            norms[t] = total
            for j in range(num_states):
                alpha[t, j] /= total
        if failed:
            log_scale[n] = np.nan
            continue
        beta = np.ones(num_states)
        previous = np.empty(num_states)
        for j in range(num_states):
            gamma[n, length - 1, j] = alpha[length - 1, j]
        for t in range(length - 1, 0, -1):
            for i in range(num_states):
                previous[i] = 0.0
            for i in range(num_states):
                for j in range(num_states):
                    weight = transition[n, t - 1, i, j] * likelihood[n, t, j] * beta[j] / norms[t]
                    xi[n, t - 1, i, j] = alpha[t - 1, i] * weight
                    previous[i] += weight
            for i in range(num_states):
                beta[i] = previous[i]
                gamma[n, t - 1, i] = alpha[t - 1, i] * beta[i]
        acc = 0.0
        for t in range(length):
            acc += np.log(norms[t])
        log_scale[n] = acc
