"""A numpy fast path of :class:`inference.PhaseFilter` for :class:`phasemodels.InputDrivenARHMM`.

The torch filter spends most of a control tick in the overhead of some forty tiny
tensor operations (building the step tensors three times per update, the mirror,
the wrench term, the dynamics, the softmax). This class computes the same
recursion with the same formulas on numpy arrays that the model's components
copy once (their :meth:`~phasemodels.components.Component.snapshot`), evaluated by
the components' own numpy densities (see :mod:`phasemodels.components`):

* every emission term's ``numpy_log_density`` of a step (the dynamics' and any other
  term observed with the next sample; the wrench term, observed at the step's first
  sample, before the step),
* the transitions' ``numpy_log_initial`` and ``numpy_log_transition`` (input-driven softmax),
* the optional sticking and resting sub-states' ``numpy_joint_*`` maps onto the model's
  states (:mod:`phasemodels.sticking`), filtered on those states and reported in phases,

with the model's own steps around them (the optional mirror of every step about the
goal, the earlier increments of dynamics of order above 1, the transition features).
It is tested against :class:`inference.PhaseFilter` to 1e-10. It takes a snapshot of
the parameters: build a new one after refitting. Models it does not know (a custom
feature function, an emission term without a numpy density, a minimum phase
duration) raise ``ValueError``; use :class:`inference.PhaseFilter` for those.
"""

from __future__ import annotations

import functools
from typing import Callable

import numpy as np

from phasemodels.components import OnlineStep, to_numpy

__all__ = ["FastPhaseFilter"]

# The transition features phi(z_t) of the built-in feature functions, before their constant.
_FEATURE_PARTS: dict[str, Callable[[np.ndarray, np.ndarray, np.ndarray], tuple[np.ndarray, ...]]] = {
    "force": lambda state, force, goal: (force,),
    "state": lambda state, force, goal: (state - goal,),
    "force+state": lambda state, force, goal: (force, state - goal),
    "none": lambda state, force, goal: (),
}
_FEATURES = tuple(_FEATURE_PARTS)
_ONE = np.ones(1)
_NO_LAGS = np.zeros(0)


def _logsumexp(values: np.ndarray, axis: int) -> np.ndarray:
    top = values.max(axis, keepdims=True)  # array methods: numpy's functions add microseconds of dispatch
    top[~np.isfinite(top)] = 0.0
    return np.log(np.exp(values - top).sum(axis)) + top.squeeze(axis)


def _numpy_density(component) -> Callable[[OnlineStep], np.ndarray]:
    """An emission term's numpy log density of one step, bound to the term's snapshot."""
    density = getattr(type(component), "numpy_log_density", None)
    if density is None:
        raise ValueError(f"model: the fast filter knows no numpy density of {type(component).__name__}; use inference.PhaseFilter")
    return functools.partial(density, component.snapshot())


class FastPhaseFilter:
    """Drop-in for ``inference.PhaseFilter(model)``: ``update(state, wrench) -> (K,)`` predictive probabilities.

    Args:
        model: a fitted :class:`phasemodels.InputDrivenARHMM` with built-in transition
            features and emission terms that have numpy densities.
    """

    def __init__(self, model):
        if not getattr(model, "is_built", False):
            raise ValueError("model: the fast filter needs a fitted model")
        if model.features.name not in _FEATURES:
            raise ValueError(f"model: the fast filter knows the features {_FEATURES}, not {model.features.name!r}")
        if getattr(model, "min_duration", 1) != 1:
            raise ValueError("model: the fast filter has no minimum phase duration; use inference.PhaseFilter")
        self.num_states = model.n_phases
        self.features = model.features.name
        self._feature_parts = _FEATURE_PARTS[self.features]
        self.goal = to_numpy(model.goal)
        self._order = model.online_history
        # As the model's online densities: the dynamics (the first term) joined with the
        # sub-states, the other terms of the next sample, the terms of the step's first sample.
        self._dynamics = _numpy_density(model.emissions[0])
        self._late = [_numpy_density(term) for term in model.emissions[1:] if not term.observed_early]
        self._early = [_numpy_density(term) for term in model.emissions if term.observed_early]
        transitions, snapshot = model.transitions, model.transitions.snapshot()
        self._log_initial = functools.partial(type(transitions).numpy_log_initial, snapshot)
        self._log_transition = functools.partial(type(transitions).numpy_log_transition, snapshot)
        self._chain, self._substates = None, None
        if model.sticking:
            self._chain, self._substates = model.sticking_state.snapshot_for(model.n_phases), type(model.sticking_state)
        self._mirror = None if model.mirror is None else model.step_transform.numpy()
        self.reset()

    def reset(self) -> None:
        """Forget all samples; the next update is the first of a new run."""
        self._previous = None
        self._states: list[np.ndarray] = []  # the last p states, the previous one last
        self._log_predicted: np.ndarray | None = None
        self._log_filtered: np.ndarray | None = None
        self.log_likelihood = 0.0
        self.num_updates = 0

    def update(self, state, wrench) -> np.ndarray:
        """Take one sample and return the predictive ``(K,)`` probabilities (numpy)."""
        state, wrench = np.asarray(state, dtype=np.float64), np.asarray(wrench, dtype=np.float64)
        sample = self._step(state, wrench, state, _NO_LAGS)  # what the new sample reveals before its step
        phi = self._phi(sample.state, sample.wrench)
        if self._previous is None:
            log_predicted = self._joint_initial(self._log_initial(phi))
        else:
            previous_state, previous_wrench = self._previous
            joint = self._log_predicted + self._late_terms(self._step(previous_state, previous_wrench, state, self._lags()))
            evidence = _logsumexp(joint, 0)
            self._log_filtered = joint - evidence
            self.log_likelihood += float(evidence)
            log_predicted = _logsumexp(self._log_filtered[:, None] + self._joint_transition(self._log_transition(phi)), 0)
        joint = log_predicted + self._early_terms(sample)
        evidence = _logsumexp(joint, 0)
        self._log_predicted = joint - evidence
        self.log_likelihood += float(evidence)
        self._previous = (state, wrench)
        self._states = (self._states or [state] * self._order)[1:] + [state]
        self.num_updates += 1
        return self.predicted

    @property
    def predicted(self) -> np.ndarray:
        """``(K,)`` p(rho_t | z_1..z_t)."""
        if self._log_predicted is None:
            raise RuntimeError("no sample yet: call update() first")
        return self._phases(np.exp(self._log_predicted))

    @property
    def filtered(self) -> np.ndarray | None:
        """``(K,)`` p(rho_{t-1} | z_1..z_t), or ``None`` before the second sample."""
        return None if self._log_filtered is None else self._phases(np.exp(self._log_filtered))

    # With sticking the recursion runs on the 3K states (k, z) and reports phases.

    def _phases(self, probabilities: np.ndarray) -> np.ndarray:
        return probabilities if self._chain is None else probabilities.reshape(self.num_states, -1).sum(-1)

    def _joint_initial(self, log_initial: np.ndarray) -> np.ndarray:
        return log_initial if self._chain is None else self._substates.numpy_joint_log_initial(self._chain, log_initial)

    def _joint_transition(self, log_transition: np.ndarray) -> np.ndarray:
        return log_transition if self._chain is None else self._substates.numpy_joint_log_transition(self._chain, log_transition)

    def _state_terms(self, per_class: np.ndarray) -> np.ndarray:
        """A term other than the dynamics over the model's states."""
        return per_class if self._chain is None else self._substates.numpy_state_terms(self._chain, per_class)

    def _late_terms(self, step: OnlineStep) -> np.ndarray:
        """The log density of what ``step`` reveals with its next sample, over the model's states."""
        moving = self._dynamics(step)
        joint = moving if self._chain is None else self._substates.numpy_joint_log_likelihood(self._chain, moving, step)
        for term in self._late:
            joint = joint + self._state_terms(term(step))
        return joint

    def _early_terms(self, sample: OnlineStep) -> np.ndarray | float:
        """The log density of what a new sample reveals before its step (0 without such terms)."""
        total = 0.0
        for term in self._early:
            total = total + self._state_terms(term(sample))
        return total

    def _step(self, current: np.ndarray, force: np.ndarray, following: np.ndarray, lags: np.ndarray) -> OnlineStep:
        """The step ``current -> following`` driven by ``force``, mirrored like the model does."""
        if self._mirror is None:
            return OnlineStep(current, force, following - current, lags)
        state_factor, wrench_factor = self._mirror.factors(current, self.goal)  # the model's own formula
        mirrored_current = self.goal + (current - self.goal) * state_factor
        return OnlineStep(mirrored_current, force * wrench_factor, (following - current) * state_factor, lags)

    def _lags(self) -> np.ndarray:
        """The increments before the step from the previous state, the latest first, mirrored with
        that step (the first state repeated before a run's start); empty for first-order dynamics."""
        if self._order == 1:
            return _NO_LAGS
        states = self._states
        lags = np.concatenate([states[-j] - states[-j - 1] for j in range(1, self._order)])
        if self._mirror is None:
            return lags
        return lags * np.tile(self._mirror.factors(states[-1], self.goal)[0], self._order - 1)

    def _phi(self, state: np.ndarray, force: np.ndarray) -> np.ndarray:
        """The transition features of one sample, the constant last."""
        return np.concatenate((*self._feature_parts(state, force, self.goal), _ONE))
