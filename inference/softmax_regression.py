"""Weighted multinomial logistic regression with soft targets, solved by Newton's method.

Each of ``R`` independent rows has weights ``W_r (K, D)``; class ``reference[r]``
is pinned at zero so the softmax is identifiable. The objective of row r,

    sum_n sum_j counts[r, n, j] log softmax_j(W_r phi_n) - 1/2 sum_j sum_d precision_d W_rjd^2,

is concave; Newton steps with a backtracking line search run to convergence.

The objective depends on the counts only through two sufficient statistics, taken
in one pass before the iterations: the class sums ``C_rj = sum_n counts[r, n, j] phi_n``
and the totals ``t_rn = sum_j counts[r, n, j]``, since

    sum_j counts_j log softmax_j(W phi) = sum_j counts_j W_j . phi - t log Z(W phi).

So each Newton pass over float64 CPU samples (a compiled kernel) reads the features and
the ``(n, R)`` totals, not the ``(n, R, K)`` counts, writes nothing per sample, takes only
the rows still iterating and skips the blocks of samples whose totals in a row are zero;
only the pass at the result writes the ``(n, R, K)`` log probabilities, which the next
E-step takes. The iterates are Newton's, as before, to round-off.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import torch
from torch import Tensor

from .dispatch import use_compiled

# Rows of the Hessian accumulate over at most this many samples at a time (memory bound).
_CHUNK = 1 << 16
# The compiled Newton statistics are summed over this many chunks of samples (one per task).
_KERNEL_CHUNKS = 16
# Samples the compiled passes of this module take together, class-major, so that their loops vectorise.
_BLOCK = 128
# Fits whose samples have zero totals in at least this share of the rows (hard labels, ordered
# or sticking chains) take the samples grouped by their heaviest row, so that whole blocks of a
# pass skip the rows they do not weigh on.
_SPARSE_SHARE = 0.5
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

    Each row takes Newton steps until its decrement meets the tolerance and then stops,
    while the others go on. If any row moved, every row that met the tolerance takes the
    Newton step from where it stopped as well, checked by the pass that writes the log
    probabilities at the result (a row whose objective that step would lower keeps its
    last iterate). So every row ends one quadratic step beyond the tolerance, where the
    same iterations taken in lockstep left the rows that converged before the last one
    (and only those), at a pass per row less.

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
            has them (an E-step computed them): returned as they are when no row moves.
    """
    num_rows, num_classes, dim = initial_weights.shape
    if allowed is None:
        allowed = torch.ones(num_rows, num_classes, dtype=torch.bool, device=features.device)
    rows = torch.arange(num_rows, device=features.device)
    free = allowed.clone()
    free[rows, reference] = False
    weights = initial_weights * free[..., None]
    if not torch.equal(weights, initial_weights):  # nonzero reference weights: the given values do not hold
        log_probabilities = None
    counts = counts.transpose(0, 1)  # (n, R, K): one sample's counts together
    if use_compiled(features.shape[0], features, counts, initial_weights):
        class_sums, totals = _count_sums(features, counts)
        passes = _bind(_CompiledSums(features, totals, allowed, free), class_sums)
    else:  # per-sample terms, whose residuals cancel before they are summed (what float32 needs)
        passes = _sample_passes(features, counts, allowed)
    problem = _Problem(precision, free, dim)
    every = torch.ones(num_rows, dtype=torch.bool, device=features.device)
    state, step, met, iterations, moved = problem.newton(passes, problem.evaluate(passes, weights, every, every), tol, max_iter)
    converged = bool(met.all())
    if not bool(moved.any()):
        if log_probabilities is None:
            log_probabilities = passes(state.weights, ~every, ~every, True).log_probs
        return SoftmaxFit(state.weights, state.objective, iterations, converged, log_probabilities)
    last, values = problem.evaluate(passes, state.weights + met[:, None, None] * step, every, ~every, True)
    kept = problem.no_worse(last, state) | ~met
    if not bool(kept.all()):  # (round-off at the optimum, if anything)
        last, values = problem.evaluate(passes, torch.where(kept[:, None, None], last.weights, state.weights), every, ~every, True)
    return SoftmaxFit(last.weights, last.objective, iterations, converged, values)


class _Sums(NamedTuple):
    """What one pass over samples gives for the rows it evaluates (the others' entries are meaningless).

    Attributes:
        log_norm: ``(R,)`` sum_n t log Z(W phi_n).
        magnitude: ``(R,)`` sum_n t |log Z|.
        expected: ``(R, K, D)`` sum_n t softmax(W phi_n) phi_n^T.
        curvature: ``(R, K*D, K*D)`` sum_n t (diag p - p p^T) (x) phi phi^T, or None where no row takes it.
        log_probs: ``(n, R, K)`` log softmax at the weights, from a pass that writes them, else None.
    """

    log_norm: Tensor
    magnitude: Tensor
    expected: Tensor
    curvature: Tensor | None
    log_probs: Tensor | None


class _Pass(NamedTuple):
    """One pass of a fit: ``fit (R,)`` unpenalised expected log-likelihood, ``magnitude (R,)`` the size
    of the sums it is a difference of (its round-off is relative to it), ``score (R, K, D)`` its gradient,
    ``curvature`` and ``log_probs`` as in :class:`_Sums`."""

    fit: Tensor
    magnitude: Tensor
    score: Tensor
    curvature: Tensor | None
    log_probs: Tensor | None


class _State(NamedTuple):
    """An iterate: ``weights (R, K, D)``, penalised ``objective (R,)``, ``gradient (R, K*D)``, the
    objective's round-off ``scale (R,)``, the Cholesky ``factor`` of the negative Hessian where the
    pass took it (else None) and the rows whose Hessian was not positive definite (``singular``,
    whose factor is an identity)."""

    weights: Tensor
    objective: Tensor
    gradient: Tensor
    scale: Tensor
    singular: Tensor
    factor: Tensor | None = None


def _bind(sums, class_sums: Tensor):
    """The pass function of the objective with class sums ``C (R, K, D)`` and the totals of ``sums``
    (a :class:`_CompiledSums`): fit = sum_j W_j . C_j - sum t log Z, score = C - sum t p phi^T."""

    def passes(weights: Tensor, active: Tensor, curvature: Tensor, write: bool = False) -> _Pass:
        result = sums(weights, active, curvature, write)
        linear = (weights * class_sums).sum((-2, -1))
        return _Pass(linear - result.log_norm, linear.abs() + result.magnitude, class_sums - result.expected,
                     result.curvature, result.log_probs)

    return passes


def _sample_passes(features: Tensor, counts: Tensor, allowed: Tensor):
    """The torch pass function of ``counts (n, R, K)``, from the per-sample terms (every row, every pass)."""
    totals = counts.sum(-1)

    def passes(weights: Tensor, active: Tensor, curvature: Tensor, write: bool = False) -> _Pass:
        log_probs = masked_log_softmax(torch.einsum("nd,rkd->nrk", features, weights), allowed)
        fit = torch.where(counts > 0, counts * log_probs, torch.zeros_like(log_probs)).sum((0, 2))
        probs = log_probs.exp()
        score = torch.einsum("nrk,nd->rkd", counts - totals[..., None] * probs, features)
        hessian = _negative_hessian(features, probs, totals) if bool((curvature & active).any()) else None
        return _Pass(fit, torch.zeros_like(fit), score, hessian, log_probs if write else None)

    return passes


def _count_sums(features: Tensor, counts: Tensor) -> tuple[Tensor, Tensor]:
    """``(R, K, D)`` class sums sum_n counts[n, r, j] phi_n and ``(n, R)`` totals sum_j counts[n, r, j]
    of ``counts (n, R, K)``, in one compiled pass (:func:`_count_sums_kernel`)."""
    from .kernels import use_torch_threads

    num_samples, num_rows, num_classes = counts.shape
    dim = features.shape[1]
    totals = features.new_empty(num_samples, num_rows)
    sums = features.new_empty(_KERNEL_CHUNKS, dim, num_rows * num_classes)
    use_torch_threads()
    _kernels().count_sums(
        features.contiguous().numpy(), counts.contiguous().reshape(num_samples, -1).numpy(), num_classes, totals.numpy(), sums.numpy()
    )
    return sums.sum(0).T.reshape(num_rows, num_classes, dim), totals


class _CompiledSums:
    """:class:`_Sums` of ``features (n, D)`` weighted by ``totals (n, R)``, by :func:`_newton_sums_kernel`.

    A pass takes only the rows it is asked for and skips, block by block, the rows whose
    totals there are zero. Where at least :data:`_SPARSE_SHARE` of the totals are zero (hard
    labels, ordered or sticking chains) the passes take the samples grouped by their
    heaviest row, so that most blocks weigh on one row; a pass that writes the log
    probabilities computes every row of every sample, in the given order.
    """

    def __init__(self, features: Tensor, totals: Tensor, allowed: Tensor, free: Tensor):
        num_samples, num_rows = totals.shape
        num_classes, dim = allowed.shape[1], features.shape[1]
        self.features, self.totals = features.contiguous(), totals.contiguous()
        self.grouped_features, self.grouped_totals = self.features, self.totals
        weighed = totals > 0
        if int(weighed.sum()) <= (1 - _SPARSE_SHARE) * weighed.numel():
            # (the sums do not depend on the order of their terms, beyond round-off)
            order = torch.argsort(totals.argmax(1), stable=True)
            self.grouped_features, self.grouped_totals = self.features[order], self.totals[order]
        classes, class_counts = _reached_classes(allowed)
        pairs, pair_columns, self.pair_counts = _free_pairs(allowed, free)
        self.layout = [x.contiguous().numpy() for x in (classes, class_counts)]
        self.pair_layout = [x.contiguous().numpy() for x in (pairs, pair_columns)]
        self.shape = (num_samples, num_rows, num_classes, dim)
        self.log_norms = features.new_empty(_KERNEL_CHUNKS, num_rows)
        self.magnitudes = features.new_empty(_KERNEL_CHUNKS, num_rows)
        self.expected = features.new_empty(_KERNEL_CHUNKS, num_rows, num_classes, dim)
        self.moments = features.new_empty(_KERNEL_CHUNKS, num_rows, num_classes * (num_classes + 1) // 2, dim * (dim + 1) // 2)

    def __call__(self, weights: Tensor, active: Tensor, curvature: Tensor, write: bool = False) -> _Sums:
        from .kernels import use_torch_threads

        num_samples, num_rows, num_classes, dim = self.shape
        taken = curvature & active
        log_probs = self.features.new_empty((num_samples, num_rows, num_classes) if write else (1, 1, 1))
        features, totals = (self.features, self.totals) if write else (self.grouped_features, self.grouped_totals)
        use_torch_threads()
        _kernels().newton_sums(
            features.numpy(), totals.numpy(), weights.contiguous().numpy(), *self.layout, active.contiguous().numpy(),
            *self.pair_layout, (self.pair_counts * taken).numpy(), write, log_probs.numpy(),
            self.log_norms.numpy(), self.magnitudes.numpy(), self.expected.numpy(), self.moments.numpy(),
        )
        hessian = _hessian_from_pair_moments(self.moments.sum(0), num_classes, dim) if bool(taken.any()) else None
        return _Sums(self.log_norms.sum(0), self.magnitudes.sum(0), self.expected.sum(0), hessian, log_probs if write else None)


class _Problem:
    """The prior, the fixed entries and the Newton steps of one fit."""

    def __init__(self, precision: Tensor, free: Tensor, dim: int):
        num_rows, num_classes = free.shape
        self.precision, self.shape = precision, (num_rows, num_classes, dim)
        self.free_flat = free[..., None].expand(-1, -1, dim).reshape(num_rows, -1)
        # Fixed entries get an identity block in the Hessian, so their step is exactly zero.
        fixed = ~self.free_flat
        self.fixed_block = fixed[:, :, None] | fixed[:, None, :]
        self.fixed_diagonal = torch.diag_embed(fixed.to(precision.dtype))
        self.prior_curvature = torch.diag(precision.repeat(num_classes))
        self.identity = torch.eye(num_classes * dim, dtype=precision.dtype, device=precision.device)

    def evaluate(self, passes, at: Tensor, active: Tensor, curvature: Tensor, write: bool = False):
        """The iterate at ``at`` for the rows ``active``, with a factor for the rows ``curvature``
        (the others factor an identity); with ``write`` also the log probabilities there."""
        result = passes(at, active, curvature, write)
        objective = result.fit - 0.5 * (self.precision * at.square()).sum((-2, -1))
        gradient = (result.score - self.precision * at).reshape(self.shape[0], -1) * self.free_flat
        state = _State(at, objective, gradient, objective.abs() + result.magnitude, torch.zeros_like(active))
        if result.curvature is not None:
            taken = (curvature & active)[:, None, None]
            hessian = (result.curvature + self.prior_curvature).masked_fill(self.fixed_block, 0.0) + self.fixed_diagonal
            factor, info = torch.linalg.cholesky_ex(torch.where(taken, hessian, self.identity))
            singular = (info != 0) | ~torch.isfinite(factor).all(-1).all(-1)
            state = state._replace(factor=torch.where(singular[:, None, None], self.identity, factor), singular=singular)
        return (state, result.log_probs) if write else state

    @staticmethod
    def no_worse(new: _State, old: _State) -> Tensor:
        """Rows whose objective at ``new`` is at least that at ``old``, to round-off."""
        return new.objective >= old.objective - _ROUND_OFF * (1 + torch.maximum(new.scale, old.scale))

    @staticmethod
    def select(rows: Tensor, new: _State, old: _State) -> _State:
        """``new`` in ``rows`` and ``old`` elsewhere (``new``'s factor, which holds for ``rows``)."""
        def pick(a, b):
            return torch.where(rows.reshape(-1, *[1] * (a.dim() - 1)), a, b)

        factor = old.factor if new.factor is None else new.factor if old.factor is None else pick(new.factor, old.factor)
        return _State(pick(new.weights, old.weights), pick(new.objective, old.objective), pick(new.gradient, old.gradient),
                      pick(new.scale, old.scale), pick(new.singular, old.singular), factor)

    def step(self, state: _State) -> tuple[Tensor, Tensor]:
        """The Newton step ``(R, K, D)`` from ``state`` and its decrement ``(R,)``."""
        step = torch.cholesky_solve(state.gradient[..., None], state.factor).squeeze(-1)
        return step.reshape(self.shape), (state.gradient * step).sum(-1)

    def newton(self, passes, state: _State, tol: float, max_iter: int):
        """Newton steps with a backtracking line search from ``state`` (with its factor) until every
        row's decrement is below ``tol * (1 + |objective|)``; a row stops when its decrement is, or
        when its Hessian is not positive definite or no step size improves it.

        Returns the last iterate, the Newton step from it, the rows that met the tolerance, the
        iterations (the steps, and the last test where they all met it) and the rows that moved.
        """
        stalled = state.singular.clone()
        moved = torch.zeros_like(stalled)
        iteration = 0
        for iteration in range(1, max_iter + 1):
            step, decrement = self.step(state)
            going = (decrement > tol * (1 + state.objective.abs())) & ~stalled
            if not bool(going.any()):
                break
            size = torch.ones(self.shape[0], dtype=step.dtype, device=step.device)
            pending = going
            for _ in range(40):
                candidate = self.evaluate(passes, state.weights + size[:, None, None] * step, pending, pending)
                accepted = pending & self.no_worse(candidate, state)
                state = self.select(accepted, candidate, state)
                stalled = stalled | (accepted & candidate.singular)
                moved = moved | accepted
                pending = pending & ~accepted
                if not bool(pending.any()):
                    break
                size = torch.where(pending, 0.5 * size, size)
            stalled = stalled | pending
        else:
            step, decrement = self.step(state)
        met = (decrement <= tol * (1 + state.objective.abs())) & ~stalled
        return state, step, met, iteration, moved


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


# -- compiled passes (numba, compiled at their first use: importing this module imports no numba) --


def _count_sums_kernel(features, counts, num_classes, totals, sums):
    """``totals[n, r] = sum_j counts[n, r * K + j]`` and, over chunk c of the samples,
    ``sums[c, d, q] = sum_n counts[n, q] features[n, d]`` for ``counts (n, R * K)``."""
    num_samples, width = counts.shape
    dim = sums.shape[1]  # 0: totals only
    num_chunks = sums.shape[0]
    size = (num_samples + num_chunks - 1) // num_chunks
    for c in numba.prange(num_chunks):
        sums[c] = 0.0
        for t in range(c * size, min(num_samples, (c + 1) * size)):
            for d in range(dim):
                f = features[t, d]
                for q in range(width):
                    sums[c, d, q] += counts[t, q] * f
            for r in range(width // num_classes):
                total = 0.0
                for j in range(num_classes):
                    total += counts[t, r * num_classes + j]
                totals[t, r] = total


def _newton_sums_kernel(
    features, totals, weights, classes, class_counts, active, pairs, pair_columns, pair_counts, write, log_probs,
    log_norms, magnitudes, expected, moments,
):
    """Sums over samples of the log partition and its derivatives, weighted by the rows' totals.

    For ``features (n, D)``, ``totals (n, R)`` and ``weights (R, K, D)``, row r reaches
    the classes ``classes[r, :class_counts[r]]``. Over chunk c of the samples and for
    the rows ``active``, ``log_norms[c, r]`` receives sum_n t log Z (``magnitudes`` the
    same of |log Z|), ``expected[c, r, j]`` sum_n t p_j phi and ``moments[c, r, column]``
    sum_n t p_j (delta_jj2 - p_j2) phi phi^T (its D(D+1)/2 products in
    ``torch.triu_indices`` order) for the class pairs ``pairs[r, :pair_counts[r]]``
    (positions in ``classes[r]``), each in the column ``pair_columns[r, i]``; everything
    else is zero. A block of samples whose totals of a row are all zero skips that row
    (it adds exact zeros). With ``write`` the pass also writes ``log_probs (n, R, K)``,
    log softmax_j(W_r phi_n) of every row, active or not (-inf outside its classes), as
    :func:`inference.kernels.softmax_log_probabilities` does. Samples are taken ``_BLOCK``
    at a time, class-major, each row's softmax by the block function of
    :func:`inference.kernels.softmax_log_probabilities`; sums may be reassociated (round-off
    only). Four features (D = 4, the wrench's three and the constant) take unrolled loops for
    the expected features and the Hessian's pairs (:func:`_pair_moments_10`).
    """
    num_samples, dim = features.shape
    num_rows = weights.shape[0]
    width = classes.shape[1]
    num_chunks = log_norms.shape[0]
    num_products = moments.shape[-1]
    size = (num_samples + num_chunks - 1) // num_chunks
    for c in numba.prange(num_chunks):
        phi = np.empty((dim, _BLOCK))
        products = np.empty((num_products, _BLOCK))
        logit = np.empty((width, _BLOCK))
        prob = np.empty((width, _BLOCK))
        weighted = np.empty((width, _BLOCK))
        total = np.empty(_BLOCK)
        log_norm = np.empty(_BLOCK)
        norm = np.empty(_BLOCK)
        scratch = np.empty(_BLOCK)
        result = np.empty((num_rows, weights.shape[1], _BLOCK))
        log_norms[c] = 0.0
        magnitudes[c] = 0.0
        expected[c] = 0.0
        moments[c] = 0.0
        stop = min(num_samples, (c + 1) * size)
        for start in range(c * size, stop, _BLOCK):
            n = min(_BLOCK, stop - start)
            loaded = False
            multiplied = False
            if write:
                result[:] = -np.inf
            for r in range(num_rows):
                weighs = False
                if active[r]:
                    mass = 0.0  # totals are non-negative: their sum is zero where they all are (NaN is not)
                    for b in range(n):
                        total[b] = totals[start + b, r]
                        mass += total[b]
                    weighs = not mass == 0.0
                if not (weighs or write):
                    continue
                if not loaded:
                    for d in range(dim):
                        for b in range(n):
                            phi[d, b] = features[start + b, d]
                    loaded = True
                reached = class_counts[r]
                _block_log_softmax(weights[r], classes[r], reached, phi, n, logit, prob, log_norm, norm)
                if write:
                    for a in range(reached):
                        j = classes[r, a]
                        for b in range(n):
                            result[r, j, b] = logit[a, b]
                if not weighs:
                    continue
                accumulated = 0.0
                absolute = 0.0
                for b in range(n):
                    accumulated += total[b] * log_norm[b]
                    absolute += total[b] * abs(log_norm[b])
                log_norms[c, r] += accumulated
                magnitudes[c, r] += absolute
                for a in range(reached):
                    j = classes[r, a]
                    for b in range(n):
                        weighted[a, b] = total[b] * prob[a, b]
                    if dim == 4:  # one loop for the four sums
                        g0 = g1 = g2 = g3 = 0.0
                        for b in range(n):
                            w = weighted[a, b]
                            g0 += w * phi[0, b]; g1 += w * phi[1, b]; g2 += w * phi[2, b]; g3 += w * phi[3, b]  # noqa: E702
                        expected[c, r, j, 0] += g0; expected[c, r, j, 1] += g1  # noqa: E702
                        expected[c, r, j, 2] += g2; expected[c, r, j, 3] += g3  # noqa: E702
                        continue
                    for d in range(dim):
                        g = 0.0
                        for b in range(n):
                            g += weighted[a, b] * phi[d, b]
                        expected[c, r, j, d] += g
                if pair_counts[r] == 0:
                    continue
                if not multiplied:
                    e = 0
                    for d in range(dim):
                        for d2 in range(d, dim):
                            for b in range(n):
                                products[e, b] = phi[d, b] * phi[d2, b]
                            e += 1
                    multiplied = True
                if num_products == 10:  # four features (three and the constant): register-blocked
                    _pair_moments_10(weighted, prob, products, n, pairs[r], pair_columns[r], pair_counts[r], moments[c, r])
                    continue
                for i in range(pair_counts[r]):
                    a, a2 = pairs[r, i, 0], pairs[r, i, 1]
                    same = 1.0 if a == a2 else 0.0
                    for b in range(n):
                        scratch[b] = weighted[a, b] * (same - prob[a2, b])
                    column = pair_columns[r, i]
                    for e in range(num_products):
                        h = 0.0
                        for b in range(n):
                            h += scratch[b] * products[e, b]
                        moments[c, r, column, e] += h
            if write:
                for b in range(n):
                    for r in range(num_rows):
                        for j in range(result.shape[1]):
                            log_probs[start + b, r, j] = result[r, j, b]


def _pair_moments_10(weighted, prob, products, n, pairs, pair_columns, pair_count, moments):
    """The pair moments of :func:`_newton_sums_kernel` for 10 feature products, two pairs that share
    their first class at a time: each product is loaded once for both, and the 20 sums stay in
    registers (about three times the speed of a loop over the products)."""
    i = 0
    while i < pair_count:
        a, a2 = pairs[i, 0], pairs[i, 1]
        same = 1.0 if a == a2 else 0.0
        column = pair_columns[i]
        if i + 1 < pair_count and pairs[i + 1, 0] == a:
            a3 = pairs[i + 1, 1]
            other = 1.0 if a == a3 else 0.0
            h0 = h1 = h2 = h3 = h4 = h5 = h6 = h7 = h8 = h9 = 0.0
            g0 = g1 = g2 = g3 = g4 = g5 = g6 = g7 = g8 = g9 = 0.0
            for b in range(n):
                w = weighted[a, b]
                s = w * (same - prob[a2, b])
                t = w * (other - prob[a3, b])
                p0, p1, p2, p3, p4 = products[0, b], products[1, b], products[2, b], products[3, b], products[4, b]
                p5, p6, p7, p8, p9 = products[5, b], products[6, b], products[7, b], products[8, b], products[9, b]
                h0 += s * p0; h1 += s * p1; h2 += s * p2; h3 += s * p3; h4 += s * p4  # noqa: E702
                h5 += s * p5; h6 += s * p6; h7 += s * p7; h8 += s * p8; h9 += s * p9  # noqa: E702
                g0 += t * p0; g1 += t * p1; g2 += t * p2; g3 += t * p3; g4 += t * p4  # noqa: E702
                g5 += t * p5; g6 += t * p6; g7 += t * p7; g8 += t * p8; g9 += t * p9  # noqa: E702
            second = pair_columns[i + 1]
            moments[second, 0] += g0; moments[second, 1] += g1; moments[second, 2] += g2  # noqa: E702
            moments[second, 3] += g3; moments[second, 4] += g4; moments[second, 5] += g5  # noqa: E702
            moments[second, 6] += g6; moments[second, 7] += g7; moments[second, 8] += g8  # noqa: E702
            moments[second, 9] += g9
            i += 2
        else:
            h0 = h1 = h2 = h3 = h4 = h5 = h6 = h7 = h8 = h9 = 0.0
            for b in range(n):
                s = weighted[a, b] * (same - prob[a2, b])
                h0 += s * products[0, b]; h1 += s * products[1, b]; h2 += s * products[2, b]  # noqa: E702
                h3 += s * products[3, b]; h4 += s * products[4, b]; h5 += s * products[5, b]  # noqa: E702
                h6 += s * products[6, b]; h7 += s * products[7, b]; h8 += s * products[8, b]  # noqa: E702
                h9 += s * products[9, b]
            i += 1
        moments[column, 0] += h0; moments[column, 1] += h1; moments[column, 2] += h2  # noqa: E702
        moments[column, 3] += h3; moments[column, 4] += h4; moments[column, 5] += h5  # noqa: E702
        moments[column, 6] += h6; moments[column, 7] += h7; moments[column, 8] += h8  # noqa: E702
        moments[column, 9] += h9


class _Kernels(NamedTuple):
    count_sums: object
    newton_sums: object


@functools.cache
def _kernels() -> _Kernels:
    """The compiled passes of this module (cached on disk where :mod:`inference.kernels` caches its own).

    They call :func:`inference.kernels.exp_nonpositive` and :func:`inference.kernels.log_positive`,
    which numba compiles into them: numba's disk cache only watches this file, so a change to
    those two needs this file touched (or the cache cleared) to take effect here.
    """
    import numba as numba_module
    import numpy as numpy_module

    from . import kernels

    options = dict(cache=kernels._CACHE, error_model="numpy", fastmath={"reassoc", "contract"})
    # The helpers the kernels call are compiled first and bound to their names here (numba
    # resolves globals when it compiles), so that importing this module imports no numba.
    globals().update(numba=numba_module, np=numpy_module, exp_nonpositive=kernels.exp_nonpositive, log_positive=kernels.log_positive)
    globals().update(_block_log_softmax=kernels._block_log_softmax,
                     _pair_moments_10=numba_module.njit(inline="always", **options)(_pair_moments_10))
    return _Kernels(numba_module.njit(parallel=True, **options)(_count_sums_kernel),
                    numba_module.njit(parallel=True, **options)(_newton_sums_kernel))
