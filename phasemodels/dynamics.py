"""Linear-Gaussian autoregressive dynamics, one per phase.

    s_{t+1} | s_t, a_t, rho_t = k  ~  N(A_k s_t + B_k a_t, Sigma_k),   a_t = [w_t, 1]

With ``order`` p above 1 the step also depends on the p - 1 increments before it,

    s_{t+1} - s_t | ...  ~  N((A_k - I) s_t + sum_{j<p} C_kj (s_{t-j+1} - s_{t-j}) + B_k a_t, Sigma_k),

an AR(p) model in s: the velocity a phase carries into a step, so one phase can
follow a hand that speeds up and slows down (the bell-shaped velocity of a
minimum-jerk reach) instead of splitting it into an accelerating and a
decelerating phase. Before a demonstration's first sample the tool is taken at
rest (the missing increments are zero), offline and online alike.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor, nn
from torch.distributions import constraints

from inference import linear_gaussian_log_prior, padded_weighted_linear_regression, whitened_residual_log_density

from .components import (
    OFFSET_PRIOR_SCALE,
    OnlineStep,
    Parameter,
    SiteMap,
    SiteScales,
    Snapshot,
    covariance_site_values,
    covariance_sites,
    declared_arrays,
    free_parameter_count,
    normal_site,
    scale_tril_from_sites,
    to_numpy,
)


def linear_gaussian_log_density(
    transition_matrix: Tensor,
    input_matrix: Tensor,
    scale_tril: Tensor,
    state: Tensor,
    wrench: Tensor,
    increment: Tensor,
    lag_matrix: Tensor | None = None,
) -> Tensor:
    """``(N, T, K)`` log N(s_{t+1}; A_k s_t + C_k l_t + B_k [w_t, 1], Sigma_k) for every step and phase.

    Args:
        transition_matrix: ``(K, m, m)`` A_k.
        input_matrix: ``(K, m, w + 1)`` B_k (its last column is the offset).
        scale_tril: ``(K, m, m)`` Cholesky factors of Sigma_k.
        state: ``(N, T, m)`` s_t, or with ``lag_matrix`` ``(N, T, m + l)`` [s_t, l_t] (the
            earlier increments l_t after the state); wrench: ``(N, T, w)`` w_t;
            increment: ``(N, T, m)`` s_{t+1} - s_t.
        lag_matrix: ``(K, m, l)`` C_k.
    """
    whitening, constant = residual_whitening(transition_matrix, input_matrix, scale_tril, lag_matrix)
    return whitened_residual_log_density(state, wrench, increment, whitening, constant)


def residual_whitening(
    transition_matrix: Tensor, input_matrix: Tensor, scale_tril: Tensor, lag_matrix: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """``(K, m, q)`` G_k and ``(K,)`` c_k with log N(step | phase k) = c_k - |G_k z|^2 / 2 for the
    stacked columns ``z = [s_t, l_t, w_t, 1, s_{t+1} - s_t]`` (of size q; see
    :func:`linear_gaussian_log_density` for the arguments)."""
    num_phases, dim = transition_matrix.shape[:2]
    # The whitened residual L_k^{-1} (Delta s - (A_k - I) s - C_k l - B_k a) is linear in the
    # stacked columns. Predicting the increment, not s_{t+1}, keeps large absolute positions
    # from costing precision.
    eye = torch.eye(dim, dtype=transition_matrix.dtype, device=transition_matrix.device)
    regressor_map = eye - transition_matrix if lag_matrix is None else torch.cat([eye - transition_matrix, -lag_matrix], -1)
    residual_map = torch.cat([regressor_map, -input_matrix, eye.expand(num_phases, dim, dim)], -1)
    whitening = torch.linalg.solve_triangular(scale_tril, residual_map, upper=False)
    constant = -torch.diagonal(scale_tril, dim1=-2, dim2=-1).log().sum(-1) - 0.5 * dim * math.log(2 * math.pi)
    return whitening, constant


def increment_floor(increments: Tensor, covariance_floor: float) -> Tensor:
    """``(m, m)`` inverse-Wishart scale of an increment covariance: ``covariance_floor`` times the
    mean variance of ``increments (n, m)``, times the identity."""
    scale = covariance_floor * increments.var(0).mean().clamp_min(torch.finfo(increments.dtype).tiny)
    return scale * torch.eye(increments.shape[-1], dtype=increments.dtype, device=increments.device)


class LinearGaussianDynamics(nn.Module):
    """Per-phase AR(``order``) dynamics with their weighted closed-form MAP M-step.

    The prior (see :mod:`inference.regression`) is scaled by the data so that a fit
    in metres and one in millimetres agree: the ridge precision of each regressor
    is ``ridge`` times its variance over the training data, and the covariance
    floor is ``covariance_floor`` times the variance of the state increments.
    """

    def __init__(
        self,
        num_phases: int,
        state_dim: int,
        wrench_dim: int,
        ridge: float,
        covariance_floor: float,
        dtype: torch.dtype,
        order: int = 1,
    ):
        super().__init__()
        self.num_phases, self.state_dim, self.wrench_dim = num_phases, state_dim, wrench_dim
        self.ridge, self.covariance_floor, self.order = ridge, covariance_floor, order
        k, m, w = num_phases, state_dim, wrench_dim
        eye = torch.eye(m, dtype=dtype)
        self.register_buffer("transition_matrix", eye.expand(k, m, m).clone())
        if order > 1:  # C_k: the earlier increments' coefficients, Delta s_{t-1} first
            self.register_buffer("lag_matrix", torch.zeros(k, m, (order - 1) * m, dtype=dtype))
        self.register_buffer("input_matrix", torch.zeros(k, m, w + 1, dtype=dtype))
        self.register_buffer("scale_tril", eye.expand(k, m, m).clone())
        self.register_buffer("prior_precision", torch.zeros(order * m + w, dtype=dtype))
        self.register_buffer("prior_scale", torch.zeros(m, m, dtype=dtype))

    @property
    def covariance(self) -> Tensor:
        """``(K, m, m)`` Sigma_k."""
        return self.scale_tril @ self.scale_tril.transpose(-1, -2)

    @property
    def _lags(self) -> Tensor | None:
        """C_k, or None for first-order dynamics."""
        return self.lag_matrix if self.order > 1 else None

    observed_early = False  # s_{t+1} arrives one sample after the step's phase must be known

    def set_prior(self, data) -> None:
        """Scale the prior to the valid steps of ``data`` (a :class:`~phasemodels.model.PreparedData`)."""
        mask = data.mask
        regressors, increments = torch.cat([data.regressors[mask], data.wrench[mask]], -1), data.increment[mask]
        tiny = torch.finfo(regressors.dtype).tiny
        variance = regressors.var(0)
        # A regressor that never varies still gets a proper (if weak) prior.
        self.prior_precision = self.ridge * variance.clamp_min(torch.finfo(variance.dtype).eps * variance.max() + tiny)
        self.prior_scale = increment_floor(increments, self.covariance_floor)

    def log_likelihood(self, data) -> Tensor:
        """``(N, T, K)`` log density of every step under every phase."""
        return linear_gaussian_log_density(
            self.transition_matrix, self.input_matrix, self.scale_tril, data.regressors, data.wrench, data.increment, self._lags
        )

    def mean_increment(self, data) -> Tensor:
        """``(N, T, K, m)`` every phase's expected increment E[s_{t+1} - s_t] at every step."""
        inputs = torch.cat([data.wrench, torch.ones_like(data.wrench[..., :1])], -1)
        eye = torch.eye(self.state_dim, dtype=inputs.dtype, device=inputs.device)
        mean = torch.einsum("kij,ntj->ntki", self.transition_matrix - eye, data.state)
        mean = mean + torch.einsum("kij,ntj->ntki", self.input_matrix, inputs)
        if self.order > 1:
            mean = mean + torch.einsum("kij,ntj->ntki", self.lag_matrix, data.lags)
        return mean

    def m_step(self, data, gamma: Tensor) -> None:
        """Closed-form MAP update from the valid steps of ``data`` and phase posteriors ``gamma (N, T, K)``."""
        fit = padded_weighted_linear_regression(
            data.regressors, data.wrench, data.increment, gamma, data.mask, self.prior_precision, self.prior_scale, data.step_means
        )
        m, p = self.state_dim, self.order
        eye = torch.eye(m, dtype=gamma.dtype, device=gamma.device)
        self.transition_matrix = eye + fit.coefficients[:, :, :m]
        if p > 1:
            self.lag_matrix = fit.coefficients[:, :, m : p * m]
        self.input_matrix = torch.cat([fit.coefficients[:, :, p * m :], fit.intercepts[:, :, None]], -1)
        self.scale_tril = torch.linalg.cholesky(fit.covariances)

    def log_prior(self) -> Tensor:
        """Log prior density of the current parameters (up to a constant)."""
        eye = torch.eye(self.state_dim, dtype=self.transition_matrix.dtype, device=self.transition_matrix.device)
        lags = [self.lag_matrix] if self.order > 1 else []
        coefficients = torch.cat([self.transition_matrix - eye, *lags, self.input_matrix[:, :, :-1]], -1)
        return linear_gaussian_log_prior(coefficients, self.covariance, self.prior_precision, self.prior_scale).sum()

    def num_free_parameters(self) -> int:
        """A_k, C_k, B_k (with offset) and the symmetric Sigma_k of every phase."""
        return free_parameter_count(self.parameter_declarations())

    # -- the component protocol (phasemodels.components) ---------------------------------------

    def parameter_declarations(self) -> tuple[Parameter, ...]:
        """A_k, C_k (order above 1), B_k, Sigma_k's Cholesky factor, and the data-scaled prior."""
        k, m, w, p = self.num_phases, self.state_dim, self.wrench_dim, self.order
        real = constraints.real
        lags = (Parameter("lag_matrix", (k, m, (p - 1) * m), real, "C_k: coefficients of the earlier increments, latest first"),)
        return (
            Parameter("transition_matrix", (k, m, m), real, "A_k: the state's coefficients of s_{t+1}"),
            *(lags if p > 1 else ()),
            Parameter("input_matrix", (k, m, w + 1), real, "B_k: the wrench's coefficients, the offset last"),
            Parameter("scale_tril", (k, m, m), constraints.lower_cholesky, "the Cholesky factor of Sigma_k"),
            Parameter("prior_precision", (p * m + w,), constraints.nonnegative, "ridge precision of every regressor", False),
            Parameter("prior_scale", (m, m), constraints.positive_semidefinite, "inverse-Wishart scale of Sigma_k", False),
        )

    def snapshot(self) -> Snapshot:
        """The declared buffers, and ``whitening`` G_k and ``constant`` c_k of :func:`residual_whitening`."""
        whitening, constant = residual_whitening(self.transition_matrix, self.input_matrix, self.scale_tril, self._lags)
        return {**declared_arrays(self), "whitening": to_numpy(whitening), "constant": to_numpy(constant)}

    @staticmethod
    def numpy_log_density(snapshot: Snapshot, step: OnlineStep) -> np.ndarray:
        """``(K,)`` log density of one online step under every phase (numpy, from :meth:`snapshot`)."""
        columns = np.concatenate([step.state, step.lags, step.wrench, _ONE, step.increment])
        whitened = snapshot["whitening"] @ columns  # (K, m)
        return snapshot["constant"] - 0.5 * (whitened * whitened).sum(-1)

    def pyro_sites(self) -> SiteMap:
        """``coefficients`` [A_k - I, B_k without offset] per increment std / regressor std,
        ``offset`` (the increment at the data's mean regressor, centred, in increment stds) and
        ``noise_*`` (Sigma_k in increment stds). C_k has no site: with order above 1 the Pyro
        model refuses the dynamics."""
        k, m, w, like = self.num_phases, self.state_dim, self.wrench_dim, self.transition_matrix
        sites = (
            normal_site("coefficients", (k, m, m + w), lambda: 1.0 / math.sqrt(self.ridge), like),
            normal_site("offset", (k, m), lambda: OFFSET_PRIOR_SCALE, like),
            *covariance_sites("noise", (k,), m, like),
        )
        real = constraints.real
        determines = {"transition_matrix": real, "input_matrix": real, "scale_tril": constraints.lower_cholesky}
        return SiteMap(sites, determines, _dynamics_sites, _dynamics_from_sites)


_ONE = np.ones(1)


def _dynamics_sites(parameters: dict[str, Tensor], scales: SiteScales) -> dict[str, Tensor]:
    """The values of :meth:`LinearGaussianDynamics.pyro_sites` for A_k, B_k and Sigma_k's factor."""
    transition_matrix, input_matrix = parameters["transition_matrix"], parameters["input_matrix"]
    eye = torch.eye(transition_matrix.shape[-1], dtype=transition_matrix.dtype, device=transition_matrix.device)
    physical = torch.cat([transition_matrix - eye, input_matrix[:, :, :-1]], -1)
    centred_offset = input_matrix[:, :, -1] + physical @ scales.regressor_mean
    return {
        "coefficients": physical * scales.regressor_scale / scales.increment_scale[:, None],
        "offset": (centred_offset - scales.increment_mean) / scales.increment_scale,
        **covariance_site_values("noise", parameters["scale_tril"], scales.increment_scale),
    }


def _dynamics_from_sites(sites: dict[str, Tensor], scales: SiteScales) -> dict[str, Tensor]:
    """A_k, B_k and Sigma_k's factor from the values of :meth:`LinearGaussianDynamics.pyro_sites`."""
    coefficients = sites["coefficients"]
    m = coefficients.shape[-2]
    physical = coefficients * scales.increment_scale[:, None] / scales.regressor_scale
    centred_offset = scales.increment_mean + scales.increment_scale * sites["offset"]
    offset = centred_offset - physical @ scales.regressor_mean
    eye = torch.eye(m, dtype=coefficients.dtype, device=coefficients.device)
    return {
        "transition_matrix": eye + physical[..., :m],
        "input_matrix": torch.cat([physical[..., m:], offset[..., None]], -1),
        "scale_tril": scale_tril_from_sites("noise", sites, scales.increment_scale),
    }
