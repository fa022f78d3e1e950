"""The state space of a model: the HMM states its potentials are over, and the phases queries report.

A model hands :mod:`inference` its potentials over ``num_states = num_phases *
substates`` states, numbered ``phase * substates + substate``, and says so by a
:class:`StateSpace` (its ``state_space`` attribute):

* ``substates`` S: a chain inside every phase that the model writes out in its
  potentials (for example a tool that sticks, slides, then rests). EM fits on
  these states; the queries report phases (marginals summed over sub-states, the
  most probable state path mapped to its phases).
* ``min_duration`` d: every phase lasts at least d steps. Inference adds the
  counters: the exact HMM is then on ``num_states * d`` states (state, counter),
  numbered ``state * d + counter``. A phase is entered at counter 0; while the
  counter is below d - 1 the step must stay in the phase and advances the counter,
  drawing its next sub-state from the model's transition conditioned on staying
  in the phase (with one state per phase it stays with certainty); at counter
  d - 1 the model's transition applies as it is (stay at d - 1, or enter another
  phase at counter 0). The model's transitions stay the input: its rows are the
  *free* transitions, those the phase takes once it may change.

The two compose: sticking sub-states in phases of a minimum duration are the
states (phase, sub-state, counter). The smoothers return, in ``xi``, the expected
counts of the free transitions (for ``i != j`` the pairwise marginals; within a
phase only the steps taken at the last counter), and, with both sub-states and a
minimum duration, in ``forced`` the expected counts of the sub-state moves of the
forced steps, ``(N, T - 1, K, S, S)``: the counts an exact M-step of a
transition that factorises into a phase part and a sub-state part needs.

Fast paths: d = 1 is the compiled forward-backward on the model's states; S = 1
is the structured duration smoother, ``O(T K (K + d))``
(:mod:`inference.duration`); both together are a structured recursion in
``O(T (K S)^2 + T K S^2 d)``, never the ``O(T (K S d)^2)`` of the generic one.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from . import duration, messages
from .potentials import Filtered, HMMPotentials, Posterior


@dataclass(frozen=True)
class StateSpace:
    """Phases, the sub-states in each, and a minimum phase duration (see the module docstring).

    Attributes:
        num_phases: K, the phases the queries report.
        substates: S, the states of each phase in the model's potentials.
        min_duration: d, the fewest steps a phase lasts.
    """

    num_phases: int
    substates: int = 1
    min_duration: int = 1

    def __post_init__(self) -> None:
        for name in ("num_phases", "substates", "min_duration"):
            value = getattr(self, name)
            if isinstance(value, bool) or int(value) != value or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
            object.__setattr__(self, name, int(value))

    @property
    def num_states(self) -> int:
        """States of the model's potentials: ``num_phases * substates``."""
        return self.num_phases * self.substates

    @property
    def num_expanded_states(self) -> int:
        """States of the exact HMM: ``num_states * min_duration``."""
        return self.num_states * self.min_duration

    # -- offline queries ------------------------------------------------------------------

    def smooth(self, potentials: HMMPotentials, method: str = "auto") -> Posterior:
        """Posteriors over the model's states (what its M-step takes); ``xi`` counts the free transitions."""
        self._check(potentials)
        if self.min_duration == 1:
            return messages.forward_backward(potentials, method=method)
        if method not in ("auto", "kernel", "scan"):
            raise ValueError(f"method must be 'auto', 'kernel' or 'scan', not {method!r}")
        if self.substates == 1:
            return duration.forward_backward(potentials, self.min_duration)
        return duration.composed_forward_backward(potentials, self.substates, self.min_duration)

    def phase_posterior(self, posterior: Posterior) -> Posterior:
        """The phase marginals of a posterior over the model's states (``xi`` summed over sub-states)."""
        if self.substates == 1:
            return posterior if posterior.forced is None else posterior._replace(forced=None)
        s = self.substates
        return Posterior(posterior.log_likelihood, self.collapse_states(posterior.gamma), _collapse_pairs(posterior.xi, s), posterior.mask)

    def posterior(self, potentials: HMMPotentials, method: str = "auto") -> Posterior:
        """Smoothed phase posteriors."""
        return self.phase_posterior(self.smooth(potentials, method))

    def most_likely_path(self, potentials: HMMPotentials) -> tuple[Tensor, Tensor]:
        """Most probable phase paths ``(N, T)`` (``-1`` on padding, from the most probable state path) and their log joints."""
        self._check(potentials)
        if self.min_duration == 1:
            paths, score = messages.most_likely_path(potentials)
        elif self.substates == 1:
            paths, score = duration.most_likely_path(potentials, self.min_duration)
        else:
            paths, score = duration.composed_most_likely_path(potentials, self.substates, self.min_duration)
        return (paths.div(self.substates, rounding_mode="floor") if self.substates > 1 else paths), score

    def filtered(self, potentials: HMMPotentials) -> Filtered:
        """Predicted and filtered phase probabilities: the exact HMM's filter, summed over its states of a phase."""
        self._check(potentials)
        result = messages.forward_filter(self.expand(potentials))
        return Filtered(result.log_likelihood, self.collapse(result.predicted), self.collapse(result.filtered), result.mask)

    # -- the exact HMM ---------------------------------------------------------------------

    def expand(self, potentials: HMMPotentials) -> HMMPotentials:
        """The potentials of the exact HMM on :attr:`num_expanded_states` states."""
        if self.min_duration == 1:
            return potentials
        early = potentials.log_early_likelihood
        return HMMPotentials(
            self.expand_initial(potentials.log_initial),
            self.expand_transition(potentials.log_transition),
            self.expand_likelihood(potentials.log_likelihood),
            potentials.mask,
            None if early is None else self.expand_likelihood(early),
        )

    def expand_initial(self, log_initial: Tensor) -> Tensor:
        """``(..., K S)`` log initial state probabilities to the exact HMM's: counter 0 only."""
        return duration.expand_initial(log_initial, self.min_duration)

    def expand_likelihood(self, log_likelihood: Tensor) -> Tensor:
        """``(..., K S)`` state log densities to the exact HMM's: the same at every counter."""
        return duration.expand_likelihood(log_likelihood, self.min_duration)

    def expand_transition(self, log_transition: Tensor) -> Tensor:
        """``(..., K S, K S)`` free state transitions to the exact HMM's (module docstring)."""
        return duration.expand_transition(log_transition, self.min_duration, self.substates)

    def collapse(self, probabilities: Tensor) -> Tensor:
        """``(..., K S d)`` probabilities of the exact HMM's states to ``(..., K)`` phase probabilities."""
        return self.collapse_states(duration.collapse(probabilities, self.min_duration))

    def collapse_states(self, probabilities: Tensor) -> Tensor:
        """``(..., K S)`` state probabilities to ``(..., K)`` phase probabilities."""
        return duration.collapse(probabilities, self.substates)

    def _check(self, potentials: HMMPotentials) -> None:
        states = potentials.log_likelihood.shape[-1]
        if states != self.num_states:
            raise ValueError(f"the potentials are over {states} states, the state space has {self.num_states}")


def _collapse_pairs(xi: Tensor, substates: int) -> Tensor:
    """``(..., K S, K S)`` state pair counts to ``(..., K, K)`` phase pairs: the sums of S x S blocks.

    The sum over the second step's sub-states is a product with a 0/1 membership matrix,
    which, unlike torch's strided sums over two inner dimensions, runs at memory speed;
    the sum over the first step's is then over a tensor S times smaller.
    """
    num_states = xi.shape[-1]
    num_phases = num_states // substates
    member = torch.eye(num_phases, dtype=xi.dtype, device=xi.device).repeat_interleave(substates, 0)
    rows = xi.reshape(-1, num_states) @ member
    return rows.view(*xi.shape[:-2], num_phases, substates, num_phases).sum(-2)

