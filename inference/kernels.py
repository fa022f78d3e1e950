"""Compiled CPU kernels (numba) for the loops over steps that dominate EM.

They run for float64 CPU tensors outside autograd (:func:`inference.dispatch.use_compiled`);
the torch code they stand in for is what gradients and other devices use, and the
tests check that both agree. Each kernel is parallel over chains or chunks of
samples on as many threads as torch uses (:func:`use_torch_threads`), so a
process-pool worker limited to one torch thread stays on one core. Scalar
``math.exp`` and ``math.log`` calls keep a loop scalar: the kernels take
:func:`exp_nonpositive` and :func:`log_positive`, which vectorise (with numpy's
error model, so that a division carries no zero check either). Loops that must
vectorise index unsigned (:func:`_at`): numba's wraparound of negative signed
indices is a select per access that keeps them scalar.

The forward-backward kernel runs in probability space with per-step
normalisation. It shifts each step's log transitions and log likelihoods by their
maxima before exponentiating them, so nothing overflows. A chain whose normaliser
underflows (every path less likely than 1e-308 relative to the step's best
entries), or whose transitions hold entries below e^-700 relative to the step's
largest (structural zeros among them), is marked, and the caller recomputes it in
log space with :func:`log_forward_backward` (see ``inference.messages._kernel_forward_backward``).
At 10^6 steps it is bound by memory: K = 10's transitions and xi are 800 MB each,
which it reads and writes about twice (``benchmarks/forward_backward.py``).
"""

from __future__ import annotations

import math
import os
import tempfile
import warnings
from pathlib import Path

import numba
import numpy as np
import torch
from llvmlite import ir
from numba.core import cgutils, types
from numba.extending import intrinsic

# The workqueue layer starts plain threads: it neither competes with torch's OpenMP
# pool nor needs TBB. An explicit NUMBA_THREADING_LAYER wins.
if "NUMBA_THREADING_LAYER" not in os.environ:
    numba.config.THREADING_LAYER = "workqueue"


def _cache_probe() -> None:
    """A function of this file for :func:`_numba_cache` to try numba's cache locators with."""


def _cache_directories() -> list[Path]:
    """Where the kernels' cache may go when numba finds no place itself, in order of preference."""
    user_cache = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return [Path(user_cache) / "phasemodels", Path(tempfile.gettempdir()) / f"phasemodels-numba-{os.getuid()}"]


def _numba_cache() -> bool:
    """Whether the kernels are cached on disk; points numba at a writable directory where needed.

    numba caches beside this file (``__pycache__``), in ``NUMBA_CACHE_DIR`` when the
    user sets it, or in its user-wide cache directory, and refuses ``cache=True``
    with a RuntimeError where it can write none of them (a read-only install and an
    unwritable home). Then the cache goes to ``$XDG_CACHE_HOME/phasemodels`` (by
    default ``~/.cache/phasemodels``), else to a directory of the user's in the
    temporary directory; where none of these can be written either, the kernels are
    compiled anew in every process, with a warning.
    """
    try:
        numba.njit(cache=True)(_cache_probe)
        return True
    except RuntimeError:  # numba: "cannot cache function ...: no locator available"
        pass
    for directory in _cache_directories():
        try:
            directory.mkdir(mode=0o700, parents=True, exist_ok=True)
            tempfile.TemporaryFile(dir=directory).close()
        except OSError:
            continue
        numba.config.CACHE_DIR = str(directory)
        return True
    warnings.warn(
        "no writable directory for numba's cache (beside the package, NUMBA_CACHE_DIR, the user's cache "
        "directory, the temporary directory): the compiled kernels are compiled anew in every process; "
        "set NUMBA_CACHE_DIR to a writable directory to keep them",
        RuntimeWarning,
        stacklevel=2,
    )
    return False


_CACHE = _numba_cache()

_SPARSE_LOG_RATIO = -700.0  # smallest log transition, relative to its step's largest, kept in probability space
# Steps or samples the kernels process together, so that their loops over them vectorise.
_BLOCK = 128


def use_torch_threads() -> None:
    """Run the kernels on as many threads as torch's intra-op pool."""
    numba.set_num_threads(max(1, min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS)))


@intrinsic
def _prefetch(typingctx, array, index):
    """Ask the CPU to bring the cache line of ``array.flat[index]`` towards its caches (to L2),
    for reading; a hint, which never faults, so ``index`` may lie outside the array."""
    if not isinstance(array, types.Array) or not isinstance(index, types.Integer):
        return None

    def codegen(context, builder, signature, args):
        data = context.make_array(signature.args[0])(context, builder, args[0]).data
        address = builder.bitcast(builder.gep(data, [args[1]]), ir.IntType(8).as_pointer())
        i32 = ir.IntType(32)
        function = cgutils.get_or_insert_function(
            builder.module, ir.FunctionType(ir.VoidType(), [address.type, i32, i32, i32]), "llvm.prefetch.p0i8"
        )
        # read (0), moderate temporal locality (2: L2 and below), data cache (1)
        builder.call(function, [address, ir.Constant(i32, 0), ir.Constant(i32, 2), ir.Constant(i32, 1)])
        return context.get_dummy_value()

    return types.void(array, index), codegen


_ORDER_MASK = np.int64(0x7FFFFFFFFFFFFFFF)


@numba.njit(inline="always")
def _ordered_bits(bits):
    """The bits of a float64 (as int64) mapped so that integer order is the floats' order (-0 < +0,
    NaN beyond infinity); the map is its own inverse. Integer minima and maxima vectorise where
    float ones do not (without fastmath), and they give NaN, not drop it, where NaN is the largest."""
    return bits ^ ((bits >> 63) & _ORDER_MASK)


@numba.njit(inline="always")
def _at(index):
    """An index known to be non-negative, as unsigned: signed indices carry numba's wraparound for
    negative ones, a select per access that keeps the loops over them from vectorising."""
    return np.uint64(index)


# The backward pass reads xi and the forward probabilities in descending order of steps, which the
# hardware prefetchers follow poorly: it asks for the data this many entries of xi ahead.
_PREFETCH_AHEAD = 2048


@numba.njit(parallel=True, cache=_CACHE, error_model="numpy")
def scaled_forward_backward(log_initial, log_transition, log_likelihood, lengths, gamma, xi, log_norm, norms):
    """Fill ``gamma (N,T,K)``, ``xi (N,T-1,K,K)`` (zero on padding) and ``log_norm (N,)``; ``norms (N,T)`` is scratch.

    Every potential comes in log space. Step t's terms ``log_transition[t-1, i, j] +
    log_likelihood[t, j]`` are shifted by the sum of the two maxima and exponentiated
    ``_BLOCK`` steps at a time into xi itself (the exponentials vectorise), so nothing
    overflows, whether or not the transitions are normalised. ``log_norm[n]`` receives
    chain n's log marginal likelihood, or NaN when the chain must be recomputed in
    log space. During the forward pass ``gamma`` holds the normalised forward
    probabilities and ``xi`` the scaled products of transition and likelihood, which
    the backward pass reads before overwriting both in place: each entry of xi costs
    one exponential, and xi is written once and then read and written once more
    (besides the outputs, only the normalisers ``norms`` have an entry per step). Every
    loop over entries indexes them unsigned, in flat views of the (C-contiguous)
    arrays, so that it vectorises.
    """
    num_chains, num_steps, num_states = log_likelihood.shape
    width = num_states * num_states
    flat_xi = xi.reshape(num_chains, xi.shape[1] * width)
    flat_transition = log_transition.reshape(num_chains, log_transition.shape[1] * width)
    flat_likelihood = log_likelihood.reshape(num_chains, num_steps * num_states)
    flat_gamma = gamma.reshape(num_chains, num_steps * num_states)
    ahead_steps = max(1, _PREFETCH_AHEAD // width)
    for n in numba.prange(num_chains):
        length = lengths[n]
        gamma[n, length:] = 0.0  # padding; the caller need not clear the outputs
        xi[n, max(length - 1, 0):] = 0.0
        pair = flat_xi[n]  # step t's entries start at (t - 1) * width
        transition = flat_transition[n]
        transition_bits = transition.view(np.int64)
        likelihood = flat_likelihood[n]
        alpha = flat_gamma[n]  # the forward probabilities, then gamma
        norm = norms[n]
        shifts = np.empty(_BLOCK)
        column = np.empty(num_states)
        accumulated = np.empty(num_states)
        failed = False
        log_total = 0.0
        shift = -np.inf
        for j in range(num_states):
            shift = max(shift, log_initial[n, j] + likelihood[j])
        if not np.isfinite(shift):
            failed = True
        else:
            log_total += shift
            total = 0.0
            for j in range(num_states):
                value = math.exp(log_initial[n, j] + likelihood[j] - shift)
                alpha[j] = value
                total += value
            norm[0] = total
            for j in range(num_states):
                alpha[j] /= total
        for start in range(1, length, _BLOCK):
            if failed:
                break
            count = min(_BLOCK, length - start)
            block = (start - 1) * width
            # The block's log terms less their step's maxima, written where their exponentials go.
            for b in range(count):
                t = start + b
                entries = (t - 1) * width
                largest = np.int64(-0x7FFFFFFFFFFFFFFF)
                smallest = np.int64(0x7FFFFFFFFFFFFFFF)
                for e in range(width):
                    key = _ordered_bits(transition_bits[_at(entries + e)])
                    largest = key if key > largest else largest
                    smallest = key if key < smallest else smallest
                largest_value = np.int64(_ordered_bits(largest)).view(np.float64)
                smallest_value = np.int64(_ordered_bits(smallest)).view(np.float64)
                l_shift = -np.inf
                for j in range(num_states):
                    value = likelihood[_at(t * num_states + j)]
                    l_shift = value if value > l_shift else l_shift
                # An entry below e^-700 of its step's largest (a structural zero among them),
                # or a non-finite maximum (NaN included), sends the chain to log space.
                if not (smallest_value - largest_value >= _SPARSE_LOG_RATIO and l_shift - l_shift == 0.0):
                    failed = True
                shifts[b] = largest_value + l_shift
                for j in range(num_states):
                    column[j] = likelihood[_at(t * num_states + j)] - l_shift
                for i in range(num_states):
                    row = entries + i * num_states
                    for j in range(num_states):
                        pair[_at(row + j)] = (transition[_at(row + j)] - largest_value) + column[j]
            if failed:
                break
            for e in range(count * width):
                pair[_at(block + e)] = exp_nonpositive_fused(pair[_at(block + e)])
            for b in range(count):
                t = start + b
                entries = (t - 1) * width
                for j in range(num_states):
                    accumulated[j] = 0.0
                for i in range(num_states):
                    previous = alpha[_at((t - 1) * num_states + i)]
                    row = entries + i * num_states
                    for j in range(num_states):
                        accumulated[j] += previous * pair[_at(row + j)]
                total = 0.0
                for j in range(num_states):
                    total += accumulated[j]
                if not (total > 0.0 and total < np.inf):
                    failed = True
                    break
                norm[t] = total
                log_total += shifts[b]
                inverse = 1.0 / total
                for j in range(num_states):
                    alpha[_at(t * num_states + j)] = accumulated[j] * inverse
        if failed:
            log_norm[n] = np.nan
            continue
        beta = np.ones(num_states)
        weight = np.empty(num_states)
        for t in range(length - 1, 0, -1):
            entries = (t - 1) * width
            if t > ahead_steps:
                for e in range(0, width, 8):  # a cache line holds 8 entries
                    _prefetch(pair, entries - ahead_steps * width + e)
                _prefetch(alpha, (t - 1 - ahead_steps) * num_states)
                _prefetch(norm, t - ahead_steps)
            inverse = 1.0 / norm[t]
            for j in range(num_states):
                weight[j] = beta[j] * inverse
            for i in range(num_states):
                previous = alpha[_at((t - 1) * num_states + i)]
                row = entries + i * num_states
                total = 0.0
                for j in range(num_states):
                    value = pair[_at(row + j)] * weight[j]
                    pair[_at(row + j)] = previous * value
                    total += value
                accumulated[i] = total
            for j in range(num_states):
                alpha[_at(t * num_states + j)] *= beta[j]
            for i in range(num_states):
                beta[i] = accumulated[i]
        for j in range(num_states):
            alpha[j] *= beta[j]
        for t in range(length):
            log_total += log_positive(norm[t])
        log_norm[n] = log_total


_SMALLEST_NORMAL_LOG = -708.0  # exp of anything below is subnormal (or zero)


@numba.njit(cache=_CACHE, inline="always")
def _exp_flushed(x):
    """:func:`exp_nonpositive`, but 0 where ``exp(x)`` is below the smallest normal number.

    Where structural zeros (-inf) abound, subnormal intermediates, which cost the CPU
    a hundred cycles each, would dominate; the values dropped are below 1e-307 of sums
    that are at least 1.
    """
    value = exp_nonpositive(x if x > _SMALLEST_NORMAL_LOG else _SMALLEST_NORMAL_LOG)
    return value if x > _SMALLEST_NORMAL_LOG else 0.0


@numba.njit(cache=_CACHE, inline="always", error_model="numpy")
def _exp_rows(terms, rows, columns, shift, total):
    """Exponentials of a flat ``rows x columns`` buffer ``terms``, each shifted by its row's largest
    entry: ``terms`` is overwritten by them, ``shift[r]`` receives the row's largest (0 for an all
    -inf row) and ``total[r]`` their sum, so that ``log sum exp`` of row r is ``shift[r] + log(total[r])``.
    The exponentials run in one flat loop so that they vectorise."""
    for r in range(rows):
        largest = -np.inf
        for c in range(columns):
            value = terms[r * columns + c]
            largest = value if value > largest else largest
        shift[r] = largest if largest > -np.inf else 0.0
    for r in range(rows):
        for c in range(columns):
            terms[r * columns + c] -= shift[r]
    for e in range(rows * columns):
        terms[e] = _exp_flushed(terms[e])
    for r in range(rows):
        value = 0.0
        for c in range(columns):
            value += terms[r * columns + c]
        total[r] = value


@numba.njit(cache=_CACHE, inline="always", error_model="numpy")
def _log_of_shifted(shift, total):
    """``shift + log(total)``, -inf where ``total`` is 0 (a sum of nothing but structural zeros)."""
    return shift + log_positive(total) if total > 0.0 else -np.inf


@numba.njit(parallel=True, cache=_CACHE, error_model="numpy")
def log_forward_backward(log_initial, log_transition, log_likelihood, lengths, chains, gamma, xi, log_norm):
    """The forward-backward recursion in log space for the chains ``chains``, written into
    ``gamma (N,T,K)``, ``xi (N,T-1,K,K)`` (zero on padding) and ``log_norm (N,)``.

    What :func:`scaled_forward_backward` leaves to log space: every sum over states
    shifts its terms by their largest, so no state is dropped however unlikely it
    becomes (with structural zeros, a dropped state could never be refilled), and
    the result equals the pairwise reduction of ``inference.messages.log_partition``
    and its gradient up to round-off. The backward pass takes xi from the
    exponentials of its own sums (``xi_ij = gamma_i e_ij / sum_j e_ij``), so a step
    costs about 2 K^2 exponentials. A chain with no possible path gets ``log_norm``
    -inf and NaN posteriors.
    """
    num_states = log_likelihood.shape[2]
    for c in numba.prange(chains.shape[0]):
        n = chains[c]
        length = lengths[n]
        gamma[n, length:] = 0.0
        xi[n, max(length - 1, 0):] = 0.0
        alpha = np.empty((length, num_states))
        terms = np.empty(num_states * num_states)
        beta = np.zeros(num_states)
        after = np.empty(num_states)
        shift = np.empty(num_states)
        total = np.empty(num_states)
        for j in range(num_states):
            alpha[0, j] = log_initial[n, j] + log_likelihood[n, 0, j]
        for t in range(1, length):
            for j in range(num_states):  # row j of terms: what flows into state j
                for i in range(num_states):
                    terms[j * num_states + i] = alpha[t - 1, i] + log_transition[n, t - 1, i, j]
            _exp_rows(terms, num_states, num_states, shift, total)
            for j in range(num_states):
                alpha[t, j] = _log_of_shifted(shift[j], total[j]) + log_likelihood[n, t, j]
        for j in range(num_states):
            terms[j] = alpha[length - 1, j]
        _exp_rows(terms, 1, num_states, shift, total)
        log_total = _log_of_shifted(shift[0], total[0])
        log_norm[n] = log_total
        if not np.isfinite(log_total):
            gamma[n, :length] = np.nan
            xi[n, : max(length - 1, 0)] = np.nan
            continue
        for j in range(num_states):
            gamma[n, length - 1, j] = _exp_flushed(alpha[length - 1, j] - log_total)
        for t in range(length - 1, 0, -1):
            for j in range(num_states):
                after[j] = log_likelihood[n, t, j] + beta[j]
            for i in range(num_states):  # row i of terms: where state i goes
                for j in range(num_states):
                    terms[i * num_states + j] = log_transition[n, t - 1, i, j] + after[j]
            _exp_rows(terms, num_states, num_states, shift, total)
            for i in range(num_states):
                beta[i] = _log_of_shifted(shift[i], total[i])
                weight = _exp_flushed(alpha[t - 1, i] + beta[i] - log_total)
                gamma[n, t - 1, i] = weight
                weight = weight / total[i] if total[i] > 0.0 else 0.0
                for j in range(num_states):
                    xi[n, t - 1, i, j] = weight * terms[i * num_states + j]


# exp(x) = 2^k exp(r) with x = k ln 2 + r, |r| <= ln 2 / 2; ln 2 is split so that k * _LN2_HIGH is exact.
_LOG2_E = 1.4426950408889634
_LN2_HIGH = 6.93147180369123816490e-01
_LN2_LOW = 1.90821492927058770002e-10


@numba.njit(inline="always")
def _exp_terms(x):
    """The arithmetic of :func:`exp_nonpositive`, inlined into its callers (so it takes their fastmath flags)."""
    x = -746.0 if x < -746.0 else x  # exp(-746) rounds to 0; a select (NaN stays), where max() keeps loops scalar
    k = math.floor(x * _LOG2_E + 0.5)
    r = (x - k * _LN2_HIGH) - k * _LN2_LOW
    p = 1.0 / 6227020800.0
    p = p * r + 1.0 / 479001600.0
    p = p * r + 1.0 / 39916800.0
    p = p * r + 1.0 / 3628800.0
    p = p * r + 1.0 / 362880.0
    p = p * r + 1.0 / 40320.0
    p = p * r + 1.0 / 5040.0
    p = p * r + 1.0 / 720.0
    p = p * r + 1.0 / 120.0
    p = p * r + 1.0 / 24.0
    p = p * r + 1.0 / 6.0
    p = p * r + 0.5
    p = p * r + 1.0
    p = p * r + 1.0
    power = np.int64(k)
    half = power >> 1
    first = np.int64((half + 1023) << 52).view(np.float64)
    second = np.int64((power - half + 1023) << 52).view(np.float64)
    return p * first * second


@numba.njit(cache=_CACHE)
def exp_nonpositive(x):
    """``exp(x)`` for ``x <= 0`` (-inf included) within one unit in the last place, in code that vectorises.

    A call of ``math.exp`` per value keeps loops scalar; this range reduction, the
    Taylor polynomial of exp(r) to degree 13 (truncation below 2e-16 relative) and
    the power of two built from its bits (in two factors, so results reach the
    smallest subnormal) compile to SIMD instructions inside a loop.
    """
    return _exp_terms(x)


@numba.njit(cache=_CACHE, fastmath={"contract"})
def exp_nonpositive_fused(x):
    """:func:`exp_nonpositive` with its multiply-adds fused (FMA): about half the instructions.

    The same polynomial, evaluated with one rounding per Horner step instead of two,
    so it is as accurate (within one unit in the last place); its results may differ
    from :func:`exp_nonpositive`'s in the last bit. Only contraction is allowed: no
    reassociation, and infinities and NaN keep their meaning.
    """
    return _exp_terms(x)


# log(x) = k ln 2 + log(1 + f) with x = 2^k (1 + f), sqrt(1/2) <= 1 + f < sqrt(2).
_SQRT2 = 1.4142135623730951
_SMALLEST_NORMAL = 2.2250738585072014e-308
_TWO_54 = 18014398509481984.0


@numba.njit(cache=_CACHE, error_model="numpy")
def log_positive(x):
    """``log(x)`` for positive finite ``x`` (subnormals included) within one unit in the last place, in code that vectorises.

    Like :func:`exp_nonpositive`, it stands in for a scalar ``math.log`` call inside
    loops. The exponent and mantissa come from the bits, the mantissa is brought
    into [sqrt(1/2), sqrt(2)), and log(1 + f) = f - f^2/2 + s (f^2/2 + R(s^2)) with
    s = f / (2 + f), where R is the Taylor series of 2 atanh(s) / s - 2 to s^24
    (truncation below 1e-18 relative for |s| < 0.172). Zero, negative, infinite or
    NaN inputs give meaningless results: the callers never pass them.
    """
    tiny = x < _SMALLEST_NORMAL
    x = x * _TWO_54 if tiny else x
    bits = np.float64(x).view(np.int64)
    k = np.float64((bits >> 52) - 1023) - (54.0 if tiny else 0.0)
    m = np.int64((bits & 0xFFFFFFFFFFFFF) | 0x3FF0000000000000).view(np.float64)  # in [1, 2)
    high = m > _SQRT2
    m = 0.5 * m if high else m
    k = k + 1.0 if high else k
    f = m - 1.0
    s = f / (2.0 + f)
    z = s * s
    r = 2.0 / 25.0
    r = r * z + 2.0 / 23.0
    r = r * z + 2.0 / 21.0
    r = r * z + 2.0 / 19.0
    r = r * z + 2.0 / 17.0
    r = r * z + 2.0 / 15.0
    r = r * z + 2.0 / 13.0
    r = r * z + 2.0 / 11.0
    r = r * z + 2.0 / 9.0
    r = r * z + 2.0 / 7.0
    r = r * z + 2.0 / 5.0
    r = r * z + 2.0 / 3.0
    r = r * z
    half_square = 0.5 * f * f
    return k * _LN2_HIGH - ((half_square - (s * (half_square + r) + k * _LN2_LOW)) - f)


@numba.njit(cache=_CACHE, inline="always")
def _block_logits(weights, phi, count, logit, largest):
    """``logit[b] = weights . phi[:, b]`` for the first ``count`` samples of a block, and
    ``largest[b]`` raised to it (a comparison, which vectorises where ``max()`` does not)."""
    for b in range(count):
        logit[b] = 0.0
    for d in range(phi.shape[0]):
        w = weights[d]
        for b in range(count):
            logit[b] += w * phi[d, b]
    for b in range(count):
        largest[b] = logit[b] if logit[b] > largest[b] else largest[b]


@numba.njit(cache=_CACHE, inline="always", error_model="numpy")
def _block_log_softmax(weights, classes, reached, phi, count, log_prob, prob, log_norm, norm):
    """One row's log softmax ``log_prob[a]`` and softmax ``prob[a]`` of class ``classes[a]`` over its
    ``reached`` classes, for the first ``count`` samples of a block (``log_norm``, ``norm``: scratch)."""
    for b in range(count):
        log_norm[b] = -np.inf
        norm[b] = 0.0
    for a in range(reached):
        _block_logits(weights[classes[a]], phi, count, log_prob[a], log_norm)
    for a in range(reached):
        for b in range(count):
            prob[a, b] = exp_nonpositive(log_prob[a, b] - log_norm[b])
            norm[b] += prob[a, b]
    for b in range(count):
        log_norm[b] += log_positive(norm[b])
        norm[b] = 1.0 / norm[b]
    for a in range(reached):
        for b in range(count):
            prob[a, b] *= norm[b]
            log_prob[a, b] -= log_norm[b]


@numba.njit(parallel=True, cache=_CACHE, error_model="numpy")
def softmax_log_probabilities(features, weights, classes, class_counts, out):
    """``out[t, r, j] = log softmax_j(W_r phi_t)`` over the classes ``classes[r, :class_counts[r]]``, -inf elsewhere.

    ``features (n, D)``, ``weights (R, K, D)``, ``out (n, R, K)``. Samples are taken
    ``_BLOCK`` at a time, class-major, so the exponentials vectorise.
    """
    num_samples, dim = features.shape
    num_rows, num_classes, _ = weights.shape
    num_blocks = (num_samples + _BLOCK - 1) // _BLOCK
    num_tasks = min(num_blocks, 64)
    size = (num_blocks + num_tasks - 1) // num_tasks
    for task in numba.prange(num_tasks):
        phi = np.empty((dim, _BLOCK))
        result = np.empty((num_rows, num_classes, _BLOCK))
        log_prob = np.empty((num_classes, _BLOCK))
        prob = np.empty((num_classes, _BLOCK))
        log_norm = np.empty(_BLOCK)
        norm = np.empty(_BLOCK)
        for block in range(task * size, min(num_blocks, (task + 1) * size)):
            start = block * _BLOCK
            n = min(_BLOCK, num_samples - start)
            for d in range(dim):
                for b in range(n):
                    phi[d, b] = features[start + b, d]
            result[:] = -np.inf
            for r in range(num_rows):
                _block_log_softmax(weights[r], classes[r], class_counts[r], phi, n, log_prob, prob, log_norm, norm)
                for a in range(class_counts[r]):
                    j = classes[r, a]
                    for b in range(n):
                        result[r, j, b] = log_prob[a, b]
            for b in range(n):
                for r in range(num_rows):
                    for j in range(num_classes):
                        out[start + b, r, j] = result[r, j, b]


@numba.njit(cache=_CACHE, inline="always")
def _stacked_columns(regressors, inputs, targets, shift, block, z):
    """Load block ``block`` of ``_BLOCK`` steps (blocks numbered chain by chain) into ``z``.

    ``z[:, b] = [regressors, inputs, 1, targets][n, start + b] - shift`` for ``b < count``,
    column-major (``shift`` is zero at the constant); returns ``(n, start, count)``.
    """
    num_steps, dim_a = regressors.shape[1], regressors.shape[2]
    dim_b, dim_m = inputs.shape[2], targets.shape[2]
    blocks_per_chain = (num_steps + _BLOCK - 1) // _BLOCK
    n = block // blocks_per_chain
    start = (block - n * blocks_per_chain) * _BLOCK
    count = min(_BLOCK, num_steps - start)
    for c in range(dim_a):
        for b in range(count):
            z[c, b] = regressors[n, start + b, c] - shift[c]
    for c in range(dim_b):
        for b in range(count):
            z[dim_a + c, b] = inputs[n, start + b, c] - shift[dim_a + c]
    for b in range(count):
        z[dim_a + dim_b, b] = 1.0
    for c in range(dim_m):
        for b in range(count):
            z[dim_a + dim_b + 1 + c, b] = targets[n, start + b, c] - shift[dim_a + dim_b + 1 + c]
    return n, start, count


@numba.njit(parallel=True, cache=_CACHE, fastmath={"contract"})
def whitened_residual_log_density(regressors, inputs, targets, whitening, constant, out):
    """``out[n, t, k] = constant[k] - |G_k z_nt|^2 / 2`` with ``z = [regressors, inputs, 1, targets]``.

    ``regressors (N, T, a)``, ``inputs (N, T, b)``, ``targets (N, T, m)`` may be strided
    views; ``whitening (K, m, a + b + 1 + m)`` maps z to a whitened residual. This is a
    linear-Gaussian log density without concatenating its columns. Steps are taken
    ``_BLOCK`` at a time (blocks of all chains shared out among the threads), column-major,
    so the loops over them vectorise.
    """
    num_chains, num_steps, _ = regressors.shape
    num_components, rows, width = whitening.shape
    blocks_per_chain = (num_steps + _BLOCK - 1) // _BLOCK
    num_blocks = num_chains * blocks_per_chain
    num_tasks = min(num_blocks, 64)
    size = (num_blocks + num_tasks - 1) // num_tasks
    no_shift = np.zeros(width)
    for task in numba.prange(num_tasks):
        z = np.empty((width, _BLOCK))
        value = np.empty(_BLOCK)
        squares = np.empty(_BLOCK)
        for block in range(task * size, min(num_blocks, (task + 1) * size)):
            n, start, count = _stacked_columns(regressors, inputs, targets, no_shift, block, z)
            for k in range(num_components):
                for b in range(count):
                    squares[b] = 0.0
                for i in range(rows):
                    for b in range(count):
                        value[b] = 0.0
                    for c in range(width):
                        w = whitening[k, i, c]
                        for b in range(count):
                            value[b] += w * z[c, b]
                    for b in range(count):
                        squares[b] += value[b] * value[b]
                for b in range(count):
                    out[n, start + b, k] = constant[k] - 0.5 * squares[b]


@numba.njit(parallel=True, cache=_CACHE, fastmath={"reassoc", "contract"})
def weighted_stacked_moments(regressors, inputs, targets, shift, weights, mask, out):
    """``out[c, k]`` = sum over chunk c of the valid steps of ``weights[n, t, k] z z^T`` (``(C, K, q, q)``).

    ``z = [regressors, inputs, 1, targets] - shift`` (``shift (q,)`` zero at the
    constant) of ``regressors (N, T, a)``, ``inputs (N, T, b)``, ``targets (N, T, m)``,
    strided views allowed; ``mask (N, T)`` marks the valid steps. The chunks split
    blocks of ``_BLOCK`` steps of all chains, so one long chain is shared out too;
    within a block the loops run over its steps (class-major), and sums may be
    reassociated (round-off only).
    """
    num_chains, num_steps, _ = regressors.shape
    num_chunks, num_components, q, _ = out.shape
    blocks_per_chain = (num_steps + _BLOCK - 1) // _BLOCK
    num_blocks = num_chains * blocks_per_chain
    size = (num_blocks + num_chunks - 1) // num_chunks
    for c in numba.prange(num_chunks):
        z = np.empty((q, _BLOCK))
        weighted = np.empty((num_components, q, _BLOCK))
        sums = np.zeros((num_components, q, q))
        for block in range(c * size, min(num_blocks, (c + 1) * size)):
            n, start, count = _stacked_columns(regressors, inputs, targets, shift, block, z)
            for k in range(num_components):
                for b in range(count):
                    weighted[k, 0, b] = weights[n, start + b, k] if mask[n, start + b] else 0.0
                for i in range(q - 1, -1, -1):  # the weight itself is overwritten last
                    for b in range(count):
                        weighted[k, i, b] = weighted[k, 0, b] * z[i, b]
                for i in range(q):
                    for i2 in range(i, q):
                        total = 0.0
                        for b in range(count):
                            total += weighted[k, i, b] * z[i2, b]
                        sums[k, i, i2] += total
        for k in range(num_components):
            for i in range(q):
                for i2 in range(i, q):
                    out[c, k, i, i2] = sums[k, i, i2]
                    out[c, k, i2, i] = sums[k, i, i2]


@numba.njit(inline="always")
def _log_sum_exp(values, count):
    """``log sum exp`` of the first ``count`` entries of ``values`` (-inf when all are -inf)."""
    largest = -np.inf
    for i in range(count):
        largest = values[i] if values[i] > largest else largest
    if largest == -np.inf:
        return -np.inf
    total = 0.0
    for i in range(count):
        total += math.exp(values[i] - largest)
    return largest + math.log(total)


@numba.njit(parallel=True, cache=_CACHE)
def most_likely_paths(log_initial, log_transition, log_likelihood, lengths, paths, log_joint):
    """Viterbi's max-product recursion in log space: ``paths (N, T)`` (-1 on padding) and ``log_joint (N,)``.

    The same recursion as ``inference.messages.most_likely_path``: a state's best
    predecessor is the first of the largest candidates.
    """
    num_chains, num_steps, num_states = log_likelihood.shape
    for n in numba.prange(num_chains):
        length = lengths[n]
        back = np.zeros((max(length, 1), num_states), dtype=np.int64)
        score = np.empty(num_states)
        new = np.empty(num_states)
        for j in range(num_states):
            score[j] = log_initial[n, j] + log_likelihood[n, 0, j]
        for t in range(1, length):
            for j in range(num_states):
                best, argbest = -np.inf, 0
                for i in range(num_states):
                    candidate = score[i] + log_transition[n, t - 1, i, j]
                    if candidate > best:
                        best, argbest = candidate, i
                new[j] = best + log_likelihood[n, t, j]
                back[t, j] = argbest
            score[:] = new
        best, state = -np.inf, 0
        for j in range(num_states):
            if score[j] > best:
                best, state = score[j], j
        log_joint[n] = best
        paths[n, :] = -1
        for t in range(length - 1, -1, -1):
            paths[n, t] = state
            state = back[t, state]


@numba.njit(parallel=True, cache=_CACHE)
def forward_filter(log_initial, log_transition, log_likelihood, log_early, has_early, lengths, predicted, filtered, log_norm):
    """The online filter of ``inference.messages.forward_filter`` in log space, chain by chain.

    Fills ``predicted`` and ``filtered (N, T, K)`` (probabilities) and ``log_norm (N,)``;
    with ``has_early`` each step first conditions on ``log_early (N, T, K)``, the part of
    its likelihood known before its outcome. Padded steps repeat the last filtered
    probabilities, as the torch code does.
    """
    num_chains, num_steps, num_states = log_likelihood.shape
    for n in numba.prange(num_chains):
        length = lengths[n]
        log_predicted = np.empty(num_states)
        log_filtered = np.empty(num_states)
        joint = np.empty(num_states)
        norm = _log_sum_exp(log_initial[n], num_states)
        for j in range(num_states):
            log_predicted[j] = log_initial[n, j] - norm
        total = 0.0
        for t in range(num_steps):
            valid = t < length
            if t > 0:
                for j in range(num_states):
                    if valid:
                        for i in range(num_states):
                            joint[i] = log_filtered[i] + log_transition[n, t - 1, i, j]
                        log_predicted[j] = _log_sum_exp(joint, num_states)
                    else:
                        log_predicted[j] = log_filtered[j]
            increment = 0.0
            if has_early:
                for j in range(num_states):
                    joint[j] = log_predicted[j] + log_early[n, t, j]
                evidence = _log_sum_exp(joint, num_states)
                for j in range(num_states):
                    log_predicted[j] = joint[j] - evidence
                increment += evidence
            if valid or t == 0:  # the torch code takes the first step's update even for an empty chain
                for j in range(num_states):
                    late = log_likelihood[n, t, j] - log_early[n, t, j] if has_early else log_likelihood[n, t, j]
                    joint[j] = log_predicted[j] + late
                evidence = _log_sum_exp(joint, num_states)
                for j in range(num_states):
                    log_filtered[j] = joint[j] - evidence
                if valid:
                    total += increment + evidence
            for j in range(num_states):
                predicted[n, t, j] = math.exp(log_predicted[j])
                filtered[n, t, j] = math.exp(log_filtered[j])
        log_norm[n] = total
