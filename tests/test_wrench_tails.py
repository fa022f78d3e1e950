"""The Student-t wrench observation (``wrench_dof``): exact EM step, monotone EM, robust to impacts, its flag.

The model file records it (``test_wrench_spread``); the exact posteriors with it are
checked against enumeration in ``test_components``.
"""

import subprocess
import sys

import numpy as np
import pytest
import torch

import inference
import phasemodels as pm
from helpers.models import fitted_model
from phasemodels.demonstration import Demonstration
from phasemodels.synthetic import reference_model, sample_demonstrations
from phasemodels.wrench_observation import StudentTWrenchObservation

DOF = 4.0
OPTIONS = dict(wrench_observation=True, wrench_dof=DOF)


def scale_mixture_objective(observation, coordinates, gamma, scale_weights):
    """The wrench term's expected complete-data objective with the t's scales u as latent
    variables (their E-step weights given), prior included, up to constants."""
    residual = (coordinates[:, None, :] - observation.mean).transpose(0, 1)[..., None]
    whitened = torch.linalg.solve_triangular(observation.scale_tril[:, None], residual, upper=False)[..., 0]
    log_det = 2 * observation.scale_tril.diagonal(dim1=-2, dim2=-1).log().sum(-1)
    per_step = -0.5 * log_det - 0.5 * scale_weights * whitened.square().sum(-1).T
    return (gamma * per_step).sum() + observation.log_prior()


def marginal_objective(observation, data, gamma):
    """The wrench term's part of the EM objective over phases: sum gamma log t + prior."""
    return float((observation.log_likelihood(data) * gamma)[data.mask].sum() + observation.log_prior())


def test_m_step_is_the_optimum_of_the_scale_mixture_objective_and_raises_the_marginal_one():
    model, demos = fitted_model(OPTIONS)
    observation = model.emissions[1]
    data = model.prepare(demos)
    gamma = inference.forward_backward(model.potentials(data)).gamma
    coordinates, _ = observation.contact_coordinates(data.wrench[data.mask])
    weights = observation.scale_weights(coordinates)  # the E-step, from the parameters before the update
    assert weights.min() < 0.5 < weights.max()  # the tails are used (else this tests a Gaussian)
    before = marginal_objective(observation, data, gamma)
    observation.m_step(data, gamma)
    # EM's guarantee: the step that maximises the augmented objective raises the marginal one.
    assert marginal_objective(observation, data, gamma) > before
    # Autograd's gradient of the augmented objective vanishes at the closed-form step ...
    mean = observation.mean.clone().requires_grad_()
    scale_tril = observation.scale_tril.clone().requires_grad_()
    probe = StudentTWrenchObservation(observation.num_phases, observation.wrench_dim, 0.0, torch.float64, DOF)
    probe.prior_scale = observation.prior_scale
    probe.mean, probe.scale_tril = mean, scale_tril
    objective = scale_mixture_objective(probe, coordinates, gamma[data.mask], weights)
    grad_mean, grad_tril = torch.autograd.grad(objective, [mean, scale_tril])
    best = float(objective.detach())
    # The objective is a sum of ~400 terms of order 1-10: round-off below 1e-8 of it.
    assert float(grad_mean.abs().max()) < 1e-8 * abs(best)
    assert float(grad_tril.tril().abs().max()) < 1e-8 * abs(best)
    # ... and it is the maximum: every nearby parameter scores lower.
    generator = torch.Generator().manual_seed(2)
    with torch.no_grad():
        for _ in range(20):
            probe.mean = mean + 1e-3 * torch.randn(mean.shape, generator=generator, dtype=torch.float64)
            probe.scale_tril = scale_tril + 1e-3 * torch.randn(scale_tril.shape, generator=generator, dtype=torch.float64).tril()
            assert float(scale_mixture_objective(probe, coordinates, gamma[data.mask], weights)) < best


def test_em_never_decreases_the_objective_with_the_t():
    demos = sample_demonstrations(reference_model(3), 2, 300, seed=4)
    result = inference.fit_em(pm.InputDrivenARHMM(3, **OPTIONS, ordered=True, preset="paper"), demos, restarts=1, seed=1, tol=1e-9)
    history = np.array(result.history)
    # Round-off of float64 sums over 600 steps of log densities of order 10: ~1e-9 relative.
    assert np.all(np.diff(history) >= -1e-9 * np.abs(history[1:]))


def test_an_impact_sample_leaves_the_t_phase_as_it_was():
    # One contact: 200 samples of a 10.9 N push with 0.3 N noise, and a copy whose first
    # sample is an impact of 27 N. In contact coordinates the impact lies delta ~ 34 noise
    # stds away (0.86 radially, against a radial std of 0.3 / (1 + 10.9) ~ 0.025).
    generator = np.random.default_rng(0)
    wrench = np.array([-7.5, 0.0, 8.0]) + 0.3 * generator.standard_normal((200, 3))
    impact = wrench.copy()
    impact[0] = [-26.0, 1.0, 8.0]
    state = np.cumsum(1e-4 * generator.standard_normal((200, 3)), 0)
    fits = {}
    for dof in (None, DOF):
        for name, values in (("clean", wrench), ("impact", impact)):
            model = pm.InputDrivenARHMM(1, wrench_observation=True, wrench_dof=dof, preset="paper")
            demo = Demonstration(np.arange(200) * 0.01, state, values, name=name)
            inference.fit_em(model, [demo], restarts=1, seed=0, tol=1e-10, max_iter=200)
            fits[dof, name] = model.emissions[1], model.prepare([demo])

    def mean_shift(dof):
        """How far the impact moves the mean, in noise stds of the clean fit."""
        clean, impacted = fits[dof, "clean"][0], fits[dof, "impact"][0]
        shift = torch.linalg.solve_triangular(clean.scale_tril[0], (impacted.mean - clean.mean)[0, :, None], upper=False)
        return float(shift.norm())

    observation, data = fits[DOF, "impact"]
    coordinates, _ = observation.contact_coordinates(data.wrench[data.mask])
    # Its E-step weight (nu + 3) / (nu + delta^2) ~ 7 / 1160 ~ 0.006.
    assert float(observation.scale_weights(coordinates)[0, 0]) < 0.01
    # So it moves the t's mean by about u delta / n ~ 0.001 std, the Gaussian's by delta / n ~ 0.17.
    assert mean_shift(DOF) < 0.01 and mean_shift(None) > 0.1
    # And the Gaussian's spread grows by about 1 + delta^2 / n ~ 7 times.
    gaussian = [float(torch.linalg.det(fits[None, name][0].covariance[0])) for name in ("clean", "impact")]
    assert gaussian[1] > 3 * gaussian[0]


def test_bad_degrees_of_freedom_are_refused():
    for bad in (0, -1.0, float("inf"), True, "4"):
        with pytest.raises(ValueError, match="wrench_dof"):
            pm.InputDrivenARHMM(2, wrench_observation=True, wrench_dof=bad, preset="paper")
    with pytest.raises(ValueError, match="wrench_observation"):
        pm.InputDrivenARHMM(2, wrench_dof=DOF, preset="paper")


def test_exact_inference_with_every_option_imports_no_pyro():
    """Fitting, smoothing, Viterbi and both filters of a model with every option on never import Pyro."""
    code = """
import sys
import inference, phasemodels as pm
from phasemodels.synthetic import reference_model, sample_demonstrations
from robot.fast_filter import FastPhaseFilter
truth = reference_model(2)
demos = sample_demonstrations(truth, 2, 60, seed=0)
model = pm.InputDrivenARHMM(2, wrench_observation=True, wrench_min_std=0.2, wrench_dof=4.0, mirror="x",
                            ordered=True, sticking=True, dynamics_order=2, ridge=1.0)
inference.fit_em(model, demos, restarts=1, seed=0, max_iter=3)
inference.posterior(model, demos[0]); inference.viterbi(model, demos[0]); inference.filtered(model, demos[0])
online, fast = inference.PhaseFilter(model), FastPhaseFilter(model)
for state, wrench in zip(demos[0].state[:5], demos[0].wrench[:5]):
    online.update(state, wrench); fast.update(state, wrench)
sys.exit(3 if "pyro" in sys.modules else 0)
"""
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr or "pyro was imported"
