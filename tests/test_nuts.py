"""NUTS over the parameters with the phases summed out, through the Pyro model SVI fits."""

from __future__ import annotations

import copy
import warnings

import pytest
import torch

import inference
import phasemodels as pm
from phasemodels.synthetic import reference_model, sample_demonstrations

pytest.importorskip("pyro")


@pytest.fixture(scope="module")
def sampled():
    """An EM fit of the paper's 2-phase model to one 200-sample demonstration, then 20 NUTS draws from it."""
    demos = sample_demonstrations(reference_model(2), 1, 200, seed=0)
    model = pm.InputDrivenARHMM(2, preset="paper")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", inference.ConvergenceWarning)
        em = inference.fit_em(model, demos, restarts=2, seed=0)
    start = copy.deepcopy(model)
    result = inference.fit_nuts(model, demos, num_samples=20, warmup_steps=20, max_tree_depth=4, seed=0, progress=False)
    return demos, start, em, model, result


@pytest.mark.slow
def test_draws_are_the_models_parameters_and_the_model_holds_their_mean(sampled):
    demos, start, _, model, result = sampled
    assert set(result.posterior_samples) == set(result.params)
    state = model.state_dict()
    for key, draws in result.posterior_samples.items():
        assert draws.shape == (20, *state[key].shape), key
        torch.testing.assert_close(state[key], draws.mean(0), rtol=0, atol=0)
        assert draws.std(0).max() > 0, f"{key}: the chain did not move"
    exact = float(inference.log_partition(model.potentials(model.prepare(demos))).sum())
    assert result.log_likelihood == exact
    assert result.r_hat and set(result.r_hat) == set(result.effective_sample_size)


@pytest.mark.slow
def test_every_draw_lies_in_the_posterior_bulk_around_the_em_optimum(sampled):
    """Near its mode a regular posterior's log-likelihood deficit is chi-square(p) / 2: p is about 66
    here (two phases' dynamics, covariances and transition weights), whose 0.9999 quantile is 113,
    so no draw falls more than 57 nats below the EM optimum; and a chain that only sat at the mode
    would have a mean deficit near 0, far below the expected 33."""
    demos, start, em, _, result = sampled
    replica, data = copy.deepcopy(start), start.prepare(demos)
    state = replica.state_dict()
    deficits = []
    for draw in range(20):
        state.update({key: value[draw] for key, value in result.posterior_samples.items()})
        replica.load_state_dict(state)
        deficits.append(em.log_likelihood - float(inference.log_partition(replica.potentials(data)).sum()))
    deficits = torch.tensor(deficits)
    # EM maximises likelihood plus a weak prior: a draw may sit a little above its log-likelihood.
    assert deficits.min() > -5 and deficits.max() < 57, deficits
    assert deficits.mean() > 5, deficits


def test_options_the_pyro_model_cannot_honour_are_refused_before_sampling():
    demos = sample_demonstrations(reference_model(2), 1, 30, seed=0)
    with pytest.raises(NotImplementedError, match="sticking=True.*not supported"):
        inference.fit_nuts(pm.InputDrivenARHMM(2), demos, num_samples=1, warmup_steps=0)
