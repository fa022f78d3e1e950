"""Dynamics of order above 1: samples follow the definition, parameters are recovered, files and flags."""

import warnings

import numpy as np
import pytest
import torch

import inference
import phasemodels as pm
from phasemodels.modelfile import load_model, save_model
from phasemodels.synthetic import force_profile, reference_model

# Phase 0 carries 60 % of its last increment into the next step, phase 1 reverses 40 % of it.
TRUE_LAGS = (0.6, -0.4)


def second_order_truth(noise_std: float = 1e-4) -> pm.InputDrivenARHMM:
    """The two-phase synthetic reference model with a velocity term C_k = c_k I per phase."""
    first = reference_model(2, noise_std=noise_std)
    truth = pm.InputDrivenARHMM(2, "force", dynamics_order=2, preset="paper").build(("x", "y", "z"), ("fx", "fy", "fz"))
    state = first.state_dict()
    state["emissions.0.lag_matrix"] = torch.stack([c * torch.eye(3, dtype=torch.float64) for c in TRUE_LAGS])
    state["emissions.0.prior_precision"] = torch.zeros(9, dtype=torch.float64)
    truth.load_state_dict(state)
    return truth


def sampled(truth, num_demos, num_samples, seed):
    rng = np.random.default_rng(seed)
    wrenches = [force_profile(num_samples, 2, rng) for _ in range(num_demos)]
    start = rng.normal(0, 0.05, size=(num_demos, 3))
    return truth.sample(wrenches, start, generator=torch.Generator().manual_seed(seed))


def test_samples_follow_the_second_order_recursion():
    truth = second_order_truth(noise_std=1e-12)
    demo = sampled(truth, 1, 80, seed=0)[0]
    dyn = truth.dynamics
    eye = np.eye(3)
    for t in range(demo.num_samples - 1):
        k = demo.phase[t]
        previous = demo.state[t] - demo.state[t - 1] if t > 0 else np.zeros(3)  # at rest before the start
        mean = (dyn.transition_matrix[k].numpy() - eye) @ demo.state[t] + dyn.lag_matrix[k].numpy() @ previous
        mean = mean + dyn.input_matrix[k].numpy() @ np.append(demo.wrench[t], 1.0)
        # Noise of 1e-12 m per step: 1e-10 is 100 sigma away, far above float64 round-off at 0.05 m.
        np.testing.assert_allclose(demo.state[t + 1] - demo.state[t], mean, atol=1e-10, rtol=0)


def test_em_recovers_the_velocity_terms_and_never_decreases():
    truth = second_order_truth()
    demos = sampled(truth, 2, 600, seed=1)
    model = pm.InputDrivenARHMM(2, "force", dynamics_order=2, preset="paper")
    with warnings.catch_warnings():
        warnings.simplefilter("error", inference.LikelihoodDecreaseWarning)
        result = inference.fit_em(model, demos, restarts=2, seed=0)
    history = np.array(result.history)
    assert (np.diff(history) > -1e-9 * np.abs(history[1:])).all()
    labels = np.concatenate([d.phase[:-1] for d in demos])
    paths = inference.viterbi(model, demos)[result.posterior.mask].numpy()
    assert (paths == labels).mean() > 0.95 or (paths == 1 - labels).mean() > 0.95
    learned = [int(np.bincount(paths[labels == k]).argmax()) for k in range(2)]
    for k, c in enumerate(TRUE_LAGS):
        lags = model.dynamics.lag_matrix[learned[k]].numpy()
        # About 300 steps per phase: the least-squares coefficient of an AR(2) increment has a
        # standard error of sqrt((1 - c^2) / n) <= 0.058, so 0.2 is more than 3.4 standard errors.
        np.testing.assert_allclose(np.diag(lags), c, atol=0.2)
        off_diagonal = lags[~np.eye(3, dtype=bool)]
        assert np.abs(off_diagonal).max() < 0.2
    # A_k, C_k (m^2 each), B_k with offset (m (w + 1)) and Sigma_k (m (m + 1) / 2) per phase.
    assert model.dynamics.num_free_parameters() == 2 * (9 + 9 + 12 + 6)


def test_model_file_round_trip_and_refusals(tmp_path):
    truth = second_order_truth()
    demos = sampled(truth, 2, 200, seed=2)
    model = pm.InputDrivenARHMM(2, "force", dynamics_order=2, preset="paper")
    inference.fit_em(model, demos, restarts=1, seed=0, max_iter=5, tol=1.0)
    loaded, header = load_model(save_model(model, tmp_path / "order2.safetensors"))
    assert header.options["dynamics_order"] == 2 and loaded.dynamics_order == 2
    assert torch.equal(inference.posterior(model, demos).gamma, inference.posterior(loaded, demos).gamma)
    with pytest.raises(NotImplementedError, match="dynamics_order=2 not supported"):
        model.pyro_model(demos)
    for value in (0, 1.5, True):
        with pytest.raises(ValueError, match="dynamics_order"):
            pm.InputDrivenARHMM(2, dynamics_order=value, preset="paper")
