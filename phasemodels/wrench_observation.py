"""A phase-dependent Gaussian over the measured wrench: contact phases differ in what they feel.

    w_t | rho_t = k  ~  N(mu_k, Lambda_k)

With it the model explains ``p(s_{t+1}, w_t | ...)``: free motion (no force) and
the contact phases (force along different normals) become distinguishable even
where one linear dynamics could cover both. The wrench of step t is measured at
sample t, so this term is available online before the step happens.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from inference import linear_gaussian_log_prior, weighted_linear_regression


class WrenchObservation(nn.Module):
    """Per-phase wrench mean and covariance with a closed-form MAP M-step.

    The covariance has the inverse-Wishart floor of :mod:`inference.regression`,
    ``covariance_floor`` times the mean variance of the wrench over the data.
    """

    observed_early = True

    def __init__(self, num_phases: int, wrench_dim: int, covariance_floor: float, dtype: torch.dtype):
        super().__init__()
        self.num_phases, self.wrench_dim, self.covariance_floor = num_phases, wrench_dim, covariance_floor
        eye = torch.eye(wrench_dim, dtype=dtype)
        self.register_buffer("mean", torch.zeros(num_phases, wrench_dim, dtype=dtype))
        self.register_buffer("scale_tril", eye.expand(num_phases, wrench_dim, wrench_dim).clone())
        self.register_buffer("prior_scale", torch.zeros(wrench_dim, wrench_dim, dtype=dtype))

    @property
    def covariance(self) -> Tensor:
        """``(K, w, w)`` Lambda_k."""
        return self.scale_tril @ self.scale_tril.transpose(-1, -2)

    def set_prior(self, data) -> None:
        """Scale the covariance floor to the wrench of the valid steps of ``data``."""
        wrench = data.wrench[data.mask]
        scale = self.covariance_floor * wrench.var(0).mean().clamp_min(torch.finfo(wrench.dtype).tiny)
        self.prior_scale = scale * torch.eye(self.wrench_dim, dtype=wrench.dtype, device=wrench.device)

    def log_likelihood(self, data) -> Tensor:
        """``(N, T, K)`` log N(w_t; mu_k, Lambda_k)."""
        normal = torch.distributions.MultivariateNormal(self.mean, scale_tril=self.scale_tril, validate_args=False)
        return normal.log_prob(data.wrench[..., None, :])

    def m_step(self, data, weights: Tensor) -> None:
        """Weighted mean and (floored) covariance from phase ``weights (K, n)``."""
        wrench = data.wrench[data.mask]
        no_inputs = wrench[:, :0]
        fit = weighted_linear_regression(no_inputs, wrench, weights, no_inputs.new_zeros(0), self.prior_scale)
        self.mean = fit.intercepts
        self.scale_tril = torch.linalg.cholesky(fit.covariances)

    def log_prior(self) -> Tensor:
        """Log density of the inverse-Wishart floor (up to a constant)."""
        no_coefficients = self.mean.new_zeros(self.num_phases, self.wrench_dim, 0)
        return linear_gaussian_log_prior(no_coefficients, self.covariance, self.mean.new_zeros(0), self.prior_scale).sum()

    def num_free_parameters(self) -> int:
        """A mean and a symmetric covariance per phase."""
        w = self.wrench_dim
        return self.num_phases * (w + w * (w + 1) // 2)
