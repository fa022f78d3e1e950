"""Phases made of several HMM states, queried in phases.

A model may describe each phase by ``S`` states (a sub-state chain inside every
phase, e.g. sticking and moving), numbered ``phase * S + sub-state``: its
potentials are over ``K * S`` states, EM fits on those, and the queries report
phases. Marginals are summed over sub-states; the most probable path is the most
probable state path, mapped to its phases. A model says so by a ``states_per_phase``
attribute (default 1); its states then need no minimum duration.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .duration import collapse, model_min_duration
from .potentials import Filtered, Posterior


def model_states_per_phase(model: object) -> int:
    """A model's ``states_per_phase`` (1 without one); ValueError for a bad value or together with a minimum duration."""
    per_phase = getattr(model, "states_per_phase", 1)
    if isinstance(per_phase, bool) or int(per_phase) != per_phase or per_phase < 1:
        raise ValueError(f"states_per_phase must be a positive integer, got {per_phase!r}")
    if per_phase > 1 and model_min_duration(model) > 1:
        raise ValueError("a model with several states per phase has no minimum phase duration")
    return int(per_phase)


def phase_posterior(posterior: Posterior, states_per_phase: int) -> Posterior:
    """The phase marginals of a posterior over ``K * S`` states (``xi`` summed over both steps' sub-states)."""
    if states_per_phase == 1:
        return posterior
    s = states_per_phase
    return Posterior(posterior.log_likelihood, collapse(posterior.gamma, s), _collapse_pairs(posterior.xi, s), posterior.mask)


def _collapse_pairs(xi: Tensor, states_per_phase: int) -> Tensor:
    """``(..., K S, K S)`` state pair probabilities to ``(..., K, K)`` phase pairs: the sums of S x S blocks.

    The sum over the second step's sub-states is a product with a 0/1 membership matrix,
    which, unlike torch's strided sums over two inner dimensions, runs at memory speed;
    the sum over the first step's is then over a tensor S times smaller.
    """
    num_states = xi.shape[-1]
    num_phases = num_states // states_per_phase
    member = torch.eye(num_phases, dtype=xi.dtype, device=xi.device).repeat_interleave(states_per_phase, 0)
    rows = xi.reshape(-1, num_states) @ member
    return rows.view(*xi.shape[:-2], num_phases, states_per_phase, num_phases).sum(-2)


def phase_filtered(result: Filtered, states_per_phase: int) -> Filtered:
    """The phase probabilities of a filter over ``K * S`` states."""
    s = states_per_phase
    return Filtered(result.log_likelihood, collapse(result.predicted, s), collapse(result.filtered, s), result.mask)


def phase_path(paths: Tensor, states_per_phase: int) -> Tensor:
    """State paths (``-1`` on padding) mapped to phase paths."""
    return paths.div(states_per_phase, rounding_mode="floor") if states_per_phase > 1 else paths
