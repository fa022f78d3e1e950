"""The seam between a model and exact inference: log potentials in, posteriors out."""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor


class HMMPotentials(NamedTuple):
    """Log potentials of a batch of chains with heterogeneous transitions.

    Step ``t`` (0-based) of chain ``n`` carries phase ``rho_t``. Chains have
    different lengths; ``mask[n, t]`` marks the valid steps, which form a prefix.

    Attributes:
        log_initial: ``(N, K)`` log p(rho_0 = j).
        log_transition: ``(N, T-1, K, K)``; ``[n, t-1, i, j]`` is
            log p(rho_t = j | rho_{t-1} = i).
        log_likelihood: ``(N, T, K)`` log density of step ``t``'s observation given rho_t.
        mask: ``(N, T)`` bool, True on valid steps.
        log_early_likelihood: optional ``(N, T, K)`` part of ``log_likelihood`` that is
            observed when step t begins (before its outcome); online filtering
            conditions on it first. ``None`` means nothing of the step is known early.
    """

    log_initial: Tensor
    log_transition: Tensor
    log_likelihood: Tensor
    mask: Tensor
    log_early_likelihood: Tensor | None = None

    @property
    def lengths(self) -> Tensor:
        """``(N,)`` number of valid steps per chain."""
        return self.mask.sum(-1)

    def validate(self) -> None:
        """Raise ValueError when the shapes do not fit together."""
        n, t, k = self.log_likelihood.shape
        expected = {
            "log_initial": (n, k),
            "log_transition": (n, max(t - 1, 0), k, k),
            "mask": (n, t),
        }
        for name, shape in expected.items():
            actual = tuple(getattr(self, name).shape)
            if actual != shape:
                raise ValueError(f"{name} has shape {actual}, expected {shape}")
        lengths = self.lengths
        if (lengths < 1).any():
            raise ValueError("every chain needs at least one valid step")
        prefix = torch.arange(t, device=self.mask.device) < lengths[:, None]
        if not torch.equal(prefix, self.mask):
            raise ValueError("mask must mark a prefix of valid steps in every chain")


class Posterior(NamedTuple):
    """Smoothed posteriors of a batch (zeros on padded steps).

    Attributes:
        log_likelihood: ``(N,)`` log marginal likelihood of each chain.
        gamma: ``(N, T, K)`` p(rho_t = j | all observations).
        xi: ``(N, T-1, K, K)`` p(rho_{t-1} = i, rho_t = j | all observations) (with a minimum
            duration, the expected counts of the free transitions, :mod:`inference.statespace`).
        mask: ``(N, T)`` valid steps.
        forced: with sub-states and a minimum duration, ``(N, T-1, P, S, S)`` the expected
            counts of the sub-state moves of the steps a phase is forced to stay
            (:mod:`inference.statespace`); None otherwise.
    """

    log_likelihood: Tensor
    gamma: Tensor
    xi: Tensor
    mask: Tensor
    forced: Tensor | None = None

    def chain(self, index: int) -> "Posterior":
        """Posterior of chain ``index`` alone, trimmed to its length (no batch dimension)."""
        length = int(self.mask[index].sum())
        return Posterior(
            self.log_likelihood[index],
            self.gamma[index, :length],
            self.xi[index, : length - 1],
            self.mask[index, :length],
            None if self.forced is None else self.forced[index, : length - 1],
        )


class Filtered(NamedTuple):
    """Causal (online) posteriors of a batch.

    Attributes:
        log_likelihood: ``(N,)`` log marginal likelihood (same value as the smoother's).
        predicted: ``(N, T, K)`` p(rho_t | what is observed when step t begins): the
            transition from the past plus the step's early observation; what an online
            controller must act on.
        filtered: ``(N, T, K)`` p(rho_t | observations up to and including step t's outcome).
        mask: ``(N, T)`` valid steps.
    """

    log_likelihood: Tensor
    predicted: Tensor
    filtered: Tensor
    mask: Tensor
