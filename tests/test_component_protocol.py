"""The component protocol: every component's declarations describe its buffers, and the
consumers built on them (the Pyro sites, the fast filter's snapshots, BIC's counts) agree."""

from __future__ import annotations

import itertools
import warnings

import numpy as np
import pytest
import torch
from torch.distributions import biject_to

import inference
import phasemodels as pm
from phasemodels.components import Component, Emission, OnlineStep, free_parameter_count
from phasemodels.config import PRESETS
from phasemodels.sticking import StickingSubstate
from phasemodels.synthetic import reference_model, sample_demonstrations
from phasemodels.transitions import SoftmaxTransitions
from phasemodels.wrench_observation import WrenchObservation

pyro_model = pytest.importorskip("phasemodels.pyro_model")

# The off and on value of every structural option: all their combinations from the paper
# preset, and each preset with each option at each value.
VALUES = {
    "wrench_observation": (False, True),
    "wrench_dof": (None, 4.0),
    "wrench_min_std": (0.0, 0.2),
    "mirror": (None, "x"),
    "ordered": (False, True),
    "sticking": (False, True),
    "dynamics_order": (1, 3),
}
LAYOUTS = {"xyz-f": (("x", "y", "z"), ("fx", "fy", "fz")), "x-wrench": (("x",), ("fx", "fy", "fz", "tx", "ty", "tz"))}


def _configs() -> dict[str, pm.ModelConfig]:
    cases = [("paper", dict(zip(VALUES, values))) for values in itertools.product(*VALUES.values())]
    cases += [(preset, {name: value}) for preset in PRESETS for name, values in VALUES.items() for value in values]
    configs = {}
    for preset, options in cases:
        try:
            config = PRESETS[preset].replace(**options)
        except ValueError:  # a combination the configuration refuses
            continue
        configs.setdefault(f"{preset}-" + "-".join(f"{name}={value}" for name, value in options.items()), config)
    return configs


CONFIGS = _configs()


def built(config: pm.ModelConfig, layout: str = "xyz-f", num_phases: int = 3) -> pm.InputDrivenARHMM:
    return pm.InputDrivenARHMM(num_phases, preset=config).build(*LAYOUTS[layout])


def random_demo(layout: str, length: int = 40, seed: int = 0) -> pm.Demonstration:
    """A random walk with a random wrench in ``layout``."""
    rng = np.random.default_rng(seed)
    state_names, wrench_names = LAYOUTS[layout]
    state = np.cumsum(rng.normal(0, 1e-3, (length, len(state_names))), 0)
    wrench = rng.normal(0, 2.0, (length, len(wrench_names)))
    return pm.Demonstration(0.01 * np.arange(length), state, wrench, name="random", state_names=state_names, wrench_names=wrench_names)


@pytest.fixture(scope="module")
def demos():
    return sample_demonstrations(reference_model(2), 2, 60, seed=1)


def fitted(demos, **options) -> pm.InputDrivenARHMM:
    """A 2-phase model a few EM iterations into a fit (parameters away from their initial values)."""
    model = pm.InputDrivenARHMM(2, **options)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", inference.ConvergenceWarning)
        inference.fit_em(model, demos, restarts=1, seed=0, max_iter=3)
    return model


FITTED = {"contact": {}, "contact-gaussian-mirror": dict(wrench_dof=None, mirror="x"), "paper": dict(preset="paper")}


def test_the_configurations_cover_both_presets_and_every_option():
    assert {name.split("-")[0] for name in CONFIGS} == set(PRESETS)
    for option, values in VALUES.items():
        assert set(values) <= {getattr(config, option) for config in CONFIGS.values()}, option


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("name", CONFIGS)
def test_declarations_are_the_buffers_of_every_component(name, layout):
    model = built(CONFIGS[name], layout)
    for prefix, component in model.named_components():
        assert isinstance(component, Component), prefix
        declared = {parameter.name: parameter.shape for parameter in component.parameter_declarations()}
        buffers = {key: tuple(buffer.shape) for key, buffer in component.named_buffers(recurse=False)}
        assert declared == buffers, prefix
        assert list(declared) == list(buffers), f"{prefix}: declarations in the buffers' order"
    assert all(isinstance(component, Emission) for component in model.emissions)


@pytest.mark.parametrize("name", CONFIGS)
def test_free_parameter_counts_of_the_declarations_are_the_components_counts(name):
    model = built(CONFIGS[name], "x-wrench")
    for prefix, component in model.named_components():
        if isinstance(component, SoftmaxTransitions):  # reference classes and structural zeros are no freedom
            assert component.num_free_parameters() < free_parameter_count(component.parameter_declarations())
        else:
            assert component.num_free_parameters() == free_parameter_count(component.parameter_declarations()), prefix


@pytest.mark.parametrize("fit", FITTED)
def test_fitted_buffers_satisfy_their_declared_constraints(demos, fit):
    model = fitted(demos, **FITTED[fit])
    for prefix, component in model.named_components():
        for parameter in component.parameter_declarations():
            value = getattr(component, parameter.name)
            assert bool(parameter.constraint.check(value).all()), f"{prefix}.{parameter.name}: {parameter.constraint}"


@pytest.mark.parametrize("fit", FITTED)
def test_snapshots_hold_the_declared_buffers(demos, fit):
    model = fitted(demos, **FITTED[fit])
    for prefix, component in model.named_components():
        snapshot = component.snapshot()
        for parameter in component.parameter_declarations():
            buffer, array = getattr(component, parameter.name), snapshot[parameter.name]
            assert array.dtype == (np.float64 if buffer.is_floating_point() else buffer.numpy().dtype), parameter.name
            np.testing.assert_array_equal(array, buffer.numpy(), err_msg=f"{prefix}.{parameter.name}")
            assert not np.shares_memory(array, buffer.numpy()), f"{prefix}.{parameter.name}: a copy, not a view"


def test_numpy_densities_equal_the_torch_densities(demos):
    """Each emission term's numpy density of a step against its own torch log-likelihood of that step."""
    model = fitted(demos, wrench_dof=None)
    data = model.prepare(demos[:1])
    for component in model.emissions:
        expected = component.log_likelihood(data)[0]
        snapshot = component.snapshot()
        for t in (0, 7, 30):
            step = OnlineStep(
                data.state[0, t].numpy(), data.wrench[0, t].numpy(), data.increment[0, t].numpy(), data.lags[0, t].numpy()
            )
            np.testing.assert_allclose(type(component).numpy_log_density(snapshot, step), expected[t].numpy(), rtol=1e-12, atol=1e-9)


SUPPORTED = {name: config for name, config in CONFIGS.items() if pyro_model.unsupported_options(config) is None}


def test_some_configurations_are_supported_and_some_refused():
    assert 0 < len(SUPPORTED) < len(CONFIGS)


@pytest.mark.parametrize("name", SUPPORTED)
def test_pyro_state_keys_are_the_fitted_declarations_of_the_components(demos, name):
    model = pm.InputDrivenARHMM(2, preset=SUPPORTED[name])
    data = model.prepare(demos)
    model.initialize(data, torch.Generator().manual_seed(0))
    target = pyro_model.ARHMMPyroModel(model, data)
    declared = {
        f"{prefix}.{parameter.name}": parameter.shape
        for prefix, component in model.named_components()
        for parameter in component.parameter_declarations()
        if parameter.fitted
    }
    assert set(target.state_keys) == set(declared)
    sites = target.initial_sites()
    assert {key: tuple(value.shape) for key, value in sites.items()} == target.site_shapes
    state = target.state_from_sites(sites)
    assert {key: tuple(value.shape) for key, value in state.items()} == declared
    buffers = model.state_dict()
    for key, value in state.items():
        torch.testing.assert_close(value, buffers[key], rtol=1e-10, atol=1e-12 * float(buffers[key].abs().max()))


@pytest.mark.parametrize("name", [name for name in SUPPORTED if not CONFIGS[name].ordered])
def test_unconstrained_site_values_are_the_models_free_parameters(name):
    """BIC's count is the dimension of the space Pyro's sites move in (ordered models' sites keep
    the weights of transitions that cannot happen, which BIC does not count)."""
    model = built(SUPPORTED[name], "x-wrench")
    target = pyro_model.ARHMMPyroModel(model, model.prepare([random_demo("x-wrench")]))
    unconstrained = sum(biject_to(target.sites[key].support).inv(value).numel() for key, value in target.initial_sites().items())
    assert unconstrained == model.num_free_parameters()


def test_the_refusals_follow_from_the_components():
    assert pyro_model.unsupported_options(PRESETS["paper"]) is None
    refusals = {
        "sticking": (dict(sticking=True), "sticking=True not supported (it needs sticking=False)"),  # no sites
        "lags": (dict(dynamics_order=2), "dynamics_order=2 not supported (it needs dynamics_order=1)"),  # C_k has none
        "floor": (dict(wrench_observation=True, wrench_min_std=0.3), "wrench_min_std=0.3 not supported (it needs wrench_min_std=0.0)"),
        "duration": (dict(ordered=True, min_duration=3), "min_duration=3 not supported (it needs min_duration=1)"),
    }
    for options, message in refusals.values():
        assert pyro_model.unsupported_options(PRESETS["paper"].replace(**options)) == message


def test_a_component_without_sites_is_refused(monkeypatch):
    config = PRESETS["paper"].replace(wrench_observation=True)
    assert pyro_model.unsupported_options(config) is None
    monkeypatch.setattr(WrenchObservation, "pyro_sites", lambda self: None)
    refused = pyro_model.unsupported_options(config)
    assert refused == "wrench_observation=True not supported (it needs wrench_observation=False)"
    model = built(config)
    with pytest.raises(NotImplementedError, match=r"emissions\.1 \(WrenchObservation\), which has no Pyro sites"):
        pyro_model.ARHMMPyroModel(model, model.prepare([random_demo("xyz-f")]))


def test_a_component_no_option_removes_is_named_as_it_is(monkeypatch):
    monkeypatch.setattr(SoftmaxTransitions, "pyro_sites", lambda self: None)
    refused = pyro_model.unsupported_options(PRESETS["paper"].replace(sticking=True))
    assert refused == (
        "sticking=True not supported (it needs sticking=False); "
        "transitions (SoftmaxTransitions), which has no Pyro sites: not supported"
    )


def test_a_fitted_parameter_without_a_site_is_refused(monkeypatch):
    """Giving the sub-state chain sites that determine only some of its parameters leaves the others refused."""
    sites = built(PRESETS["paper"]).transitions.pyro_sites()
    partial = type(sites)((), {"scale_tril": torch.distributions.constraints.lower_cholesky}, sites.to_sites, sites.from_sites)
    monkeypatch.setattr(StickingSubstate, "pyro_sites", lambda self: partial)
    gaps = pyro_model.site_gaps(built(PRESETS["paper"].replace(sticking=True)))
    assert [(gap.rank, gap.key) for gap in gaps] == [
        (1, "sticking_state.log_sticking_next"), (1, "sticking_state.log_moving_next"), (1, "sticking_state.log_entry")
    ]
