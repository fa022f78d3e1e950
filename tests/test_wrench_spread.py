"""The wrench observation's smallest spread (``wrench_min_std``): exact M-step, exact posteriors; both wrench options recorded."""

import numpy as np
import pytest
import torch

import inference
import phasemodels as pm
from helpers.enumeration import enumerate_paths
from helpers.models import fitted_model, reference_log_joint
from phasemodels.modelfile import load_model, save_model

# Binds for some phases and directions of the synthetic reference model's wrench (its
# contact-coordinate variances range over about 0.01 .. 0.5), not for all.
MIN_STD = 0.3
OPTIONS = dict(wrench_observation=True, wrench_min_std=MIN_STD)


def wrench_objective(observation, data, posterior):
    """The wrench term's part of the expected complete-data objective, prior included."""
    return float((observation.log_likelihood(data) * posterior.gamma)[data.mask].sum() + observation.log_prior())


def test_m_step_is_the_optimum_over_covariances_with_the_spread():
    model, demos = fitted_model(OPTIONS)
    observation = model.emissions[1]
    data = model.prepare(demos)
    posterior = inference.forward_backward(model.potentials(data))
    model.m_step(data, posterior)
    values = torch.linalg.eigvalsh(observation.covariance)
    assert (values >= MIN_STD**2 * (1 - 1e-12)).all()
    # The constraint is active somewhere (else this would only test the unconstrained M-step).
    assert (values < MIN_STD**2 * (1 + 1e-9)).any()
    best = wrench_objective(observation, data, posterior)
    mean, covariance = observation.mean.clone(), observation.covariance.clone()
    generator = torch.Generator().manual_seed(1)
    for trial in range(20):
        noise = torch.randn(covariance.shape, generator=generator, dtype=torch.float64)
        candidate = covariance + 1e-3 * (noise + noise.transpose(-1, -2))
        # Back onto the feasible set: eigenvalues at least MIN_STD^2.
        values, vectors = torch.linalg.eigh(candidate)
        candidate = (vectors * values.clamp_min(MIN_STD**2)[..., None, :]) @ vectors.transpose(-1, -2)
        shift = 1e-3 * torch.randn(mean.shape, generator=generator, dtype=torch.float64)
        observation.mean = mean + (shift if trial % 2 else 0.0)
        observation.scale_tril = torch.linalg.cholesky(0.5 * (candidate + candidate.transpose(-1, -2)))
        assert wrench_objective(observation, data, posterior) < best
    observation.mean, observation.scale_tril = mean, torch.linalg.cholesky(covariance)


def test_posteriors_match_enumeration_with_the_spread():
    model, demos = fitted_model(dict(OPTIONS, ordered=True, mirror="x"), num_phases=2)
    demo = pm.Demonstration(demos[0].time[:7], demos[0].state[:7], demos[0].wrench[:7], name="short")
    posterior = inference.posterior(model, demo)
    enumeration = enumerate_paths(lambda path: reference_log_joint(model, demo, path), 2, demo.num_samples - 1)
    log_z, gamma = enumeration.log_z, enumeration.gamma(2)
    # Float64 densities of order 10-100 nats: round-off far below 1e-8.
    assert abs(float(posterior.log_likelihood) - log_z) < 1e-8 * abs(log_z)
    np.testing.assert_allclose(posterior.gamma.numpy(), gamma, atol=1e-9)


@pytest.mark.parametrize("name, value", [("wrench_min_std", MIN_STD), ("wrench_dof", 4.0)])
def test_the_wrench_options_are_recorded_in_the_model_file(tmp_path, name, value):
    model, demos = fitted_model({"wrench_observation": True, name: value})
    loaded, header = load_model(save_model(model, tmp_path / "option.safetensors"))
    assert header.options[name] == value and getattr(loaded, name) == value
    assert torch.equal(inference.posterior(model, demos).gamma, inference.posterior(loaded, demos).gamma)


