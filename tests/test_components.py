"""The identifiability components: exact densities, exact posteriors, optimal M-steps."""

import math

import numpy as np
import pytest
import torch

import inference
import phasemodels as pm
from helpers.enumeration import enumerate_paths
from helpers.models import complete_data_objective, fitted_model, reference_log_joint
from phasemodels.wrench_observation import WrenchObservation

CONFIGS = {
    "paper": {},
    "wrench": dict(wrench_observation=True),
    "ordered": dict(ordered=True),
    "mirror": dict(mirror="x"),
    "all": dict(wrench_observation=True, ordered=True, mirror="x"),
    "order2": dict(dynamics_order=2),
    "order3+mirror": dict(dynamics_order=3, mirror="x", wrench_observation=True),
    "wrench-t+ordered": dict(wrench_observation=True, wrench_dof=4.0, ordered=True),
}


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_posteriors_match_enumeration_of_the_model_definition(name):
    model, demos = fitted_model(CONFIGS[name], num_phases=2)
    # Samples alternate sides of the goal (the last sample) in x, so a mirror flips some steps and not others.
    state = demos[0].state[:7].copy()
    state[:-1, 0] = state[-1, 0] + 2e-3 * (-1.0) ** np.arange(6)
    demo = pm.Demonstration(demos[0].time[:7], state, demos[0].wrench[:7], name="short")
    posterior = inference.posterior(model, demo)
    enumeration = enumerate_paths(lambda path: reference_log_joint(model, demo, path), 2, demo.num_samples - 1)
    log_z, gamma = enumeration.log_z, enumeration.gamma(2)
    # Float64 densities of order 10-100 nats: round-off far below 1e-8.
    assert abs(float(posterior.log_likelihood) - log_z) < 1e-8 * abs(log_z)
    np.testing.assert_allclose(posterior.gamma.numpy(), gamma, atol=1e-9)


def test_contact_coordinates_log_jacobian_is_exact():
    observation = WrenchObservation(1, 6, 0.0, torch.float64)
    generator = torch.Generator().manual_seed(0)
    for trial in range(5):
        wrench = torch.randn(6, generator=generator, dtype=torch.float64) * torch.tensor([5.0, 5, 5, 0.3, 0.3, 0.3], dtype=torch.float64)
        jacobian = torch.autograd.functional.jacobian(lambda w: observation.contact_coordinates(w)[0], wrench)
        _, log_jacobian = observation.contact_coordinates(wrench)
        assert abs(float(torch.linalg.slogdet(jacobian)[1]) - float(log_jacobian)) < 1e-10


@pytest.mark.parametrize("name", ["wrench", "ordered", "all", "order3+mirror"])
def test_m_step_maximises_the_expected_objective_with_components(name):
    model, demos = fitted_model(CONFIGS[name])
    data = model.prepare(demos)
    posterior = inference.forward_backward(model.potentials(data))
    model.m_step(data, posterior)
    best = complete_data_objective(model, data, posterior)
    state = {key: value.clone() for key, value in model.state_dict().items()}
    generator = torch.Generator().manual_seed(1)
    names = [key for key in state if key.endswith(("mean", "scale_tril", "lag_matrix", "input_matrix", "transition_weights"))]
    assert ("emissions.0.lag_matrix" in names) == (model.dynamics_order > 1)
    for key in names:
        for trial in range(4):
            perturbed = dict(state)
            noise = torch.randn(state[key].shape, generator=generator, dtype=torch.float64)
            if key.endswith("scale_tril"):
                noise = torch.tril(noise)
            if key.endswith("transition_weights"):
                free = model.transitions.allowed & ~torch.eye(3, dtype=torch.bool)
                noise = noise * free[..., None]
            perturbed[key] = state[key] + 1e-4 * noise * (state[key].abs().amax() + 1e-3)
            model.load_state_dict(perturbed)
            assert complete_data_objective(model, data, posterior) < best, key
    model.load_state_dict(state)


def test_ordered_model_never_moves_backwards():
    model, demos = fitted_model(CONFIGS["ordered"])
    paths = inference.viterbi(model, demos)
    for n, demo in enumerate(demos):
        assert (np.diff(paths[n, : demo.num_samples - 1].numpy()) >= 0).all()
    assert math.isinf(float(model.transitions.log_transition(torch.zeros(1, 1, 4, dtype=torch.float64))[0, 0, 2, 0]))


def test_parameter_count_follows_the_components():
    model, _ = fitted_model(CONFIGS["all"])
    k, m, w, d = 3, 3, 3, 4
    dynamics = k * (m * m + m * (w + 1) + m * (m + 1) // 2)
    wrench = k * (w + w * (w + 1) // 2)
    allowed_moves = 3  # 0->1, 0->2, 1->2 (forward only; staying is each row's reference)
    transitions = (k - 1) * d + allowed_moves * d
    assert model.num_free_parameters() == dynamics + wrench + transitions
