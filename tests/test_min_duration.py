"""Minimum phase duration: exact phase posteriors, paths and filters, optimal M-steps, files and flags.

Semantics under test: every run of a phase lasts at least ``min_duration`` steps,
except the last run of a demonstration, which the end of the data may cut short.
"""

import functools

import numpy as np
import pytest
import torch
from scipy.stats import multivariate_normal

import inference
import phasemodels as pm
from helpers.enumeration import enumerate_paths, enumerated_filter
from helpers.models import complete_data_objective, fitted_model
from inference import duration
from phasemodels.modelfile import load_model, save_model
from phasemodels.synthetic import reference_model, sample_demonstrations

OPTIONS = dict(wrench_observation=True, ordered=True)


def step_terms(model, demo):
    """Per-step log densities ``(T, K)``, log initial ``(K,)`` and log transition rows ``(T, K, K)``, in numpy."""
    trans, dyn, observation = model.transitions, model.dynamics, model.emissions[1]
    allowed = trans.allowed.numpy()
    num_steps, k = demo.num_samples - 1, model.n_phases
    emission = np.zeros((num_steps, k))
    rows = np.zeros((num_steps, k, k))
    for t in range(num_steps):
        s_now, s_next, w = demo.state[t], demo.state[t + 1], demo.wrench[t]
        phi = np.append(w, 1.0)
        if t == 0:
            logits = trans.initial_weights.numpy() @ phi
            initial = logits - np.logaddexp.reduce(logits)
        logits = np.where(allowed, trans.transition_weights.numpy() @ phi, -np.inf)
        rows[t] = logits - np.logaddexp.reduce(logits, axis=-1, keepdims=True)
        c, log_jacobian = observation.contact_coordinates(torch.as_tensor(w))
        for j in range(k):
            mean = dyn.transition_matrix[j].numpy() @ s_now + dyn.input_matrix[j].numpy() @ phi
            emission[t, j] = multivariate_normal(mean, dyn.covariance[j].numpy()).logpdf(s_next)
            emission[t, j] += multivariate_normal(observation.mean[j].numpy(), observation.covariance[j].numpy()).logpdf(c.numpy())
            emission[t, j] += float(log_jacobian)
    return emission, initial, rows


def reference_log_joint(terms, path, min_duration):
    """log p(phase path, data) from the definition: a phase may change only after lasting ``min_duration`` steps.

    While the current run is shorter, staying is certain and uses no transition row;
    once it is long enough, the row of ``W[i]`` gives both staying and leaving.
    """
    emission, initial, rows = terms
    total, run = initial[path[0]] + emission[0, path[0]], 1
    for t in range(1, len(path)):
        i, j = path[t - 1], path[t]
        if run < min_duration:
            if j != i:
                return -np.inf
            run += 1
        else:
            total += rows[t, i, j]
            run = run + 1 if j == i else 1
        total += emission[t, j]
    return total


@pytest.mark.parametrize("num_phases, min_duration", [(2, 2), (3, 3)])
def test_phase_posteriors_paths_and_filter_match_enumeration(num_phases, min_duration):
    model, demos = fitted_model(dict(OPTIONS, min_duration=min_duration), num_phases)
    change = int(np.flatnonzero(np.diff(demos[0].phase))[0])  # 8 samples around the first phase change
    window = slice(change - 3, change + 5)
    demo = pm.Demonstration(demos[0].time[window], demos[0].state[window], demos[0].wrench[window], name="short")
    terms = step_terms(model, demo)
    length = demo.num_samples - 1
    score = functools.partial(reference_log_joint, terms, min_duration=min_duration)
    enumeration = enumerate_paths(score, num_phases, length)
    log_z, gamma = enumeration.log_z, enumeration.gamma(num_phases)
    counts = np.zeros((length - 1, num_phases, num_phases))  # uses of the transition rows
    for path, weight in zip(enumeration.paths, enumeration.weights):
        run = 1
        for t in range(1, length):
            if run >= min_duration:
                counts[t - 1, path[t - 1], path[t]] += weight
            run = run + 1 if path[t] == path[t - 1] else 1
    posterior = inference.posterior(model, demo)
    # Float64 densities of order 10-100 nats: round-off far below 1e-8.
    assert abs(float(posterior.log_likelihood) - log_z) < 1e-8 * abs(log_z)
    np.testing.assert_allclose(posterior.gamma.numpy(), gamma, atol=1e-9)
    np.testing.assert_allclose(posterior.xi.numpy(), counts, atol=1e-9)
    assert counts[:, range(num_phases), range(num_phases)].sum() < length - 1.5  # the data does change phase
    np.testing.assert_array_equal(inference.viterbi(model, demo).numpy(), enumeration.best)
    # Filtering: the last step's marginal of the enumeration over every prefix.
    result = inference.filtered(model, demo)
    expected = enumerated_filter(score, num_phases, length, num_phases)
    for t in range(length):
        np.testing.assert_allclose(result.filtered[t].numpy(), expected[t], atol=1e-9)
    assert abs(float(result.log_likelihood) - log_z) < 1e-8 * abs(log_z)
    # The online filter gives the offline filter's numbers in phases.
    online = inference.PhaseFilter(model)
    for t in range(demo.num_samples):
        predicted = online.update(demo.state[t], demo.wrench[t])
        if t < length:
            np.testing.assert_allclose(predicted.numpy(), result.predicted[t].numpy(), atol=1e-12)
        if t > 0:
            np.testing.assert_allclose(online.filtered.numpy(), result.filtered[t - 1].numpy(), atol=1e-12)


def test_structured_smoother_equals_the_generic_one_on_the_expanded_chain():
    generator = torch.Generator().manual_seed(0)
    k, d, lengths = 3, 4, [23, 9, 1]
    allowed = torch.ones(k, k, dtype=torch.bool).triu()
    logits = torch.randn(3, 22, k, k, generator=generator, dtype=torch.float64)
    potentials = inference.HMMPotentials(
        torch.randn(3, k, generator=generator, dtype=torch.float64).log_softmax(-1),
        logits.masked_fill(~allowed, -torch.inf).log_softmax(-1),
        3 * torch.randn(3, 23, k, generator=generator, dtype=torch.float64),
        torch.arange(23)[None] < torch.tensor(lengths)[:, None],
    )
    fast = duration.forward_backward(potentials, d)
    expanded = inference.StateSpace(k, 1, d).expand(potentials)
    generic = inference.forward_backward(expanded)
    # Both exact in float64 over 23 steps: agreement to round-off.
    np.testing.assert_allclose(fast.log_likelihood.numpy(), generic.log_likelihood.numpy(), rtol=1e-12)
    np.testing.assert_allclose(fast.gamma.numpy(), duration.collapse(generic.gamma, d).numpy(), atol=1e-10)
    expanded_xi = generic.xi.unflatten(-1, (k, d)).unflatten(-3, (k, d))[:, :, :, d - 1]  # from last sub-states
    rows = expanded_xi[..., 0].clone()
    rows[..., range(k), range(k)] = expanded_xi[:, :, range(k), range(k), d - 1]
    np.testing.assert_allclose(fast.xi.numpy(), rows.numpy(), atol=1e-10)
    paths, log_joint = duration.most_likely_path(potentials, d)
    expanded_paths, expanded_joint = inference.most_likely_path(expanded)
    np.testing.assert_array_equal(paths.numpy(), torch.where(expanded_paths >= 0, expanded_paths // d, -1).numpy())
    np.testing.assert_allclose(log_joint.numpy(), expanded_joint.numpy(), rtol=1e-12)


def runs(labels):
    """Lengths of the runs of equal values in ``labels``."""
    change = np.flatnonzero(np.diff(labels)) + 1
    return np.diff(np.concatenate([[0], change, [len(labels)]]))


def test_paths_and_samples_respect_the_minimum_duration():
    d = 15
    model, demos = fitted_model(dict(OPTIONS, min_duration=d), 3)
    samples = model.sample([demo.wrench for demo in demos], demos[0].state[0], torch.Generator().manual_seed(1))
    checked = 0
    for data in (demos, samples):
        paths = inference.viterbi(model, data)
        for n, demo in enumerate(data):
            for labels in (paths[n, : demo.num_samples - 1].numpy(), demo.phase[:-1] if data is samples else None):
                if labels is None:
                    continue
                lengths = runs(labels)
                assert (lengths[:-1] >= d).all(), lengths  # the last run may be cut by the end
                checked += len(lengths) - 1
    assert checked > 0  # phase changes were found to check


def test_m_step_is_the_optimum_of_the_expected_objective():
    model, demos = fitted_model(dict(OPTIONS, min_duration=5), 3)
    data = model.prepare(demos)
    posterior = inference.posterior(model, data)
    model.m_step(data, posterior)
    best = complete_data_objective(model, data, posterior)
    state = {key: value.clone() for key, value in model.state_dict().items()}
    free = model.transitions.allowed & ~torch.eye(3, dtype=torch.bool)
    # The transition rows: Newton's decrement g^T (-H)^-1 g on the free weights (autograd's
    # gradient and Hessian of the objective) is within the solver's stopping rule, 1e-10
    # (1 + |objective|) per row, which the whole objective bounds from above.
    weights = state["transitions.transition_weights"]

    def objective(values):
        model.transitions.transition_weights = weights.masked_scatter(free[..., None].expand_as(weights), values)
        return complete_data_objective(model, data, posterior)

    values = weights[free].flatten().clone()
    gradient = torch.autograd.functional.jacobian(objective, values)
    hessian = torch.autograd.functional.hessian(objective, values)
    decrement = gradient @ torch.linalg.solve(-hessian, gradient)
    assert 0 <= decrement <= 1e-10 * (3 + abs(best)), decrement
    model.load_state_dict(state)
    generator = torch.Generator().manual_seed(1)
    names = [key for key in state if key.endswith(("mean", "scale_tril", "input_matrix", "transition_matrix", "weights"))]
    for key in names:
        for trial in range(3):
            perturbed = dict(state)
            noise = torch.randn(state[key].shape, generator=generator, dtype=torch.float64)
            scale = state[key].abs().amax() + 1e-3
            if key.endswith("scale_tril"):  # relative to each factor's own size, so it stays a Cholesky factor
                diagonal = state[key].diagonal(dim1=-2, dim2=-1).abs()
                noise, scale = torch.tril(noise), state[key].abs() + 1e-3 * diagonal.amin(-1)[..., None, None]
            if key.endswith("transition_weights"):
                noise = noise * free[..., None]
            if key.endswith("initial_weights"):
                noise[0] = 0  # the reference class
            perturbed[key] = state[key] + 1e-4 * noise * scale
            model.load_state_dict(perturbed)
            assert complete_data_objective(model, data, posterior) < best, key
    model.load_state_dict(state)


def test_em_never_decreases_and_reseeding_counts_phases():
    demos = sample_demonstrations(reference_model(3), 2, 200, seed=2)
    model = pm.InputDrivenARHMM(3, min_duration=8, **OPTIONS, preset="paper")
    result = inference.fit_em(model, demos, restarts=1, seed=0, max_iter=15, tol=1e-3)
    history = np.array(result.history)
    assert result.posterior.gamma.shape[-1] == 3 and model.n_phases == 3
    if not result.reseeded:
        assert (np.diff(history) > -1e-9 * (np.abs(history[1:]) + result.num_steps)).all()
    np.testing.assert_allclose(result.posterior.gamma.sum(-1)[result.posterior.mask].numpy(), 1.0, atol=1e-12)


def test_options_are_checked():
    with pytest.raises(ValueError, match="ordered"):
        pm.InputDrivenARHMM(3, min_duration=2, preset="paper")
    for bad in (0, -1, 2.5, True):
        with pytest.raises(ValueError, match="min_duration"):
            pm.InputDrivenARHMM(3, ordered=True, min_duration=bad, preset="paper")
    model, demos = fitted_model(dict(OPTIONS, min_duration=2), 2)
    with pytest.raises(NotImplementedError):
        model.pyro_model(demos)
    from robot.fast_filter import FastPhaseFilter

    with pytest.raises(ValueError, match="minimum phase duration"):
        FastPhaseFilter(model)  # the sequencer then falls back to inference.PhaseFilter


def test_model_file_round_trip(tmp_path):
    model, demos = fitted_model(dict(OPTIONS, min_duration=4), 2)
    loaded, header = load_model(save_model(model, tmp_path / "m.safetensors"))
    assert header.options["min_duration"] == 4 and loaded.min_duration == 4
    np.testing.assert_array_equal(inference.viterbi(loaded, demos).numpy(), inference.viterbi(model, demos).numpy())




