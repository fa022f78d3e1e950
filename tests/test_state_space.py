"""The explicit state space: sub-states in phases of a minimum duration, checked against enumeration.

The reference scores every path over the model's ``K S`` states from the definition in
:mod:`inference.statespace`: a phase entered runs at least d steps; while it is shorter
the step stays in the phase and draws its sub-state from the transition conditioned on
staying; afterwards the transition applies as it is.
"""

from __future__ import annotations

import functools
import math
import warnings

import numpy as np
import pytest
import torch

import inference
import phasemodels as pm
from helpers.enumeration import enumerate_paths, enumerated_filter
from inference import HMMPotentials, StateSpace
from phasemodels.synthetic import reference_model, sample_demonstrations


def random_potentials(num_phases: int, substates: int, lengths: list[int], seed: int) -> HMMPotentials:
    """Random log potentials over ``K S`` states, with structural zeros (a sub-state that cannot follow another)."""
    generator = torch.Generator().manual_seed(seed)
    states, longest = num_phases * substates, max(lengths)
    log_transition = torch.randn(len(lengths), longest - 1, states, states, generator=generator, dtype=torch.float64)
    if substates > 1:  # within every phase, the last sub-state never goes back to the first
        for k in range(num_phases):
            log_transition[..., k * substates + substates - 1, k * substates] = -math.inf
    log_transition = log_transition.log_softmax(-1)
    log_initial = torch.randn(len(lengths), states, generator=generator, dtype=torch.float64).log_softmax(-1)
    log_likelihood = 2.0 * torch.randn(len(lengths), longest, states, generator=generator, dtype=torch.float64)
    mask = torch.arange(longest)[None] < torch.tensor(lengths)[:, None]
    return HMMPotentials(log_initial, log_transition, log_likelihood, mask)


def reference_log_joint(potentials: HMMPotentials, chain: int, substates: int, min_duration: int, path) -> float:
    """log p(state path, data) of chain ``chain`` from the definition (module docstring)."""
    log_initial, log_transition, log_likelihood = (p[chain].numpy() for p in potentials[:3])
    s = substates
    total, run = log_initial[path[0]] + log_likelihood[0, path[0]], 1
    for t in range(1, len(path)):
        i, j = path[t - 1], path[t]
        phase, other = i // s, j // s
        if run < min_duration:
            if other != phase:
                return -np.inf
            block = log_transition[t - 1, i, phase * s : (phase + 1) * s]
            total += 0.0 if s == 1 else block[j % s] - np.logaddexp.reduce(block)
            run += 1
        else:
            total += log_transition[t - 1, i, j]
            run = run + 1 if other == phase else 1
        total += log_likelihood[t, j]
    return total


def enumerated_counts(enumeration, substates: int, min_duration: int, num_states: int):
    """Expected counts of the free transitions ``(T - 1, S', S')`` and of the forced sub-state moves ``(T - 1, K, S, S)``."""
    s, length = substates, enumeration.paths.shape[1]
    free = np.zeros((length - 1, num_states, num_states))
    forced = np.zeros((length - 1, num_states // s, s, s))
    for path, weight in zip(enumeration.paths, enumeration.weights):
        run = 1
        for t in range(1, length):
            i, j = path[t - 1], path[t]
            if run < min_duration:
                forced[t - 1, i // s, i % s, j % s] += weight
                run += 1
            else:
                free[t - 1, i, j] += weight
                run = run + 1 if i // s == j // s else 1
    return free, forced


@pytest.mark.parametrize(("num_phases", "substates", "min_duration"), [(2, 2, 2), (2, 3, 3), (3, 2, 2), (2, 1, 3)])
def test_smoother_viterbi_and_filter_equal_enumeration(num_phases, substates, min_duration):
    lengths = [6, 4]  # the second chain padded: padding must change nothing
    potentials = random_potentials(num_phases, substates, lengths, seed=num_phases + 10 * substates + 100 * min_duration)
    space = StateSpace(num_phases, substates, min_duration)
    posterior = space.smooth(potentials)
    phases = space.phase_posterior(posterior)
    paths, _ = space.most_likely_path(potentials)
    result = space.filtered(potentials)
    for chain, length in enumerate(lengths):
        score = functools.partial(reference_log_joint, potentials, chain, substates, min_duration)
        enumeration = enumerate_paths(score, space.num_states, length)
        free, forced = enumerated_counts(enumeration, substates, min_duration, space.num_states)
        # Float64 sums of a few terms of order 1-10: round-off far below these tolerances.
        assert abs(float(posterior.log_likelihood[chain]) - enumeration.log_z) < 1e-10 * abs(enumeration.log_z)
        np.testing.assert_allclose(posterior.gamma[chain, :length].numpy(), enumeration.gamma(space.num_states), atol=1e-10)
        np.testing.assert_allclose(posterior.xi[chain, : length - 1].numpy(), free, atol=1e-10)
        if substates > 1:
            np.testing.assert_allclose(posterior.forced[chain, : length - 1].numpy(), forced, atol=1e-10)
            assert forced.sum() > 0.5  # the chains do take forced steps
        phase_of = lambda states: states // substates  # noqa: E731
        np.testing.assert_allclose(phases.gamma[chain, :length].numpy(), enumeration.gamma(num_phases, phase_of), atol=1e-10)
        np.testing.assert_array_equal(paths[chain, :length].numpy(), enumeration.best // substates)
        expected = enumerated_filter(score, space.num_states, length, num_phases, phase_of)
        np.testing.assert_allclose(result.filtered[chain, :length].numpy(), expected, atol=1e-10)
        assert (paths[chain, length:] == -1).all() and (posterior.gamma[chain, length:] == 0).all()


def test_the_exact_hmm_of_the_state_space_gives_the_same_marginals():
    """The composed recursion against the generic smoother on the expanded chain."""
    potentials = random_potentials(3, 3, [40, 25], seed=7)
    space = StateSpace(3, 3, 4)
    fast = space.smooth(potentials)
    generic = inference.forward_backward(space.expand(potentials), method="scan")
    torch.testing.assert_close(fast.log_likelihood, generic.log_likelihood, rtol=1e-12, atol=0)
    torch.testing.assert_close(fast.gamma, generic.gamma.unflatten(-1, (-1, 4)).sum(-1), rtol=0, atol=1e-10)


def test_a_state_space_checks_its_sizes():
    with pytest.raises(ValueError, match="min_duration must be a positive integer"):
        StateSpace(2, 3, 0)
    with pytest.raises(ValueError, match="substates must be a positive integer"):
        StateSpace(2, True)
    with pytest.raises(ValueError, match="over 4 states, the state space has 6"):
        StateSpace(2, 3).smooth(random_potentials(2, 2, [5], seed=0))


@pytest.fixture(scope="module")
def composed_fit():
    """A sticking model whose phases last at least 4 steps, fitted by EM."""
    demos = sample_demonstrations(reference_model(2), 2, 80, seed=5)
    model = pm.InputDrivenARHMM(2, preset="paper", ordered=True, sticking=True, min_duration=4)
    with warnings.catch_warnings():
        warnings.simplefilter("error", inference.LikelihoodDecreaseWarning)
        warnings.simplefilter("ignore", inference.ConvergenceWarning)
        result = inference.fit_em(model, demos, restarts=2, seed=0, max_iter=30, min_phase_weight=0.0)
    return model, demos, result


def test_sticking_and_a_minimum_duration_compose_and_em_never_decreases(composed_fit):
    model, demos, result = composed_fit
    assert model.state_space == StateSpace(2, 3, 4)
    # The objective may not fall by more than float64 round-off over the steps' sum (fit_em's own check).
    assert all(b - a > -1e-9 * (abs(b) + result.num_steps) for a, b in zip(result.history, result.history[1:]))
    assert result.history[-1] > result.history[0]
    for demo in demos:  # every run of a phase but a chain's last lasts the minimum
        path = inference.viterbi(model, demo).numpy()
        runs = np.split(path, np.flatnonzero(np.diff(path)) + 1)
        assert all(len(run) >= 4 for run in runs[:-1])


def test_the_online_filter_of_the_composed_model_equals_the_offline_one(composed_fit):
    model, demos, _ = composed_fit
    demo = demos[0]
    offline = inference.filtered(model, demo)
    online = inference.PhaseFilter(model)
    for t in range(demo.num_samples):
        predicted = online.update(demo.state[t], demo.wrench[t])
        if t < demo.num_samples - 1:  # the same float64 recursion, one step at a time
            np.testing.assert_allclose(predicted.numpy(), offline.predicted[t].numpy(), atol=1e-10)
    assert abs(online.log_likelihood - float(offline.log_likelihood)) < 1e-9 * abs(float(offline.log_likelihood))


def test_samples_of_the_composed_model_keep_the_minimum_duration(composed_fit):
    model, demos, _ = composed_fit
    sampled = model.sample([demo.wrench for demo in demos], demos[0].state[0], torch.Generator().manual_seed(1))
    for demo in sampled:
        runs = np.split(demo.phase[:-1], np.flatnonzero(np.diff(demo.phase[:-1])) + 1)
        assert all(len(run) >= 4 for run in runs[:-1])
