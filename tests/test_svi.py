"""SVI over the parameters against EM, and the calibration of the mean-field posterior."""

import functools
import itertools

import pyro.distributions as dist
import pytest
import torch
from pyro.infer.autoguide import AutoDiagonalNormal, AutoNormal

import inference
from inference.svi import fit_svi, posterior_predictive_segmentation
from phasemodels import InputDrivenARHMM
from phasemodels.pyro_model import ARHMMPyroModel
from phasemodels.synthetic import reference_model, sample_demonstrations

# EM with the scan smoother: the compiled kernel leaves OpenMP threads behind that
# slow the many small tensor operations of SVI down on a busy machine.
SMOOTHER = "scan"


def pyro_factory(model):
    """``model.pyro_model`` until InputDrivenARHMM delegates to phasemodels.pyro_model itself."""
    return functools.partial(ARHMMPyroModel, model)


def em_fit(demos, num_phases=3, seed=0):
    model = InputDrivenARHMM(num_phases, preset="paper")
    fit = inference.fit_em(model, demos, restarts=1, seed=seed, method=SMOOTHER)
    return model, fit


def objective(model, demos):
    """EM's objective (log-likelihood plus EM's log prior) at the model's parameters."""
    data = model.prepare(demos)
    return float(inference.log_partition(model.potentials(data)).sum() + model.log_prior())


@pytest.fixture(scope="module")
def easy_fit():
    demos = sample_demonstrations(reference_model(3), 3, 200, seed=0)
    model, fit = em_fit(demos)
    return demos, model.state_dict(), fit


def model_at(state):
    model = InputDrivenARHMM(3, preset="paper")
    model.build(("x", "y", "z"), ("fx", "fy", "fz"))
    model.load_state_dict({key: value.clone() for key, value in state.items()})
    return model


@pytest.mark.parametrize("priors", ["em", None], ids=["em-prior", "default-prior"])
def test_map_started_at_em_stays_there(easy_fit, priors):
    demos, state, fit = easy_fit
    model = model_at(state)
    result = fit_svi(model, demos, guide="map", steps=150, lr=1e-3, priors=priors, pyro_model=pyro_factory(model))
    # With EM's own prior the objective is EM's, and EM converged (1e-7 nats per step):
    # Adam's steps of at most lr = 1e-3 site units (posterior widths are ~1e-2 there)
    # cost well under 0.05 nats. The default priors differ from EM's (weak, proper), which
    # moves the MAP by a fraction of a posterior width: under 1 nat of log-likelihood.
    tolerance = 0.05 if priors == "em" else 1.0
    assert abs(result.log_likelihood - fit.log_likelihood) < tolerance
    assert len(result.elbo) == 150
    assert all(value.shape[0] == 1 for value in result.posterior_samples.values())
    assert not any(buffer.requires_grad for buffer in model.state_dict(keep_vars=True).values())


def test_map_from_kmeans_reaches_em():
    # Noise of 1 mm per step against phase velocities of 0.4 mm per step: the phases
    # overlap, k-means starts far from the optimum and EM needs tens of iterations.
    demos = sample_demonstrations(reference_model(3, noise_std=1e-3), 3, 200, seed=0)
    model, fit = em_fit(demos)
    model.initialize(model.prepare(demos), torch.Generator().manual_seed(0))  # EM's own start
    start = objective(model, demos)
    result = fit_svi(model, demos, guide="map", steps=500, lr=0.05, priors="em", pyro_model=pyro_factory(model))
    reached = objective(model, demos)
    assert fit.objective - start > 10.0  # the start is far away
    # The same objective by gradient ascent from the same start: within 0.5 nats of EM's
    # (EM stops when it gains under 1e-7 nats per step, on this data ~5 nats below where
    # SVI ends; SVI passes EM after ~220 steps).
    assert reached > fit.objective - 0.5
    assert result.elbo[-1] == pytest.approx(reached, abs=1e-6 * abs(reached))  # AutoDelta's ELBO is the log joint


def phase_mean_start(model, fit, demos):
    """EM's segmentation with A = I and no force terms: each phase at its mean velocity."""
    data = model.prepare(demos)
    gamma, increment = fit.posterior.gamma[data.mask], data.increment[data.mask]
    k, m = model.n_phases, model.dynamics.state_dim
    input_matrix = torch.zeros_like(model.dynamics.input_matrix)
    input_matrix[:, :, -1] = (gamma.T @ increment) / gamma.sum(0)[:, None]
    model.dynamics.transition_matrix = torch.eye(m, dtype=torch.float64).expand(k, m, m).clone()
    model.dynamics.input_matrix = input_matrix


@pytest.mark.slow
def test_mean_field_posterior_covers_true_offset_velocities():
    """A small simulation-based calibration check over 5 seeds.

    Within one phase the state and force barely vary, so A_k - I and the force terms
    are nearly collinear with the offset: with EM's weak ridge the offset is not
    identified and no mean-field band can cover it. The prior here says what a user
    who expects pure velocity phases would say (coefficients ~ N(0, 0.05) in site
    units, the true compliance is 0.02 there); then the offsets are identified.
    """
    truth = reference_model(2)
    true_offsets = truth.dynamics.input_matrix[:, :, -1]
    scores = []
    for seed in range(5):
        demos = sample_demonstrations(truth, 2, 200, seed=seed)
        model, fit = em_fit(demos, num_phases=2, seed=seed)
        phase_mean_start(model, fit, demos)
        shape = (2, 3, 6)
        priors = {"coefficients": dist.Normal(torch.zeros(shape, dtype=torch.float64), 0.05).to_event(3)}
        result = fit_svi(
            model, demos, guide="normal", steps=150, lr=0.01, seed=seed, priors=priors,
            num_posterior_samples=100, pyro_model=pyro_factory(model),
        )
        offsets = result.posterior_samples["emissions.0.input_matrix"][:, :, :, -1]
        mean, std = offsets.mean(0), offsets.std(0)
        order = min(itertools.permutations(range(2)), key=lambda p: float((mean[list(p)] - true_offsets).abs().sum()))
        scores.append(((mean[list(order)] - true_offsets) / std[list(order)], float(std.max())))
    # Informative bands: far narrower than the phases' speeds (4e-4 m per step). One seed
    # of five may fit a phase loosely (its band then covers trivially and is not counted).
    informative = [z for z, width in scores if width < 4e-5]
    assert len(informative) >= 4
    z = torch.cat([z.flatten() for z in informative])
    # Mean-field under-disperses, so the +-3 sd band covers less than its nominal 99.7 %;
    # 80 % is the bound (on these seeds about 90 % fall inside).
    assert (z.abs() < 3).double().mean() >= 0.8


def test_posterior_predictive_segmentation_averages_draws(easy_fit):
    demos, state, _ = easy_fit
    model = model_at(state)
    result = fit_svi(
        model, demos, guide="normal", steps=30, lr=1e-3, num_posterior_samples=8, pyro_model=pyro_factory(model)
    )
    data = model.prepare(demos)
    probabilities = posterior_predictive_segmentation(model, demos, result.posterior_samples, method=SMOOTHER)
    assert probabilities.shape == data.mask.shape + (3,)
    torch.testing.assert_close(probabilities.sum(-1)[data.mask], torch.ones(int(data.mask.sum()), dtype=torch.float64))
    # The average of identical draws is that draw's posterior.
    point = {key: value.expand((3,) + value.shape).clone() for key, value in result.params.items()}
    single = posterior_predictive_segmentation(model, demos, point, method=SMOOTHER)
    torch.testing.assert_close(single, inference.posterior(model, demos, method=SMOOTHER).gamma)
    with pytest.raises(ValueError, match="same number of draws"):
        uneven = {**point, "emissions.0.scale_tril": point["emissions.0.scale_tril"][:2]}
        posterior_predictive_segmentation(model, demos, uneven, method=SMOOTHER)


@pytest.mark.parametrize(
    "guide",
    ["lowrank", AutoDiagonalNormal, lambda pyro_model: AutoNormal(pyro_model, init_scale=1e-3)],
    ids=["lowrank", "autoguide-class", "callable"],
)
def test_other_guides_fit_and_sample(easy_fit, guide):
    demos, state, fit = easy_fit
    model = model_at(state)
    result = fit_svi(
        model, demos, guide=guide, steps=20, lr=1e-3, num_posterior_samples=4, pyro_model=pyro_factory(model)
    )
    assert result.posterior_samples["emissions.0.scale_tril"].shape == (4, 3, 3, 3)
    assert torch.isfinite(torch.tensor(result.log_likelihood))


def test_bad_arguments_raise(easy_fit):
    demos, state, _ = easy_fit
    model = model_at(state)
    factory = pyro_factory(model)
    with pytest.raises(ValueError, match="guide must be"):
        fit_svi(model, demos, guide="laplace", steps=1, pyro_model=factory)
    with pytest.raises(ValueError, match="steps"):
        fit_svi(model, demos, steps=0, pyro_model=factory)
    with pytest.raises(ValueError, match="lr"):
        fit_svi(model, demos, lr=-1.0, steps=1, pyro_model=factory)
