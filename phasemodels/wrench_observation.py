"""A phase-dependent density over the measured wrench: contact phases differ in what they feel.

    c(w_t) | rho_t = k  ~  N(mu_k, Lambda_k),   c(f) = f / |f| * f0 log(1 + |f| / f0)

The Gaussian lives on contact coordinates: the force (and, separately, the torque)
keeps its direction while its magnitude is compressed logarithmically beyond the
scale ``f0``. Sensor noise in free space (a fraction of ``f0``) then sits near the
origin while every contact, light or firm, lies far out along its own direction,
so a contact state is one cluster whatever the pressing force. The map is
invertible and its log-Jacobian is added, so this is an exact density of ``w_t``.

With it the model explains ``p(s_{t+1}, w_t | ...)``: free motion (no force) and
the contact phases (force along different normals) become distinguishable even
where one linear dynamics could cover both. The wrench of step t is measured at
sample t, so this term is available online before the step happens.

An optional spread ``min_std`` bounds every eigenvalue of ``Lambda_k`` from below
by ``min_std^2``. Near a contact, the radial contact coordinate is about ``f0`` times
the log of the force magnitude and a tangential one about ``f0`` log(1 + |f| / f0)
times the direction's angle, so ``min_std = 0.2`` says that a person presses
about 20 % harder or softer from one demonstration to the next (and tilts the
force by a few degrees), a spread that one or two demonstrations do not show
within a phase. The M-step is the exact maximiser under that constraint.

With ``dof`` nu (:class:`StudentTWrenchObservation`) the density over the contact
coordinates is a multivariate Student t with nu degrees of freedom (same location and scale matrix). A contact
onset is an impact: its first sample can carry several times the force of the
contact that follows (a box hitting a wall), and under a Gaussian that one sample
widens the phase's covariance or pulls the phase's first steps into a class of
their own, which BIC then pays for with an extra phase. The t is the Gaussian
scale mixture ``c | u ~ N(mu_k, Lambda_k / u)``, ``u ~ Gamma(nu / 2, nu / 2)``, so
EM stays exact with u as a further latent variable: given the phase class, u's
posterior mean is ``(nu + w) / (nu + delta^2)`` (delta the Mahalanobis distance
under the current parameters), and the M-step is the weighted mean and covariance
with those weights (Liu and Rubin 1995; Peel and McLachlan 2000). nu = 4 is the
robust default of Lange, Little and Taylor (1989).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor, nn
from torch.distributions import constraints

from inference import linear_gaussian_log_prior, weighted_linear_regression

from .components import (
    OFFSET_PRIOR_SCALE,
    OnlineStep,
    Parameter,
    SiteMap,
    SiteScales,
    Snapshot,
    cholesky_constraint,
    covariance_site_values,
    covariance_sites,
    declared_arrays,
    free_parameter_count,
    normal_site,
    scale_tril_from_sites,
    to_numpy,
)


def contact_coordinates(wrench: Tensor, force_scale: float = 1.0, torque_scale: float = 0.1) -> tuple[Tensor, Tensor]:
    """``c(w) (..., w)`` and ``log |det dc/dw| (...)``: force and torque each keep their
    direction while their magnitude ``r`` becomes ``s log(1 + r / s)`` (scale ``s``)."""
    parts, log_jacobian = [], torch.zeros_like(wrench[..., 0])
    for start, scale in ((0, force_scale), (3, torque_scale)):
        vector = wrench[..., start : start + 3]
        if vector.shape[-1] == 0:
            continue
        magnitude = torch.linalg.vector_norm(vector, dim=-1, keepdim=True)
        compressed = scale * torch.log1p(magnitude / scale)
        tiny = torch.finfo(wrench.dtype).tiny
        ratio = torch.where(magnitude > 0, compressed / magnitude.clamp_min(tiny), torch.ones_like(magnitude))
        parts.append(vector * ratio)
        log_jacobian = log_jacobian - torch.log1p(magnitude / scale)[..., 0] + (vector.shape[-1] - 1) * ratio.log()[..., 0]
    return torch.cat(parts, -1), log_jacobian


def numpy_contact_coordinates(wrench: np.ndarray, force_scale: float, torque_scale: float) -> tuple[np.ndarray, float]:
    """:func:`contact_coordinates` of one wrench ``(w,)`` in numpy: ``c(w)`` and ``log |det dc/dw|``."""
    parts, log_jacobian = [], 0.0
    for start, scale in ((0, force_scale), (3, torque_scale)):
        vector = wrench[start : start + 3]
        if vector.shape[0] == 0:
            continue
        magnitude = math.sqrt(float(vector @ vector))
        compressed = scale * math.log1p(magnitude / scale)
        ratio = compressed / magnitude if magnitude > 0 else 1.0
        parts.append(vector * ratio)
        log_jacobian += -math.log1p(magnitude / scale) + (vector.shape[0] - 1) * math.log(ratio)
    return np.concatenate(parts), log_jacobian


def check_dof(dof: float | None) -> float | None:
    """``dof`` as a float (None stays None); ValueError unless it is a positive finite number."""
    if dof is None:
        return None
    if isinstance(dof, bool) or not isinstance(dof, (int, float)) or not (0 < dof < math.inf):
        raise ValueError(f"wrench_dof must be a positive number or None, got {dof!r}")
    return float(dof)


def wrench_observation_from_config(num_classes: int, wrench_dim: int, config, dtype: torch.dtype) -> "WrenchObservation":
    """The wrench term a :class:`~phasemodels.config.ModelConfig` asks for: a Gaussian, or a Student t
    with ``wrench_dof``, floored by ``covariance_floor`` and ``wrench_min_std``."""
    options = dict(min_std=config.wrench_min_std)
    if config.wrench_dof is None:
        return WrenchObservation(num_classes, wrench_dim, config.covariance_floor, dtype, **options)
    return StudentTWrenchObservation(num_classes, wrench_dim, config.covariance_floor, dtype, config.wrench_dof, **options)


class WrenchObservation(nn.Module):
    """Per-phase Gaussian over the wrench's contact coordinates, with a closed-form MAP M-step.

    The covariance has the inverse-Wishart floor of :mod:`inference.regression`,
    ``covariance_floor`` times the mean variance of the wrench over the data, and
    its eigenvalues are at least ``min_std ** 2`` (see the module docstring).
    :class:`StudentTWrenchObservation` is the heavy-tailed variant.
    """

    observed_early = True
    dof: float | None = None  # the Gaussian: no degrees of freedom

    def __init__(
        self,
        num_phases: int,
        wrench_dim: int,
        covariance_floor: float,
        dtype: torch.dtype,
        force_scale: float = 1.0,
        torque_scale: float = 0.1,
        min_std: float = 0.0,
    ):
        super().__init__()
        if not min_std >= 0:
            raise ValueError(f"min_std must be non-negative, got {min_std!r}")
        self.num_phases, self.wrench_dim, self.covariance_floor = num_phases, wrench_dim, covariance_floor
        self.force_scale, self.torque_scale, self.min_std = force_scale, torque_scale, float(min_std)
        eye = torch.eye(wrench_dim, dtype=dtype)
        self.register_buffer("mean", torch.zeros(num_phases, wrench_dim, dtype=dtype))
        self.register_buffer("scale_tril", eye.expand(num_phases, wrench_dim, wrench_dim).clone())
        self.register_buffer("prior_scale", torch.zeros(wrench_dim, wrench_dim, dtype=dtype))
        self.starting = False  # set by set_prior: the next M-step, from initial labels, has no fit to weight by

    @property
    def covariance(self) -> Tensor:
        """``(K, w, w)`` Lambda_k."""
        return self.scale_tril @ self.scale_tril.transpose(-1, -2)

    def contact_coordinates(self, wrench: Tensor) -> tuple[Tensor, Tensor]:
        """``c(w) (..., w)`` and the log-Jacobian ``log |det dc/dw| (...)`` at this component's scales."""
        return contact_coordinates(wrench, self.force_scale, self.torque_scale)

    def set_prior(self, data) -> None:
        """Scale the covariance floor to the contact coordinates of the valid steps of ``data``."""
        wrench, _ = self.contact_coordinates(data.wrench[data.mask])
        scale = self.covariance_floor * wrench.var(0).mean().clamp_min(torch.finfo(wrench.dtype).tiny)
        self.prior_scale = scale * torch.eye(self.wrench_dim, dtype=wrench.dtype, device=wrench.device)
        self.starting = True

    def log_likelihood(self, data) -> Tensor:
        """``(N, T, K)`` log density of w_t: the Gaussian (or t) of c(w_t) plus the log-Jacobian.

        Written out rather than taken from a distribution class: exact inference
        imports no Pyro (whose ``MultivariateStudentT`` this equals), and torch's
        distributions check their shapes with torch's symbolic-shape machinery,
        a second of imports on first use.
        """
        coordinates, log_jacobian = self.contact_coordinates(data.wrench)
        log_det = self.scale_tril.diagonal(dim1=-2, dim2=-1).log().sum(-1)
        return self.whitened_log_density(self.squared_distances(coordinates)) - log_det + log_jacobian[..., None]

    def whitened_log_density(self, squares: Tensor) -> Tensor:
        """The standard density of a whitened point at squared distance ``squares`` from the centre."""
        return -0.5 * squares - 0.5 * self.wrench_dim * math.log(2.0 * math.pi)

    def squared_distances(self, coordinates: Tensor) -> Tensor:
        """``(..., K)`` squared whitened distances ``|L_k^-1 (c - mu_k)|^2`` of contact coordinates ``(..., w)``."""
        # One solve per class with every step as a right-hand side: a batch of one solve per
        # step and class costs far more.
        residual = coordinates.reshape(-1, 1, self.wrench_dim) - self.mean  # (n, K, w)
        whitened = torch.linalg.solve_triangular(self.scale_tril, residual.permute(1, 2, 0), upper=False)  # (K, w, n)
        return whitened.square().sum(-2).T.reshape(*coordinates.shape[:-1], self.num_phases)

    def scale_weights(self, coordinates: Tensor) -> Tensor:
        """``(n, K)`` the E-step's weight of every step in the M-step's mean and scatter: ones for the Gaussian."""
        return coordinates.new_ones(coordinates.shape[0], self.num_phases)

    def m_step(self, data, gamma: Tensor) -> None:
        """Weighted mean and (floored) covariance of c(w) from phase posteriors ``gamma (N, T, K)``.

        With ``min_std`` the eigenvalues of the MAP covariance are raised to
        ``min_std ** 2``: the objective, ``-W/2 (log|L| + tr(L^-1 S))`` in the covariance
        L at the optimal mean, depends on L's eigenvalues ``d`` along S's eigenvectors
        through ``-log d - s / d`` each, whose maximum over ``d >= min_std ** 2`` is
        ``max(s, min_std ** 2)``.

        The E-step's scale weights u (:meth:`scale_weights`, from the parameters before
        this update; ones for the Gaussian) weight the mean and the scatter, while the
        log-determinant keeps the phase weights: the covariance is the u-weighted
        scatter (plus the floor) over the sum of the phase weights.
        """
        wrench, _ = self.contact_coordinates(data.wrench[data.mask])
        weights = gamma[data.mask]
        scaled = weights * self.scale_weights(wrench)
        no_inputs = wrench[:, :0]
        fit = weighted_linear_regression(no_inputs, wrench, scaled.T, no_inputs.new_zeros(0), self.prior_scale)
        self.mean = fit.intercepts
        total = weights.sum(0).clamp_min(torch.finfo(weights.dtype).tiny)
        covariance = fit.covariances * (fit.total_weight.clamp_min(torch.finfo(weights.dtype).tiny) / total)[:, None, None]
        if self.min_std > 0:
            values, vectors = torch.linalg.eigh(covariance)
            covariance = (vectors * values.clamp_min(self.min_std**2)[..., None, :]) @ vectors.transpose(-1, -2)
            covariance = 0.5 * (covariance + covariance.transpose(-1, -2))
        self.scale_tril = torch.linalg.cholesky(covariance)
        self.starting = False

    def log_prior(self) -> Tensor:
        """Log density of the inverse-Wishart floor (up to a constant)."""
        no_coefficients = self.mean.new_zeros(self.num_phases, self.wrench_dim, 0)
        return linear_gaussian_log_prior(no_coefficients, self.covariance, self.mean.new_zeros(0), self.prior_scale).sum()

    def num_free_parameters(self) -> int:
        """A mean and a symmetric covariance per phase."""
        return free_parameter_count(self.parameter_declarations())

    # -- the component protocol (phasemodels.components) ---------------------------------------

    def parameter_declarations(self) -> tuple[Parameter, ...]:
        """mu_k, Lambda_k's Cholesky factor (its eigenvalues floored by ``min_std``) and the covariance floor."""
        k, w = self.num_phases, self.wrench_dim
        return (
            Parameter("mean", (k, w), constraints.real, "mu_k, in contact coordinates"),
            Parameter("scale_tril", (k, w, w), cholesky_constraint(self.min_std), "the Cholesky factor of Lambda_k"),
            Parameter("prior_scale", (w, w), constraints.positive_semidefinite, "inverse-Wishart scale of Lambda_k", False),
        )

    def snapshot(self) -> Snapshot:
        """The declared buffers; ``whitening`` L_k^-1, ``whitened_mean`` L_k^-1 mu_k, the normaliser
        ``constant`` and the contact coordinates' scales."""
        eye = torch.eye(self.wrench_dim, dtype=self.mean.dtype, device=self.mean.device)
        whitening = torch.linalg.solve_triangular(self.scale_tril, eye.expand_as(self.scale_tril), upper=False)
        log_det = self.scale_tril.diagonal(dim1=-2, dim2=-1).log().sum(-1)
        normaliser = self.whitened_log_density(self.mean.new_zeros(()))  # the standard density at the centre
        return {
            **declared_arrays(self),
            "whitening": to_numpy(whitening),
            "whitened_mean": to_numpy((whitening @ self.mean[..., None])[..., 0]),
            "constant": to_numpy(normaliser - log_det),
            "force_scale": self.force_scale,
            "torque_scale": self.torque_scale,
        }

    @classmethod
    def numpy_log_density(cls, snapshot: Snapshot, step: OnlineStep) -> np.ndarray:
        """``(K,)`` :meth:`log_likelihood` of one online step's wrench (numpy, from :meth:`snapshot`)."""
        coordinates, log_jacobian = numpy_contact_coordinates(step.wrench, snapshot["force_scale"], snapshot["torque_scale"])
        whitened = snapshot["whitening"] @ coordinates - snapshot["whitened_mean"]
        return cls.numpy_exponent(snapshot, (whitened * whitened).sum(-1)) + (snapshot["constant"] + log_jacobian)

    @staticmethod
    def numpy_exponent(snapshot: Snapshot, squares: np.ndarray) -> np.ndarray:
        """The Gaussian's log density at squared whitened distances ``squares``, less its normaliser."""
        return -0.5 * squares

    def pyro_sites(self) -> SiteMap:
        """``wrench_mean`` (mu_k centred and in wrench stds) and ``wrench_noise_*`` (Lambda_k in
        wrench stds). They express no eigenvalue floor: with ``min_std`` the Pyro model refuses
        the term."""
        k, w, like = self.num_phases, self.wrench_dim, self.mean
        sites = (normal_site("wrench_mean", (k, w), lambda: OFFSET_PRIOR_SCALE, like), *covariance_sites("wrench_noise", (k,), w, like))
        return SiteMap(sites, {"mean": constraints.real, "scale_tril": constraints.lower_cholesky}, _wrench_sites, _wrench_from_sites)


class StudentTWrenchObservation(WrenchObservation):
    """The wrench term with a multivariate Student t of ``dof`` degrees of freedom in place of the Gaussian.

    EM treats the t as a Gaussian scale mixture: the E-step's weight of a step in its
    class is ``E[u] = (nu + w) / (nu + delta^2)``, small for a step far out (a contact's
    impact sample), so that such a step neither widens its phase nor moves its mean.
    """

    def __init__(
        self,
        num_phases: int,
        wrench_dim: int,
        covariance_floor: float,
        dtype: torch.dtype,
        dof: float,
        force_scale: float = 1.0,
        torque_scale: float = 0.1,
        min_std: float = 0.0,
    ):
        super().__init__(num_phases, wrench_dim, covariance_floor, dtype, force_scale, torque_scale, min_std)
        self.dof = check_dof(dof)
        if self.dof is None:
            raise ValueError("a Student t needs its degrees of freedom")

    def whitened_log_density(self, squares: Tensor) -> Tensor:
        """The standard multivariate t's log density at squared distance ``squares``."""
        nu, w = self.dof, self.wrench_dim
        constant = math.lgamma(0.5 * (nu + w)) - math.lgamma(0.5 * nu) - 0.5 * w * math.log(nu * math.pi)
        return constant - 0.5 * (nu + w) * torch.log1p(squares / nu)

    def scale_weights(self, coordinates: Tensor) -> Tensor:
        """``(n, K)`` E[u | c, class k] under the current parameters (ones for the first M-step of a fit)."""
        if self.starting:
            return coordinates.new_ones(coordinates.shape[0], self.num_phases)
        return (self.dof + self.wrench_dim) / (self.dof + self.squared_distances(coordinates))

    def snapshot(self) -> Snapshot:
        """:meth:`WrenchObservation.snapshot` with the degrees of freedom ``dof`` and the exponent's ``power`` (nu + w) / 2."""
        return {**super().snapshot(), "dof": self.dof, "power": 0.5 * (self.dof + self.wrench_dim)}

    @staticmethod
    def numpy_exponent(snapshot: Snapshot, squares: np.ndarray) -> np.ndarray:
        """The standard t's log density at squared whitened distances ``squares``, less its normaliser."""
        return -snapshot["power"] * np.log1p(squares / snapshot["dof"])


def _wrench_sites(parameters: dict[str, Tensor], scales: SiteScales) -> dict[str, Tensor]:
    """The values of :meth:`WrenchObservation.pyro_sites` for mu_k and Lambda_k's factor."""
    return {
        "wrench_mean": (parameters["mean"] - scales.wrench_mean) / scales.wrench_scale,
        **covariance_site_values("wrench_noise", parameters["scale_tril"], scales.wrench_scale),
    }


def _wrench_from_sites(sites: dict[str, Tensor], scales: SiteScales) -> dict[str, Tensor]:
    """mu_k and Lambda_k's factor from the values of :meth:`WrenchObservation.pyro_sites`."""
    return {
        "mean": scales.wrench_mean + scales.wrench_scale * sites["wrench_mean"],
        "scale_tril": scale_tril_from_sites("wrench_noise", sites, scales.wrench_scale),
    }
