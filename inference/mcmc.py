"""NUTS over a model's parameters, with the phases summed out exactly.

The same Pyro model that :func:`inference.fit_svi` fits (``model.pyro_model(data,
bayesian=True)``, whose likelihood is the exact forward pass) is sampled by Pyro's
No-U-Turn sampler, so one model definition serves EM, variational Bayes, MCMC and
online filtering. Each NUTS step costs a forward pass and its gradient per leapfrog
step: this is for small data (a few demonstrations of a few hundred samples), where
the spread of the parameters given the data is worth seeing. Importing this module
imports Pyro, so :mod:`inference` loads it lazily.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from typing import Any, Callable

import torch
from pyro.infer import MCMC, NUTS
from pyro.infer.autoguide import init_to_value
from torch import Tensor

from .messages import log_partition
from .svi import PyroModel, bayesian_target


@dataclass
class NUTSResult:
    """Outcome of :func:`fit_nuts`; the model holds ``params``.

    Attributes:
        params: the posterior mean of every parameter (``state_dict`` keys), written into the model.
        posterior_samples: ``(S, ...)`` draws of every parameter (``state_dict`` keys).
        log_likelihood: exact log marginal likelihood of the data at ``params``.
        r_hat: split Gelman-Rubin statistic of each Pyro site, its largest entry (near 1: mixed).
        effective_sample_size: each Pyro site's smallest effective sample size.
        divergences: how many post-warm-up transitions diverged.
        seconds: wall time of warm-up and sampling.
    """

    params: dict[str, Tensor]
    posterior_samples: dict[str, Tensor]
    log_likelihood: float
    r_hat: dict[str, float]
    effective_sample_size: dict[str, float]
    divergences: int
    seconds: float


def fit_nuts(
    model: Any,
    data: Any,
    num_samples: int = 200,
    warmup_steps: int = 200,
    seed: int = 0,
    priors: Any = None,
    max_tree_depth: int = 6,
    target_accept_prob: float = 0.8,
    pyro_model: Callable[..., PyroModel] | None = None,
    progress: bool | None = None,
) -> NUTSResult:
    """Sample the parameters of ``model`` given ``data`` by NUTS, starting from its current parameters.

    Start from an EM fit (:func:`inference.fit_em`): the chain then starts in the
    posterior's bulk, and its phases keep the EM fit's labels (a chain that swaps
    labels mid-run would average them away in ``params``).

    Args:
        model: as for :func:`inference.fit_svi` (``prepare``, ``potentials``, and a
            ``pyro_model(data, bayesian=True, priors=...)`` method); a model whose
            options the Pyro model cannot honour refuses them there.
        data: whatever ``model.prepare`` accepts.
        num_samples, warmup_steps: kept draws and adaptation steps of one chain.
        seed: seeds Pyro.
        priors: passed to ``model.pyro_model`` (``None``: its defaults; ``"em"``: EM's own prior).
        max_tree_depth: at most ``2 ** max_tree_depth`` leapfrog steps per draw.
        target_accept_prob: NUTS' step-size adaptation target.
        pyro_model: factory ``(data, bayesian=True, priors=...) -> PyroModel`` used
            instead of ``model.pyro_model``.
        progress: show Pyro's progress bar; ``None`` shows one only on a terminal.
    """
    if num_samples < 1 or warmup_steps < 0:
        raise ValueError(f"num_samples must be at least 1 and warmup_steps non-negative, got {num_samples} and {warmup_steps}")
    batch, target = bayesian_target(model, data, pyro_model, priors, seed)
    start = {name: value.detach() for name, value in target.initial_sites().items()}
    kernel = NUTS(
        target, init_strategy=init_to_value(values=start), max_tree_depth=max_tree_depth,
        target_accept_prob=target_accept_prob, jit_compile=False,
    )
    show = sys.stderr.isatty() if progress is None else progress
    sampler = MCMC(kernel, num_samples=num_samples, warmup_steps=warmup_steps, disable_progbar=not show)
    started = time.perf_counter()
    sampler.run()
    seconds = time.perf_counter() - started
    sites = sampler.get_samples()
    draws = [target.state_from_sites({name: value[draw] for name, value in sites.items()}) for draw in range(num_samples)]
    samples = {key: torch.stack([draw[key] for draw in draws]) for key in draws[0]}
    params = {key: value.mean(0) for key, value in samples.items()}
    target.load(params)
    with torch.no_grad():
        log_likelihood = float(log_partition(model.potentials(batch)).sum())
    diagnostics = sampler.diagnostics()
    divergences = sum(len(chain) for chain in diagnostics.get("divergences", {}).values())
    r_hat = {name: float(torch.as_tensor(values["r_hat"]).nan_to_num(1.0).max()) for name, values in diagnostics.items() if name in sites}
    effective = {name: float(torch.as_tensor(values["n_eff"]).min()) for name, values in diagnostics.items() if name in sites}
    return NUTSResult(params, samples, log_likelihood, r_hat, effective, divergences, seconds)
