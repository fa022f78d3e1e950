"""EM on the input-driven AR-HMM: monotone, recovers known parameters, scale-free, robust."""

import math
import subprocess
import sys

import numpy as np
import pytest
import torch

import inference
import phasemodels as pm
from inference import ConvergenceWarning
from phasemodels.metrics import best_permutation_accuracy
from phasemodels.synthetic import reference_model, sample_demonstrations


@pytest.fixture(scope="module")
def sampled():
    """K = 3, m = 3, force inputs, 5 demonstrations of 2000 steps, from known parameters."""
    truth = reference_model(3)
    return truth, sample_demonstrations(truth, 5, 2001, seed=1)


@pytest.fixture(scope="module")
def fitted(sampled):
    truth, demos = sampled
    model = pm.InputDrivenARHMM(3, preset="paper")
    result = inference.fit_em(model, demos, restarts=2, seed=0)
    return model, result


def stacked_accuracy(model, demos):
    paths = inference.viterbi(model, demos)
    truth = np.concatenate([d.phase[:-1] for d in demos])
    predicted = np.concatenate([paths[n, : d.num_samples - 1].numpy() for n, d in enumerate(demos)])
    return best_permutation_accuracy(truth, predicted, model.n_phases), predicted


def test_em_never_decreases_the_objective(sampled):
    _, demos = sampled
    model = pm.InputDrivenARHMM(3, l2=0.1, preset="paper")
    # A poor start (one restart, k-means on velocity and force) so that EM has work to do.
    result = inference.fit_em(model, demos[:2], restarts=1, seed=5, tol=1e-9)
    history = np.array(result.history)
    # Round-off of float64 sums over 4000 steps of log densities of order 10: ~1e-9 relative.
    assert np.all(np.diff(history) >= -1e-9 * np.abs(history[1:]))
    assert result.converged


def test_segmentation_and_offset_velocities_are_recovered(sampled, fitted):
    truth, demos = sampled
    model, result = fitted
    accuracy, predicted = stacked_accuracy(model, demos)
    assert accuracy >= 0.95
    # Match learned phases to true ones, then compare the offset velocities B_k[:, -1].
    labels = np.concatenate([d.phase[:-1] for d in demos])
    confusion = np.zeros((3, 3))
    np.add.at(confusion, (labels, predicted), 1)
    from scipy.optimize import linear_sum_assignment

    rows, cols = linear_sum_assignment(-confusion)
    states = np.concatenate([d.state[:-1] for d in demos])
    wrench = np.concatenate([d.wrench[:-1] for d in demos])
    regressors = np.concatenate([states, wrench, np.ones((len(states), 1))], 1)
    noise = float(truth.dynamics.scale_tril[0, 0, 0])
    for true_phase, learned_phase in zip(rows, cols):
        design = regressors[labels == true_phase]
        # Least-squares standard error of the intercept given this phase's design matrix.
        standard_error = noise * math.sqrt(np.linalg.inv(design.T @ design)[-1, -1])
        error = (model.dynamics.input_matrix[learned_phase, :, -1] - truth.dynamics.input_matrix[true_phase, :, -1]).abs()
        # Five standard errors: a Gaussian estimate exceeds this with probability < 1e-6 per axis.
        assert error.max() < 5 * standard_error, (true_phase, error, standard_error)


def test_fit_is_the_same_in_millimetres(sampled, fitted):
    _, demos = sampled
    model, result = fitted
    scaled = [pm.Demonstration(d.time, 1000 * d.state, d.wrench, d.phase, d.name) for d in demos]
    model_mm = pm.InputDrivenARHMM(3, preset="paper")
    result_mm = inference.fit_em(model_mm, scaled, restarts=2, seed=0)
    # Changing units multiplies each step's density by 1000^-m: an exact shift of the log-likelihood.
    shift = result.num_steps * 3 * math.log(1000.0)
    assert abs(result_mm.log_likelihood - (result.log_likelihood - shift)) < 1e-6 * abs(result.log_likelihood)
    assert torch.equal(inference.viterbi(model, demos), inference.viterbi(model_mm, scaled))


def test_restarts_keep_the_best(sampled):
    _, demos = sampled
    model = pm.InputDrivenARHMM(3, preset="paper")
    result = inference.fit_em(model, demos[:2], restarts=3, seed=2, tol=1e-4)
    assert result.restart_objectives[result.best_restart] == max(result.restart_objectives)
    assert abs(result.objective - max(result.restart_objectives)) < 1e-6 * abs(result.objective)


def test_non_convergence_warns_and_is_recorded(sampled):
    _, demos = sampled
    model = pm.InputDrivenARHMM(3, preset="paper")
    with pytest.warns(ConvergenceWarning):
        result = inference.fit_em(model, demos[:1], restarts=1, max_iter=1, tol=0.0)
    assert not result.converged


class StarvedPhaseModel(pm.InputDrivenARHMM):
    """Initialises phase 3 a metre per step away from any data, so it gets no weight."""

    def initialize(self, data, generator):
        super().initialize(data, generator)
        self.dynamics.input_matrix[3, :, -1] = 1.0


def test_a_phase_without_data_is_reseeded_not_nan(sampled):
    _, demos = sampled
    model = StarvedPhaseModel(4, preset="paper")
    result = inference.fit_em(model, demos[:1], restarts=1, seed=0, max_iter=300)
    assert (0, 0, 3) in result.reseeded
    assert math.isfinite(result.log_likelihood)
    assert all(torch.isfinite(v).all() for v in model.state_dict().values())
    posterior = inference.posterior(model, demos[0])
    assert torch.isfinite(posterior.gamma).all()
    assert posterior.gamma[:, 3].sum() >= 3.0  # the re-seeded phase keeps data


def test_long_demonstration_has_a_finite_log_likelihood(fitted):
    model, _ = fitted
    rng = np.random.default_rng(0)
    steps = 100_000
    state = np.cumsum(rng.normal(0, 1e-4, (steps + 1, 3)), 0)
    wrench = rng.normal(0, 1, (steps + 1, 3)) + np.array([0, 0, 5.0])
    demo = pm.Demonstration(np.arange(steps + 1) * 0.01, state, wrench, name="long")
    posterior = inference.posterior(model, demo)
    assert math.isfinite(float(posterior.log_likelihood))
    assert torch.isfinite(posterior.gamma).all()


def test_results_are_reproducible(sampled):
    _, demos = sampled
    a = inference.fit_em(pm.InputDrivenARHMM(3, preset="paper"), demos[:2], restarts=2, seed=7)
    b = inference.fit_em(pm.InputDrivenARHMM(3, preset="paper"), demos[:2], restarts=2, seed=7)
    assert a.history == b.history


def test_inference_imports_no_project_package_and_no_pyro():
    code = (
        "import sys, inference; "
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('phasemodels', 'robot', 'pyro')); "
        "print(bad); sys.exit(1 if bad else 0)"
    )
    completed = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert completed.returncode == 0, completed.stdout + completed.stderr


def test_phasemodels_does_not_import_robot():
    code = "import sys, phasemodels; sys.exit(1 if any(m.split('.')[0] == 'robot' for m in sys.modules) else 0)"
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


BAD_DEMOS = {
    "nan": dict(state=np.array([[0.0, 0, 0], [np.nan, 0, 0], [0, 0, 0]]), message="non-finite value"),
    "inf wrench": dict(wrench=np.array([[0.0, 0, 0], [0, np.inf, 0], [0, 0, 0]]), message="non-finite value"),
    "too few samples": dict(time=np.array([0.0, 0.01]), state=np.zeros((2, 3)), wrench=np.zeros((2, 3)), message="at least 3"),
    "mismatched lengths": dict(wrench=np.zeros((4, 3)), message="wrench has 4 rows"),
    "wrong dimension": dict(state=np.zeros((3, 3, 1)), message="3 dimensions"),
    "unsorted time": dict(time=np.array([0.0, 0.02, 0.01]), message="not strictly increasing"),
}


@pytest.mark.parametrize("case", sorted(BAD_DEMOS))
def test_bad_demonstrations_raise_one_value_error_naming_the_demo(case):
    arguments = dict(time=np.array([0.0, 0.01, 0.02]), state=np.zeros((3, 3)), wrench=np.zeros((3, 3)), name="demo-7")
    spec = dict(BAD_DEMOS[case])
    message = spec.pop("message")
    arguments.update(spec)
    with pytest.raises(ValueError, match=message) as error:
        pm.Demonstration(**arguments)
    assert "demo-7" in str(error.value)


def test_data_that_does_not_match_the_model_is_refused_before_fitting(fitted):
    model, _ = fitted
    demo = pm.Demonstration(np.arange(5) * 0.01, np.zeros((5, 3)), np.zeros((5, 6)), name="torques.csv")
    with pytest.raises(ValueError, match="torques.csv"):
        inference.posterior(model, demo)
