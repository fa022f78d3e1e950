"""The input-driven AR-HMM as a Pyro model, written from the densities EM uses.

The phases are marginalised exactly: the model's own log potentials (its
:func:`~phasemodels.dynamics.linear_gaussian_log_density`,
:func:`~phasemodels.transitions.softmax_log_initial`,
:func:`~phasemodels.transitions.softmax_log_transition`, and the wrench
observation when the model has one), evaluated at the sampled parameters, enter
Pyro's :class:`~pyro.distributions.DiscreteHMM` (a parallel reduction over time),
so the Pyro model and the exact forward pass cannot disagree.

Each component of the model describes its own sites (its
:meth:`~phasemodels.components.Component.pyro_sites`: names, shapes, supports,
default priors, and the transforms between its parameters and the site values);
this module iterates ``model.named_components()`` and holds only the generic
machinery (``pyro.param`` or ``pyro.sample`` per site, the DiscreteHMM). A component
without sites, a fitted parameter that no site determines, or a declared constraint
that no site expresses is refused (:func:`unsupported_options`, :func:`site_gaps`).

The sites live in standardised units (:class:`~phasemodels.components.SiteScales`),
so that one optimiser step size suits all of them (a velocity of 4e-4 m per step and
a logit weight of 10 are both O(1) there). The components of today have these:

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

import dataclasses
import functools
from typing import Any, Mapping, NamedTuple

import pyro
import pyro.distributions as dist
import torch
from pyro.distributions import constraints
from pyro.distributions.util import broadcast_shape
from pyro.ops.indexing import Vindex
from torch import Tensor, nn

from inference import HMMPotentials

from .components import SiteMap, SiteScales
from .config import OPTIONS, PRESETS, ModelConfig
from .demonstration import FORCE_NAMES, POSITION_NAMES
from .model import InputDrivenARHMM, PreparedData

__all__ = ["ARHMMPyroModel", "SiteScales", "em_log_prior", "load_state", "site_gaps", "unsupported_options"]

# Options of the state space, not of a component, and the value the Pyro model needs: its
# DiscreteHMM runs over the model's states, without the counters of a minimum phase duration.
STATE_SPACE_REQUIREMENTS = {"min_duration": 1}


class Gap(NamedTuple):
    """Something in a model that the Pyro model cannot represent.

    Attributes:
        rank: 0 a component without sites, 1 a fitted parameter that no site determines,
            2 a declared constraint that the sites do not express (the order refusals name them in).
        key: the component's ``state_dict`` prefix (rank 0) or the parameter's key.
        reason: the gap in words.
    """

    rank: int
    key: str
    reason: str


def site_gaps(model: InputDrivenARHMM) -> list[Gap]:
    """What the Pyro model cannot represent in the built ``model``, from its components' declarations."""
    gaps = []
    for prefix, component in model.named_components():
        site_map = component.pyro_sites()
        if site_map is None:
            gaps.append(Gap(0, prefix, f"{prefix} ({type(component).__name__}), which has no Pyro sites"))
            continue
        for parameter in (p for p in component.parameter_declarations() if p.fitted):
            key, expressed = f"{prefix}.{parameter.name}", site_map.determines.get(parameter.name)
            if expressed is None:
                gaps.append(Gap(1, key, f"{key}, which no site determines"))
            elif expressed != parameter.constraint:
                gaps.append(Gap(2, key, f"{key} constrained to {parameter.constraint}, which no site expresses"))
    return sorted(gaps, key=lambda gap: gap.rank)


def unsupported_options(config: ModelConfig) -> str | None:
    """What in a :class:`~phasemodels.config.ModelConfig` the Pyro model cannot honour, in words, or None.

    Besides :data:`STATE_SPACE_REQUIREMENTS`, an option is refused when the model it
    builds has a gap (:func:`site_gaps`) that the option's value in the ``paper`` preset
    (whose model the sites were written for) closes, and the refusal names that value
    as the one needed. A gap that no single option closes is named as it is.
    """
    needed = {name: value for name, value in STATE_SPACE_REQUIREMENTS.items() if getattr(config, name) != value}
    unexplained = []
    gaps = site_gaps(_probe(config))
    alternatives = _paper_alternatives(config) if gaps else {}
    for gap in gaps:
        closing = {name: value for name, (value, keys) in alternatives.items() if gap.key not in keys}
        if closing:
            needed.update(closing)
        else:
            unexplained.append(gap.reason)
    parts = []
    if needed:
        refused = ", ".join(f"{name}={getattr(config, name)!r}" for name in needed)
        parts.append(f"{refused} not supported (it needs {', '.join(f'{name}={value!r}' for name, value in needed.items())})")
    if unexplained:
        parts.append(f"{'; '.join(unexplained)}: not supported")
    return "; ".join(parts) or None


def _probe(config: ModelConfig) -> InputDrivenARHMM:
    """A model of ``config`` with its components built (two phases, positions and forces)."""
    return InputDrivenARHMM(2, preset=config).build(POSITION_NAMES, FORCE_NAMES)


def _paper_alternatives(config: ModelConfig) -> dict[str, tuple[Any, set[str]]]:
    """For every option that may take its ``paper`` value alone (no other option needs it):
    that value, and the keys of the gaps of the model with it."""
    alternatives = {}
    for name in OPTIONS:
        value = getattr(PRESETS["paper"], name)
        if getattr(config, name) == value:
            continue
        try:
            changed = dataclasses.replace(config, **{name: value})
        except ValueError:  # another option of the configuration needs this one's value
            continue
        alternatives[name] = (value, {gap.key for gap in site_gaps(_probe(changed))})
    return alternatives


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


class ARHMMPyroModel:
    """A Pyro model of an :class:`InputDrivenARHMM` on one prepared batch.

    Calling the object (no arguments) runs the Pyro model: parameter sites, then
    one ``"observations"`` site per demonstration, a DiscreteHMM whose
    ``log_prob`` is the exact log marginal likelihood with the phases summed out.

    Args:
        model: a built model; its buffers are the initial values (and the fixed
            values of :meth:`enumerated_model`). ``NotImplementedError`` if it has a
            :func:`site_gaps` gap.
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
        gaps = site_gaps(model)
        if gaps:
            raise NotImplementedError(f"the Pyro model cannot represent {'; '.join(gap.reason for gap in gaps)}")
        self.model, self.data, self.bayesian = model, data, bayesian
        self.scales = SiteScales.from_data(data)
        self.site_maps: list[tuple[str, nn.Module, SiteMap]] = [
            (prefix, component, component.pyro_sites()) for prefix, component in model.named_components()
        ]
        self.sites = {site.name: site for _, _, site_map in self.site_maps for site in site_map.sites}
        if len(self.sites) < sum(len(site_map.sites) for _, _, site_map in self.site_maps):
            raise ValueError("two components of the model declare a Pyro site of the same name")
        self.site_shapes = {name: site.shape for name, site in self.sites.items()}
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
        """Weakly informative priors in site units, matched to EM's where EM's are proper: each
        site's own (:meth:`phasemodels.components.Site.prior`), as a Pyro distribution.

        * ``coefficients``: Normal(0, 1/sqrt(ridge)), EM's ridge prior with Sigma at the increments' variance;
        * ``offset`` (and ``wrench_mean``): Normal(0, 10) (EM's are flat);
        * ``*noise_scale``: HalfNormal(1); ``*noise_correlation``: LKJ-Cholesky(concentration 1);
        * weights: Normal(0, 1/sqrt(l2)), exactly EM's L2 prior on standardised features.
        """
        return {name: _as_pyro(site.prior()) for name, site in self.sites.items()}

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
                name: pyro.param(name, functools.partial(self._initial_site, name), site.support)
                for name, site in self.sites.items()
            }
        if self.priors is None:
            return {name: pyro.sample(name, dist.ImproperUniform(site.support, (), site.shape)) for name, site in self.sites.items()}
        return {name: pyro.sample(name, prior) for name, prior in self.priors.items()}

    @property
    def state_keys(self) -> tuple[str, ...]:
        """The ``state_dict`` keys the sites determine: every component's declared fitted parameters."""
        return tuple(
            f"{prefix}.{parameter.name}"
            for prefix, component, _ in self.site_maps
            for parameter in component.parameter_declarations()
            if parameter.fitted
        )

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
        sites: dict[str, Tensor] = {}
        for _, component, site_map in self.site_maps:
            parameters = {name: getattr(component, name) for name in site_map.determines}
            sites.update(site_map.to_sites(parameters, self.scales))
        return sites

    def state_from_sites(self, sites: Mapping[str, Tensor]) -> dict[str, Tensor]:
        """Physical parameters (``state_dict`` keys) from site values; differentiable."""
        return {
            f"{prefix}.{name}": value
            for prefix, _, site_map in self.site_maps
            for name, value in site_map.from_sites(sites, self.scales).items()
        }

    def load(self, state: Mapping[str, Tensor]) -> None:
        """Write physical parameters (``state_dict`` keys, e.g. a posterior mean) into the model."""
        load_state(self.model, state)


def _as_pyro(prior: torch.distributions.Distribution) -> dist.TorchDistribution:
    """A torch distribution as the Pyro class that wraps its class, with the same state
    (Pyro's distributions are torch's with Pyro's methods added)."""
    if isinstance(prior, torch.distributions.Independent):
        return _as_pyro(prior.base_dist).to_event(prior.reinterpreted_batch_ndims)
    wrapper = getattr(dist, type(prior).__name__)
    if not issubclass(wrapper, type(prior)):
        raise TypeError(f"no Pyro distribution wraps {type(prior).__name__}")
    converted = wrapper.__new__(wrapper)
    converted.__dict__.update(prior.__dict__)
    return converted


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
