"""The sticking sub-state: exact posteriors against enumeration, exact M-step, EM, files, flags."""

import functools
import warnings

import numpy as np
import pytest
import torch
from scipy.stats import multivariate_normal

import inference
import phasemodels as pm
from helpers.enumeration import enumerate_paths, enumerated_filter
from helpers.models import complete_data_objective, fitted_model
from helpers.processes import run_cli
from phasemodels.modelfile import load_model, save_model
from phasemodels.synthetic import reference_model, sample_demonstrations

OPTIONS = dict(wrench_observation=True, ordered=True, sticking=True)


def reference_terms(model, demo):
    """The model's definition in numpy and scipy: ``initial (S,)``, ``transition (T - 1, S, S)``
    and ``emission (T, S)`` log terms over the HMM states ``3 k + z``: z = 0 moves with the
    phase's dynamics, z = 1 sticks and z = 2 rests (zero-mean increments of covariance
    Sigma_rest); the wrench Gaussian of (k, z) is ``2 k + 1`` when sticking, else ``2 k``.
    Within a phase the sub-state goes sticking -> moving -> resting; a phase is entered
    moving or sticking."""
    state, wrench = demo.state, demo.wrench
    dyn, trans, stick, observation = model.dynamics, model.transitions, model.sticking_state, model.emissions[1]
    allowed = trans.allowed.numpy()
    moving_next, sticking_next, entry = (x.numpy() for x in (stick.log_moving_next, stick.log_sticking_next, stick.log_entry))
    within = np.full((3, 3), -np.inf)
    within[0, 0], within[0, 2], within[1, 0], within[1, 1], within[2, 2] = moving_next[0], moving_next[1], *sticking_next, 0.0
    enter = np.array([entry[0], entry[1], -np.inf])
    steps, num_states = demo.num_samples - 1, 3 * model.n_phases
    states = [divmod(joint, 3) for joint in range(num_states)]
    initial, transition, emission = np.zeros(num_states), np.zeros((steps - 1, num_states, num_states)), np.zeros((steps, num_states))
    rest = multivariate_normal(np.zeros(state.shape[1]), stick.covariance.numpy())
    for t in range(steps):
        phi = np.append(wrench[t], 1.0)
        c, log_jacobian = observation.contact_coordinates(torch.as_tensor(wrench[t]))
        for joint, (phase, substate) in enumerate(states):
            if t == 0:
                logits = trans.initial_weights.numpy() @ phi
                initial[joint] = logits[phase] - np.logaddexp.reduce(logits) + enter[substate]
            else:
                for previous_joint, (previous, previous_substate) in enumerate(states):
                    logits = np.where(allowed[previous], trans.transition_weights.numpy()[previous] @ phi, -np.inf)
                    sub = within[previous_substate, substate] if phase == previous else enter[substate]
                    transition[t - 1, previous_joint, joint] = logits[phase] - np.logaddexp.reduce(logits) + sub
            if substate == 0:
                mean = dyn.transition_matrix[phase].numpy() @ state[t] + dyn.input_matrix[phase].numpy() @ phi
                emission[t, joint] = multivariate_normal(mean, dyn.covariance[phase].numpy()).logpdf(state[t + 1])
            else:
                emission[t, joint] = rest.logpdf(state[t + 1] - state[t])
            wrench_class = 2 * phase + (substate == 1)
            density = multivariate_normal(observation.mean[wrench_class].numpy(), observation.covariance[wrench_class].numpy())
            emission[t, joint] += density.logpdf(c.numpy()) + float(log_jacobian)
    return initial, transition, emission


def phase_of(states):
    """The phase of HMM states ``3 k + z``."""
    return states // 3


def path_score(terms, path):
    """log p(path, data) of a state path from :func:`reference_terms`."""
    initial, transition, emission = terms
    score = initial[path[0]] + sum(emission[t, j] for t, j in enumerate(path))
    return score + sum(transition[t - 1, path[t - 1], path[t]] for t in range(1, len(path)))


@pytest.fixture(scope="module")
def sticking_model():
    return fitted_model(OPTIONS, num_phases=2)


def short_demo(demos, samples):
    return pm.Demonstration(demos[0].time[:samples], demos[0].state[:samples], demos[0].wrench[:samples], name="short")


def test_phase_posteriors_paths_and_filter_match_enumeration(sticking_model):
    model, demos = sticking_model
    demo = short_demo(demos, 6)
    steps = demo.num_samples - 1
    terms = reference_terms(model, demo)
    score = functools.partial(path_score, terms)
    enumeration = enumerate_paths(score, 6, steps)
    assert np.isinf(enumeration.scores).any()  # e.g. moving -> sticking within a phase, or backward phases
    assert np.isfinite(enumeration.scores).sum() > 100
    log_z = enumeration.log_z
    gamma, xi = enumeration.gamma(2, phase_of), enumeration.xi(2, phase_of)
    posterior = inference.posterior(model, demo)
    # Float64 densities of order 10-100 nats: round-off far below these tolerances.
    assert abs(float(posterior.log_likelihood) - log_z) < 1e-8 * abs(log_z)
    np.testing.assert_allclose(posterior.gamma.numpy(), gamma, atol=1e-9)
    np.testing.assert_allclose(posterior.xi.numpy(), xi, atol=1e-9)
    best = phase_of(enumeration.best)
    np.testing.assert_array_equal(inference.viterbi(model, demo).numpy(), best)
    # The filter at step t is the enumeration of the paths up to step t.
    filtered = inference.filtered(model, demo).filtered.numpy()
    marginals = enumerated_filter(score, 6, steps, 2, phase_of)
    online = inference.PhaseFilter(model)
    for t in range(steps):
        np.testing.assert_allclose(filtered[t], marginals[t], atol=1e-9)
        online.update(demo.state[t], demo.wrench[t])
        if t > 0:
            np.testing.assert_allclose(online.filtered.numpy(), filtered[t - 1], atol=1e-10)


def test_m_step_is_the_optimum_of_the_expected_objective():
    truth = reference_model(2)
    demos = sample_demonstrations(truth, 2, 300, seed=3)
    model = pm.InputDrivenARHMM(2, **OPTIONS, preset="paper")
    data = model.prepare(demos)
    model.initialize(data, torch.Generator().manual_seed(0))
    stick = model.sticking_state
    posterior = inference.forward_backward(model.potentials(data))
    model.m_step(data, posterior)
    best = complete_data_objective(model, data, posterior)
    # The bound on Sigma_rest binds in some direction here (else this would only test the
    # unconstrained update): an eigenvalue of B^-1/2 Sigma_rest B^-1/2 is 1.
    whitened = torch.linalg.solve_triangular(stick.bound_tril, stick.covariance, upper=False)
    whitened = torch.linalg.solve_triangular(stick.bound_tril, whitened.T, upper=False)
    assert abs(float(torch.linalg.eigvalsh(whitened).max()) - 1.0) < 1e-9
    generator = torch.Generator().manual_seed(4)
    state = {name: value.clone() for name, value in model.state_dict().items()}
    for trial in range(30):
        model.load_state_dict(state)
        noise = lambda shape: 1e-3 * torch.randn(shape, generator=generator, dtype=torch.float64)  # noqa: E731
        part = trial % 5
        if part == 0:  # Sigma_rest, projected back under the bound
            values, vectors = torch.linalg.eigh(whitened + noise(whitened.shape) + noise(whitened.shape).T)
            inside = (vectors * values.clamp(1e-6, 1.0)) @ vectors.T
            stick.scale_tril = torch.linalg.cholesky(stick.bound_tril @ inside @ stick.bound_tril.T)
        elif part == 1:  # the free rows of the sub-state chain
            stick.log_sticking_next = torch.log_softmax(stick.log_sticking_next + noise(2), -1)
            stick.log_moving_next = torch.log_softmax(stick.log_moving_next + noise(2), -1)
        elif part == 2:
            stick.log_entry = torch.log_softmax(stick.log_entry + noise(2), -1)
        elif part == 3:  # the wrench Gaussians, one per state
            model.emissions[1].mean = model.emissions[1].mean + noise(model.emissions[1].mean.shape)
        else:
            model.dynamics.input_matrix = model.dynamics.input_matrix + noise(model.dynamics.input_matrix.shape)
        assert complete_data_objective(model, data, posterior) < best


def test_em_never_decreases_and_every_state_is_used():
    demos = sample_demonstrations(reference_model(3), 2, 300, seed=5)
    model = pm.InputDrivenARHMM(3, **OPTIONS, preset="paper")
    with warnings.catch_warnings():
        warnings.simplefilter("error", inference.LikelihoodDecreaseWarning)
        result = inference.fit_em(model, demos, restarts=2, seed=0, max_iter=60)
    assert result.posterior.gamma.shape[-1] == 3  # fit results are reported in phases
    np.testing.assert_allclose(result.posterior.gamma.sum(-1)[result.posterior.mask].numpy(), 1.0, atol=1e-12)
    history = np.array(result.history)
    assert (np.diff(history) > -1e-9 * np.abs(history[1:])).all()
    # Sigma_rest (m = 3: 6 entries), the sticking and moving rows of Q and E: 9 for the whole
    # model; the wrench term has a sticking and a moving Gaussian per phase.
    assert model.sticking_state.num_free_parameters() == 9
    assert model.emissions[1].num_phases == 6
    parts = [model.dynamics, model.emissions[1], model.transitions, model.sticking_state]
    assert model.num_free_parameters() == sum(part.num_free_parameters() for part in parts)


def test_samples_rest_while_sticking():
    model, demos = fitted_model(OPTIONS, num_phases=2)
    stick = model.sticking_state
    # Every phase sticks throughout.
    stick.log_sticking_next = stick.log_entry = torch.tensor([-torch.inf, 0.0], dtype=torch.float64)
    stick.scale_tril = 1e-9 * torch.eye(3, dtype=torch.float64)
    sampled = model.sample([demos[0].wrench], demos[0].state[0])[0]
    assert np.abs(np.diff(sampled.state, axis=0)).max() < 1e-7  # 1e-9 noise, 10^-7 is > 20 sigma


def test_model_file_round_trip_and_select(tmp_path, sticking_model):
    model, demos = sticking_model
    loaded, header = load_model(save_model(model, tmp_path / "sticking.safetensors"))
    assert header.options["sticking"] is True and loaded.sticking
    assert torch.equal(inference.posterior(model, demos).gamma, inference.posterior(loaded, demos).gamma)
    pm.save_demonstrations(demos, tmp_path / "demos")
    files = sorted(str(p) for p in (tmp_path / "demos").iterdir())
    selected = run_cli("select", *files, "--max-phases", "2", "--restarts", "1", "--max-iter", "5", "--preset", "paper",
                       "--wrench-observation", "--ordered", "--sticking", cwd=tmp_path)
    assert selected.returncode == 0 and "chosen K" in selected.stdout, selected.stderr


def test_options_are_checked(sticking_model):
    with pytest.raises(ValueError, match="sticking"):
        pm.InputDrivenARHMM(2, sticking="yes", preset="paper")
    model, demos = sticking_model
    with pytest.raises(NotImplementedError, match="sticking"):
        model.pyro_model(demos)
