"""The Pyro model against exact inference: same log marginal likelihood, same MAP path."""

import subprocess
import sys

import pyro
import pyro.distributions as dist
import pytest
import torch
from pyro import poutine
from pyro.infer import TraceEnum_ELBO, infer_discrete

import inference
from phasemodels import Demonstration, InputDrivenARHMM
from phasemodels.pyro_model import ARHMMPyroModel, em_log_prior
from phasemodels.synthetic import reference_model, sample_demonstrations

# float64 round-off of sums over a few hundred steps of log densities of size ~10:
# the two paths reduce in different orders, so they agree to ~1e-12, far inside 1e-8.
LOG_LIKELIHOOD_TOLERANCE = 1e-8
# The scan smoother (equal to the compiled kernel, see test_messages): the kernel's
# OpenMP threads would slow every later small tensor operation on a busy machine.
SMOOTHER = "scan"


def truncated(demo: Demonstration, length: int) -> Demonstration:
    return Demonstration(
        time=demo.time[:length], state=demo.state[:length], wrench=demo.wrench[:length], phase=demo.phase[:length],
        name=f"{demo.name} (first {length})", state_names=demo.state_names, wrench_names=demo.wrench_names,
    )


def fitted_model(lengths, seed=0, **options):
    """A model a few EM iterations into a fit of demonstrations of ``lengths`` samples (unequal: padding and masks)."""
    demos = sample_demonstrations(reference_model(3), len(lengths), max(lengths), seed)
    demos = [truncated(demo, length) for demo, length in zip(demos, lengths)]
    model = InputDrivenARHMM(3, **options, preset="paper")
    data = model.prepare(demos)
    model.initialize(data, torch.Generator().manual_seed(seed))
    return model, data


def observation_log_prob(trace):
    node = trace.nodes["observations"]
    return node["fn"].log_prob(node["value"])


@pytest.mark.parametrize(
    "options", [{}, {"wrench_observation": True}, {"wrench_observation": True, "wrench_dof": 4.0}, {"ordered": True}], ids=str
)
@pytest.mark.parametrize("bayesian", [False, True], ids=["param", "sample"])
def test_log_marginal_likelihood_equals_forward_pass(options, bayesian):
    model, data = fitted_model([150, 90, 120], **options)
    exact = inference.forward_backward(model.potentials(data), method=SMOOTHER).log_likelihood
    pyro_model = ARHMMPyroModel(model, data, bayesian=bayesian)
    pyro.clear_param_store()
    runnable = poutine.condition(pyro_model, data=pyro_model.initial_sites()) if bayesian else pyro_model
    log_prob = observation_log_prob(poutine.trace(runnable).get_trace())
    assert log_prob.shape == exact.shape
    torch.testing.assert_close(log_prob.detach(), exact, rtol=0, atol=LOG_LIKELIHOOD_TOLERANCE)


def test_sites_round_trip_to_buffers():
    model, data = fitted_model([80, 60], wrench_observation=True)
    pyro_model = ARHMMPyroModel(model, data)
    state = pyro_model.state_from_sites(pyro_model.initial_sites())
    buffers = model.state_dict()
    assert set(state) == set(pyro_model.state_keys)
    for key, value in state.items():
        # A standardisation and its inverse: round-off relative to each buffer's scale.
        torch.testing.assert_close(value, buffers[key], rtol=1e-10, atol=1e-12 * float(buffers[key].abs().max()))


def test_load_writes_every_view_of_a_buffer():
    model, data = fitted_model([80, 60])
    pyro_model = ARHMMPyroModel(model, data)
    sites = pyro_model.initial_sites()
    sites["offset"] = sites["offset"] + 0.5
    state = pyro_model.state_from_sites(sites)
    pyro_model.load(state)
    # model.dynamics is also model.emissions[0]: both names must see the new values.
    assert torch.equal(model.state_dict()["emissions.0.input_matrix"], state["emissions.0.input_matrix"])
    assert torch.equal(model.dynamics.input_matrix, state["emissions.0.input_matrix"])


def test_log_prior_factor_is_em_log_prior():
    model, data = fitted_model([80, 60])
    pyro.clear_param_store()
    trace = poutine.trace(ARHMMPyroModel(model, data, bayesian=False)).get_trace()
    factor = trace.nodes["log_prior"]["fn"].log_prob(trace.nodes["log_prior"]["value"])
    # The same function at the same values.
    torch.testing.assert_close(factor.detach(), model.log_prior(), rtol=1e-12, atol=0)
    assert float(em_log_prior(model, ARHMMPyroModel(model, data).buffer_state())) == pytest.approx(float(model.log_prior()))


def test_enumerated_model_agrees_with_trace_enum_elbo():
    """TraceEnum_ELBO on the explicit-phase model is an independent oracle for the marginal."""
    model, data = fitted_model([25, 18])
    exact = inference.forward_backward(model.potentials(data), method=SMOOTHER).log_likelihood.sum()
    pyro_model = ARHMMPyroModel(model, data)
    loss = TraceEnum_ELBO(max_plate_nesting=1).loss(pyro_model.enumerated_model, lambda: None)
    assert -loss == pytest.approx(float(exact), rel=0, abs=LOG_LIKELIHOOD_TOLERANCE)


@pytest.mark.parametrize("options", [{}, {"ordered": True}], ids=str)
def test_infer_discrete_map_equals_viterbi(options):
    model, data = fitted_model([30, 22], seed=1, **options)
    paths, _ = inference.most_likely_path(model.potentials(data))
    pyro_model = ARHMMPyroModel(model, data)
    decoded = infer_discrete(pyro_model.enumerated_model, first_available_dim=-2, temperature=0)
    trace = poutine.trace(decoded).get_trace()
    phases = torch.stack([trace.nodes[f"phase_{t}"]["value"] for t in range(data.mask.shape[1])], -1)
    mask = data.mask
    assert torch.equal(phases[mask], paths[mask])


def test_default_priors_cover_every_site_and_can_be_replaced():
    model, data = fitted_model([60, 50])
    pyro_model = ARHMMPyroModel(model, data, bayesian=True)
    assert set(pyro_model.priors) == set(pyro_model.site_shapes)
    shape = pyro_model.site_shapes["offset"]
    tight = dist.Normal(torch.zeros(shape, dtype=torch.float64), 0.1).to_event(2)
    replaced = ARHMMPyroModel(model, data, bayesian=True, priors={"offset": tight})
    assert replaced.priors["offset"] is tight
    with pytest.raises(ValueError, match="unknown site"):
        ARHMMPyroModel(model, data, bayesian=True, priors={"velocity": tight})
    with pytest.raises(ValueError, match="event shape"):
        ARHMMPyroModel(model, data, bayesian=True, priors={"coefficients": tight})
    with pytest.raises(ValueError, match="priors must be"):
        ARHMMPyroModel(model, data, bayesian=True, priors="flat")


def test_unbuilt_model_is_rejected():
    model, data = fitted_model([40])
    with pytest.raises(ValueError, match="no parameters yet"):
        ARHMMPyroModel(InputDrivenARHMM(3, preset="paper"), data)


def test_exact_inference_never_imports_pyro():
    code = "import sys, inference, phasemodels; print('pyro' in sys.modules)"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "False"
