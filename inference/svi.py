"""Stochastic variational inference over a model's parameters, with the phases summed out exactly.

Generic: the model hands over a Pyro model object (``model.pyro_model(data, ...)``)
that maps its sites to the model's ``state_dict`` entries; this module never
looks inside. Importing it imports Pyro, so :mod:`inference` loads it lazily.
"""

from __future__ import annotations

import copy
import sys
import time
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Protocol

import pyro
import pyro.optim
import torch
from pyro import poutine
from pyro.infer import SVI, Trace_ELBO
from pyro.infer.autoguide import AutoDelta, AutoGuide, AutoLowRankMultivariateNormal, AutoNormal, init_to_value
from torch import Tensor
from tqdm.auto import tqdm

from .messages import forward_backward, log_partition


class PyroModel(Protocol):
    """What :func:`fit_svi` needs from ``model.pyro_model(data, bayesian=..., priors=...)``.

    Calling it runs the Pyro model (no arguments). ``initial_sites`` gives site
    values equivalent to the model's current parameters; ``state_from_sites``
    maps site values to the model's ``state_dict`` entries; ``load`` writes such
    entries into the model.
    """

    def __call__(self) -> None: ...

    def initial_sites(self) -> dict[str, Tensor]: ...

    def state_from_sites(self, sites: Mapping[str, Tensor]) -> dict[str, Tensor]: ...

    def load(self, state: Mapping[str, Tensor]) -> None: ...


@dataclass
class SVIResult:
    """Outcome of :func:`fit_svi`; the model holds ``params``.

    Attributes:
        elbo: ELBO (nats, higher is better) after each step; for ``"map"`` the log joint.
        log_likelihood: exact log marginal likelihood of the data at ``params``.
        params: the parameters written into the model (``state_dict`` keys): the
            MAP for ``"map"``, the mean of ``posterior_samples`` otherwise.
        posterior_samples: ``(S, ...)`` draws of every parameter from the guide
            (``state_dict`` keys); the one MAP point for ``"map"``.
        guide: the fitted guide (its parameters are in Pyro's param store).
        seconds_per_step: wall time of one SVI step (after the first, which builds the guide).
    """

    elbo: list[float]
    log_likelihood: float
    params: dict[str, Tensor]
    posterior_samples: dict[str, Tensor]
    guide: Callable
    seconds_per_step: float


AUTOGUIDES = {"map": AutoDelta, "normal": AutoNormal, "lowrank": AutoLowRankMultivariateNormal}


def fit_svi(
    model: Any,
    data: Any,
    guide: str | Callable = "map",
    steps: int = 1000,
    lr: float = 0.01,
    final_lr: float | None = None,
    seed: int = 0,
    num_posterior_samples: int = 100,
    priors: Any = None,
    init_scale: float = 0.01,
    pyro_model: Callable[..., PyroModel] | None = None,
    progress: bool | None = None,
) -> SVIResult:
    """Fit the parameters of ``model`` by SVI, starting from its current parameters.

    The phases are marginalised exactly inside the Pyro model, so the ELBO only
    approximates the posterior over parameters. Clears Pyro's global param store.

    Args:
        model: a model with ``prepare``, ``potentials``, ``state_dict`` and
            ``load_state_dict``, and (unless ``pyro_model`` is given) a
            ``pyro_model(data, bayesian=True, priors=...)`` method returning a :class:`PyroModel`.
            Initialise it first (an EM fit, or ``model.initialize``).
        data: whatever ``model.prepare`` accepts.
        guide: ``"map"`` (AutoDelta: the MAP), ``"normal"`` (AutoNormal: mean field),
            ``"lowrank"`` (AutoLowRankMultivariateNormal), an AutoGuide subclass, or a
            callable taking the Pyro model and returning a guide.
        steps: optimisation steps (ClippedAdam).
        lr: initial learning rate, in the Pyro model's site units.
        final_lr: learning rate at the last step, reached by geometric decay
            (default ``lr / 100``: Adam's steps must shrink below the posterior's
            width for the result to settle).
        seed: seeds Pyro (the guide's draws and the posterior samples).
        num_posterior_samples: draws from the guide kept in the result.
        priors: passed to ``model.pyro_model`` (``None``: its defaults; ``"em"``: EM's own prior).
        init_scale: initial standard deviation of the Gaussian guides, in site units.
        pyro_model: factory ``(data, bayesian=True, priors=...) -> PyroModel`` used
            instead of ``model.pyro_model``.
        progress: show a progress bar; ``None`` shows one only on a terminal.
    """
    if steps < 1:
        raise ValueError(f"steps must be at least 1, got {steps}")
    if num_posterior_samples < 1:
        raise ValueError(f"num_posterior_samples must be at least 1, got {num_posterior_samples}")
    final_lr = lr / 100 if final_lr is None else final_lr
    if lr <= 0 or final_lr <= 0:
        raise ValueError(f"lr and final_lr must be positive, got {lr} and {final_lr}")
    batch, target = bayesian_target(model, data, pyro_model, priors, seed)
    fitted_guide = _make_guide(guide, target, init_scale)
    decay = (final_lr / lr) ** (1.0 / max(steps - 1, 1))
    optimizer = pyro.optim.ClippedAdam({"lr": lr, "lrd": decay})
    svi = SVI(target, fitted_guide, optimizer, loss=Trace_ELBO())
    show = sys.stderr.isatty() if progress is None else progress
    elbo: list[float] = []
    started = time.perf_counter()
    label = guide if isinstance(guide, str) else "guide"
    with tqdm(range(steps), disable=not show, desc=f"SVI ({label})", leave=False) as bar:
        for _ in bar:
            elbo.append(-svi.step())
            if len(elbo) == 1:  # the first step builds the guide and the optimiser: not a typical step
                started = time.perf_counter()
            if not torch.isfinite(torch.tensor(elbo[-1])):
                raise FloatingPointError(f"SVI's ELBO became {elbo[-1]} at step {len(elbo)}")
            bar.set_postfix(elbo=f"{elbo[-1]:.6g}", refresh=False)
    seconds_per_step = (time.perf_counter() - started) / max(steps - 1, 1)
    num_draws = 1 if guide == "map" else num_posterior_samples
    samples = _draw(fitted_guide, target, num_draws)
    params = {key: value.mean(0) for key, value in samples.items()}
    target.load(params)
    with torch.no_grad():
        log_likelihood = float(log_partition(model.potentials(batch)).sum())
    return SVIResult(elbo, log_likelihood, params, samples, fitted_guide, seconds_per_step)


def bayesian_target(model: Any, data: Any, pyro_model: Callable[..., PyroModel] | None, priors: Any, seed: int):
    """``(batch, target)``: ``data`` prepared and the model's Bayesian Pyro model on it, with
    Pyro's param store cleared and its random state seeded (what SVI and NUTS start from)."""
    batch = model.prepare(data)
    factory = model.pyro_model if pyro_model is None else pyro_model
    target = factory(batch, bayesian=True, priors=priors)
    pyro.clear_param_store()
    pyro.set_rng_seed(seed)
    return batch, target


def posterior_predictive_segmentation(
    model: Any, data: Any, samples: Mapping[str, Tensor], method: str = "auto"
) -> Tensor:
    """``(N, T, K)`` smoothed phase probabilities averaged over parameter draws.

    Each draw ``samples[key][s]`` (``state_dict`` keys, e.g.
    :attr:`SVIResult.posterior_samples`) is loaded into a copy of ``model``; the
    spread between draws shows how much the segmentation depends on parameter
    uncertainty. Phases must keep their labels across draws (true of one guide's draws).
    ``method`` is the smoother of :func:`inference.forward_backward`.
    """
    sizes = {value.shape[0] for value in samples.values()}
    if len(sizes) != 1:
        raise ValueError(f"samples must all have the same number of draws, got {sorted(sizes)}")
    (num_draws,) = sizes
    batch = model.prepare(data)
    replica = copy.deepcopy(model)
    state = replica.state_dict()
    total = None
    with torch.no_grad():
        for draw in range(num_draws):  # one exact smoother per parameter draw
            state.update({key: value[draw] for key, value in samples.items()})
            replica.load_state_dict(state)
            gamma = forward_backward(replica.potentials(batch), method=method).gamma
            total = gamma if total is None else total + gamma
    return total / num_draws


def _make_guide(guide: str | Callable, target: PyroModel, init_scale: float) -> Callable:
    init = init_to_value(values={key: value.detach() for key, value in target.initial_sites().items()})
    if isinstance(guide, str):
        if guide not in AUTOGUIDES:
            raise ValueError(f"guide must be one of {sorted(AUTOGUIDES)} or a callable, not {guide!r}")
        guide = AUTOGUIDES[guide]
    if isinstance(guide, type) and issubclass(guide, AutoGuide):
        if guide is AutoDelta:
            return guide(target, init_loc_fn=init)
        return guide(target, init_loc_fn=init, init_scale=init_scale)
    if not callable(guide):
        raise ValueError(f"guide must be a name, an AutoGuide class or a callable, not {type(guide).__name__}")
    return guide(target)


def _draw(guide: Callable, target: PyroModel, num_draws: int) -> dict[str, Tensor]:
    """``num_draws`` draws of the physical parameters from ``guide``, stacked on a new first dim."""
    draws: list[dict[str, Tensor]] = []
    with torch.no_grad():
        for _ in range(num_draws):  # guides draw one joint sample per call
            trace = poutine.trace(guide).get_trace()
            sites = {
                name: node["value"]
                for name, node in trace.nodes.items()
                if node["type"] == "sample" and not node["is_observed"] and not node["infer"].get("is_auxiliary")
            }
            draws.append(target.state_from_sites(sites))
    return {key: torch.stack([draw[key] for draw in draws]) for key in draws[0]}
