"""The faster E- and M-step code computes what the direct formulas it replaced compute.

The compiled log-space smoother (the kernel path for chains with structural zeros)
against the pairwise reduction, the block sums of sub-state posteriors, and the
sticking and wrench terms against their per-step formulas.
"""

import torch

import inference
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
