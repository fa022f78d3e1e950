"""The input-driven AR-HMM as a Pyro model, written from the densities EM uses.

The phases are marginalised exactly: the model's own log potentials (its
:func:`~phasemodels.dynamics.linear_gaussian_log_density`,
:func:`~phasemodels.transitions.softmax_log_initial`,
:func:`~phasemodels.transitions.softmax_log_transition`, and the wrench
observation when the model has one), evaluated at the sampled parameters, enter
Pyro's :class:`~pyro.distributions.DiscreteHMM` (a parallel reduction over time),
so the Pyro model and the exact forward pass cannot disagree.

Pyro sites live in standardised units, so that one optimiser step size suits all
of them (a velocity of 4e-4 m per step and a logit weight of 10 are both O(1)
there):

==================== ============== =====================================================
site                 shape          meaning
==================== ============== =====================================================
``coefficients``     (K, m, m + w)  [A_k - I, B_k without offset], per increment std / regressor std
``offset``           (K, m)         increment at the data's mean regressor, centred and in increment stds
``noise_scale``      (K, m)         standard deviations of Sigma_k, in increment stds
``noise_correlation`` (K, m, m)     Cholesky factor of Sigma_k's correlation (absent when m = 1)
``initial_weights``  (K - 1, D)     W0[1:] times the feature stds (W0[0] = 0 is the reference)
``transition_weights`` (K, K - 1, D) off-diagonal W[i, j] times the feature stds (W[i, i] = 0)
``wrench_mean``      (K, w)         mu_k of the wrench observation, centred and in wrench stds
``wrench_noise_*``   (K, w), (K, w, w) Lambda_k like Sigma_k, in wrench stds
==================== ============== =====================================================

Physical values come back keyed like ``InputDrivenARHMM.state_dict()``
(``"emissions.0.transition_matrix"``, ...), so that they can be loaded into the model
and everything downstream (posteriors, model files) works after SVI.

DiscreteHMM's ``initial_logits`` is the phase *before* the first observed step;
the input-driven initial distribution therefore fills every row of the first
step's transition logits, and the initial logits are uniform.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Mapping

import pyro
import pyro.distributions as dist
import torch
from pyro.distributions import constraints
from pyro.distributions.util import broadcast_shape
from pyro.ops.indexing import Vindex
from torch import Tensor, nn

from inference import HMMPotentials

from .model import InputDrivenARHMM, PreparedData
from .wrench_observation import WrenchObservation

# The options the Pyro model cannot represent yet, and the value each must have: its sites
# are first-order dynamics over the phases (no sticking or duration sub-states), and the
# wrench term's eigenvalue floor is an M-step constraint that no site's support expresses.
REQUIRED_VALUES = {"min_duration": 1, "sticking": False, "dynamics_order": 1, "wrench_min_std": 0.0}
OFFSET_PRIOR_SCALE = 10.0  # increment stds: the offset prior is weak (EM's is flat)
NOISE_PRIOR_SCALE = 1.0  # increment stds: no phase is noisier than all increments together


def unsupported_options(config) -> str | None:
    """What in a :class:`~phasemodels.config.ModelConfig` the Pyro model cannot honour, in words, or None."""
    names = [name for name, value in REQUIRED_VALUES.items() if getattr(config, name) != value]
    if not names:
        return None
    refused = ", ".join(f"{name}={getattr(config, name)!r}" for name in names)
    needed = ", ".join(f"{name}={REQUIRED_VALUES[name]!r}" for name in names)
    return f"{refused} not supported (it needs {needed})"


class LogDensity(dist.TorchDistribution):
    """A "distribution" over a dummy value whose ``log_prob`` is a given tensor.

    It lets precomputed per-step log densities ``(..., K)`` act as DiscreteHMM's
    observation distribution: DiscreteHMM evaluates ``log_prob`` on the value
    unsqueezed against the phase dimension, which broadcasts to the tensor.
    """

    arg_constraints: dict = {}
    support = constraints.real

    def __init__(self, log_density: Tensor, validate_args: bool | None = None):
        self.log_density = log_density
        super().__init__(batch_shape=log_density.shape, event_shape=torch.Size(), validate_args=validate_args)

    def expand(self, batch_shape, _instance=None):
        return LogDensity(self.log_density.expand(batch_shape), validate_args=False)

    def log_prob(self, value: Tensor) -> Tensor:
        return self.log_density.expand(broadcast_shape(value.shape, self.log_density.shape))


@dataclass(frozen=True)
class SiteScales:
    """Data statistics that define the standardised site units.

    Attributes:
        regressor_mean, regressor_scale: ``(m + w,)`` mean and std of ``[s_t, w_t]`` over valid steps.
        increment_mean, increment_scale: ``(m,)`` mean and std of ``s_{t+1} - s_t``.
        feature_scale: ``(D,)`` std of the transition features (1 for the constant and constant features).
        wrench_mean, wrench_scale: ``(w,)`` mean and std of the wrench.
    """

    regressor_mean: Tensor
    regressor_scale: Tensor
    increment_mean: Tensor
    increment_scale: Tensor
    feature_scale: Tensor
    wrench_mean: Tensor
    wrench_scale: Tensor

    @classmethod
    def from_data(cls, data: PreparedData) -> "SiteScales":
        """Statistics of the valid steps of ``data`` (the samples EM's priors are scaled by)."""
        mask = data.mask
        regressors, increments = torch.cat([data.state[mask], data.wrench[mask]], -1), data.increment[mask]
        features = data.features[mask]
        tiny = torch.finfo(regressors.dtype).tiny
        feature_scale = features.std(0)
        feature_scale = torch.where(feature_scale > 0, feature_scale, torch.ones_like(feature_scale))
        feature_scale[-1] = 1.0
        return cls(
            regressors.mean(0),
            regressors.std(0).clamp_min(tiny),
            increments.mean(0),
            increments.std(0).clamp_min(tiny),
            feature_scale,
            data.wrench[mask].mean(0),
            data.wrench[mask].std(0).clamp_min(tiny),
        )


class ARHMMPyroModel:
    """A Pyro model of an :class:`InputDrivenARHMM` on one prepared batch.

    Calling the object (no arguments) runs the Pyro model: parameter sites, then
    one ``"observations"`` site per demonstration, a DiscreteHMM whose
    ``log_prob`` is the exact log marginal likelihood with the phases summed out.

    Args:
        model: a built model; its buffers are the initial values (and the fixed
            values of :meth:`enumerated_model`).
        data: ``model.prepare(demos)``.
        bayesian: ``False``: sites are ``pyro.param`` initialised from the buffers,
            plus ``pyro.factor("log_prior", ...)`` with EM's own log prior, so the
            log joint is exactly EM's objective. ``True``: sites are ``pyro.sample``
            from ``priors``.
        priors: ``None`` for :meth:`default_priors`; a mapping from site name to a
            distribution (with the site's full shape as event shape) replacing some
            of them; or ``"em"`` for flat sites plus EM's (improper) log prior as a factor.
    """

    def __init__(
        self,
        model: InputDrivenARHMM,
        data: PreparedData,
        bayesian: bool = False,
        priors: Mapping[str, dist.Distribution] | str | None = None,
    ):
        if not model.is_built:
            raise ValueError("the model has no parameters yet: call model.prepare(demos) or build() first")
        if isinstance(priors, str) and priors != "em":
            raise ValueError(f"priors must be None, 'em' or a mapping of site names to distributions, not {priors!r}")
        self.model, self.data, self.bayesian = model, data, bayesian
        self.scales = SiteScales.from_data(data)
        self.site_shapes = {name: tuple(value.shape) for name, value in self.initial_sites().items()}
        self.priors = self._resolve_priors(priors)

    # -- the Pyro models ------------------------------------------------------------------

    def __call__(self) -> None:
        """The Pyro model: parameters, then the exact marginal likelihood of every demonstration."""
        sites = self._parameter_sites()
        state = self.state_from_sites(sites)
        if not self.bayesian or self.priors is None:
            pyro.factor("log_prior", em_log_prior(self.model, state))
        potentials = self.potentials(state)
        log_initial, log_transition, log_likelihood = potentials[:3]
        num_chains, num_steps, num_states = log_likelihood.shape
        first = log_initial[:, None, None, :].expand(num_chains, 1, num_states, num_states)
        hmm = dist.DiscreteHMM(
            torch.zeros(num_states, dtype=log_likelihood.dtype, device=log_likelihood.device),
            torch.cat([first, log_transition], 1),
            LogDensity(log_likelihood),
        )
        with pyro.plate("demos", num_chains, dim=-1):
            pyro.sample("observations", hmm, obs=log_likelihood.new_zeros(num_chains, num_steps))

    def enumerated_model(self) -> None:
        """The same chain with explicit phase sites ``phase_0 .. phase_{T-1}`` at the buffers' values.

        Slow (one site per step, use T of tens); for ``infer_discrete`` and
        ``TraceEnum_ELBO``, which check the marginal model against an independent
        formulation.
        """
        potentials = self.potentials(self.buffer_state())
        log_initial, log_transition, log_likelihood = potentials[:3]
        num_chains, num_steps, _ = log_likelihood.shape
        chains = torch.arange(num_chains, device=log_likelihood.device)
        dummy = log_likelihood.new_zeros(num_chains)
        with pyro.plate("demos", num_chains, dim=-1):
            phase = None
            for t in pyro.markov(range(num_steps)):
                logits = log_initial if t == 0 else Vindex(log_transition[:, t - 1])[chains, phase]
                phase = pyro.sample(f"phase_{t}", dist.Categorical(logits=logits), infer={"enumerate": "parallel"})
                pyro.sample(f"observation_{t}", LogDensity(Vindex(log_likelihood[:, t])[chains, phase]), obs=dummy)

    def potentials(self, state: Mapping[str, Tensor]) -> HMMPotentials:
        """Log potentials of the batch under physical parameters ``state``, padding neutral.

        They are the model's own :meth:`InputDrivenARHMM.potentials` (its
        ``linear_gaussian_log_density``, ``softmax_log_initial``,
        ``softmax_log_transition`` and any further emission) with the buffers in
        ``state`` swapped in, so EM and Pyro evaluate one density. Padded steps get
        log-likelihood 0 and uniform transitions, so they change neither the
        marginal likelihood nor the most likely path of the valid steps.
        """
        potentials = _call_with(self.model, "potentials", state, self.data)
        mask = potentials.mask
        zero = potentials.log_likelihood.new_zeros(())
        return HMMPotentials(
            potentials.log_initial,
            torch.where(mask[:, 1:, None, None], potentials.log_transition, zero),
            torch.where(mask[:, :, None], potentials.log_likelihood, zero),
            mask,
        )

    # -- priors ------------------------------------------------------------------------------

    def default_priors(self) -> dict[str, dist.Distribution]:
        """Weakly informative priors in site units, matched to EM's where EM's are proper.

        * ``coefficients``: Normal(0, 1/sqrt(ridge)), EM's ridge prior with Sigma at the increments' variance;
        * ``offset`` (and ``wrench_mean``): Normal(0, 10) (EM's are flat);
        * ``*noise_scale``: HalfNormal(1); ``*noise_correlation``: LKJ-Cholesky(concentration 1);
        * weights: Normal(0, 1/sqrt(l2)), exactly EM's L2 prior on standardised features.
        """
        like = self.scales.regressor_mean
        scales = {
            "coefficients": 1.0 / math.sqrt(self.model.ridge),
            "offset": OFFSET_PRIOR_SCALE,
            "wrench_mean": OFFSET_PRIOR_SCALE,
            "initial_weights": 1.0 / math.sqrt(self.model.l2),
            "transition_weights": 1.0 / math.sqrt(self.model.l2),
        }
        priors: dict[str, dist.Distribution] = {}
        for name, shape in self.site_shapes.items():
            if name in scales:
                base = dist.Normal(like.new_zeros(()), like.new_tensor(scales[name]))
            elif name.endswith("noise_scale"):
                base = dist.HalfNormal(like.new_tensor(NOISE_PRIOR_SCALE))
            else:  # a correlation's Cholesky factor per phase
                base = dist.LKJCholesky(shape[-1], like.new_tensor(1.0))
            batch = shape[: len(shape) - len(base.event_shape)]
            priors[name] = base.expand(batch).to_event(len(batch))
        return priors

    def _resolve_priors(self, priors) -> dict[str, dist.Distribution] | None:
        if priors == "em":
            return None
        resolved = self.default_priors()
        for name, prior in (priors or {}).items():
            if name not in resolved:
                raise ValueError(f"priors: unknown site {name!r}; the sites are {sorted(resolved)}")
            if tuple(prior.event_shape) != self.site_shapes[name] or prior.batch_shape:
                raise ValueError(
                    f"priors[{name!r}] must have event shape {self.site_shapes[name]} and no batch shape, "
                    f"got batch {tuple(prior.batch_shape)} and event {tuple(prior.event_shape)}"
                )
            resolved[name] = prior
        return resolved

    # -- sites <-> physical parameters ---------------------------------------------------

    def _parameter_sites(self) -> dict[str, Tensor]:
        if not self.bayesian:  # the initial values are computed only while the param store lacks them
            return {
                name: pyro.param(name, functools.partial(self._initial_site, name), _support(name, len(shape)))
                for name, shape in self.site_shapes.items()
            }
        if self.priors is None:
            return {
                name: pyro.sample(name, dist.ImproperUniform(_support(name, len(shape)), (), shape))
                for name, shape in self.site_shapes.items()
            }
        return {name: pyro.sample(name, prior) for name, prior in self.priors.items()}

    @property
    def state_keys(self) -> tuple[str, ...]:
        """The ``state_dict`` keys the sites determine."""
        keys = (
            "emissions.0.transition_matrix",
            "emissions.0.input_matrix",
            "emissions.0.scale_tril",
            "transitions.initial_weights",
            "transitions.transition_weights",
        )
        if self.wrench_prefix is not None:
            keys += (f"{self.wrench_prefix}.mean", f"{self.wrench_prefix}.scale_tril")
        return keys

    @property
    def wrench_prefix(self) -> str | None:
        """Module path of the model's wrench observation, or None without one."""
        for name, module in self.model.named_modules():
            if isinstance(module, WrenchObservation):
                return name
        return None

    def buffer_state(self) -> dict[str, Tensor]:
        """The model's current physical parameters, keyed like its ``state_dict``."""
        state = self.model.state_dict()
        return {key: state[key] for key in self.state_keys}

    def _initial_site(self, name: str) -> Tensor:
        return self.initial_sites()[name]

    def initial_sites(self) -> dict[str, Tensor]:
        """Site values equivalent to the model's current buffers (the initialisation of SVI).

        The weights are shifted so that the reference entries are zero, which
        leaves every softmax unchanged.
        """
        dyn, tr, scales = self.model.dynamics, self.model.transitions, self.scales
        m = dyn.state_dim
        eye = torch.eye(m, dtype=dyn.transition_matrix.dtype, device=dyn.transition_matrix.device)
        physical = torch.cat([dyn.transition_matrix - eye, dyn.input_matrix[:, :, :-1]], -1)
        centred_offset = dyn.input_matrix[:, :, -1] + physical @ scales.regressor_mean
        sites = {
            "coefficients": physical * scales.regressor_scale / scales.increment_scale[:, None],
            "offset": (centred_offset - scales.increment_mean) / scales.increment_scale,
        }
        sites.update(_covariance_sites("noise", dyn.scale_tril, scales.increment_scale))
        initial = tr.initial_weights - tr.initial_weights[:1]
        k = tr.num_phases
        diagonal = tr.transition_weights[torch.arange(k), torch.arange(k)]
        transition = tr.transition_weights - diagonal[:, None, :]
        off_diagonal = ~torch.eye(k, dtype=torch.bool, device=transition.device)
        sites["initial_weights"] = initial[1:] * scales.feature_scale
        sites["transition_weights"] = transition[off_diagonal].reshape(k, k - 1, -1) * scales.feature_scale
        if self.wrench_prefix is not None:
            wrench = self.model.get_submodule(self.wrench_prefix)
            sites["wrench_mean"] = (wrench.mean - scales.wrench_mean) / scales.wrench_scale
            sites.update(_covariance_sites("wrench_noise", wrench.scale_tril, scales.wrench_scale))
        return sites

    def state_from_sites(self, sites: Mapping[str, Tensor]) -> dict[str, Tensor]:
        """Physical parameters (``state_dict`` keys) from site values; differentiable."""
        scales = self.scales
        coefficients = sites["coefficients"]
        m = coefficients.shape[-2]
        physical = coefficients * scales.increment_scale[:, None] / scales.regressor_scale
        centred_offset = scales.increment_mean + scales.increment_scale * sites["offset"]
        offset = centred_offset - physical @ scales.regressor_mean
        eye = torch.eye(m, dtype=coefficients.dtype, device=coefficients.device)
        initial = sites["initial_weights"] / scales.feature_scale
        transition = sites["transition_weights"] / scales.feature_scale
        state = {
            "emissions.0.transition_matrix": eye + physical[..., :m],
            "emissions.0.input_matrix": torch.cat([physical[..., m:], offset[..., None]], -1),
            "emissions.0.scale_tril": _scale_tril("noise", sites, scales.increment_scale),
            "transitions.initial_weights": torch.cat([torch.zeros_like(initial[:1]), initial], 0),
            "transitions.transition_weights": _insert_diagonal_zeros(transition),
        }
        if self.wrench_prefix is not None:
            state[f"{self.wrench_prefix}.mean"] = scales.wrench_mean + scales.wrench_scale * sites["wrench_mean"]
            state[f"{self.wrench_prefix}.scale_tril"] = _scale_tril("wrench_noise", sites, scales.wrench_scale)
        return state

    def load(self, state: Mapping[str, Tensor]) -> None:
        """Write physical parameters (``state_dict`` keys, e.g. a posterior mean) into the model."""
        load_state(self.model, state)


def _support(name: str, rank: int) -> constraints.Constraint:
    """The support of a site of ``rank`` dimensions, all of them event dimensions."""
    if name.endswith("noise_scale"):
        base = constraints.positive
    elif name.endswith("noise_correlation"):
        base = constraints.corr_cholesky
    else:
        base = constraints.real
    return constraints.independent(base, rank - base.event_dim)


def _covariance_sites(prefix: str, scale_tril: Tensor, unit: Tensor) -> dict[str, Tensor]:
    """Standard deviations (in ``unit``) and the correlation's Cholesky factor of ``L L^T``.

    A one-dimensional covariance has no correlation site.
    """
    covariance = scale_tril @ scale_tril.transpose(-1, -2) / (unit[:, None] * unit[None, :])
    std = torch.diagonal(covariance, dim1=-2, dim2=-1).sqrt()
    sites = {f"{prefix}_scale": std}
    if unit.shape[0] > 1:
        sites[f"{prefix}_correlation"] = torch.linalg.cholesky(covariance) / std[..., None]
    return sites


def _scale_tril(prefix: str, sites: Mapping[str, Tensor], unit: Tensor) -> Tensor:
    """Physical Cholesky factor from the sites of :func:`_covariance_sites`."""
    std = sites[f"{prefix}_scale"]
    correlation = sites.get(f"{prefix}_correlation", torch.ones_like(std[..., None]))
    return unit[:, None] * std[..., None] * correlation


def load_state(model: nn.Module, state: Mapping[str, Tensor]) -> None:
    """Copy ``state`` (some ``state_dict`` entries) into ``model``'s buffers, leaving the others."""
    unknown = set(state) - set(model.state_dict())
    if unknown:
        raise ValueError(f"state has keys the model does not: {sorted(unknown)}")
    with torch.no_grad():
        model.load_state_dict({key: value.detach() for key, value in state.items()}, strict=False)


def em_log_prior(model: nn.Module, state: Mapping[str, Tensor]) -> Tensor:
    """``model.log_prior()`` evaluated at the physical parameters ``state`` (differentiably)."""
    return _call_with(model, "log_prior", state)


def _call_with(model: nn.Module, method: str, state: Mapping[str, Tensor], *args):
    """``model.<method>(*args)`` with the buffers in ``state`` swapped in, then restored.

    A module reachable under two names (``dynamics`` is also ``emissions.0``) holds
    one attribute: swapping it under one name swaps it for both. Weight tying is
    off because torch's tying swaps such a buffer twice and fails to restore it.
    """
    swapped = {f"model.{key}": value for key, value in state.items()}
    return torch.func.functional_call(_Call(model, method), swapped, args, tie_weights=False)


class _Call(nn.Module):
    """Calls one method of a model, so that ``functional_call`` can swap the model's buffers meanwhile."""

    def __init__(self, model: nn.Module, method: str):
        super().__init__()
        self.model, self.method = model, method

    def forward(self, *args):
        return getattr(self.model, self.method)(*args)


def _insert_diagonal_zeros(off_diagonal: Tensor) -> Tensor:
    """``(K, K, D)`` from the off-diagonal entries ``(K, K - 1, D)`` (row i without column i)."""
    k = off_diagonal.shape[-3]
    padded = torch.cat([off_diagonal, torch.zeros_like(off_diagonal[:, :1])], -2)  # column K - 1 is the zero
    rows = torch.arange(k, device=off_diagonal.device)[:, None]
    cols = torch.arange(k, device=off_diagonal.device)[None, :]
    index = torch.where(cols < rows, cols, torch.where(cols == rows, k - 1, cols - 1))
    return padded[rows, index]

