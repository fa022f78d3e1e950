"""What every part of the model implements and declares: the component protocol.

:class:`~phasemodels.InputDrivenARHMM` is assembled from torch ``nn.Module`` components
(``model.named_components()`` lists them with their ``state_dict`` prefixes): the
dynamics (:class:`~phasemodels.dynamics.LinearGaussianDynamics`), the optional wrench
observation (:class:`~phasemodels.wrench_observation.WrenchObservation`), the softmax
transitions (:class:`~phasemodels.transitions.SoftmaxTransitions`) and the optional
sticking sub-states (:class:`~phasemodels.sticking.StickingSubstate`). Each implements
:class:`Component`: its densities, its exact M-step, its prior, its free-parameter
count, and three things that its consumers build on instead of its attribute names:

* :meth:`Component.parameter_declarations`: one :class:`Parameter` per buffer (name,
  shape, constraint, meaning; ``fitted`` False for what the data or the structure fix).
  BIC's counts follow from them where that is exact (:func:`free_parameter_count`).
* :meth:`Component.snapshot`: numpy copies of the declared buffers plus the derived
  constants its numpy densities want (whitening matrices, normalisers), which the
  fast filter (:mod:`robot.fast_filter`) evaluates with the component type's
  ``numpy_*`` functions (an emission term's ``numpy_log_density(snapshot, step)`` of an
  :class:`OnlineStep`).
* :meth:`Component.pyro_sites`: the component's Pyro sites (:class:`SiteMap`: names,
  shapes, supports, default priors in torch distributions, and the transforms between
  its fitted parameters and the site values, in the units :class:`SiteScales` define),
  or None where the Pyro model cannot represent it. :mod:`phasemodels.pyro_model`
  iterates the components and refuses a component without sites, a fitted parameter
  that no site determines, and a declared constraint that the sites do not express.

This module imports torch and numpy, never Pyro.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, Mapping, NamedTuple, Protocol, runtime_checkable

import numpy as np
import torch
from torch import Tensor
from torch.distributions import Distribution, HalfNormal, Independent, LKJCholesky, Normal, constraints
from torch.distributions.constraints import Constraint

if TYPE_CHECKING:
    from .model import PreparedData

Snapshot = dict[str, Any]
"""A component's numpy snapshot: its declared buffers (float64 arrays, bool for masks) and derived constants."""

OFFSET_PRIOR_SCALE = 10.0  # site units: the priors of offsets and means are weak (EM's are flat)
NOISE_PRIOR_SCALE = 1.0  # site units: no phase is noisier than all the data together


# -- parameter declarations --------------------------------------------------------------


@dataclass(frozen=True)
class Parameter:
    """The declaration of one buffer of a component.

    Attributes:
        name: the buffer's attribute name (its ``state_dict`` key after the component's prefix).
        shape: its shape for the component's dimensions.
        constraint: the set its values lie in (a ``torch.distributions.constraints`` object).
        meaning: what it is, in one line.
        fitted: whether the M-step estimates it; False for what the data fix at
            initialisation (a prior's scale) or the structure fixes (a mask).
    """

    name: str
    shape: tuple[int, ...]
    constraint: Constraint
    meaning: str
    fitted: bool = True


class _LogSimplex(Constraint):
    """Log-probability vectors: ``exp(value)`` lies on the simplex (entries may be ``-inf``)."""

    event_dim = 1

    def check(self, value: Tensor) -> Tensor:
        return (value <= 0).all(-1) & ((value.logsumexp(-1).abs()) < 1e-6)


log_simplex = _LogSimplex()


class CovarianceFloor(Constraint):
    """Lower Cholesky factors ``L`` with every eigenvalue of ``L L^T`` at least ``min_std ** 2``."""

    event_dim = 2

    def __init__(self, min_std: float):
        super().__init__()
        self.min_std = min_std

    def check(self, value: Tensor) -> Tensor:
        eigenvalues = torch.linalg.eigvalsh(value @ value.transpose(-1, -2))
        floor = self.min_std**2 * (1 - 1e-8)  # the M-step raises them to the floor, up to round-off
        return constraints.lower_cholesky.check(value) & (eigenvalues >= floor).all(-1)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(min_std={self.min_std})"


def cholesky_constraint(min_std: float) -> Constraint:
    """The constraint of a covariance's Cholesky factor whose eigenvalues are floored at ``min_std ** 2`` (none at 0)."""
    return CovarianceFloor(min_std) if min_std > 0 else constraints.lower_cholesky


def degrees_of_freedom(parameter: Parameter) -> int:
    """The free real values of ``parameter``: every entry of a real one, ``n (n + 1) / 2`` per
    ``(n, n)`` Cholesky factor, ``n - 1`` per log-probability vector of ``n``."""
    shape, constraint = parameter.shape, parameter.constraint
    if constraint is constraints.real:
        return math.prod(shape)
    if constraint is constraints.lower_cholesky or isinstance(constraint, CovarianceFloor):
        return math.prod(shape[:-2]) * shape[-1] * (shape[-1] + 1) // 2
    if constraint is log_simplex:
        return math.prod(shape[:-1]) * (shape[-1] - 1)
    raise ValueError(f"{parameter.name}: no count of the free values of {constraint}")


def free_parameter_count(declarations: tuple[Parameter, ...]) -> int:
    """The free real values of the fitted parameters among ``declarations`` (BIC's count)."""
    return sum(degrees_of_freedom(parameter) for parameter in declarations if parameter.fitted)


def declared_arrays(component: torch.nn.Module) -> Snapshot:
    """The declared buffers of ``component`` as numpy arrays, floating ones in float64 (the default snapshot)."""
    return {p.name: to_numpy(getattr(component, p.name)) for p in component.parameter_declarations()}


def to_numpy(tensor: Tensor) -> np.ndarray:
    """A numpy copy of ``tensor``, floating point in float64."""
    array = tensor.detach().cpu().numpy()
    return array.astype(np.float64) if tensor.is_floating_point() else array.copy()


# -- the protocol ------------------------------------------------------------------------------


class OnlineStep(NamedTuple):
    """One step of the online filter in numpy, as the model's step tensors have it (mirrored).

    Attributes:
        state: ``(m,)`` s_t; wrench: ``(w,)`` w_t.
        increment: ``(m,)`` s_{t+1} - s_t (zero for the terms observed at the step's first sample).
        lags: ``((p - 1) m,)`` the increments before the step, the latest first (empty for p = 1).
    """

    state: np.ndarray
    wrench: np.ndarray
    increment: np.ndarray
    lags: np.ndarray


@runtime_checkable
class Component(Protocol):
    """What every part of the model implements.

    * Densities: an emission term (:class:`Emission`) has ``log_likelihood(data)``, the
      transitions ``log_initial`` and ``log_transition``, the sticking sub-states their
      ``joint_*`` maps onto the HMM states; each has numpy twins (``numpy_*``, static or
      class methods taking a :meth:`snapshot`) for the fast filter.
    * ``set_prior``: scale its prior to the training data; ``m_step``: its exact MAP update
      from the posteriors (each kind of component takes the statistics it needs).
    * :meth:`log_prior`, :meth:`num_free_parameters`, and the declarations below.
    """

    set_prior: Callable[..., None]
    m_step: Callable[..., None]

    def log_prior(self) -> Tensor:
        """Log prior density of the current parameters (up to a constant)."""

    def num_free_parameters(self) -> int:
        """Free parameters for BIC (:func:`free_parameter_count` of the declarations where that is exact)."""

    def parameter_declarations(self) -> tuple[Parameter, ...]:
        """One :class:`Parameter` per buffer, in the order they are registered."""

    def snapshot(self) -> Snapshot:
        """Numpy copies of the declared buffers (:func:`declared_arrays`) plus derived constants."""

    def pyro_sites(self) -> "SiteMap | None":
        """The component's Pyro sites, or None where the Pyro model cannot represent it."""


@runtime_checkable
class Emission(Component, Protocol):
    """An emission term: a density of what a step reveals, per phase (or per class with sticking)."""

    observed_early: bool  # revealed at the step's first sample (the wrench), not with the next one

    def log_likelihood(self, data: "PreparedData") -> Tensor:
        """``(N, T, classes)`` log density of every step under every class."""

    def numpy_log_density(self, snapshot: Snapshot, step: OnlineStep) -> np.ndarray:
        """``(classes,)`` the same density of one online step, in numpy (a static or class method)."""


# -- Pyro sites (described with torch distributions; phasemodels.pyro_model wraps them) -----------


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
    def from_data(cls, data: "PreparedData") -> "SiteScales":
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


@dataclass(frozen=True)
class Site:
    """One Pyro site of a component, in standardised units.

    Attributes:
        name: the site's name, which users key priors by.
        shape: its full shape; every dimension is an event dimension.
        element_support: the support of one entry (or of one matrix, for a correlation's Cholesky factor).
        element_prior: the default prior of one entry (or matrix), built when asked (a zero
            ``l2`` leaves the transition weights none).
    """

    name: str
    shape: tuple[int, ...]
    element_support: Constraint
    element_prior: Callable[[], Distribution]

    @property
    def support(self) -> Constraint:
        """The support of the whole site."""
        return constraints.independent(self.element_support, len(self.shape) - self.element_support.event_dim)

    def prior(self) -> Distribution:
        """The default prior of the whole site: independent entries, event shape :attr:`shape`."""
        element = self.element_prior()
        batch = self.shape[: len(self.shape) - len(element.event_shape)]
        return Independent(element.expand(batch), len(batch))


@dataclass(frozen=True)
class SiteMap:
    """A component's Pyro sites and the two transforms between them and its fitted parameters.

    Attributes:
        sites: the sites, in the order the Pyro model creates them.
        determines: every parameter the sites determine, with the constraint its values satisfy
            whatever the site values (a declared parameter with another constraint is refused).
        to_sites: ``(parameters by name, scales) -> site values`` (the initial values of SVI).
        from_sites: ``(site values by name, scales) -> parameters by name``; differentiable.
    """

    sites: tuple[Site, ...]
    determines: Mapping[str, Constraint]
    to_sites: Callable[[Mapping[str, Tensor], SiteScales], dict[str, Tensor]]
    from_sites: Callable[[Mapping[str, Tensor], SiteScales], dict[str, Tensor]]


def normal_site(name: str, shape: tuple[int, ...], scale: Callable[[], float], like: Tensor) -> Site:
    """A real site with the default prior Normal(0, ``scale()``) on every entry."""
    return Site(name, shape, constraints.real, lambda: Normal(like.new_zeros(()), like.new_tensor(scale())))


def covariance_sites(prefix: str, batch: tuple[int, ...], dim: int, like: Tensor) -> tuple[Site, ...]:
    """The sites of ``(*batch, dim, dim)`` covariances: their standard deviations ``{prefix}_scale``
    (HalfNormal prior) and, for ``dim > 1``, their correlations' Cholesky factors
    ``{prefix}_correlation`` (LKJ prior of concentration 1)."""
    scale = Site(f"{prefix}_scale", (*batch, dim), constraints.positive, lambda: HalfNormal(like.new_tensor(NOISE_PRIOR_SCALE)))
    if dim == 1:
        return (scale,)
    correlation = Site(
        f"{prefix}_correlation", (*batch, dim, dim), constraints.corr_cholesky, lambda: LKJCholesky(dim, like.new_tensor(1.0))
    )
    return scale, correlation


def covariance_site_values(prefix: str, scale_tril: Tensor, unit: Tensor) -> dict[str, Tensor]:
    """The values of :func:`covariance_sites` for Cholesky factors ``scale_tril``, standard deviations in ``unit``."""
    covariance = scale_tril @ scale_tril.transpose(-1, -2) / (unit[:, None] * unit[None, :])
    std = torch.diagonal(covariance, dim1=-2, dim2=-1).sqrt()
    sites = {f"{prefix}_scale": std}
    if unit.shape[0] > 1:
        sites[f"{prefix}_correlation"] = torch.linalg.cholesky(covariance) / std[..., None]
    return sites


def scale_tril_from_sites(prefix: str, sites: Mapping[str, Tensor], unit: Tensor) -> Tensor:
    """The physical Cholesky factors from the values of :func:`covariance_sites`."""
    std = sites[f"{prefix}_scale"]
    correlation = sites.get(f"{prefix}_correlation", torch.ones_like(std[..., None]))
    return unit[:, None] * std[..., None] * correlation


__all__ = [
    "Component", "CovarianceFloor", "Emission", "NOISE_PRIOR_SCALE", "OFFSET_PRIOR_SCALE", "OnlineStep", "Parameter",
    "Site", "SiteMap", "SiteScales", "Snapshot", "cholesky_constraint", "covariance_site_values", "covariance_sites",
    "declared_arrays", "degrees_of_freedom", "free_parameter_count", "log_simplex", "normal_site", "scale_tril_from_sites",
    "to_numpy",
]
