"""Diagnostics: the paper's prediction-error matrix, posterior entropy, near-duplicate phases."""

import torch

import phasemodels as pm
from phasemodels.synthetic import reference_model, sample_demonstrations


def test_each_phase_predicts_its_own_steps_best_and_duplicates_are_found():
    truth = reference_model(3)
    demos = sample_demonstrations(truth, 2, 600, seed=4)
    errors = pm.prediction_error_matrix(truth, demos)
    assert errors.shape == (3, 3)
    # With the true parameters each column's smallest error is its own phase's.
    assert torch.equal(errors.argmin(0), torch.arange(3))
    assert pm.near_duplicate_phases(errors) == []
    # Give phase 2 the dynamics of phase 1: the two become indistinguishable by motion.
    twin = reference_model(3)
    twin.dynamics.input_matrix[2] = twin.dynamics.input_matrix[1]
    twin.dynamics.transition_matrix[2] = twin.dynamics.transition_matrix[1]
    pairs = pm.near_duplicate_phases(pm.prediction_error_matrix(twin, demos))
    assert [(p.first, p.second) for p in pairs] == [(1, 2)]


def test_posterior_entropy_is_bounded_by_log_k():
    truth = reference_model(3)
    demos = sample_demonstrations(truth, 2, 300, seed=5)
    entropies = pm.posterior_entropy(truth, demos)
    assert [len(e) for e in entropies] == [d.num_samples - 1 for d in demos]
    for entropy in entropies:
        assert (entropy >= -1e-12).all() and (entropy <= torch.log(torch.tensor(3.0)) + 1e-12).all()
