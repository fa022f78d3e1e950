"""A numpy fast path of :class:`inference.PhaseFilter` for :class:`phasemodels.InputDrivenARHMM`.

The torch filter spends most of a control tick in the overhead of some forty tiny
tensor operations (building the step tensors three times per update, the mirror,
the wrench term, the dynamics, the softmax). This class computes the same
recursion with the same formulas on numpy arrays copied from the model once:

* dynamics ``log N(s_{t+1} - s_t; (A_k - I) s_t + C_k l_t + B_k [w_t, 1], Sigma_k)``, with the
  earlier increments ``l_t`` of dynamics of order above 1,
* the optional wrench term ``log N(c(w_t); mu_k, Lambda_k) + log |dc/dw|``,
* input-driven softmax transitions (with the ``ordered`` mask),
* the optional mirror of every step about the goal,
* the optional sticking and resting sub-states (:mod:`phasemodels.sticking`), filtered
  on the model's states and reported in phases,

and it is tested against :class:`inference.PhaseFilter` to 1e-10. It takes a
snapshot of the parameters: build a new one after refitting. Models it does not
know (a custom feature function, other emission terms) raise ``ValueError``; use
:class:`inference.PhaseFilter` for those.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from phasemodels.sticking import MOVING

__all__ = ["FastPhaseFilter"]

_FEATURES = ("force", "state", "force+state", "none")


def _log_softmax(logits: np.ndarray) -> np.ndarray:
    top = np.max(logits, axis=-1, keepdims=True)
    top = np.where(np.isfinite(top), top, 0.0)
    shifted = logits - top
    return shifted - np.log(np.sum(np.exp(shifted), axis=-1, keepdims=True))


def _logsumexp(values: np.ndarray, axis: int) -> np.ndarray:
    top = np.max(values, axis=axis, keepdims=True)
    top = np.where(np.isfinite(top), top, 0.0)
    return np.squeeze(top, axis) + np.log(np.sum(np.exp(values - top), axis=axis))


class _Sticking(NamedTuple):
    """A snapshot of the model's sticking sub-states (:mod:`phasemodels.sticking`)."""

    whiten: np.ndarray  # (m, m) inverse Cholesky factor of Sigma_rest
    constant: float  # the rest density's normaliser
    per_phase: int  # S, sub-states per phase
    log_entry: np.ndarray  # (S,) log E
    substates: np.ndarray  # (K, S, K, S) the sub-state part of every state transition
    classes: np.ndarray  # (K S,) the wrench class of every state


def _numpy(tensor) -> np.ndarray:
    return tensor.detach().cpu().numpy().astype(np.float64)


class FastPhaseFilter:
    """Drop-in for ``inference.PhaseFilter(model)``: ``update(state, wrench) -> (K,)`` predictive probabilities.

    Args:
        model: a fitted :class:`phasemodels.InputDrivenARHMM` with built-in transition
            features, its dynamics and optionally its wrench observation term.
    """

    def __init__(self, model):
        import torch

        from phasemodels.dynamics import LinearGaussianDynamics
        from phasemodels.sticking import WRENCH_CLASSES
        from phasemodels.wrench_observation import StudentTWrenchObservation, WrenchObservation

        if not getattr(model, "is_built", False):
            raise ValueError("model: the fast filter needs a fitted model")
        if model.features.name not in _FEATURES:
            raise ValueError(f"model: the fast filter knows the features {_FEATURES}, not {model.features.name!r}")
        if getattr(model, "min_duration", 1) != 1:
            raise ValueError("model: the fast filter has no minimum phase duration; use inference.PhaseFilter")
        kinds = [type(component) for component in model.emissions]
        wrench_terms = ([], [WrenchObservation], [StudentTWrenchObservation])
        if kinds[:1] != [LinearGaussianDynamics] or kinds[1:] not in wrench_terms:
            raise ValueError(f"model: the fast filter knows dynamics and the wrench term, not {kinds}")
        dynamics = model.dynamics
        self.num_states = model.n_phases
        self.features = model.features.name
        self.goal = _numpy(model.goal)
        eye = np.eye(dynamics.state_dim)
        self._drift = _numpy(dynamics.transition_matrix) - eye  # (K, m, m)
        self._input = _numpy(dynamics.input_matrix)  # (K, m, w + 1)
        self._lag = _numpy(dynamics.lag_matrix) if dynamics.order > 1 else None  # (K, m, (p - 1) m)
        self._order = dynamics.order
        scale = _numpy(dynamics.scale_tril)
        self._whiten = np.linalg.inv(scale)
        self._dynamics_constant = -np.log(np.diagonal(scale, axis1=1, axis2=2)).sum(-1) - 0.5 * dynamics.state_dim * math.log(2 * math.pi)
        self._wrench = None
        if len(model.emissions) == 2:
            term = model.emissions[1]
            wrench_scale, w, dof = _numpy(term.scale_tril), term.wrench_dim, term.dof
            constant = -np.log(np.diagonal(wrench_scale, axis1=1, axis2=2)).sum(-1)
            if dof is None:
                constant = constant - 0.5 * w * math.log(2 * math.pi)
            else:  # the Student t's normaliser
                constant = constant + math.lgamma(0.5 * (dof + w)) - math.lgamma(0.5 * dof) - 0.5 * w * math.log(dof * math.pi)
            self._wrench = (_numpy(term.mean), np.linalg.inv(wrench_scale), constant, term.force_scale, term.torque_scale, dof)
        transitions = model.transitions
        self._initial_weights = _numpy(transitions.initial_weights)  # (K, D)
        self._transition_weights = _numpy(transitions.transition_weights)  # (K, K, D)
        self._allowed = transitions.allowed.cpu().numpy().astype(bool)
        self._sticking = None
        if model.sticking:
            stick = model.sticking_state
            rest_scale = _numpy(stick.scale_tril)
            rest_constant = -np.log(np.diagonal(rest_scale)).sum() - 0.5 * dynamics.state_dim * math.log(2 * math.pi)
            # The emission class of every state (3 k + z), through the model's own map.
            classes = stick.state_terms(torch.arange(WRENCH_CLASSES * model.n_phases, dtype=torch.float64)).long().numpy()
            k, log_stay, log_entry = model.n_phases, _numpy(stick.log_stay), _numpy(stick.log_entry_all)
            within = np.eye(k, dtype=bool)[:, None, :, None]
            self._sticking = _Sticking(
                whiten=np.linalg.inv(rest_scale),
                constant=rest_constant,
                per_phase=log_stay.shape[0],
                log_entry=log_entry,
                substates=np.where(within, log_stay[None, :, None, :], log_entry),  # (K, S, K, S)
                classes=classes,
            )
        self._mirror = None
        if model.mirror is not None:
            self._mirror = (model.mirror_axis, model.state_flips.cpu().numpy(), model.wrench_flips.cpu().numpy())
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
        current, force, _ = self._step(state, wrench, state)
        phi = self._phi(current, force)
        if self._previous is None:
            log_predicted = self._joint_initial(_log_softmax(self._initial_weights @ phi))
        else:
            previous_state, previous_wrench = self._previous
            late = self._joint_dynamics(*self._step(previous_state, previous_wrench, state), self._lags())
            joint = self._log_predicted + late
            evidence = _logsumexp(joint, 0)
            self._log_filtered = joint - evidence
            self.log_likelihood += float(evidence)
            log_transition = _log_softmax(np.where(self._allowed, self._transition_weights @ phi, -np.inf))
            log_predicted = _logsumexp(self._log_filtered[:, None] + self._joint_transition(log_transition), 0)
        early = self._joint_wrench(force) if self._wrench is not None else np.zeros_like(log_predicted)
        joint = log_predicted + early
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
        return probabilities if self._sticking is None else probabilities.reshape(self.num_states, -1).sum(-1)

    def _joint_initial(self, log_initial: np.ndarray) -> np.ndarray:
        if self._sticking is None:
            return log_initial
        return (log_initial[:, None] + self._sticking.log_entry).reshape(-1)

    def _joint_transition(self, log_transition: np.ndarray) -> np.ndarray:
        if self._sticking is None:
            return log_transition
        size = self._sticking.per_phase * self.num_states
        return (log_transition[:, None, :, None] + self._sticking.substates).reshape(size, size)

    def _joint_dynamics(self, current: np.ndarray, force: np.ndarray, increment: np.ndarray, lags) -> np.ndarray:
        moving = self._dynamics(current, force, increment, lags)
        if self._sticking is None:
            return moving
        sticking = self._sticking
        whitened = sticking.whiten @ increment
        states = np.full((self.num_states, sticking.per_phase), -0.5 * float(whitened @ whitened) + sticking.constant)
        states[:, MOVING] = moving  # every other sub-state is at rest
        return states.reshape(-1)

    def _joint_wrench(self, force: np.ndarray) -> np.ndarray:
        term = self._wrench_term(force)
        return term if self._sticking is None else term[self._sticking.classes]

    def _step(self, current: np.ndarray, force: np.ndarray, following: np.ndarray):
        """The step ``current -> following`` driven by ``force``, mirrored like the model does."""
        if self._mirror is None:
            return current, force, following - current
        state_factor, wrench_factor = self._reflection(current)
        mirrored_current = self.goal + (current - self.goal) * state_factor
        mirrored_following = self.goal + (following - self.goal) * state_factor
        return mirrored_current, force * wrench_factor, mirrored_following - mirrored_current

    def _reflection(self, current: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The mirror's per-component signs of state and wrench vectors for the step from ``current``."""
        axis, state_flips, wrench_flips = self._mirror
        sign = 1.0 if self.goal[axis] - current[axis] >= 0 else -1.0
        return np.where(state_flips, sign, 1.0), np.where(wrench_flips, sign, 1.0)

    def _lags(self) -> np.ndarray | None:
        """The increments before the step from the previous state, the latest first, mirrored with
        that step (the first state repeated before a run's start), or None for first-order dynamics."""
        if self._lag is None:
            return None
        states = self._states
        lags = np.concatenate([states[-j] - states[-j - 1] for j in range(1, self._order)])
        if self._mirror is None:
            return lags
        return lags * np.tile(self._reflection(states[-1])[0], self._order - 1)

    def _phi(self, state: np.ndarray, force: np.ndarray) -> np.ndarray:
        parts = {"force": [force], "state": [state - self.goal], "force+state": [force, state - self.goal], "none": []}
        return np.concatenate(parts[self.features] + [np.ones(1)])

    def _dynamics(self, current: np.ndarray, force: np.ndarray, increment: np.ndarray, lags) -> np.ndarray:
        inputs = np.concatenate([force, np.ones(1)])
        residual = increment - self._drift @ current - self._input @ inputs  # (K, m)
        if lags is not None:
            residual = residual - self._lag @ lags
        whitened = (self._whiten @ residual[:, :, None])[:, :, 0]
        return -0.5 * np.sum(whitened * whitened, -1) + self._dynamics_constant

    def _wrench_term(self, force: np.ndarray) -> np.ndarray:
        mean, whiten, constant, force_scale, torque_scale, dof = self._wrench
        parts, log_jacobian = [], 0.0
        for start, scale in ((0, force_scale), (3, torque_scale)):
            vector = force[start : start + 3]
            if vector.shape[0] == 0:
                continue
            magnitude = float(np.linalg.norm(vector))
            compressed = scale * math.log1p(magnitude / scale)
            ratio = compressed / magnitude if magnitude > 0 else 1.0
            parts.append(vector * ratio)
            log_jacobian += -math.log1p(magnitude / scale) + (vector.shape[0] - 1) * math.log(ratio)
        whitened = (whiten @ (np.concatenate(parts) - mean)[:, :, None])[:, :, 0]
        squared = np.sum(whitened * whitened, -1)
        exponent = -0.5 * squared if dof is None else -0.5 * (dof + mean.shape[-1]) * np.log1p(squared / dof)
        return exponent + constant + log_jacobian
