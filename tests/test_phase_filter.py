"""The streaming filter equals the offline forward pass and tracks sampled phases."""

import numpy as np
import pytest
import torch

import inference
import phasemodels as pm
from phasemodels.synthetic import reference_model, sample_demonstrations


@pytest.fixture(scope="module")
def truth_and_demos():
    truth = reference_model(3)
    return truth, sample_demonstrations(truth, 2, 801, seed=11)


# Third-order dynamics need the filter's history of samples, mirrored with each step.
HISTORY = dict(dynamics_order=3, mirror="x", sticking=True)


@pytest.mark.parametrize(
    "features, options",
    [("force", {}), ("state", {}), ("force+state", {}), ("none", {}), ("force", HISTORY)],
    ids=["force", "state", "force+state", "none", "force-order3+mirror+sticking"],
)
def test_filter_equals_the_offline_forward_pass(truth_and_demos, features, options):
    _, demos = truth_and_demos
    model = pm.InputDrivenARHMM(3, features, **options, preset="paper")
    inference.fit_em(model, demos, restarts=1, seed=0, max_iter=20, tol=1e-3)
    demo = demos[1]
    offline = inference.filtered(model, demo)
    phase_filter = inference.PhaseFilter(model)
    predicted, filtered = [], []
    # The offline 'state' features use the demonstration's own final state as goal; online, the model's.
    model.goal = torch.as_tensor(demo.state[-1])
    for t in range(demo.num_samples):
        predicted.append(phase_filter.update(demo.state[t], demo.wrench[t]))
        if t > 0:
            filtered.append(phase_filter.filtered)
    steps = demo.num_samples - 1
    # Same float64 operations in a different grouping: agreement to round-off.
    torch.testing.assert_close(torch.stack(predicted[:steps]), offline.predicted, atol=1e-10, rtol=0)
    torch.testing.assert_close(torch.stack(filtered), offline.filtered, atol=1e-10, rtol=0)
    assert abs(phase_filter.log_likelihood - float(offline.log_likelihood)) < 1e-8 * abs(phase_filter.log_likelihood)


def test_filtered_phase_is_right_on_sampled_data(truth_and_demos):
    truth, demos = truth_and_demos
    # With the true parameters, the causal filter must follow the true phase on >= 90 % of steps.
    result = inference.filtered(truth, demos)
    correct = total = 0
    for n, demo in enumerate(demos):
        steps = demo.num_samples - 1
        correct += int((result.filtered[n, :steps].argmax(-1).numpy() == demo.phase[:-1]).sum())
        total += steps
    assert correct / total >= 0.9


def test_reset_starts_a_new_run(truth_and_demos):
    truth, demos = truth_and_demos
    phase_filter = inference.PhaseFilter(truth)
    first = phase_filter.update(demos[0].state[0], demos[0].wrench[0])
    phase_filter.update(demos[0].state[1], demos[0].wrench[1])
    phase_filter.reset()
    again = phase_filter.update(demos[0].state[0], demos[0].wrench[0])
    torch.testing.assert_close(first, again, atol=0, rtol=0)
    assert phase_filter.filtered is None
