"""Small fitted models, and the model's definition written out by hand, for checking the library's numbers."""

from __future__ import annotations

import warnings
from typing import Any, Sequence

import numpy as np
import torch
from scipy.stats import multivariate_normal, multivariate_t

import inference
import phasemodels as pm
from phasemodels.synthetic import reference_model, sample_demonstrations


def fitted_model(options: dict[str, Any], num_phases: int = 3, seed: int = 0) -> tuple[pm.InputDrivenARHMM, list]:
    """A model with ``options`` after a few EM iterations on two 200-sample demonstrations of the reference model.

    The iterations only give the test parameters away from the initialisation; whether
    they converged does not matter, so the convergence warning is not raised.
    """
    demos = sample_demonstrations(reference_model(num_phases), 2, 200, seed=seed)
    model = pm.InputDrivenARHMM(num_phases, **options, preset="paper")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", inference.ConvergenceWarning)
        inference.fit_em(model, demos, restarts=1, seed=seed, max_iter=5, tol=1.0)
    return model, demos


def reference_log_joint(model: pm.InputDrivenARHMM, demo: pm.Demonstration, path: Sequence[int]) -> float:
    """log p(path, data) from the model's definition, written with numpy and scipy only."""
    state, wrench, goal = demo.state, demo.wrench, demo.state[-1]
    dyn, trans = model.dynamics, model.transitions
    allowed = trans.allowed.numpy()
    total = 0.0
    for t, phase in enumerate(path):
        sign = 1.0
        if model.mirror is not None:
            sign = 1.0 if goal[0] - state[t, 0] >= 0 else -1.0
        flip = np.array([sign, 1.0, 1.0])
        s_now = goal + flip * (state[t] - goal)
        s_next = goal + flip * (state[t + 1] - goal)
        w = flip * wrench[t]
        phi = np.append(w, 1.0)
        if t == 0:
            logits = trans.initial_weights.numpy() @ phi
            total += logits[phase] - np.logaddexp.reduce(logits)
        else:
            logits = np.where(allowed[path[t - 1]], trans.transition_weights.numpy()[path[t - 1]] @ phi, -np.inf)
            total += logits[phase] - np.logaddexp.reduce(logits)
        mean = dyn.transition_matrix[phase].numpy() @ s_now + dyn.input_matrix[phase].numpy() @ np.append(w, 1.0)
        for j in range(1, dyn.order):  # the increment j steps back, zero before the first sample
            earlier = state[t - j + 1] - state[t - j] if t >= j else np.zeros(3)
            mean = mean + dyn.lag_matrix[phase, :, 3 * (j - 1) : 3 * j].numpy() @ (flip * earlier)
        total += multivariate_normal(mean, dyn.covariance[phase].numpy()).logpdf(s_next)
        if model.wrench_observation:
            observation = model.emissions[1]
            c, log_jacobian = observation.contact_coordinates(torch.as_tensor(w))
            mean, covariance = observation.mean[phase].numpy(), observation.covariance[phase].numpy()
            if observation.dof is None:
                total += multivariate_normal(mean, covariance).logpdf(c.numpy())
            else:
                total += multivariate_t(mean, covariance, df=observation.dof).logpdf(c.numpy())
            total += float(log_jacobian)
    return total


def complete_data_objective(model: pm.InputDrivenARHMM, data, posterior: inference.Posterior) -> torch.Tensor:
    """Q(theta) + log prior for the model's current parameters."""
    potentials = model.potentials(data)
    mask = potentials.mask
    q = (posterior.gamma * potentials.log_likelihood.masked_fill(~mask[..., None], 0)).sum()
    initial = posterior.gamma[:, 0]  # structural zeros (-inf) carry no weight
    q = q + torch.where(initial > 0, initial * potentials.log_initial, torch.zeros_like(initial)).sum()
    log_transition = potentials.log_transition.masked_fill(~mask[:, 1:, None, None], 0)
    q = q + torch.where(posterior.xi > 0, posterior.xi * log_transition, torch.zeros_like(log_transition)).sum()
    return q + model.log_prior()
