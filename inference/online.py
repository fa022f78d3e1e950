"""The streaming forward filter: one update per control tick, O(K^2) work."""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import torch
from torch import Tensor

from .messages import filter_predict, filter_update
from .statespace import StateSpace


@runtime_checkable
class OnlineModel(Protocol):
    """What :class:`PhaseFilter` needs: the model's potentials for one sample at a time.

    An observation is whatever the caller passes to :meth:`PhaseFilter.update`
    (for the AR-HMM: the state and the wrench of one sample). The online potentials
    are over the model's states (``state_space``, :class:`inference.StateSpace`); the
    filter runs on the exact HMM (with the counters of a minimum duration) and reports
    phases. ``online_history`` h is the number of observations a step's density
    depends on: with h above 1 the model gets the h - 1 observations before
    ``previous`` as ``earlier`` (oldest first), a run's first observation repeated
    before its start, as the offline model takes the tool at rest before its first sample.
    """

    state_space: StateSpace
    online_history: int

    def online_log_initial(self, observation: Any) -> Tensor: ...

    def online_log_transition(self, observation: Any) -> Tensor: ...

    def online_log_likelihood(self, previous: Any, observation: Any) -> Tensor: ...

    def online_log_early_likelihood(self, observation: Any) -> Tensor: ...


class PhaseFilter:
    """Online phase probabilities from live samples, identical to the offline forward pass.

    Each :meth:`update` with sample ``z_t`` does two things:

    1. it conditions the phase of the previous step, ``rho_{t-1}``, on the newly
       observed ``s_t`` (:attr:`filtered`, ``p(rho_{t-1} | z_1..z_t)``);
    2. it predicts the phase of the step about to happen, ``rho_t``, from the
       transition driven by ``phi(z_t)`` and what the step reveals at once (a
       wrench observation term, if the model has one): :attr:`predicted`,
       ``p(rho_t | z_1..z_t)``.

    The controller must act on :attr:`predicted`: ``s_{t+1}`` does not exist yet.
    """

    def __init__(self, model: OnlineModel):
        self.model = model
        self._space = model.state_space
        self._history = model.online_history
        self.reset()

    def reset(self) -> None:
        """Forget all samples; the next update is the first of a new run."""
        self._previous: Any = None
        self._earlier: list[Any] = []  # the online_history - 1 observations before the previous one
        self._log_predicted: Tensor | None = None
        self._log_filtered: Tensor | None = None
        self.log_likelihood = 0.0
        self.num_updates = 0

    def update(self, *observation: Any) -> Tensor:
        """Take one sample (e.g. ``state, wrench``) and return the predictive ``(K,)`` probabilities."""
        model, space = self.model, self._space
        if self._previous is None:
            log_predicted = torch.log_softmax(space.expand_initial(model.online_log_initial(observation)), -1)
        else:
            earlier = {"earlier": tuple(self._earlier)} if self._history > 1 else {}
            log_likelihood = space.expand_likelihood(model.online_log_likelihood(self._previous, observation, **earlier))
            self._log_filtered, evidence = filter_update(self._log_predicted, log_likelihood)
            self.log_likelihood += float(evidence)
            log_transition = space.expand_transition(model.online_log_transition(observation))
            log_predicted = filter_predict(self._log_filtered, log_transition)
        early = space.expand_likelihood(model.online_log_early_likelihood(observation))
        self._log_predicted, evidence = filter_update(log_predicted, early)
        self.log_likelihood += float(evidence)
        if self._history > 1:
            first = self._previous is None
            self._earlier = [observation] * (self._history - 1) if first else self._earlier[1:] + [self._previous]
        self._previous = observation
        self.num_updates += 1
        return self.predicted

    @property
    def predicted(self) -> Tensor:
        """``(K,)`` p(rho_t | z_1..z_t): the phase of the step about to happen."""
        if self._log_predicted is None:
            raise RuntimeError("no sample yet: call update() first")
        return self._space.collapse(self._log_predicted.exp())

    @property
    def filtered(self) -> Tensor | None:
        """``(K,)`` p(rho_{t-1} | z_1..z_t), or ``None`` before the second sample."""
        return None if self._log_filtered is None else self._space.collapse(self._log_filtered.exp())

    @property
    def phase(self) -> int:
        """Most probable phase of the step about to happen."""
        return int(self.predicted.argmax())
