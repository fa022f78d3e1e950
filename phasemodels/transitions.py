"""Input-driven softmax phase transitions.

    p(rho_1 = j | z_1)                = softmax_j(W0[j] . phi(z_1))
    p(rho_t = j | rho_{t-1} = i, z_t) = softmax_j(W[i, j] . phi(z_t))

Reference classes fix identifiability: ``W0[0] = 0`` and ``W[i, i] = 0`` (staying
in a phase is each row's baseline). With ``ordered=True`` the phases run left to
right: ``i -> j`` is a structural zero for ``j < i``, since a compliant task goes
through its phases in order. An L2 prior of precision ``l2 * scale_d^2``
on feature d (``scale_d`` its standard deviation over the training data) keeps
separable data finite and makes the prior independent of the features' units.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from inference import fit_softmax_regression, softmax_log_probabilities


def softmax_log_initial(initial_weights: Tensor, features: Tensor) -> Tensor:
    """``(N, K)`` log p(rho_1 | z_1) from ``initial_weights (K, D)`` and ``features (N, D)``."""
    return softmax_log_probabilities(features, initial_weights[None])[:, 0]


def softmax_log_transition(transition_weights: Tensor, features: Tensor, allowed: Tensor | None = None) -> Tensor:
    """``(N, T, K, K)`` log p(rho_t = j | rho_{t-1} = i, z_t) from ``(K, K, D)`` and ``(N, T, D)``.

    ``allowed (K, K)`` marks the possible transitions (default: all).
    """
    flat = softmax_log_probabilities(features.reshape(-1, features.shape[-1]), transition_weights, allowed)
    return flat.reshape(*features.shape[:-1], *flat.shape[1:])


class SoftmaxTransitions(nn.Module):
    """Initial and transition weights with their Newton M-step."""

    def __init__(self, num_phases: int, feature_dim: int, l2: float, dtype: torch.dtype, ordered: bool = False):
        super().__init__()
        self.num_phases, self.feature_dim, self.l2, self.ordered = num_phases, feature_dim, l2, ordered
        allowed = torch.ones(num_phases, num_phases, dtype=torch.bool)
        self.register_buffer("allowed", allowed.triu() if ordered else allowed)
        self.register_buffer("initial_weights", torch.zeros(num_phases, feature_dim, dtype=dtype))
        self.register_buffer("transition_weights", torch.zeros(num_phases, num_phases, feature_dim, dtype=dtype))
        self.register_buffer("prior_precision", torch.full((feature_dim,), l2, dtype=dtype))

    def set_prior(self, features: Tensor) -> None:
        """Scale the L2 prior to the data's features ``(n, D)`` (the constant keeps precision l2)."""
        scale = features.std(0)
        scale = torch.where(scale > 0, scale, torch.ones_like(scale))
        scale[-1] = 1.0
        self.prior_precision = self.l2 * scale.square()

    def log_initial(self, features: Tensor) -> Tensor:
        """``(N, K)`` log initial phase probabilities from the first samples' features ``(N, D)``."""
        return softmax_log_initial(self.initial_weights, features)

    def log_transition(self, features: Tensor) -> Tensor:
        """``(N, T, K, K)`` log transition tensors from features ``(N, T, D)``."""
        return softmax_log_transition(self.transition_weights, features, self.allowed)

    def m_step(self, initial_features: Tensor, initial_counts: Tensor, features: Tensor, counts: Tensor) -> None:
        """Newton MAP update.

        Args:
            initial_features: ``(N, D)`` phi of each first sample; initial_counts ``(N, K)`` its gamma.
            features: ``(n, D)`` phi of each transition step; counts ``(n, K, K)`` its xi (steps
                with zero counts, such as padding, add nothing).
        """
        k = self.num_phases
        reference0 = torch.zeros(1, dtype=torch.long, device=features.device)
        initial = fit_softmax_regression(
            initial_features, initial_counts[None], self.initial_weights[None], reference0, self.prior_precision
        )
        self.initial_weights = initial.weights[0]
        transitions = fit_softmax_regression(
            features,
            counts.permute(1, 0, 2),
            self.transition_weights,
            torch.arange(k, device=features.device),
            self.prior_precision,
            allowed=self.allowed,
        )
        self.transition_weights = transitions.weights

    def log_prior(self) -> Tensor:
        """Log density of the L2 prior on the weights (up to a constant)."""
        squares = self.initial_weights.square().sum(0) + self.transition_weights.square().sum((0, 1))
        return -0.5 * (self.prior_precision * squares).sum()

    def num_free_parameters(self) -> int:
        """(K - 1) D initial weights and D per allowed transition that is not a row's reference."""
        k, d = self.num_phases, self.feature_dim
        return (k - 1) * d + (int(self.allowed.sum()) - k) * d

