"""The input-driven autoregressive HMM of DESIGN.md section 2."""

from __future__ import annotations

import operator
from dataclasses import dataclass, field
from functools import cached_property, reduce
from typing import Any, Sequence

import numpy as np
import torch
from torch import Tensor, nn

import inference
from inference import HMMPotentials, Posterior, StateSpace

from .batch import DemoBatch, pad_rows
from .config import OPTIONS, PRESETS, ModelConfig, resolve_config
from .demonstration import Demonstration
from .dynamics import LinearGaussianDynamics
from .features import FeatureFunction, TransitionFeatures, resolve_features
from .sticking import (
    MOVING,
    SUBSTATES,
    WRENCH_CLASSES,
    StickingSubstate,
    initial_substates,
    slow_steps,
    without_sliding_friction,
)
from .steps import StepTransform
from .symmetry import flip_mask
from .transitions import LogTransitionCache, SoftmaxTransitions
from .wrench_observation import WrenchObservation, contact_coordinates, wrench_observation_from_config


@dataclass(frozen=True)
class PreparedData:
    """Demonstrations as per-step tensors, with everything EM reuses across iterations.

    Step t of a demonstration goes from sample t to sample t + 1. When the model
    mirrors a symmetric task, these are the mirrored quantities (see
    :mod:`phasemodels.symmetry`).

    Attributes:
        batch: the padded demonstrations.
        state: ``(N, T, m)`` s_t.
        wrench: ``(N, T, w)`` w_t.
        increment: ``(N, T, m)`` s_{t+1} - s_t.
        features: ``(N, T, D)`` transition features phi(z_t).
        lags: ``(N, T, (p - 1) m)`` the increments before step t, s_t - s_{t-1} first, for
            dynamics of order p (zero before a demonstration's first sample; width 0 for p = 1).
    """

    batch: DemoBatch
    state: Tensor
    wrench: Tensor
    increment: Tensor
    features: Tensor
    lags: Tensor
    log_transition_cache: LogTransitionCache = field(default_factory=LogTransitionCache, repr=False, compare=False)

    @property
    def mask(self) -> Tensor:
        """``(N, T)`` valid steps."""
        return self.batch.mask

    @cached_property
    def transition_features(self) -> Tensor:
        """``(N, T - 1, D)`` features of the steps transitions go into, contiguous (flattened without a copy)."""
        return self.features[:, 1:].contiguous()

    @cached_property
    def regressors(self) -> Tensor:
        """``(N, T, p m)`` what the dynamics regress the increment on besides the wrench: ``[state, lags]``."""
        return torch.cat([self.state, self.lags], -1) if self.lags.shape[-1] else self.state

    @cached_property
    def step_means(self) -> Tensor:
        """``(p m + w + m,)`` means of ``regressors``, ``wrench`` and ``increment`` over the valid steps."""
        mask = self.mask
        return torch.cat([self.regressors[mask].mean(0), self.wrench[mask].mean(0), self.increment[mask].mean(0)])


class InputDrivenARHMM(nn.Module):
    """Phases with linear-Gaussian AR dynamics and wrench-driven softmax transitions.

    .. math::
        s_{t+1} | s_t, a_t, \\rho_t = k \\sim N(A_k s_t + B_k a_t, \\Sigma_k), \\quad a_t = [w_t, 1]

        p(\\rho_t = j | \\rho_{t-1} = i, z_t) = \\mathrm{softmax}_j(W_{ij} \\cdot \\phi(z_t))

    Every option is a field of :class:`~phasemodels.config.ModelConfig`; ``preset`` (default
    ``"contact"``) gives them all and keyword ``options`` override single ones:
    ``InputDrivenARHMM(3)`` is the contact model, ``InputDrivenARHMM(3, preset="paper")``
    the seed paper's model exactly, ``InputDrivenARHMM(3, mirror="x")`` the contact model
    mirrored about x. The model's options are read-only attributes of the same names
    (``model.sticking``), and ``model.config`` is the whole configuration.

    Beyond the paper (each a component with its own exact M-step): ``wrench_observation``
    adds ``w_t | rho_t = k ~ N(mu_k, Lambda_k)`` (a Student t with ``wrench_dof``),
    ``mirror`` makes the dynamics of the two sides of a symmetric chamfer one phase,
    ``ordered`` makes the phases run left to right, ``min_duration`` makes each of them
    last a minimum number of steps (:mod:`inference.duration`), ``sticking`` lets every
    phase begin with the tool sticking and end with it at rest
    (:mod:`phasemodels.sticking`), ``dynamics_order`` 2 lets each step depend on the one
    before (:mod:`phasemodels.dynamics`). :data:`phasemodels.config.OPTIONS` describes each.

    Dimensions are taken from the first data the model sees. Fit with
    :func:`inference.fit_em` (or :meth:`fit`); query with :func:`inference.posterior`,
    :func:`inference.viterbi` and :class:`inference.PhaseFilter`.

    Args:
        n_phases: number of phases K.
        transition_features: ``"force"``, ``"state"``, ``"force+state"``, ``"none"`` or a
            callable ``phi(state, wrench, goal)``; default the preset's (``"force"``).
        preset: a name of :data:`phasemodels.config.PRESETS` or a
            :class:`~phasemodels.config.ModelConfig`.
        dtype: float64 by default.
        **options: fields of :class:`~phasemodels.config.ModelConfig` that override the
            preset's (turning ``wrench_observation`` or ``ordered`` off also resets the
            options that need it).
    """

    def __init__(
        self,
        n_phases: int,
        transition_features: str | FeatureFunction | TransitionFeatures | None = None,
        *,
        preset: str | ModelConfig | None = None,
        dtype: torch.dtype = torch.float64,
        **options: Any,
    ):
        super().__init__()
        if isinstance(n_phases, bool) or int(n_phases) != n_phases or n_phases < 1:
            raise ValueError(f"n_phases must be a positive integer, got {n_phases!r}")
        if transition_features is not None:
            options["transition_features"] = transition_features
        self.config = resolve_config(preset, **options)
        self.n_phases = int(n_phases)
        self.features = resolve_features(self.config.transition_features)
        self.dtype = dtype
        self.sticking_state: StickingSubstate | None = None
        self.state_names: tuple[str, ...] | None = None
        self.wrench_names: tuple[str, ...] | None = None
        self.transitions: SoftmaxTransitions | None = None
        self.emissions = nn.ModuleList()
        # The quaternion (scalar last) the state's rotation chart is relative to: the one the
        # demonstrations the model was built on share (files loaded together share the first
        # one's), kept in its file, so that segmenting and the sequencer measure orientation
        # as the fit did. None without orientation, or when each demonstration has its own.
        self.orientation_reference: np.ndarray | None = None

    # -- construction ------------------------------------------------------------------

    @property
    def state_space(self) -> StateSpace:
        """The HMM states of the potentials (:class:`inference.StateSpace`): the phases, each
        with three sub-states with ``sticking``, lasting ``min_duration`` steps at least."""
        return StateSpace(self.n_phases, SUBSTATES if self.sticking else 1, self.min_duration)

    @property
    def num_hmm_states(self) -> int:
        """States of the HMM the potentials are over: ``n_phases`` times the sub-states of a phase."""
        return self.state_space.num_states

    @property
    def _num_classes(self) -> int:
        """Classes of the emission terms besides the dynamics: per phase, or (with
        ``sticking``) a sticking and a moving class per phase."""
        return self.n_phases * (WRENCH_CLASSES if self.sticking else 1)

    @property
    def is_built(self) -> bool:
        """Whether the dimensions are known (after the first data or :meth:`build`)."""
        return len(self.emissions) > 0

    @property
    def dynamics(self) -> LinearGaussianDynamics:
        """The AR dynamics component (always the first emission component)."""
        return self.emissions[0]

    def build(self, state_names: Sequence[str], wrench_names: Sequence[str], feature_dim: int | None = None) -> "InputDrivenARHMM":
        """Allocate parameters for a state and wrench layout (done automatically on first data)."""
        self.state_names, self.wrench_names = tuple(state_names), tuple(wrench_names)
        m, w = len(self.state_names), len(self.wrench_names)
        if feature_dim is None:
            probe = self.features(torch.zeros(1, 2, m, dtype=self.dtype), torch.zeros(1, 2, w, dtype=self.dtype), torch.zeros(1, m, dtype=self.dtype))
            feature_dim = probe.shape[-1]
        dynamics = LinearGaussianDynamics(self.n_phases, m, w, self.ridge, self.covariance_floor, self.dtype, self.dynamics_order)
        self.emissions = nn.ModuleList([dynamics])
        if self.wrench_observation:
            self.emissions.append(wrench_observation_from_config(self._num_classes, w, self.config, self.dtype))
        self.transitions = SoftmaxTransitions(self.n_phases, feature_dim, self.l2, self.dtype, ordered=self.ordered)
        if self.sticking:
            self.sticking_state = StickingSubstate(m, self.covariance_floor, self.dtype)
        self.register_buffer("goal", torch.zeros(m, dtype=self.dtype))
        if self.mirror is not None:
            self.register_buffer("state_flips", flip_mask(self.state_names, self.mirror))
            self.register_buffer("wrench_flips", flip_mask(self.wrench_names, self.mirror))
            self.mirror_axis = self.state_names.index(self.mirror)
        return self

    @property
    def feature_names(self) -> list[str]:
        """Names of the transition features, the constant last."""
        self._require_built()
        return self.features.names(self.state_names, self.wrench_names, self.transitions.feature_dim)

    # -- the inference.EMModel protocol ------------------------------------------------

    def prepare(self, data: Demonstration | Sequence[Demonstration] | PreparedData) -> PreparedData:
        """Pad demonstrations into a batch and compute their transition features."""
        if isinstance(data, PreparedData):
            return data
        device = self.dynamics.transition_matrix.device if self.is_built else None
        batch = DemoBatch.from_demonstrations(data, dtype=self.dtype, device=device)
        if not self.is_built:
            self.build(batch.state_names, batch.wrench_names)
            self.orientation_reference = _shared_orientation_reference([data] if isinstance(data, Demonstration) else data)
        elif (batch.state_names, batch.wrench_names) != (self.state_names, self.wrench_names):
            raise ValueError(
                f"{batch.names[0]}: columns {batch.state_names + batch.wrench_names} do not match the model's "
                f"{self.state_names + self.wrench_names}"
            )
        return self._step_tensors(batch, batch.state, batch.wrench, batch.goal)

    @property
    def step_transform(self) -> StepTransform:
        """How samples become steps: the lags of the dynamics and the mirror (:mod:`phasemodels.steps`)."""
        if self.mirror is None:
            return StepTransform(self.dynamics_order - 1)
        return StepTransform(self.dynamics_order - 1, self.mirror_axis, self.state_flips, self.wrench_flips)

    def _step_tensors(self, batch, state: Tensor, wrench: Tensor, goal: Tensor) -> PreparedData:
        """Per-step tensors of samples ``state (N, L, m)``, ``wrench (N, L, w)``, mirrored if asked."""
        steps = self.step_transform.steps(state, wrench, goal)
        features = self.features(steps.state, steps.wrench, goal)
        return PreparedData(batch, steps.state, steps.wrench, steps.increment, features, steps.lags)

    def initialize(self, data: PreparedData, generator: torch.Generator) -> None:
        """Scale the priors to the data, then an M-step from k-means labels of velocity and wrench.

        k-means++ clusters are numbered in the order they appear in time (their mean
        position in the normalised time of each demonstration), which an ordered model
        needs. An ordered model started by a generator with an odd seed (every other
        restart of :func:`inference.fit_em`) takes ordered k-means instead
        (:func:`inference.ordered_kmeans`), whose clusters follow each other in every
        demonstration: plain k-means lumps look-alike steps of different phases (a
        tool at rest on one surface and pushed still into the next), the ordered one
        can lump neighbours; restarts try both and keep the better fit.
        """
        mask = data.mask
        for component in self._components():
            component.set_prior(data)
        self.transitions.set_prior(data.features[mask])
        self.goal = data.batch.goal.mean(0)
        if self.sticking:  # the tool sticks or rests on the slowest steps (sticking.slow_steps)
            slow = slow_steps(data.increment[mask], generator)
            self.sticking_state.set_bound(data, slow)
        points = self._initial_points(data, generator)
        if self.ordered and generator.initial_seed() % 2 == 1:
            padded = points.new_zeros(*mask.shape, points.shape[-1])
            padded[mask] = points
            labels = inference.ordered_kmeans(padded, mask, self.n_phases, generator)[mask]
        else:
            labels = inference.kmeans(points, self.n_phases, generator).labels
            progress = (torch.arange(mask.shape[1], device=mask.device)[None] / data.batch.num_steps[:, None])[mask]
            mean_time = torch.zeros(self.n_phases, dtype=progress.dtype).index_add_(0, labels, progress)
            mean_time = mean_time / torch.bincount(labels, minlength=self.n_phases).clamp_min(1)
            rank = torch.empty_like(labels[: self.n_phases])
            rank[mean_time.argsort()] = torch.arange(self.n_phases, device=labels.device)
            labels = rank[labels]
        allowed = self.transitions.allowed
        if self.sticking:
            phases, padded_slow = torch.zeros(mask.shape, dtype=labels.dtype, device=labels.device), torch.zeros_like(mask)
            phases[mask], padded_slow[mask] = labels, slow
            labels = SUBSTATES * labels + initial_substates(phases, padded_slow)[mask]
            allowed = self.sticking_state.joint_allowed(allowed)
        self.m_step(data, _hard_posterior(labels, mask, self.num_hmm_states, self.dtype, allowed))

    def _initial_points(self, data: PreparedData, generator: torch.Generator) -> Tensor:
        """Per-step features that k-means clusters for the first M-step (with ``sticking``,
        contact coordinates of the wrench less the sliding friction)."""
        mask = data.mask
        contact = self.init == "contact" or (self.init == "auto" and self.wrench_observation)
        if contact:
            wrench = data.wrench[mask]
            if self.sticking:
                wrench = without_sliding_friction(wrench, data.increment[mask], self.state_names, self.wrench_names, generator)
            observation = next((c for c in self.emissions if isinstance(c, WrenchObservation)), None)
            if observation is not None:
                return observation.contact_coordinates(wrench)[0]
            return contact_coordinates(wrench)[0]
        points = torch.cat([data.increment[mask], data.wrench[mask]], -1)
        return (points - points.mean(0)) / points.std(0).clamp_min(torch.finfo(points.dtype).tiny)

    def potentials(self, data: PreparedData) -> HMMPotentials:
        """Log potentials of every demonstration in ``data``, over the :attr:`num_hmm_states` states."""
        likelihoods = [component.log_likelihood(data) for component in self.emissions]
        if self.sticking:
            dynamics = self.sticking_state.joint_log_likelihood(likelihoods[0], data)
            likelihoods = [dynamics, *map(self._state_terms, likelihoods[1:])]
        early = [value for value, c in zip(likelihoods, self.emissions) if c.observed_early]
        return HMMPotentials(
            self._log_initial(data.features[:, 0]),
            self._log_transition(data.transition_features, data.log_transition_cache),
            reduce(operator.add, likelihoods),  # not sum(): 0 + x would copy a single term
            data.mask,
            reduce(operator.add, early) if early else None,
        )

    def _log_initial(self, features: Tensor) -> Tensor:
        log_initial = self.transitions.log_initial(features)
        return self.sticking_state.joint_log_initial(log_initial) if self.sticking else log_initial

    def _log_transition(self, features: Tensor, cache: LogTransitionCache | None = None) -> Tensor:
        log_transition = self.transitions.log_transition(features, cache)
        return self.sticking_state.joint_log_transition(log_transition) if self.sticking else log_transition

    def m_step(self, data: PreparedData, posterior: Posterior) -> None:
        """Closed-form dynamics update and Newton transition update from the posteriors.

        The posteriors are zero on padded steps (as :mod:`inference` returns them), so the
        transition update takes every step of the batch: padding adds exact zeros. With
        ``sticking`` they are over states: the dynamics take the moving sub-states, the
        other emission terms their classes (:mod:`phasemodels.sticking`), the
        transitions the phases.
        """
        gamma, xi, moving = posterior.gamma, posterior.xi, posterior.gamma
        if self.sticking:
            k, s = self.n_phases, SUBSTATES
            joint_gamma, joint_xi = gamma.unflatten(-1, (k, s)), xi.unflatten(-1, (k, s)).unflatten(-3, (k, s))
            forced = None if posterior.forced is None else posterior.forced.flatten(0, 1).sum(0)  # (K, S, S)
            self.sticking_state.m_step(data, joint_gamma, joint_xi, forced)
            phases = self.state_space.phase_posterior(posterior)
            gamma, xi, moving = phases.gamma, phases.xi, joint_gamma[..., MOVING]
        self.dynamics.m_step(data, moving)
        weights = self.sticking_state.class_weights(posterior.gamma) if self.sticking else gamma
        for component in self.emissions[1:]:
            component.m_step(data, weights)
        self.transitions.m_step(data.features[:, 0], gamma[:, 0], data.transition_features, xi, data.log_transition_cache)

    def log_prior(self) -> Tensor:
        """Log prior density of all parameters (what EM adds to the log-likelihood)."""
        return sum(component.log_prior() for component in self._components()) + self.transitions.log_prior()

    def _components(self) -> list[nn.Module]:
        """The emission terms and, with ``sticking``, the sticking sub-state."""
        return [*self.emissions, *([self.sticking_state] if self.sticking else [])]

    def named_components(self) -> list[tuple[str, nn.Module]]:
        """Every part of the model with its ``state_dict`` prefix: the emission terms
        (``"emissions.0"`` the dynamics, ...), ``"transitions"`` and, with ``sticking``,
        ``"sticking_state"``."""
        self._require_built()
        named = [(f"emissions.{i}", component) for i, component in enumerate(self.emissions)]
        named.append(("transitions", self.transitions))
        if self.sticking:
            named.append(("sticking_state", self.sticking_state))
        return named

    # -- the inference.OnlineModel protocol ----------------------------------------------

    # Over the S = num_hmm_states states (the phases, unless the model has sticking sub-states).

    def online_log_initial(self, observation: tuple) -> Tensor:
        """``(S,)`` log p(rho_1 | z_1) for one live sample ``(state, wrench)``."""
        return self._log_initial(self._online_steps(observation, observation).features[:, 0])[0]

    def online_log_transition(self, observation: tuple) -> Tensor:
        """``(S, S)`` log transition matrix driven by one live sample ``(state, wrench)``."""
        return self._log_transition(self._online_steps(observation, observation).features)[0, 0]

    def online_log_early_likelihood(self, observation: tuple) -> Tensor:
        """``(S,)`` log density of what a step reveals at its first sample (the wrench term)."""
        steps = self._online_steps(observation, observation)
        early = [self._state_terms(c.log_likelihood(steps))[0, 0] for c in self.emissions if c.observed_early]
        return sum(early) if early else steps.state.new_zeros(self.num_hmm_states)

    @property
    def online_history(self) -> int:
        """Samples before the newest that a step's density depends on: the dynamics order."""
        return self.dynamics_order

    def online_log_likelihood(self, previous: tuple, observation: tuple, earlier: Sequence[tuple] = ()) -> Tensor:
        """``(S,)`` log density of what the step from ``previous`` reveals with ``observation``
        (``earlier``: the :attr:`online_history` - 1 samples before ``previous``, oldest first)."""
        steps = self._online_steps(*earlier, previous, observation)
        dynamics = self.dynamics.log_likelihood(steps)
        late = self.sticking_state.joint_log_likelihood(dynamics, steps) if self.sticking else dynamics
        others = [self._state_terms(c.log_likelihood(steps)) for c in self.emissions[1:] if not c.observed_early]
        return sum(others, late)[0, -1]  # the last step; the others only carry its history

    def _state_terms(self, log_likelihood: Tensor) -> Tensor:
        """A non-dynamics emission term over the HMM states."""
        return self.sticking_state.state_terms(log_likelihood) if self.sticking else log_likelihood

    def _online_steps(self, *samples: tuple) -> PreparedData:
        """The steps between consecutive live ``(state, wrench)`` samples, as one chain."""
        state = torch.stack([self._as_tensor(sample[0]) for sample in samples])[None]
        wrench = torch.stack([self._as_tensor(sample[1]) for sample in samples])[None]
        return self._step_tensors(None, state, wrench, self.goal[None])

    def _as_tensor(self, value) -> Tensor:
        return torch.as_tensor(value, dtype=self.dtype, device=self.goal.device)

    # -- conveniences --------------------------------------------------------------------

    def fit(self, demos: Sequence[Demonstration], **options) -> inference.EMResult:
        """Fit by EM (:func:`inference.fit_em`) and return its result."""
        return inference.fit_em(self, demos, **options)

    def pyro_model(self, data, bayesian: bool = False, priors=None):
        """The Pyro model of this model on ``data``, phases marginalised exactly (:mod:`phasemodels.pyro_model`)."""
        from .pyro_model import ARHMMPyroModel, unsupported_options

        refused = unsupported_options(self.config)
        if refused:
            raise NotImplementedError(f"the Pyro model (SVI, NUTS): {refused}")
        return ARHMMPyroModel(self, self.prepare(data), bayesian=bayesian, priors=priors)

    def load_pyro_params(self, state: dict) -> None:
        """Load physical parameters (``state_dict`` keys) from SVI or MCMC draws."""
        from .pyro_model import load_state

        load_state(self, state)

    def num_free_parameters(self, count: str = "model") -> int:
        """Free parameters for BIC/AIC.

        ``"model"`` counts dynamics, covariances and softmax weights with one
        reference class per row; ``"paper"`` is the paper's ``K^2 + 2K - 1``.
        """
        self._require_built()
        if count == "paper":
            return self.n_phases**2 + 2 * self.n_phases - 1
        if count == "model":
            return sum(c.num_free_parameters() for c in self._components()) + self.transitions.num_free_parameters()
        raise ValueError(f"count must be 'model' or 'paper', not {count!r}")

    @torch.no_grad()
    def sample(
        self,
        wrench: Sequence[np.ndarray],
        initial_state: np.ndarray,
        generator: torch.Generator | None = None,
        goal: np.ndarray | None = None,
        sample_period: float = 0.01,
    ) -> list[Demonstration]:
        """Draw demonstrations from the model, given their wrench sequences.

        The wrench is exogenous: ``wrench[n]`` is ``(L_n, w)``. The phase of step t is
        drawn from the transition given phi(z_t), then s_{t+1} from phase dynamics (with
        ``sticking``, from the rest dynamics at the steps whose drawn sub-state sticks or rests).
        With ``dynamics_order`` p the tool is at rest before the first sample.
        ``initial_state`` is ``(m,)`` or ``(N, m)``; ``goal`` is needed by state features
        (default: the model's ``goal``). The ``phase`` of the last sample repeats the
        last step's.
        """
        self._require_built()
        generator = generator or torch.Generator().manual_seed(0)
        lengths = [len(w) for w in wrench]
        num, longest, m = len(lengths), max(lengths), self.dynamics.state_dim
        forces = torch.stack([pad_rows(torch.as_tensor(np.asarray(w), dtype=self.dtype), longest) for w in wrench])
        state = torch.zeros(num, longest, m, dtype=self.dtype)
        state[:, 0] = torch.as_tensor(np.asarray(initial_state), dtype=self.dtype).expand(num, m)
        goal_t = self.goal if goal is None else torch.as_tensor(np.asarray(goal), dtype=self.dtype)
        goal_t = goal_t.expand(num, m)
        phases = torch.zeros(num, longest, dtype=torch.long)
        run = torch.zeros(num, dtype=torch.long)  # steps the current phase has lasted
        substate = torch.zeros(num, dtype=torch.long)  # with sticking: moving, sticking or resting
        scale_tril, transform = self.dynamics.scale_tril, self.step_transform
        rows = torch.arange(num)
        for t in range(longest - 1):
            # The samples step t depends on (the first repeated before the start), and a copy of
            # sample t in place of the next one, which is not drawn yet.
            window = torch.arange(t - self.dynamics_order + 1, t + 2).clamp(0, t)
            steps = self._step_tensors(None, state[:, window], forces[:, window], goal_t)
            phi = steps.features[:, -1]
            if t == 0:
                logits = self.transitions.log_initial(phi)
            else:
                logits = self.transitions.log_transition(phi[:, None])[rows, 0, phases[:, t - 1]]
            drawn = torch.multinomial(logits.exp(), 1, generator=generator).squeeze(-1)
            phases[:, t] = drawn if t == 0 else torch.where(run < self.min_duration, phases[:, t - 1], drawn)
            stays = (t > 0) & (phases[:, t] == phases[:, t - 1])
            run = torch.where(stays, run + 1, torch.ones_like(run))
            k = phases[:, t]
            increment = self.dynamics.mean_increment(steps)[rows, -1, k]
            noise = torch.randn(num, m, 1, generator=generator, dtype=self.dtype)
            increment = increment + (scale_tril[k] @ noise).squeeze(-1)
            if self.sticking:  # the sub-state: E on entering a phase, Q while it stays
                stick = self.sticking_state
                log_probs = torch.where(stays[:, None], stick.log_stay[substate], stick.log_entry_all)
                substate = torch.multinomial(log_probs.exp(), 1, generator=generator).squeeze(-1)
                rest = (stick.scale_tril @ noise).squeeze(-1)
                increment = torch.where(substate[:, None] == MOVING, increment, rest)
            state[:, t + 1] = state[:, t] + transform.restore(increment, state[:, t], goal_t)
        phases[:, -1] = phases[:, -2]
        demos = []
        for n, length in enumerate(lengths):
            labels = phases[n, :length].clone()
            labels[-1] = labels[-2]
            demos.append(
                Demonstration(
                    time=np.arange(length) * sample_period,
                    state=state[n, :length].numpy(),
                    wrench=forces[n, :length].numpy(),
                    phase=labels.numpy(),
                    name=f"sample {n}",
                    state_names=self.state_names,
                    wrench_names=self.wrench_names,
                )
            )
        return demos

    def extra_repr(self) -> str:
        preset = self.config.preset_name()
        if preset is not None:
            return f"n_phases={self.n_phases}, preset={preset!r}"
        closest = min(PRESETS, key=lambda name: len(self.config.differences(PRESETS[name])))
        changes = ", ".join(f"{name}={value!r}" for name, value in self.config.differences(PRESETS[closest]).items())
        return f"n_phases={self.n_phases}, preset={closest!r}, {changes}"

    def _require_built(self) -> None:
        if not self.is_built:
            raise RuntimeError("the model has no parameters yet: fit it, load it, or call build() first")

    # -- warm start from K - 1 phases (inference.EMModel's optional hook; phasemodels.splitting) --

    def initialize_from(self, smaller: "InputDrivenARHMM", data: PreparedData, phase: int | None = None) -> int:
        """Start from fitted ``smaller`` (one phase fewer) with a phase split in two; returns that phase."""
        from .splitting import initialize_from_split

        return initialize_from_split(self, smaller, self.prepare(data), phase)


def _config_property(name: str) -> property:
    return property(lambda self: getattr(self.config, name), doc=f"The configuration's ``{name}`` (read-only).")


for _name in OPTIONS:  # the options, read from the one configuration
    if _name != "transition_features":  # the model's resolved ``features``
        setattr(InputDrivenARHMM, _name, _config_property(_name))


def _shared_orientation_reference(demos: Sequence[Demonstration]) -> np.ndarray | None:
    """The orientation reference every demonstration has, or None."""
    references = [demo.orientation_reference for demo in demos]
    if references[0] is None or any(r is None or not np.array_equal(r, references[0]) for r in references):
        return None
    return np.asarray(references[0], dtype=np.float64).copy()


def _hard_posterior(labels: Tensor, mask: Tensor, num_states: int, dtype: torch.dtype, allowed: Tensor) -> Posterior:
    """One-hot gamma and xi from hard labels of the valid steps (disallowed moves dropped)."""
    gamma = torch.zeros(*mask.shape, num_states, dtype=dtype, device=mask.device)
    gamma[mask] = nn.functional.one_hot(labels, num_states).to(gamma.dtype)
    padded = torch.zeros(mask.shape, dtype=labels.dtype, device=mask.device)
    padded[mask] = labels
    chains, steps = mask[:, 1:].nonzero(as_tuple=True)  # pairs of valid steps (the mask is a prefix)
    before, after = padded[chains, steps], padded[chains, steps + 1]
    xi = gamma.new_zeros(mask.shape[0], max(mask.shape[1] - 1, 0), num_states, num_states)
    xi[chains, steps, before, after] = allowed[before, after].to(dtype)
    return Posterior(torch.zeros(mask.shape[0], dtype=gamma.dtype), gamma, xi, mask)
