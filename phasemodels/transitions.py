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

import math

import numpy as np
import torch
from torch import Tensor, nn
from torch.distributions import constraints

from inference import fit_softmax_regression, softmax_log_probabilities

from .components import Parameter, SiteMap, SiteScales, Snapshot, declared_arrays, normal_site


def softmax_log_initial(initial_weights: Tensor, features: Tensor) -> Tensor:
    """``(N, K)`` log p(rho_1 | z_1) from ``initial_weights (K, D)`` and ``features (N, D)``."""
    return softmax_log_probabilities(features, initial_weights[None])[:, 0]


def softmax_log_transition(transition_weights: Tensor, features: Tensor, allowed: Tensor | None = None) -> Tensor:
    """``(N, T, K, K)`` log p(rho_t = j | rho_{t-1} = i, z_t) from ``(K, K, D)`` and ``(N, T, D)``.

    ``allowed (K, K)`` marks the possible transitions (default: all).
    """
    flat = softmax_log_probabilities(features.reshape(-1, features.shape[-1]), transition_weights, allowed)
    return flat.reshape(*features.shape[:-1], *flat.shape[1:])


def numpy_log_softmax(logits: np.ndarray) -> np.ndarray:
    """Log softmax along the last axis of ``logits`` (numpy; rows of ``-inf`` only stay ``-inf``)."""
    top = logits.max(-1, keepdims=True)  # array methods: numpy's functions add microseconds of dispatch
    top[~np.isfinite(top)] = 0.0
    shifted = logits - top
    return shifted - np.log(np.exp(shifted).sum(-1, keepdims=True))


class LogTransitionCache:
    """The log transition tensors of one batch, at the weights they were computed from.

    The E-step stores what it computes; the M-step starts its Newton iterations from
    it and stores the log probabilities of its last pass, which the next E-step
    takes. So each EM iteration evaluates the softmax of every step once less. The
    entry is keyed by the weight tensors and their version counters, and by the
    version of the stored tensor: assigning new weights or changing either in place
    (``load_state_dict``, a restart's initialisation) makes it stale.
    """

    def __init__(self) -> None:
        self._value: Tensor | None = None
        self._weights: tuple[Tensor, ...] = ()  # held, so that no new tensor can take their identity
        self._versions: tuple[int, ...] = ()

    def get(self, *weights: Tensor) -> Tensor | None:
        """The stored tensor if it was computed from exactly ``weights`` as they are now, else None
        (always None while autograd records any of them: the stored tensor has no graph)."""
        if self._value is None or _recorded(weights) or len(weights) != len(self._weights):
            return None
        if any(w is not held for w, held in zip(weights, self._weights)):
            return None
        return self._value if self._versions == self._versions_of(self._value, weights) else None

    def put(self, value: Tensor, *weights: Tensor) -> None:
        """Store ``value`` as computed from ``weights`` (nothing is kept for weights that autograd records)."""
        self._value = None if _recorded(weights) or value.requires_grad else value
        self._weights = weights
        self._versions = self._versions_of(value, weights)

    @staticmethod
    def _versions_of(value: Tensor, weights: tuple[Tensor, ...]) -> tuple[int, ...]:
        return (value._version, *(w._version for w in weights))


def _recorded(tensors: tuple[Tensor, ...]) -> bool:
    """Whether autograd records operations on any of ``tensors``."""
    return torch.is_grad_enabled() and any(t.requires_grad for t in tensors)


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

    def log_transition(self, features: Tensor, cache: LogTransitionCache | None = None) -> Tensor:
        """``(N, T, K, K)`` log transition tensors from features ``(N, T, D)``.

        ``cache`` belongs to ``features`` (one batch): its tensors are taken if they were
        computed at the current weights, and what is computed is stored there.
        """
        value = None if cache is None else cache.get(*self._cache_key(features))
        if value is None:
            value = softmax_log_transition(self.transition_weights, features, self.allowed)
            if cache is not None:
                cache.put(value, *self._cache_key(features))
        return value

    def _cache_key(self, features: Tensor) -> tuple[Tensor, ...]:
        """What the log transition tensors of ``features`` are computed from."""
        return self.transition_weights, self.allowed, features

    def m_step(
        self, initial_features: Tensor, initial_counts: Tensor, features: Tensor, counts: Tensor,
        cache: LogTransitionCache | None = None,
    ) -> None:
        """Newton MAP update.

        Args:
            initial_features: ``(N, D)`` phi of each first sample; initial_counts ``(N, K)`` its gamma.
            features: ``(N, T, D)`` phi of each transition step; counts ``(N, T, K, K)`` its xi
                (steps with zero counts, such as padding, add nothing).
            cache: the batch's :class:`LogTransitionCache`: the Newton iterations start from
                its tensors where they hold the current weights, and leave theirs there.
        """
        k = self.num_phases
        reference0 = torch.zeros(1, dtype=torch.long, device=features.device)
        initial = fit_softmax_regression(
            initial_features, initial_counts[None], self.initial_weights[None], reference0, self.prior_precision
        )
        self.initial_weights = initial.weights[0]
        known = None if cache is None else cache.get(*self._cache_key(features))
        flat = features.reshape(-1, features.shape[-1])
        transitions = fit_softmax_regression(
            flat,
            counts.reshape(flat.shape[0], k, k).permute(1, 0, 2),
            self.transition_weights,
            torch.arange(k, device=features.device),
            self.prior_precision,
            allowed=self.allowed,
            log_probabilities=None if known is None else known.reshape(flat.shape[0], k, k),
        )
        self.transition_weights = transitions.weights
        if cache is not None:
            log_transition = transitions.log_probabilities.reshape(counts.shape)
            cache.put(log_transition, *self._cache_key(features))

    def log_prior(self) -> Tensor:
        """Log density of the L2 prior on the weights (up to a constant)."""
        squares = self.initial_weights.square().sum(0) + self.transition_weights.square().sum((0, 1))
        return -0.5 * (self.prior_precision * squares).sum()

    def num_free_parameters(self) -> int:
        """(K - 1) D initial weights and D per allowed transition that is not a row's reference
        (not the count of the declarations: the references and the structural zeros are no freedom)."""
        k, d = self.num_phases, self.feature_dim
        return (k - 1) * d + (int(self.allowed.sum()) - k) * d

    # -- the component protocol (phasemodels.components) ---------------------------------------

    def parameter_declarations(self) -> tuple[Parameter, ...]:
        """The allowed transitions, W0, W and the data-scaled L2 precision."""
        k, d = self.num_phases, self.feature_dim
        return (
            Parameter("allowed", (k, k), constraints.boolean, "the possible transitions i -> j (ordered: j >= i)", False),
            Parameter("initial_weights", (k, d), constraints.real, "W0[j]: the initial logits' weights, W0[0] the reference"),
            Parameter("transition_weights", (k, k, d), constraints.real, "W[i, j]: the logits' weights, W[i, i] the reference"),
            Parameter("prior_precision", (d,), constraints.nonnegative, "L2 precision of every feature's weights", False),
        )

    def snapshot(self) -> Snapshot:
        """The declared buffers and ``logit_mask``, 0 where a transition is allowed and ``-inf`` elsewhere."""
        arrays = declared_arrays(self)
        return {**arrays, "logit_mask": np.where(arrays["allowed"], 0.0, -np.inf)}

    @staticmethod
    def numpy_log_initial(snapshot: Snapshot, phi: np.ndarray) -> np.ndarray:
        """``(K,)`` :meth:`log_initial` of one sample's features ``phi (D,)`` (numpy, from :meth:`snapshot`)."""
        return numpy_log_softmax(snapshot["initial_weights"] @ phi)

    @staticmethod
    def numpy_log_transition(snapshot: Snapshot, phi: np.ndarray) -> np.ndarray:
        """``(K, K)`` :meth:`log_transition` driven by one sample's features ``phi (D,)`` (numpy)."""
        return numpy_log_softmax(snapshot["transition_weights"] @ phi + snapshot["logit_mask"])

    def pyro_sites(self) -> SiteMap:
        """``initial_weights`` W0[1:] and ``transition_weights`` (the off-diagonal W[i, j]) times the
        feature stds: the reference entries are zero (a shift of a softmax's logits changes nothing)."""
        k, d, like, scale = self.num_phases, self.feature_dim, self.initial_weights, self._weight_prior_scale
        sites = (normal_site("initial_weights", (k - 1, d), scale, like), normal_site("transition_weights", (k, k - 1, d), scale, like))
        determines = {"initial_weights": constraints.real, "transition_weights": constraints.real}
        return SiteMap(sites, determines, _weight_sites, _weights_from_sites)

    def _weight_prior_scale(self) -> float:
        """The weight sites' prior std: EM's L2 prior on standardised features."""
        return 1.0 / math.sqrt(self.l2)


def _weight_sites(parameters: dict[str, Tensor], scales: SiteScales) -> dict[str, Tensor]:
    """The values of :meth:`SoftmaxTransitions.pyro_sites`: the weights shifted so that the references are zero."""
    initial_weights, transition_weights = parameters["initial_weights"], parameters["transition_weights"]
    k = transition_weights.shape[0]
    initial = initial_weights - initial_weights[:1]
    diagonal = transition_weights[torch.arange(k), torch.arange(k)]
    transition = transition_weights - diagonal[:, None, :]
    off_diagonal = ~torch.eye(k, dtype=torch.bool, device=transition.device)
    return {
        "initial_weights": initial[1:] * scales.feature_scale,
        "transition_weights": transition[off_diagonal].reshape(k, k - 1, -1) * scales.feature_scale,
    }


def _weights_from_sites(sites: dict[str, Tensor], scales: SiteScales) -> dict[str, Tensor]:
    """W0 and W from the values of :meth:`SoftmaxTransitions.pyro_sites`."""
    initial = sites["initial_weights"] / scales.feature_scale
    transition = sites["transition_weights"] / scales.feature_scale
    return {
        "initial_weights": torch.cat([torch.zeros_like(initial[:1]), initial], 0),
        "transition_weights": _insert_diagonal_zeros(transition),
    }


def _insert_diagonal_zeros(off_diagonal: Tensor) -> Tensor:
    """``(K, K, D)`` from the off-diagonal entries ``(K, K - 1, D)`` (row i without column i)."""
    k = off_diagonal.shape[-3]
    padded = torch.cat([off_diagonal, torch.zeros_like(off_diagonal[:, :1])], -2)  # column K - 1 is the zero
    rows = torch.arange(k, device=off_diagonal.device)[:, None]
    cols = torch.arange(k, device=off_diagonal.device)[None, :]
    index = torch.where(cols < rows, cols, torch.where(cols == rows, k - 1, cols - 1))
    return padded[rows, index]

