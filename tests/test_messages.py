"""Exact message passing against brute-force enumeration of all K^T paths."""

import functools

import pytest
import torch

from helpers.enumeration import enumerate_paths, enumerated_filter
from inference import HMMPotentials, forward_backward, forward_filter, log_partition, most_likely_path

# Round-off only: float64 sums of at most 3^5 terms.
TOLERANCE = 1e-10


def random_potentials(num_states, lengths, seed, structural_zeros=False):
    generator = torch.Generator().manual_seed(seed)
    num_chains, num_steps = len(lengths), max(lengths)
    log_initial = torch.log_softmax(torch.randn(num_chains, num_states, generator=generator, dtype=torch.float64), -1)
    log_transition = torch.log_softmax(
        3 * torch.randn(num_chains, num_steps - 1, num_states, num_states, generator=generator, dtype=torch.float64),
        -1,
    )
    if structural_zeros:  # left-to-right: never move back
        back = torch.ones(num_states, num_states).tril(-1).bool()
        log_transition = torch.log_softmax(log_transition.masked_fill(back, -torch.inf), -1)
    log_likelihood = 4 * torch.randn(num_chains, num_steps, num_states, generator=generator, dtype=torch.float64)
    mask = torch.arange(num_steps)[None] < torch.tensor(lengths)[:, None]
    return HMMPotentials(log_initial, log_transition, log_likelihood, mask)


def path_score(potentials, n, path):
    """Joint log probability of a path of chain n (of any length up to the chain's)."""
    score = potentials.log_initial[n, path[0]] + potentials.log_likelihood[n, 0, path[0]]
    for t in range(1, len(path)):
        score = score + potentials.log_transition[n, t - 1, path[t - 1], path[t]]
        score = score + potentials.log_likelihood[n, t, path[t]]
    return float(score)


def brute_force(potentials, n):
    """log Z, gamma, xi, the filter, the best path and its score of chain n, by enumeration."""
    length = int(potentials.mask[n].sum())
    num_states = potentials.log_likelihood.shape[-1]
    score = functools.partial(path_score, potentials, n)
    enumeration = enumerate_paths(score, num_states, length)
    filtered = enumerated_filter(score, num_states, length, num_states)
    return (
        enumeration.log_z,
        torch.as_tensor(enumeration.gamma(num_states)),
        torch.as_tensor(enumeration.xi(num_states)),
        torch.as_tensor(filtered),
        torch.as_tensor(enumeration.best),
        float(enumeration.scores.max()),
    )


CASES = [(2, [5, 3, 1, 4]), (3, [4, 5, 2]), (3, [1]), (2, [6])]


@pytest.mark.parametrize("method", ["kernel", "scan"])
@pytest.mark.parametrize("structural_zeros", [False, True], ids=["dense", "left-to-right"])
@pytest.mark.parametrize("num_states,lengths", CASES, ids=str)
def test_smoother_matches_enumeration(method, structural_zeros, num_states, lengths):
    potentials = random_potentials(num_states, lengths, seed=sum(lengths) + num_states, structural_zeros=structural_zeros)
    posterior = forward_backward(potentials, method=method)
    for n, length in enumerate(lengths):
        log_z, gamma, xi, _, _, _ = brute_force(potentials, n)
        chain = posterior.chain(n)
        assert abs(chain.log_likelihood - log_z) < TOLERANCE
        torch.testing.assert_close(chain.gamma, gamma, atol=TOLERANCE, rtol=0)
        torch.testing.assert_close(chain.xi, xi, atol=TOLERANCE, rtol=0)
    assert posterior.gamma[~potentials.mask].abs().max() == 0 if (~potentials.mask).any() else True


@pytest.mark.parametrize("num_states,lengths", CASES, ids=str)
def test_log_partition_filter_and_viterbi_match_enumeration(num_states, lengths):
    potentials = random_potentials(num_states, lengths, seed=7 * sum(lengths))
    log_z = log_partition(potentials)
    filtered = forward_filter(potentials)
    paths, log_joint = most_likely_path(potentials)
    for n, length in enumerate(lengths):
        brute_log_z, _, _, brute_filtered, best_path, best_score = brute_force(potentials, n)
        assert abs(log_z[n] - brute_log_z) < TOLERANCE
        assert abs(filtered.log_likelihood[n] - brute_log_z) < TOLERANCE
        torch.testing.assert_close(filtered.filtered[n, :length], brute_filtered, atol=TOLERANCE, rtol=0)
        assert torch.equal(paths[n, :length], best_path)
        assert (paths[n, length:] == -1).all()
        assert abs(log_joint[n] - best_score) < TOLERANCE


def test_predicted_is_filtered_pushed_through_the_transition():
    potentials = random_potentials(3, [5, 4], seed=3)
    result = forward_filter(potentials)
    initial = potentials.log_initial.softmax(-1)
    torch.testing.assert_close(result.predicted[:, 0], initial, atol=TOLERANCE, rtol=0)
    pushed = torch.einsum("ni,nij->nj", result.filtered[:, 1], potentials.log_transition[:, 1].exp())  # step 2 uses transition index 1
    torch.testing.assert_close(result.predicted[:, 2], pushed, atol=TOLERANCE, rtol=0)


def test_results_do_not_depend_on_the_order_of_chains():
    potentials = random_potentials(3, [5, 2, 4], seed=11)
    order = torch.tensor([2, 0, 1])
    permuted = HMMPotentials(*(p[order] for p in potentials[:4]))
    for method in ("kernel", "scan"):
        a = forward_backward(potentials, method=method)
        b = forward_backward(permuted, method=method)
        torch.testing.assert_close(a.log_likelihood[order], b.log_likelihood, atol=TOLERANCE, rtol=0)
        torch.testing.assert_close(a.gamma[order], b.gamma, atol=TOLERANCE, rtol=0)


def test_kernel_falls_back_to_log_space_when_probabilities_underflow():
    # A path forced through a step that is e^-2000 less likely than its alternatives
    # underflows in probability space; the answer must still be exact.
    potentials = random_potentials(2, [4], seed=5, structural_zeros=True)
    log_likelihood = potentials.log_likelihood.clone()
    log_likelihood[0, 0] = torch.tensor([0.0, -torch.inf])  # must start in phase 0
    log_likelihood[0, 1] = torch.tensor([-2000.0, 0.0])
    log_transition = potentials.log_transition.clone()
    log_transition[0, 0] = torch.tensor([[0.0, -3000.0], [-torch.inf, 0.0]])
    potentials = potentials._replace(log_likelihood=log_likelihood, log_transition=log_transition)
    posterior = forward_backward(potentials, method="kernel")
    brute_log_z = brute_force(potentials, 0)[0]
    assert torch.isfinite(posterior.log_likelihood).all()
    assert abs(posterior.log_likelihood[0] - brute_log_z) < 1e-9
    assert not torch.isnan(posterior.gamma).any()


def test_long_chain_stays_finite():
    # T = 10^5 steps of strongly peaked likelihoods: no underflow in either smoother.
    generator = torch.Generator().manual_seed(0)
    steps, k = 100_000, 3
    potentials = HMMPotentials(
        torch.log_softmax(torch.randn(1, k, dtype=torch.float64, generator=generator), -1),
        torch.log_softmax(torch.randn(1, steps - 1, k, k, dtype=torch.float64, generator=generator), -1),
        -50 * torch.rand(1, steps, k, dtype=torch.float64, generator=generator),
        torch.ones(1, steps, dtype=torch.bool),
    )
    a = forward_backward(potentials, method="kernel")
    b = forward_backward(potentials, method="scan")
    assert torch.isfinite(a.log_likelihood).all()
    assert abs(a.log_likelihood - b.log_likelihood).item() < 1e-8 * abs(a.log_likelihood).item()
    torch.testing.assert_close(a.gamma.sum(-1), torch.ones(1, steps, dtype=torch.float64))


def test_kernel_is_exact_when_a_pruned_path_becomes_the_only_good_one():
    # Left-to-right chain: the data first favour phase 1 by 800 nats per step, then
    # make it 5000 nats per step worse. Probability space would have dropped phase 0
    # (relative probability e^-800) and can never return to it; the answer must be exact.
    steps = 10
    log_likelihood = torch.zeros(1, steps, 2, dtype=torch.float64)
    log_likelihood[0, :5, 0] = -800.0
    log_likelihood[0, 5:, 1] = -5000.0
    log_transition = torch.log(torch.tensor([[0.9, 0.1], [0.0, 1.0]], dtype=torch.float64)).expand(1, steps - 1, 2, 2)
    potentials = HMMPotentials(
        torch.log(torch.tensor([[0.5, 0.5]], dtype=torch.float64)), log_transition.clone(), log_likelihood,
        torch.ones(1, steps, dtype=torch.bool),
    )
    brute_log_z, brute_gamma, _, _, _, _ = brute_force(potentials, 0)
    posterior = forward_backward(potentials, method="kernel")
    assert abs(posterior.log_likelihood[0] - brute_log_z) < 1e-9 * abs(brute_log_z)
    torch.testing.assert_close(posterior.gamma[0], brute_gamma, atol=TOLERANCE, rtol=0)
