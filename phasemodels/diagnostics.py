"""What a researcher looks at to trust a segmentation: cross-prediction errors, entropy, duplicates."""

from __future__ import annotations

from typing import NamedTuple, Sequence

import torch
from torch import Tensor

import inference

from .demonstration import Demonstration


def prediction_error_matrix(model, demos: Sequence[Demonstration]) -> Tensor:
    """``(K, K)`` the paper's E_j(theta_i): row i, column j.

    The mean squared one-step prediction error ``|s_{t+1}(theta_i) - s_{t+1}|^2`` of
    phase i's dynamics over the steps the Viterbi path assigns to phase j. A good
    segmentation has its smallest entry of every column on the diagonal. Columns of
    phases that no step is assigned to are NaN.
    """
    data = model.prepare(list(demos))
    mask = data.mask
    predicted = model.dynamics.mean_increment(data)
    errors = (predicted - data.increment[:, :, None, :]).square().sum(-1)[mask]  # (n, K): phase i's error
    labels = inference.viterbi(model, list(demos))[mask]
    one_hot = torch.nn.functional.one_hot(labels, model.n_phases).to(errors.dtype)  # (n, K): assigned phase j
    counts = one_hot.sum(0)
    return (errors.T @ one_hot) / counts  # 0/0 gives NaN for empty phases


def posterior_entropy(model, demos: Sequence[Demonstration]) -> list[Tensor]:
    """Per demonstration, ``(T,)`` entropy in nats of the smoothed phase posterior at each step."""
    posterior = inference.posterior(model, list(demos))
    gamma = posterior.gamma
    entropy = -torch.where(gamma > 0, gamma * gamma.log(), torch.zeros_like(gamma)).sum(-1)
    return [entropy[n, : int(posterior.mask[n].sum())] for n in range(gamma.shape[0])]


class DuplicatePair(NamedTuple):
    """Two phases whose dynamics predict each other's steps almost as well as their own."""

    first: int
    second: int
    ratio: float


def near_duplicate_phases(errors: Tensor, tolerance: float = 1.2) -> list[DuplicatePair]:
    """Pairs (i, j) with ``E_j(theta_i) <= tolerance E_j(theta_j)`` and the same the other way.

    ``errors`` is :func:`prediction_error_matrix`; ``ratio`` is the larger of the two
    cross-to-own error ratios (1 means indistinguishable dynamics).
    """
    pairs = []
    num = errors.shape[0]
    own = torch.diagonal(errors)
    for i in range(num):
        for j in range(i + 1, num):
            ratio = max(float(errors[i, j] / own[j]), float(errors[j, i] / own[i]))
            if ratio <= tolerance:
                pairs.append(DuplicatePair(i, j, ratio))
    return pairs
