"""The compiled CPU kernels give what the torch code they stand in for gives.

Float64 CPU tensors outside autograd take :mod:`inference.kernels`; tensors that
need gradients take the torch code (which is also what other devices run). Each
test computes both on the same inputs: with ``requires_grad`` for the torch side.
"""

import pytest
import torch

import inference
from inference import dispatch
from inference.softmax_regression import _bind, _CompiledSums, _count_sums, _sample_passes


@pytest.fixture(autouse=True)
def compiled_for_small_inputs(monkeypatch):
    """The kernels normally start at dispatch.MIN_SAMPLES samples; these inputs are smaller."""
    monkeypatch.setattr(dispatch, "MIN_SAMPLES", 1)
    assert dispatch.use_compiled(2, torch.zeros(2))


def _features(n, d, generator, scale=3.0):
    return torch.cat([scale * torch.randn(n, d - 1, generator=generator), torch.ones(n, 1)], -1)


def test_softmax_log_probabilities_match_torch_with_structural_zeros():
    generator = torch.Generator().manual_seed(0)
    features = _features(500, 4, generator)
    weights = 20 * torch.randn(3, 3, 4, generator=generator)  # logits of order 100: the shift matters
    allowed = torch.ones(3, 3, dtype=torch.bool).triu()
    compiled = inference.softmax_log_probabilities(features, weights, allowed)
    reference = inference.softmax_log_probabilities(features, weights.clone().requires_grad_(), allowed).detach()
    assert torch.equal(torch.isinf(compiled), ~allowed.expand(500, 3, 3))
    finite = allowed.expand(500, 3, 3)
    # Both are exact log-softmax in float64; they differ only in summation order.
    torch.testing.assert_close(compiled[finite], reference[finite], rtol=0, atol=1e-12)


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "torch"])
def test_newton_passes_are_the_autograd_derivatives_of_the_objective(compiled):
    generator = torch.Generator().manual_seed(1)
    n, rows, classes, dim = 400, 3, 3, 4
    features = _features(n, dim, generator)
    allowed = torch.ones(rows, classes, dtype=torch.bool).triu()
    counts = torch.rand(n, rows, classes, generator=generator) * allowed
    counts[:50] = 0.0  # samples that carry no weight in some rows
    free = allowed.clone()
    free[torch.arange(rows), torch.arange(rows)] = False
    weights = 0.3 * torch.randn(rows, classes, dim, generator=generator) * free[..., None]
    if compiled:
        class_sums, totals = _count_sums(features, counts)
        passes = _bind(_CompiledSums(features, totals, allowed, free), class_sums)
    else:
        passes = _sample_passes(features, counts, allowed)
    every = torch.ones(rows, dtype=torch.bool)
    result = passes(weights, every, every, True)

    def expected_log_likelihood(w):
        log_probs = inference.softmax_log_probabilities(features, w, allowed)
        return torch.where(counts > 0, counts * log_probs, torch.zeros_like(log_probs)).sum()

    at = weights.clone().requires_grad_()
    value = expected_log_likelihood(at)
    (autograd_gradient,) = torch.autograd.grad(value, at)
    autograd_hessian = torch.autograd.functional.hessian(expected_log_likelihood, weights)
    # Sums of 400 terms of order 1-10 in float64: agreement to 1e-9 is round-off.
    torch.testing.assert_close(result.fit.sum(), value.detach(), rtol=1e-12, atol=1e-9)
    torch.testing.assert_close(result.score * free[..., None], autograd_gradient * free[..., None], rtol=0, atol=1e-9)
    flat_free = free[..., None].expand(-1, -1, dim).reshape(rows, -1)
    for r in range(rows):
        block = -autograd_hessian[r, :, :, r].reshape(classes * dim, classes * dim)
        keep = flat_free[r]
        torch.testing.assert_close(result.curvature[r][keep][:, keep], block[keep][:, keep], rtol=0, atol=1e-9)
    torch.testing.assert_close(result.log_probs, inference.softmax_log_probabilities(features, weights, allowed), rtol=0, atol=1e-13)


def test_whitened_residual_log_density_matches_torch_on_strided_inputs():
    generator = torch.Generator().manual_seed(2)
    samples = torch.randn(4, 31, 9, generator=generator)
    regressors, inputs, targets = samples[:, :-1, :3], samples[:, :-1, 3:6], samples[:, 1:, 6:]  # views, not copies
    whitening = torch.randn(5, 3, 10, generator=generator)
    constant = torch.randn(5, generator=generator)
    compiled = inference.whitened_residual_log_density(regressors, inputs, targets, whitening, constant)
    reference = inference.whitened_residual_log_density(regressors, inputs, targets, whitening.clone().requires_grad_(), constant)
    columns = torch.cat([regressors, inputs, torch.ones(4, 30, 1), targets], -1)
    direct = constant - 0.5 * torch.einsum("kic,ntc->ntki", whitening, columns).square().sum(-1)
    torch.testing.assert_close(compiled, reference.detach(), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(compiled, direct, rtol=1e-12, atol=1e-12)


def test_kernel_smoother_is_exact_when_transition_potentials_would_overflow():
    generator = torch.Generator().manual_seed(3)
    log_initial = torch.randn(3, 2, generator=generator)
    # Unnormalised potentials whose exp overflows: the kernel shifts each step by its largest entry.
    log_transition = 800 + torch.randn(3, 5, 2, 2, generator=generator)
    log_transition[0] = torch.randn(5, 2, 2, generator=generator).log_softmax(-1)
    log_likelihood = torch.randn(3, 6, 2, generator=generator)
    mask = torch.ones(3, 6, dtype=torch.bool)
    potentials = inference.HMMPotentials(log_initial, log_transition, log_likelihood, mask)
    kernel = inference.forward_backward(potentials, method="kernel")
    scan = inference.forward_backward(potentials, method="scan")
    torch.testing.assert_close(kernel.log_likelihood, scan.log_likelihood, rtol=1e-12, atol=1e-10)
    torch.testing.assert_close(kernel.gamma, scan.gamma, rtol=0, atol=1e-10)
    torch.testing.assert_close(kernel.xi, scan.xi, rtol=0, atol=1e-10)


def test_vectorised_exponential_is_within_an_ulp_of_the_c_library():
    import math

    import numpy as np

    from inference.kernels import exp_nonpositive

    values = np.concatenate([-np.random.default_rng(4).uniform(0, 30, 2000), np.linspace(-746, 0, 2001)])
    for x in values:
        assert abs(exp_nonpositive(x) - math.exp(x)) <= 2.3e-16 * math.exp(x) + 5e-324
    assert exp_nonpositive(0.0) == 1.0
    assert exp_nonpositive(-np.inf) == 0.0 and exp_nonpositive(-800.0) == 0.0
    assert math.isnan(exp_nonpositive(np.nan))


def test_vectorised_logarithm_is_within_an_ulp_of_the_c_library():
    import math

    import numpy as np

    from inference.kernels import log_positive

    rng = np.random.default_rng(6)
    values = np.concatenate([
        rng.uniform(1, 10, 2000),  # what the kernels take: sums of exponentials, at least 1
        np.exp(rng.uniform(-708, 709, 2000)),
        rng.uniform(0, 1, 200) * 2.2250738585072014e-308,  # subnormals
        1 + rng.uniform(-1e-6, 1e-6, 200),
        [5e-324, 0.5, 1.0, 2.0, math.sqrt(2), np.nextafter(math.sqrt(2), 2), 1.7976931348623157e308],
    ])
    for x in values:
        assert abs(log_positive(x) - math.log(x)) <= np.spacing(abs(math.log(x))), x
    assert log_positive(1.0) == 0.0


def test_newton_fit_takes_back_the_log_probabilities_it_returns():
    generator = torch.Generator().manual_seed(7)
    n, rows, classes, dim = 500, 3, 3, 4
    features = _features(n, dim, generator)
    allowed = torch.ones(rows, classes, dtype=torch.bool).triu()
    counts = torch.rand(rows, n, classes, generator=generator) * allowed[:, None]
    reference, precision = torch.arange(rows), torch.full((dim,), 0.1)
    free = allowed.clone()
    free[reference, reference] = False
    start = 0.5 * torch.randn(rows, classes, dim, generator=generator) * free[..., None]
    fit = inference.fit_softmax_regression(features, counts, start, reference, precision, allowed)
    given = inference.fit_softmax_regression(
        features, counts, start, reference, precision, allowed,
        log_probabilities=inference.softmax_log_probabilities(features, start, allowed),
    )
    # Exact log-softmax either way: only the order of float64 sums differs.
    torch.testing.assert_close(fit.log_probabilities, inference.softmax_log_probabilities(features, fit.weights, allowed), rtol=0, atol=1e-12)
    assert given.iterations == fit.iterations
    torch.testing.assert_close(given.weights, fit.weights, rtol=0, atol=1e-12)
    torch.testing.assert_close(given.log_probabilities, fit.log_probabilities, rtol=0, atol=1e-12)


def test_padded_regression_matches_the_regression_of_the_gathered_valid_steps():
    from inference.regression import padded_weighted_linear_regression

    generator = torch.Generator().manual_seed(5)
    samples = 10 + torch.randn(3, 41, 8, generator=generator)
    regressors, inputs, targets = samples[:, :-1, :3], samples[:, :-1, 3:5], samples[:, 1:, 5:]  # strided views
    mask = torch.arange(40)[None] < torch.tensor([40, 25, 7])[:, None]
    weights = torch.rand(3, 40, 4, generator=generator)
    weights[~mask] = torch.nan  # padding is left out, whatever its weights
    precision, scale = torch.rand(5, generator=generator), 0.1 * torch.eye(3)
    shift = torch.cat([regressors[mask].mean(0), inputs[mask].mean(0), targets[mask].mean(0)])
    compiled = padded_weighted_linear_regression(regressors, inputs, targets, weights, mask, precision, scale, shift)
    torch_path = padded_weighted_linear_regression(
        regressors, inputs, targets, weights.clone().requires_grad_(), mask, precision, scale, shift
    )
    stacked = torch.cat([regressors[mask], inputs[mask]], -1)
    gathered = inference.weighted_linear_regression(stacked, targets[mask], weights[mask].T, precision, scale)
    for value, reference, direct in zip(compiled, torch_path, gathered):
        torch.testing.assert_close(value, reference.detach(), rtol=1e-11, atol=1e-12)
        torch.testing.assert_close(value, direct, rtol=1e-11, atol=1e-12)


def _chain_potentials(generator, early: bool, ordered: bool):
    """Random potentials of four chains of different lengths (padding filled with garbage)."""
    n, t, k = 4, 60, 4
    log_transition = torch.log_softmax(3 * torch.randn(n, t - 1, k, k, generator=generator), -1)
    if ordered:  # structural zeros: phases only move forward
        log_transition = log_transition.masked_fill(~torch.ones(k, k, dtype=torch.bool).triu(), -torch.inf)
        log_initial = torch.tensor([0.0, -torch.inf, -torch.inf, -torch.inf]).expand(n, k).clone()
    else:
        log_initial = torch.log_softmax(torch.randn(n, k, generator=generator), -1)
    log_likelihood = 5 * torch.randn(n, t, k, generator=generator)
    mask = torch.arange(t) < torch.tensor([60, 41, 2, 1])[:, None]
    log_early = 2 * torch.randn(n, t, k, generator=generator) if early else None
    return inference.HMMPotentials(log_initial, log_transition, log_likelihood, mask, log_early)


@pytest.mark.parametrize("ordered", [False, True], ids=["dense", "ordered"])
@pytest.mark.parametrize("early", [False, True], ids=["late", "early"])
def test_filter_and_viterbi_kernels_match_torch(early, ordered):
    potentials = _chain_potentials(torch.Generator().manual_seed(3 + 2 * early + ordered), early, ordered)
    compiled_filter = inference.forward_filter(potentials)
    compiled_paths, compiled_joint = inference.most_likely_path(potentials)
    with dispatch.torch_only():
        reference_filter = inference.forward_filter(potentials)
        reference_paths, reference_joint = inference.most_likely_path(potentials)
    # Both run the same recursions in float64 log space; they differ only in summation order.
    for compiled, reference in zip(compiled_filter[:3], reference_filter[:3]):
        torch.testing.assert_close(compiled, reference, rtol=0, atol=1e-12)
    # Continuous random potentials have no ties, so the paths are exactly the same.
    assert torch.equal(compiled_paths, reference_paths)
    torch.testing.assert_close(compiled_joint, reference_joint, rtol=1e-14, atol=0)


def test_fused_exponential_is_within_an_ulp_of_the_c_library():
    import math

    import numpy as np

    from inference.kernels import exp_nonpositive, exp_nonpositive_fused

    values = np.concatenate([-np.random.default_rng(8).uniform(0, 30, 2000), np.linspace(-746, 0, 2001)])
    for x in values:
        assert abs(exp_nonpositive_fused(x) - math.exp(x)) <= 2.3e-16 * math.exp(x) + 5e-324
        assert abs(exp_nonpositive_fused(x) - exp_nonpositive(x)) <= 2.3e-16 * math.exp(x) + 5e-324
    assert exp_nonpositive_fused(0.0) == 1.0
    assert exp_nonpositive_fused(-np.inf) == 0.0 and exp_nonpositive_fused(-800.0) == 0.0
    assert math.isnan(exp_nonpositive_fused(np.nan))


def test_ordered_bits_give_the_float_order():
    import numba
    import numpy as np

    from inference.kernels import _ordered_bits

    @numba.njit
    def extremes(values):
        bits = values.view(np.int64)
        largest, smallest = np.int64(-0x7FFFFFFFFFFFFFFF), np.int64(0x7FFFFFFFFFFFFFFF)
        for e in range(bits.shape[0]):
            key = _ordered_bits(bits[e])
            largest = key if key > largest else largest
            smallest = key if key < smallest else smallest
        return np.int64(_ordered_bits(largest)).view(np.float64), np.int64(_ordered_bits(smallest)).view(np.float64)

    rng = np.random.default_rng(9)
    for values in (rng.normal(size=100) * 1e3, -rng.random(7), rng.random(5) + 1e-300,
                   np.array([-np.inf, -0.0, 0.0, 5e-324, -5e-324, np.inf]), np.array([-3.0])):
        assert extremes(values) == (values.max(), values.min())
    assert np.isnan(extremes(np.array([1.0, np.nan, -1.0]))[0])  # NaN is not dropped
    assert np.isnan(extremes(np.array([1.0, -np.nan, -1.0]))[1])


def _long_potentials(num_states, lengths, seed):
    generator = torch.Generator().manual_seed(seed)
    n, t = len(lengths), max(lengths)
    return inference.HMMPotentials(
        torch.log_softmax(torch.randn(n, num_states, generator=generator, dtype=torch.float64), -1),
        torch.log_softmax(2 * torch.randn(n, t - 1, num_states, num_states, generator=generator, dtype=torch.float64), -1),
        3 * torch.randn(n, t, num_states, generator=generator, dtype=torch.float64),
        torch.arange(t) < torch.tensor(lengths)[:, None],
    )


# Lengths around the kernel's blocks of 128 steps and beyond the backward pass's prefetch
# distance (227 steps at K = 3, 20 at K = 10, 1 at K = 50).
@pytest.mark.parametrize("num_states,lengths", [(3, [300, 1, 2, 128, 129]), (10, [129, 1, 22, 128]), (50, [40, 3])], ids=str)
def test_kernel_smoother_matches_scan_across_blocks(num_states, lengths):
    potentials = _long_potentials(num_states, lengths, seed=num_states)
    kernel = inference.forward_backward(potentials, method="kernel")
    scan = inference.forward_backward(potentials, method="scan")
    torch.testing.assert_close(kernel.log_likelihood, scan.log_likelihood, rtol=1e-12, atol=1e-10)
    torch.testing.assert_close(kernel.gamma, scan.gamma, rtol=0, atol=1e-10)
    torch.testing.assert_close(kernel.xi, scan.xi, rtol=0, atol=1e-10)
    assert (kernel.gamma[~potentials.mask] == 0).all() and (kernel.xi[~potentials.mask[:, 1:]] == 0).all()


def test_kernel_smoother_sends_nan_potentials_to_log_space_and_keeps_the_other_chains():
    import numpy as np

    from inference.kernels import log_forward_backward

    potentials = _long_potentials(3, [50, 50, 50], seed=10)
    log_transition, log_likelihood = potentials.log_transition.clone(), potentials.log_likelihood.clone()
    log_transition[0, 20, 1, 2] = torch.nan
    log_likelihood[1, 30, 0] = torch.nan
    potentials = potentials._replace(log_transition=log_transition, log_likelihood=log_likelihood)
    kernel = inference.forward_backward(potentials, method="kernel")
    # The chains with NaN get the log-space recursion's answer, whatever it makes of NaN.
    gamma, xi, total = torch.zeros_like(kernel.gamma), torch.zeros_like(kernel.xi), torch.zeros_like(kernel.log_likelihood)
    arrays = (p.numpy() for p in (potentials.log_initial, log_transition, log_likelihood, potentials.mask.sum(-1)))
    log_forward_backward(*arrays, np.array([0, 1]), gamma.numpy(), xi.numpy(), total.numpy())
    for computed, expected in zip((kernel.log_likelihood, kernel.gamma, kernel.xi), (total, gamma, xi)):
        assert torch.equal(computed[:2].nan_to_num(), expected[:2].nan_to_num())
    clean = inference.HMMPotentials(*(p[2:] for p in potentials[:4]))
    scan = inference.forward_backward(clean, method="scan")
    torch.testing.assert_close(kernel.log_likelihood[2:], scan.log_likelihood, rtol=1e-12, atol=1e-10)
    torch.testing.assert_close(kernel.gamma[2:], scan.gamma, rtol=0, atol=1e-10)
    torch.testing.assert_close(kernel.xi[2:], scan.xi, rtol=0, atol=1e-10)


def test_kernel_smoother_does_not_depend_on_the_number_of_threads(monkeypatch):
    import numba

    if numba.config.NUMBA_NUM_THREADS < 2:
        pytest.skip("numba has a single thread")
    potentials = _long_potentials(4, [200, 150, 1, 200, 77], seed=11)
    results = []
    for threads in (1, 2):
        monkeypatch.setattr(torch, "get_num_threads", lambda: threads)  # what use_torch_threads() reads
        results.append(inference.forward_backward(potentials, method="kernel"))
    for one, two in zip(results[0][:3], results[1][:3]):
        assert torch.equal(one, two)  # each chain is one thread's: bit for bit
