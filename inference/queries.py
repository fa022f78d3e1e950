"""Posterior queries on a model and its data (what users call after fitting)."""

from __future__ import annotations

from typing import Any

from torch import Tensor

from .potentials import Filtered, Posterior


def posterior(model: Any, data: Any, method: str = "auto") -> Posterior:
    """Smoothed phase posteriors of ``data`` under ``model``.

    A single item (not a list) gives that chain's :class:`Posterior` without the
    batch dimension, trimmed to its length. The marginals are the phases' (summed over
    the model's sub-states); with a minimum phase duration ``xi`` holds the expected
    counts of the free transitions (see :mod:`inference.statespace`).
    """
    result = model.state_space.posterior(model.potentials(model.prepare(data)), method)
    return result if _is_batch(data) else result.chain(0)


def viterbi(model: Any, data: Any) -> Tensor:
    """Most probable phase of every step: ``(N, T)`` (``-1`` on padding), or ``(T,)`` for one item."""
    paths, _ = model.state_space.most_likely_path(model.potentials(model.prepare(data)))
    return paths if _is_batch(data) else paths[0]


def filtered(model: Any, data: Any) -> Filtered:
    """Predicted and filtered phase probabilities (causal, what an online filter sees)."""
    result = model.state_space.filtered(model.potentials(model.prepare(data)))
    if _is_batch(data):
        return result
    length = int(result.mask[0].sum())
    return Filtered(result.log_likelihood[0], result.predicted[0, :length], result.filtered[0, :length], result.mask[0, :length])


def _is_batch(data: Any) -> bool:
    return isinstance(data, (list, tuple)) or hasattr(data, "batch")
