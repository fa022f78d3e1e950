"""The streaming forward filter: one update per control tick, O(K^2) work."""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import torch
from torch import Tensor

from .duration import collapse, expand_initial, expand_likelihood, expand_transition, model_min_duration
from .messages import filter_predict, filter_update
from .substates import model_states_per_phase


@runtime_checkable
class OnlineModel(Protocol):
    """What :class:`PhaseFilter` needs: the model's potentials for one sample at a time.

    An observation is whatever the caller passes to :meth:`PhaseFilter.update`
    (for the AR-HMM: the state and the wrench of one sample). A model with
    ``min_duration`` above 1 (:mod:`inference.duration`) is filtered on its expanded
    states and reported in phases; so is a model with several states per phase
    (:mod:`inference.substates`), whose online potentials are over its states.
    A model whose step density depends on more than the previous observation has an
    ``online_history`` h above 1: it gets the h - 1 observations before ``previous``
    as ``earlier`` (oldest first), a run's first observation repeated before its
    start, as the offline model takes the tool at rest before its first sample.
    """

    num_states: int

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
        self._min_duration = model_min_duration(model)
        self._states_per_phase = self._min_duration * model_states_per_phase(model)  # one of them is 1
        self._history = getattr(model, "online_history", 1)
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
        model, d = self.model, self._min_duration
        if self._previous is None:
            log_predicted = torch.log_softmax(expand_initial(model.online_log_initial(observation), d), -1)
        else:
            earlier = {"earlier": tuple(self._earlier)} if self._history > 1 else {}
            log_likelihood = expand_likelihood(model.online_log_likelihood(self._previous, observation, **earlier), d)
            self._log_filtered, evidence = filter_update(self._log_predicted, log_likelihood)
            self.log_likelihood += float(evidence)
            log_transition = expand_transition(model.online_log_transition(observation), d)
            log_predicted = filter_predict(self._log_filtered, log_transition)
        early = expand_likelihood(model.online_log_early_likelihood(observation), d)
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
        return collapse(self._log_predicted.exp(), self._states_per_phase)

    @property
    def filtered(self) -> Tensor | None:
        """``(K,)`` p(rho_{t-1} | z_1..z_t), or ``None`` before the second sample."""
        return None if self._log_filtered is None else collapse(self._log_filtered.exp(), self._states_per_phase)

    @property
    def phase(self) -> int:
        """Most probable phase of the step about to happen."""
        return int(self.predicted.argmax())
