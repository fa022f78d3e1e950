"""Posterior queries on a model and its data (what users call after fitting)."""

from __future__ import annotations

from typing import Any

from torch import Tensor

from . import duration
from .potentials import Filtered, Posterior
from .substates import model_states_per_phase, phase_filtered, phase_path, phase_posterior


def posterior(model: Any, data: Any, method: str = "auto") -> Posterior:
    """Smoothed phase posteriors of ``data`` under ``model``.

    A single item (not a list) gives that chain's :class:`Posterior` without the
    batch dimension, trimmed to its length. For a model with ``min_duration`` above 1,
    ``xi`` holds expected transition counts (see :mod:`inference.duration`); for a
    model with several states per phase, the marginals are the phases' (see
    :mod:`inference.substates`).
    """
    per_phase = model_states_per_phase(model)
    result = duration.smooth(model.potentials(model.prepare(data)), duration.model_min_duration(model), method)
    result = phase_posterior(result, per_phase)
    return result if _is_batch(data) else result.chain(0)


def viterbi(model: Any, data: Any) -> Tensor:
    """Most probable phase of every step: ``(N, T)`` (``-1`` on padding), or ``(T,)`` for one item."""
    potentials, min_duration = model.potentials(model.prepare(data)), duration.model_min_duration(model)
    paths, _ = duration.most_likely_path(potentials, min_duration)
    paths = phase_path(paths, model_states_per_phase(model))
    return paths if _is_batch(data) else paths[0]


def filtered(model: Any, data: Any) -> Filtered:
    """Predicted and filtered phase probabilities (causal, what an online filter sees)."""
    potentials, min_duration = model.potentials(model.prepare(data)), duration.model_min_duration(model)
    result = phase_filtered(duration.filtered(potentials, min_duration), model_states_per_phase(model))
    if _is_batch(data):
        return result
    length = int(result.mask[0].sum())
    return Filtered(result.log_likelihood[0], result.predicted[0, :length], result.filtered[0, :length], result.mask[0, :length])


def _is_batch(data: Any) -> bool:
    return isinstance(data, (list, tuple)) or hasattr(data, "batch")
