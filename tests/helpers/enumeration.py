"""The brute-force oracle: every state path of a short chain, scored by a log joint written from the definition.

Exact inference is checked against sums over all ``S ** T`` paths, so a short chain
(``S ** T`` in the thousands) is the test's whole state space.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

LogJoint = Callable[[Sequence[int]], float]


@dataclass(frozen=True)
class Enumeration:
    """Every path of a chain and its score.

    Attributes:
        paths: ``(P, T)`` state paths, every one of ``S ** T``.
        scores: ``(P,)`` log p(path, data); ``-inf`` for a path the model forbids.
    """

    paths: np.ndarray
    scores: np.ndarray

    @property
    def log_z(self) -> float:
        """log p(data): the log of the sum over paths."""
        return np.logaddexp.reduce(self.scores)

    @property
    def weights(self) -> np.ndarray:
        """``(P,)`` posterior probability of each path."""
        return np.exp(self.scores - self.log_z)

    @property
    def best(self) -> np.ndarray:
        """``(T,)`` the most probable path."""
        return self.paths[int(np.argmax(self.scores))]

    def gamma(self, num_phases: int, phase_of: Callable[[np.ndarray], np.ndarray] | None = None) -> np.ndarray:
        """``(T, num_phases)`` posterior marginals of the phases (``phase_of`` maps states to phases)."""
        phases = self.paths if phase_of is None else phase_of(self.paths)
        gamma = np.zeros((self.paths.shape[1], num_phases))
        for t in range(self.paths.shape[1]):
            np.add.at(gamma[t], phases[:, t], self.weights)
        return gamma

    def xi(self, num_phases: int, phase_of: Callable[[np.ndarray], np.ndarray] | None = None) -> np.ndarray:
        """``(T - 1, num_phases, num_phases)`` posterior marginals of consecutive phase pairs."""
        phases = self.paths if phase_of is None else phase_of(self.paths)
        xi = np.zeros((max(self.paths.shape[1] - 1, 0), num_phases, num_phases))
        for t in range(1, self.paths.shape[1]):
            np.add.at(xi[t - 1], (phases[:, t - 1], phases[:, t]), self.weights)
        return xi


def enumerate_paths(log_joint: LogJoint, num_states: int, length: int) -> Enumeration:
    """Every path of ``length`` states out of ``num_states``, scored by ``log_joint(path)``."""
    paths = np.array(list(itertools.product(range(num_states), repeat=length)), dtype=np.int64).reshape(-1, length)
    return Enumeration(paths, np.array([log_joint(tuple(path)) for path in paths], dtype=np.float64))


def enumerated_filter(
    log_joint: LogJoint, num_states: int, length: int, num_phases: int,
    phase_of: Callable[[np.ndarray], np.ndarray] | None = None,
) -> np.ndarray:
    """``(length, num_phases)``: at step t the last phase's marginal over the paths of the first t + 1 steps.

    ``log_joint`` must score a path of any length up to ``length`` (the data up to its end).
    """
    return np.stack([enumerate_paths(log_joint, num_states, t + 1).gamma(num_phases, phase_of)[-1] for t in range(length)])
