"""Each closed-form or Newton M-step is the optimum of its expected complete-data objective."""

import pytest
import torch

import inference
import phasemodels as pm
from helpers.models import complete_data_objective
from inference import dispatch, fit_softmax_regression, linear_gaussian_log_prior, softmax_objective, weighted_linear_regression
from phasemodels.synthetic import reference_model, sample_demonstrations


def regression_objective(inputs, targets, weights, coefficients, intercepts, scale_tril, precision, scale):
    covariances = scale_tril @ scale_tril.transpose(-1, -2)
    mean = torch.einsum("kmp,np->knm", coefficients, inputs) + intercepts[:, None, :]
    normal = torch.distributions.MultivariateNormal(mean, scale_tril=scale_tril[:, None])
    fit = (weights * normal.log_prob(targets[None])).sum()
    return fit + linear_gaussian_log_prior(coefficients, covariances, precision, scale).sum()


def test_weighted_regression_is_the_map():
    generator = torch.Generator().manual_seed(0)
    n, p, m, k = 400, 4, 3, 2
    inputs = torch.randn(n, p, generator=generator) * torch.tensor([1.0, 10.0, 0.1, 3.0]) + 5.0
    targets = inputs @ torch.randn(p, m, generator=generator) + 0.3 * torch.randn(n, m, generator=generator)
    weights = torch.rand(k, n, generator=generator)
    precision = torch.full((p,), 0.5)
    scale = 0.1 * torch.eye(m)
    fit = weighted_linear_regression(inputs, targets, weights, precision, scale)
    params = [
        fit.coefficients.clone().requires_grad_(),
        fit.intercepts.clone().requires_grad_(),
        torch.linalg.cholesky(fit.covariances).requires_grad_(),
    ]
    value = regression_objective(inputs, targets, weights, *params, precision, scale)
    gradients = list(torch.autograd.grad(value, params))
    gradients[2] = torch.tril(gradients[2])  # only the lower triangle parametrises the covariance
    for gradient in gradients:
        # The objective is a sum of 400 terms of order 1; round-off in the gradient is ~1e-10.
        assert gradient.abs().max() < 1e-7
    # No random perturbation improves it (it is the unique maximum of a concave-in-(C, c) problem).
    with torch.no_grad():
        for trial in range(20):
            perturbed = [x + 1e-3 * torch.randn(x.shape, generator=generator) for x in params]
            perturbed[2] = torch.tril(perturbed[2])
            assert regression_objective(inputs, targets, weights, *perturbed, precision, scale) < value


def test_softmax_newton_is_the_optimum():
    generator = torch.Generator().manual_seed(1)
    n, d, k, rows = 300, 3, 3, 2
    features = torch.cat([3 * torch.randn(n, d - 1, generator=generator), torch.ones(n, 1)], -1)
    counts = torch.rand(rows, n, k, generator=generator) ** 4  # uneven soft counts
    reference = torch.tensor([0, 2])
    precision = torch.full((d,), 0.1)
    fit = fit_softmax_regression(features, counts, torch.zeros(rows, k, d), reference, precision)
    assert fit.converged
    weights = fit.weights.clone().requires_grad_()
    value = softmax_objective(weights, features, counts, precision).sum()
    (gradient,) = torch.autograd.grad(value, [weights])
    free = torch.ones(rows, k, dtype=torch.bool)
    free[torch.arange(rows), reference] = False
    # Newton's decrement tolerance 1e-10 relative leaves gradients far below 1e-6.
    assert gradient[free].abs().max() < 1e-6
    assert (fit.weights[~free] == 0).all()
    with torch.no_grad():
        for trial in range(20):
            step = 1e-3 * torch.randn(weights.shape, generator=generator) * free[..., None]
            assert softmax_objective(fit.weights + step, features, counts, precision).sum() < value


def test_softmax_newton_stays_finite_on_separable_data():
    # Free space (zero force) and contact (large force) are perfectly separable.
    features = torch.cat([torch.cat([torch.zeros(50, 1), 10 * torch.ones(50, 1)]), torch.ones(100, 1)], -1)
    counts = torch.zeros(1, 100, 2)
    counts[0, :50, 0] = 1.0
    counts[0, 50:, 1] = 1.0
    fit = fit_softmax_regression(features, counts, torch.zeros(1, 2, 2), torch.tensor([0]), torch.full((2,), 1e-2))
    assert fit.converged and torch.isfinite(fit.weights).all()


def test_model_m_step_maximises_the_expected_complete_data_objective():
    truth = reference_model(3)
    demos = sample_demonstrations(truth, 2, 300, seed=3)
    model = pm.InputDrivenARHMM(3, preset="paper")
    data = model.prepare(demos)
    model.initialize(data, torch.Generator().manual_seed(0))
    posterior = inference.forward_backward(model.potentials(data))
    model.m_step(data, posterior)
    best = complete_data_objective(model, data, posterior)
    generator = torch.Generator().manual_seed(4)
    names = ["emissions.0.transition_matrix", "emissions.0.input_matrix", "emissions.0.scale_tril",
             "transitions.initial_weights", "transitions.transition_weights"]
    state = {name: value.clone() for name, value in model.state_dict().items()}
    for name in names:
        for trial in range(5):
            perturbed = dict(state)
            noise = torch.randn(state[name].shape, generator=generator)
            if name == "emissions.0.scale_tril":
                noise = torch.tril(noise) * state[name].abs().amax()
            elif name == "transitions.transition_weights":
                noise = noise * (1 - torch.eye(3))[..., None]
            elif name == "transitions.initial_weights":
                noise[0] = 0
            perturbed[name] = state[name] + 1e-4 * noise * (state[name].abs().amax() + 1e-3)
            model.load_state_dict(perturbed)
            assert complete_data_objective(model, data, posterior) < best, name
    model.load_state_dict(state)


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "torch"])
def test_potentials_after_an_m_step_are_those_of_the_new_parameters(compiled, monkeypatch):
    # The M-step leaves its last Newton pass's log transitions for the next E-step;
    # whatever changes the weights afterwards must make the E-step compute them again.
    monkeypatch.setattr(dispatch, "MIN_SAMPLES", 1 if compiled else 10**9)
    demos = sample_demonstrations(reference_model(3), 2, 300, seed=3)
    model = pm.InputDrivenARHMM(3, preset="paper")
    data = model.prepare(demos)
    model.initialize(data, torch.Generator().manual_seed(0))
    before = {name: value.clone() for name, value in model.state_dict().items()}
    model.m_step(data, inference.forward_backward(model.potentials(data)))

    def check_fresh():
        # A new batch has nothing stored; the log-softmax is exact in float64 either way.
        fresh = model.potentials(model.prepare(demos)).log_transition
        torch.testing.assert_close(model.potentials(data).log_transition, fresh, rtol=0, atol=1e-12)

    assert model.potentials(data).log_transition is model.potentials(data).log_transition  # stored, and reused
    check_fresh()
    model.load_state_dict(before)
    check_fresh()
    with torch.no_grad():
        model.transitions.transition_weights.mul_(0.5)
    check_fresh()
    model.transitions.transition_weights = 2 * model.transitions.transition_weights
    check_fresh()
    # Weights that autograd records (switched on in place, which keeps their version) get a graph.
    model.potentials(data)
    model.transitions.transition_weights.requires_grad_()
    assert model.potentials(data).log_transition.requires_grad
