"""Every inference path agrees with the others over every combination of options the configuration allows.

The combinations are generated from :data:`phasemodels.config.OPTIONS`: each structural
option takes its off value and one on value, and every product the configuration
accepts is a case (a combination it refuses is refused with one line, checked in
test_config). For each case:

- the numpy fast filter equals the torch filter (or refuses, naming the option);
- the smoother's phase posteriors and log-likelihood equal a brute-force sum over
  every path of the model's HMM states (sticking sub-states included);
- where the Pyro model honours the options, its marginal likelihood equals the
  forward pass, and otherwise it refuses them with one line naming them.
"""

from __future__ import annotations

import itertools
import warnings

import numpy as np
import pytest
import torch

import inference
import phasemodels as pm
from helpers.enumeration import enumerate_paths
from phasemodels.config import PRESETS, ModelConfig
from phasemodels.synthetic import reference_model, sample_demonstrations
from robot.fast_filter import FastPhaseFilter

# The off and on value of every structural option (the transition features, the
# hyperparameters and the start's k-means features change numbers, not structure).
VALUES = {
    "wrench_observation": (False, True),
    "wrench_dof": (None, 4.0),
    "mirror": (None, "x"),
    "ordered": (False, True),
    "min_duration": (1, 3),
    "sticking": (False, True),
    "dynamics_order": (1, 2),
}


def _allowed_combinations() -> list[dict]:
    cases = []
    for values in itertools.product(*VALUES.values()):
        options = dict(zip(VALUES, values))
        options["wrench_min_std"] = 0.2 if options["wrench_observation"] else 0.0
        try:
            PRESETS["paper"].replace(**options)
        except ValueError:
            continue
        cases.append(options)
    return cases


CASES = _allowed_combinations()


def _case_id(case: dict) -> str:
    """The options a case turns on, e.g. ``wrench_observation-wrench_dof=4.0-sticking``."""
    on = [(name, value) for name, value in case.items() if name in VALUES and value is not VALUES[name][0]]
    return "-".join(name if value is True else f"{name}={value}" for name, value in on) or "none"


IDS = [_case_id(case) for case in CASES]


@pytest.fixture(scope="module")
def demos():
    return sample_demonstrations(reference_model(2), 2, 40, seed=3)


@pytest.fixture(scope="module")
def models(demos):
    """The fitted model of each case, shared by the tests of that case."""
    cache: dict[str, pm.InputDrivenARHMM] = {}

    def model(options: dict) -> pm.InputDrivenARHMM:
        key = _case_id(options)
        if key not in cache:
            cache[key] = _model(options, demos)
        return cache[key]

    return model


def _model(options: dict, demos) -> pm.InputDrivenARHMM:
    """A 2-phase model with ``options``, two EM iterations away from its start (parameters that are not the start's)."""
    model = pm.InputDrivenARHMM(2, preset="paper", **options)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", inference.ConvergenceWarning)
        inference.fit_em(model, demos, restarts=1, seed=0, max_iter=2)
    model.goal = torch.as_tensor(demos[1].state[-1])  # the online features' goal: the offline one
    return model


def test_the_cases_cover_every_allowed_combination():
    # The wrench term: off, a Gaussian or a Student t (3); the mirror (2); the dynamics order (2);
    # ordering, minimum duration and sticking: unordered with or without sticking (2), ordered
    # with or without a minimum duration, with or without sticking (4).
    assert len(CASES) == 3 * 2 * 2 * 6 == len({tuple(case.items()) for case in CASES})
    assert all(isinstance(PRESETS["paper"].replace(**case), ModelConfig) for case in CASES)


@pytest.mark.parametrize("options", CASES, ids=IDS)
def test_fast_filter_equals_the_torch_filter(options, demos, models):
    model = models(options)
    if options["min_duration"] > 1:
        with pytest.raises(ValueError, match="minimum phase duration"):
            FastPhaseFilter(model)
        return
    reference, fast = inference.PhaseFilter(model), FastPhaseFilter(model)
    demo = demos[1]
    for t in range(demo.num_samples):
        expected = reference.update(demo.state[t], demo.wrench[t]).numpy()
        # The same float64 formulas grouped differently: agreement to round-off.
        np.testing.assert_allclose(fast.update(demo.state[t], demo.wrench[t]), expected, atol=1e-10, rtol=0)
    assert abs(fast.log_likelihood - reference.log_likelihood) <= 1e-10 * abs(reference.log_likelihood)


@pytest.mark.parametrize("options", CASES, ids=IDS)
def test_smoother_equals_enumeration_over_the_hmm_states(options, demos, models):
    """A 5-sample chain: (2 phases x 3 sub-states)^4 paths at most, scored from the model's own potentials.

    With a minimum duration d, a phase entered runs d steps at least, its forced steps
    drawing the sub-state from the transition conditioned on staying (inference.statespace).
    """
    model = models(options)
    demo = pm.Demonstration(demos[0].time[:5], demos[0].state[:5], demos[0].wrench[:5], name="short")
    potentials = model.potentials(model.prepare([demo]))
    log_initial, log_transition = potentials.log_initial[0].numpy(), potentials.log_transition[0].numpy()
    log_likelihood = potentials.log_likelihood[0].numpy()

    s, d = model.state_space.substates, model.min_duration

    def log_joint(path):
        total, run = log_initial[path[0]] + log_likelihood[0, path[0]], 1
        for t in range(1, len(path)):
            i, j = path[t - 1], path[t]
            if run < d:  # forced to stay
                if i // s != j // s:
                    return -np.inf
                block = log_transition[t - 1, i, (i // s) * s : (i // s + 1) * s]
                total += block[j % s] - np.logaddexp.reduce(block) if s > 1 else 0.0
                run += 1
            else:
                total += log_transition[t - 1, i, j]
                run = run + 1 if i // s == j // s else 1
            total += log_likelihood[t, j]
        return total

    enumeration = enumerate_paths(log_joint, model.num_hmm_states, demo.num_samples - 1)
    posterior = inference.posterior(model, demo)
    # Float64 sums of a few densities of order 10 nats: round-off far below these tolerances.
    assert abs(float(posterior.log_likelihood) - enumeration.log_z) < 1e-9 * abs(enumeration.log_z)
    gamma = enumeration.gamma(model.num_hmm_states).reshape(-1, model.n_phases, s).sum(-1)
    np.testing.assert_allclose(posterior.gamma.reshape(-1, model.n_phases).numpy(), gamma, atol=1e-9)


@pytest.mark.parametrize("options", CASES, ids=IDS)
def test_pyro_marginal_likelihood_equals_the_forward_pass_or_refuses(options, demos, models):
    pyro_model_module = pytest.importorskip("phasemodels.pyro_model")
    import pyro
    from pyro import poutine

    model = models(options)
    refused = pyro_model_module.unsupported_options(model.config)
    if refused:
        with pytest.raises(NotImplementedError, match="not supported"):
            model.pyro_model(demos)
        return
    pyro_model = model.pyro_model(demos)
    pyro.clear_param_store()  # the parameter sites start from this model, not from an earlier case's
    exact = inference.forward_backward(model.potentials(pyro_model.data)).log_likelihood
    trace = poutine.trace(pyro_model).get_trace()
    node = trace.nodes["observations"]
    # Two reduction orders over 60-step chains of float64 densities: ~1e-12 apart.
    torch.testing.assert_close(node["fn"].log_prob(node["value"]).detach(), exact, rtol=0, atol=1e-8)
