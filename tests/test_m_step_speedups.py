"""The faster E- and M-step code computes what the direct formulas it replaced compute.

The compiled log-space smoother (the kernel path for chains with structural zeros)
against the pairwise reduction, the block sums of sub-state posteriors, the
sticking and wrench terms against their per-step formulas, and the transition
M-step's passes over sufficient statistics against the per-sample terms and its
result against plain Newton iterations to round-off.
"""

import pytest
import torch

import inference
from inference import dispatch, softmax_objective
from inference.kernels import log_forward_backward
from inference.statespace import StateSpace
from phasemodels.sticking import StickingSubstate
from phasemodels.wrench_observation import WrenchObservation


def sticking_potentials(num_phases=3, lengths=(60, 41, 1), seed=0):
    """Potentials of an ordered model with sticking sub-states: most transitions are structural zeros."""
    generator = torch.Generator().manual_seed(seed)
    sticking = StickingSubstate(2, 1e-6, torch.float64)
    num_chains, num_steps = len(lengths), max(lengths)
    logits = torch.randn(num_chains, num_steps - 1, num_phases, num_phases, generator=generator, dtype=torch.float64)
    ordered = torch.ones(num_phases, num_phases, dtype=torch.bool).triu()
    log_transition = sticking.joint_log_transition(torch.log_softmax(3 * logits.masked_fill(~ordered, -torch.inf), -1))
    log_initial = sticking.joint_log_initial(torch.log_softmax(torch.randn(num_chains, num_phases, generator=generator, dtype=torch.float64), -1))
    # Strongly peaked likelihoods, so that states fall far below e^-700 and come back.
    log_likelihood = 60 * torch.randn(num_chains, num_steps, 3 * num_phases, generator=generator, dtype=torch.float64)
    mask = torch.arange(num_steps)[None] < torch.tensor(lengths)[:, None]
    return inference.HMMPotentials(log_initial, log_transition.contiguous(), log_likelihood, mask)


def test_log_space_kernel_matches_the_pairwise_reduction_with_structural_zeros():
    potentials = sticking_potentials()
    assert torch.isinf(potentials.log_transition).any()
    kernel = inference.forward_backward(potentials, method="kernel")
    scan = inference.forward_backward(potentials, method="scan")
    torch.testing.assert_close(kernel.log_likelihood, scan.log_likelihood, rtol=1e-12, atol=0)
    torch.testing.assert_close(kernel.gamma, scan.gamma, rtol=0, atol=1e-10)
    torch.testing.assert_close(kernel.xi, scan.xi, rtol=0, atol=1e-10)
    assert (kernel.xi[torch.isinf(potentials.log_transition)] == 0).all()  # exact zeros where impossible


def test_log_space_kernel_marks_a_chain_without_a_possible_path():
    potentials = sticking_potentials(lengths=(5,))
    log_likelihood = potentials.log_likelihood.clone()
    log_likelihood[0, 2] = -torch.inf  # no state can explain step 2
    arrays = [p.contiguous().numpy() for p in (potentials.log_initial, potentials.log_transition, log_likelihood)]
    gamma, xi = torch.zeros_like(log_likelihood), torch.zeros_like(potentials.log_transition)
    total = torch.zeros(1, dtype=torch.float64)
    log_forward_backward(*arrays, potentials.mask.sum(-1).numpy(), torch.tensor([0]).numpy(), gamma.numpy(), xi.numpy(), total.numpy())
    assert total[0] == -torch.inf and torch.isnan(gamma).all()


def test_phase_posterior_sums_the_sub_state_blocks():
    potentials = sticking_potentials()
    posterior = inference.forward_backward(potentials, method="kernel")
    phases = StateSpace(potentials.log_likelihood.shape[-1] // 3, 3).phase_posterior(posterior)
    direct = posterior.xi.unflatten(-1, (-1, 3)).sum(-1).unflatten(-2, (-1, 3)).sum(-2)
    torch.testing.assert_close(phases.xi, direct, rtol=1e-14, atol=1e-15)
    torch.testing.assert_close(phases.gamma, posterior.gamma.unflatten(-1, (-1, 3)).sum(-1))
    assert StateSpace(potentials.log_likelihood.shape[-1]).phase_posterior(posterior) is posterior


def test_joint_log_transition_is_the_phase_entry_plus_the_sub_state_pattern():
    sticking = StickingSubstate(2, 1e-6, torch.float64)
    sticking.log_sticking_next = torch.log(torch.tensor([0.3, 0.7], dtype=torch.float64))
    phases = torch.log_softmax(torch.randn(2, 5, 4, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(1)), -1)
    joint = sticking.joint_log_transition(phases).unflatten(-1, (4, 3)).unflatten(-3, (4, 3))
    for i in range(4):
        for j in range(4):
            pattern = sticking.log_stay if i == j else sticking.log_entry_all.expand(3, 3)
            torch.testing.assert_close(joint[:, :, i, :, j, :], phases[:, :, i, j, None, None] + pattern, rtol=0, atol=0)


def test_rest_and_wrench_terms_match_their_per_step_solves():
    generator = torch.Generator().manual_seed(2)
    sticking = StickingSubstate(3, 1e-6, torch.float64)
    sticking.scale_tril = torch.linalg.cholesky(torch.eye(3, dtype=torch.float64) + 0.3 * torch.ones(3, 3, dtype=torch.float64))
    increment = torch.randn(2, 7, 3, generator=generator, dtype=torch.float64)
    data = type("Steps", (), {"increment": increment})()
    direct = torch.distributions.MultivariateNormal(torch.zeros(3, dtype=torch.float64), scale_tril=sticking.scale_tril)
    torch.testing.assert_close(sticking.rest_log_likelihood(data), direct.log_prob(increment), rtol=1e-13, atol=1e-13)

    observation = WrenchObservation(4, 6, 1e-6, torch.float64)
    observation.mean = torch.randn(4, 6, generator=generator, dtype=torch.float64)
    factors = torch.randn(4, 6, 6, generator=generator, dtype=torch.float64)
    observation.scale_tril = torch.linalg.cholesky(factors @ factors.transpose(-1, -2) + torch.eye(6, dtype=torch.float64))
    coordinates = torch.randn(2, 7, 6, generator=generator, dtype=torch.float64)
    residual = (coordinates[..., None, :] - observation.mean)[..., None]
    per_step = torch.linalg.solve_triangular(observation.scale_tril, residual, upper=False)[..., 0].square().sum(-1)
    torch.testing.assert_close(observation.squared_distances(coordinates), per_step, rtol=1e-12, atol=1e-12)


# -- the transition M-step (inference.softmax_regression) -----------------------------------


def softmax_problem(n, rows, classes, dim, seed, ordered=False, hard=False, dtype=torch.float64):
    """A random weighted softmax regression: features with a constant last, soft (or one-hot) counts."""
    generator = torch.Generator().manual_seed(seed)
    features = torch.cat([3 * torch.randn(n, dim - 1, generator=generator, dtype=dtype), torch.ones(n, 1, dtype=dtype)], -1)
    allowed = torch.ones(rows, classes, dtype=torch.bool)
    if ordered:
        allowed = allowed.triu()
    if hard:  # each sample weighs on one row with one class: most totals are exact zeros
        counts = torch.zeros(rows, n, classes, dtype=dtype)
        counts[torch.randint(rows, (n,), generator=generator), torch.arange(n), torch.randint(classes, (n,), generator=generator)] = 1.0
    else:
        counts = torch.rand(rows, n, classes, generator=generator, dtype=dtype) ** 4
        counts[:, : n // 10] = 0.0  # samples without weight
    counts = counts * allowed[:, None]
    reference = torch.arange(rows) % classes
    start = 0.3 * torch.randn(rows, classes, dim, generator=generator, dtype=dtype)
    return features, counts, start, reference, torch.full((dim,), 0.1, dtype=dtype), allowed


def reference_fit(features, counts, start, reference, precision, allowed):
    """The optimum to round-off by plain (undamped) Newton steps from ``start`` near it, with autograd's
    derivatives of the per-sample objective."""
    free = allowed.clone()
    free[torch.arange(len(reference)), reference] = False
    weights = start * free[..., None]
    num_rows, num_classes, dim = weights.shape

    def objective(w):
        return softmax_objective(w, features, counts, precision, allowed).sum()

    for _ in range(30):
        at = weights.clone().requires_grad_()
        (gradient,) = torch.autograd.grad(objective(at), [at])
        gradient = gradient * free[..., None]
        hessian = torch.autograd.functional.hessian(objective, weights).reshape(num_rows * num_classes * dim, -1)
        mask = free[..., None].expand(-1, -1, dim).reshape(-1)
        step = torch.zeros_like(weights).reshape(-1)
        step[mask] = torch.linalg.solve(-hessian[mask][:, mask], gradient.reshape(-1)[mask])
        weights = weights + step.reshape(weights.shape)
        if step.abs().max() < 1e-13:
            break
    return weights


@pytest.mark.parametrize("ordered, hard, dim", [(False, False, 4), (True, False, 4), (False, True, 4), (True, True, 3)],
                         ids=["dense", "ordered", "hard-labels", "ordered-hard-3-features"])
def test_newton_passes_match_the_per_sample_terms(ordered, hard, dim, monkeypatch):
    """The compiled passes over sufficient statistics (grouped where most totals are zero) give the
    objective, gradient and Hessian the per-sample torch terms give, and the log probabilities."""
    from inference.softmax_regression import _bind, _CompiledSums, _count_sums, _sample_passes

    features, counts, start, reference, precision, allowed = softmax_problem(600, 4, 4, dim, 3, ordered, hard)
    counts = counts.transpose(0, 1)
    free = allowed.clone()
    free[torch.arange(4), reference] = False
    weights = 2 * start * free[..., None]
    class_sums, totals = _count_sums(features, counts)
    torch.testing.assert_close(totals, counts.sum(-1), rtol=1e-15, atol=0)
    torch.testing.assert_close(class_sums, torch.einsum("nrk,nd->rkd", counts, features), rtol=1e-13, atol=1e-12)
    sums = _CompiledSums(features, totals, allowed, free)
    assert (sums.grouped_totals is not sums.totals) == hard  # hard labels: samples grouped by their row
    compiled, direct = _bind(sums, class_sums), _sample_passes(features, counts, allowed)
    every = torch.ones(4, dtype=torch.bool)
    for active in (every, torch.tensor([True, False, True, False])):
        ours, theirs = compiled(weights, active, active, True), direct(weights, active, active, True)
        torch.testing.assert_close(ours.fit[active], theirs.fit[active], rtol=1e-12, atol=1e-9)
        torch.testing.assert_close(ours.score[active] * free[active, :, None], theirs.score[active] * free[active, :, None], rtol=0, atol=1e-9)
        keep = free[..., None].expand(-1, -1, dim).reshape(4, -1)
        for r in active.nonzero().flatten().tolist():
            torch.testing.assert_close(ours.curvature[r][keep[r]][:, keep[r]], theirs.curvature[r][keep[r]][:, keep[r]], rtol=0, atol=1e-9)
        # Every row's log probabilities, active or not.
        torch.testing.assert_close(ours.log_probs, inference.softmax_log_probabilities(features, weights, allowed), rtol=0, atol=1e-13)


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "torch"])
@pytest.mark.parametrize("ordered, hard", [(False, False), (True, False), (False, True)], ids=["dense", "ordered", "hard-labels"])
def test_softmax_fit_is_the_optimum_to_round_off(compiled, ordered, hard, monkeypatch):
    """Newton's iterates, then the last step (checked): the maximiser of plain Newton iterations to
    round-off, and the log probabilities there."""
    monkeypatch.setattr(dispatch, "MIN_SAMPLES", 1 if compiled else 10**9)
    problem = softmax_problem(2000, 3, 4, 4, 5, ordered, hard)
    fit = inference.fit_softmax_regression(*problem[:5], allowed=problem[5])
    assert fit.converged
    expected = reference_fit(problem[0], problem[1], fit.weights, *problem[3:])
    torch.testing.assert_close(fit.weights, expected, rtol=0, atol=1e-9)
    torch.testing.assert_close(fit.objective, softmax_objective(expected, problem[0], problem[1], problem[4], problem[5]), rtol=1e-13, atol=1e-9)
    torch.testing.assert_close(fit.log_probabilities, inference.softmax_log_probabilities(problem[0], fit.weights, problem[5]), rtol=0, atol=1e-12)


def test_softmax_fit_paths_take_the_same_steps(monkeypatch):
    """The compiled passes and the torch ones make the same Newton iterations (the sums differ in round-off)."""
    problem = softmax_problem(3000, 4, 4, 4, 6, ordered=True)
    monkeypatch.setattr(dispatch, "MIN_SAMPLES", 1)
    compiled = inference.fit_softmax_regression(*problem[:5], allowed=problem[5])
    monkeypatch.setattr(dispatch, "MIN_SAMPLES", 10**9)
    plain = inference.fit_softmax_regression(*problem[:5], allowed=problem[5])
    assert compiled.iterations == plain.iterations
    torch.testing.assert_close(compiled.weights, plain.weights, rtol=0, atol=1e-10)


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "torch"])
def test_softmax_fit_at_its_optimum_returns_what_it_was_given(compiled, monkeypatch):
    monkeypatch.setattr(dispatch, "MIN_SAMPLES", 1 if compiled else 10**9)
    features, counts, start, reference, precision, allowed = softmax_problem(1000, 3, 3, 4, 7)
    fit = inference.fit_softmax_regression(features, counts, start, reference, precision, allowed)
    given = fit.log_probabilities.clone()
    again = inference.fit_softmax_regression(features, counts, fit.weights, reference, precision, allowed, log_probabilities=given)
    assert again.iterations == 1 and again.log_probabilities is given and torch.equal(again.weights, fit.weights)
