"""Expectation-maximisation for models that expose log potentials and weighted M-steps."""

from __future__ import annotations

import copy
import sys
import warnings
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import torch
from torch import Tensor
from tqdm.auto import tqdm

from .duration import collapse, model_min_duration, smooth
from .potentials import HMMPotentials, Posterior
from .substates import model_states_per_phase, phase_posterior
from .warnings import ConvergenceWarning, LikelihoodDecreaseWarning


@runtime_checkable
class EMModel(Protocol):
    """What :func:`fit_em` needs from a model (``InputDrivenARHMM`` implements it).

    ``prepare`` turns user data into whatever batch the model understands; the
    driver never looks inside it. ``log_prior`` is the log density of the priors
    the M-step maximises with, so that ``log_likelihood + log_prior`` never
    decreases.

    A model may also have ``min_duration`` (default 1): its potentials are then those
    of phases lasting at least that many steps (:mod:`inference.duration`), and
    ``m_step`` receives phase posteriors whose ``xi`` counts the transition rows' use.
    Or it may have ``states_per_phase`` (:mod:`inference.substates`): its potentials
    and the posteriors its ``m_step`` receives are then over its states.
    """

    num_states: int

    def prepare(self, data: Any) -> Any: ...

    def initialize(self, batch: Any, generator: torch.Generator) -> None: ...

    def potentials(self, batch: Any) -> HMMPotentials: ...

    def m_step(self, batch: Any, posterior: Posterior) -> None: ...

    def log_prior(self) -> Tensor: ...

    def state_dict(self) -> dict: ...

    def load_state_dict(self, state: dict) -> Any: ...


@dataclass
class EMResult:
    """Outcome of :func:`fit_em`; the model holds the best restart's parameters.

    Attributes:
        log_likelihood: total log marginal likelihood of the data at the result.
        log_prior: log prior density at the result.
        history: objective (log-likelihood + log prior) after each E-step of the best restart.
        converged: whether the best restart met the tolerance.
        num_iterations: EM iterations of the best restart.
        best_restart: index of the best restart.
        restart_objectives: final objective of every restart.
        reseeded: ``(restart, iteration, phase)`` for every phase re-seeded after losing its weight.
        posterior: smoothed phase posterior of the data at the result.
        num_steps: number of observed steps (what per-step figures divide by).
    """

    log_likelihood: float
    log_prior: float
    history: list[float]
    converged: bool
    num_iterations: int
    best_restart: int
    restart_objectives: list[float]
    reseeded: list[tuple[int, int, int]] = field(default_factory=list)
    posterior: Posterior | None = None
    num_steps: int = 0

    @property
    def objective(self) -> float:
        """Log-likelihood plus log prior, the quantity EM maximises."""
        return self.log_likelihood + self.log_prior


def fit_em(
    model: EMModel,
    data: Any,
    restarts: int = 5,
    seed: int = 0,
    max_iter: int = 300,
    tol: float = 1e-5,
    min_phase_weight: float = 3.0,
    method: str = "auto",
    progress: bool | None = None,
) -> EMResult:
    """Fit ``model`` to ``data`` by EM from ``restarts`` initialisations; keep the best.

    Args:
        model: an :class:`EMModel`; it is left holding the best parameters.
        data: whatever ``model.prepare`` accepts (a list of demonstrations).
        restarts: number of initialisations (seeded ``seed, seed + 1, ...``).
        seed: base seed; the same seed gives the same fit.
        max_iter: EM iterations per restart.
        tol: stop when the objective improves by less than ``tol`` nats per step.
        min_phase_weight: a phase whose expected number of steps falls below this
            is re-seeded on the worst-explained stretch of data instead of dying,
            once per restart: a phase that the data reject again is left empty (else
            EM would re-seed it forever and never converge).
        method: smoother, see :func:`inference.forward_backward`.
        progress: show a progress bar; ``None`` shows one only on a terminal.
    """
    if restarts < 1:
        raise ValueError(f"restarts must be at least 1, got {restarts}")
    batch = model.prepare(data)
    show = sys.stderr.isatty() if progress is None else progress
    best: tuple[float, dict, dict] | None = None
    restart_objectives: list[float] = []
    reseeded: list[tuple[int, int, int]] = []
    bar = tqdm(total=restarts * max_iter, disable=not show, desc="EM", unit="it", leave=False)
    try:
        for restart in range(restarts):
            generator = torch.Generator().manual_seed(seed + restart)
            model.initialize(batch, generator)
            history, converged, events = _run_em(
                model, batch, max_iter, tol, min_phase_weight, method, bar, restart
            )
            reseeded.extend((restart, it, k) for it, k in events)
            restart_objectives.append(history[-1])
            if best is None or history[-1] > best[0]:
                summary = {"history": history, "converged": converged, "restart": restart}
                best = (history[-1], copy.deepcopy(model.state_dict()), summary)
            bar.update(max_iter - (len(history) - 1))
    finally:
        bar.close()
    assert best is not None
    model.load_state_dict(best[1])
    summary = best[2]
    posterior = smooth(model.potentials(batch), model_min_duration(model), method)
    posterior = phase_posterior(posterior, model_states_per_phase(model))
    if not summary["converged"]:
        warnings.warn(
            f"EM did not converge in {max_iter} iterations (best restart {summary['restart']}); "
            "raise max_iter or loosen tol",
            ConvergenceWarning,
            stacklevel=2,
        )
    return EMResult(
        log_likelihood=float(posterior.log_likelihood.sum()),
        log_prior=float(model.log_prior()),
        history=summary["history"],
        converged=summary["converged"],
        num_iterations=len(summary["history"]) - 1,
        best_restart=summary["restart"],
        restart_objectives=restart_objectives,
        reseeded=reseeded,
        posterior=posterior,
        num_steps=int(posterior.mask.sum()),
    )


def _run_em(model, batch, max_iter, tol, min_phase_weight, method, bar, restart):
    """One EM run from the model's current parameters; returns (history, converged, reseed events)."""
    history: list[float] = []
    events: list[tuple[int, int]] = []
    reseeded_last = False
    min_duration, states_per_phase = model_min_duration(model), model_states_per_phase(model)
    for iteration in range(max_iter + 1):
        potentials = model.potentials(batch)
        posterior = smooth(potentials, min_duration, method)
        objective = float(posterior.log_likelihood.sum() + model.log_prior())
        num_steps = int(posterior.mask.sum())
        if not torch.isfinite(torch.tensor(objective)):
            raise FloatingPointError(f"EM objective became {objective} at iteration {iteration}")
        if history and not reseeded_last:
            change = objective - history[-1]
            # Round-off of a float64 sum over num_steps terms.
            if change < -1e-9 * (abs(objective) + num_steps):
                warnings.warn(
                    f"EM objective decreased by {-change:.3g} at iteration {iteration}",
                    LikelihoodDecreaseWarning,
                    stacklevel=3,
                )
        history.append(objective)
        bar.set_postfix(restart=restart, loglik_per_step=f"{objective / num_steps:.5g}")
        if len(history) > 1 and not reseeded_last and abs(history[-1] - history[-2]) < tol * num_steps:
            return history, True, events
        if iteration == max_iter:
            break
        posterior, dead = reseed_dead_phases(
            posterior, potentials, min_phase_weight, states_per_phase, frozenset(k for _, k in events)
        )
        events.extend((iteration, k) for k in dead)
        reseeded_last = bool(dead)
        model.m_step(batch, posterior)
        bar.update(1)
    return history, False, events


def reseed_dead_phases(
    posterior: Posterior,
    potentials: HMMPotentials,
    min_phase_weight: float,
    states_per_phase: int = 1,
    exclude: frozenset[int] = frozenset(),
) -> tuple[Posterior, list[int]]:
    """Give each phase with expected count below ``min_phase_weight`` the worst-explained stretch.

    The stretch is a window of steps around the step whose best state explains it
    least; its posterior becomes certain of the dead phase (its first state, when
    a phase has ``states_per_phase`` states) so the next M-step fits that phase
    there. Phases in ``exclude`` are left alone. Returns the modified posterior and
    the re-seeded phases.
    """
    weights = collapse(posterior.gamma.sum((0, 1)), states_per_phase)
    dead = [k for k in (weights < min_phase_weight).nonzero().flatten().tolist() if k not in exclude]
    if not dead:
        return posterior, []
    gamma, xi, mask = posterior.gamma.clone(), posterior.xi.clone(), posterior.mask
    fit = potentials.log_likelihood.amax(-1).masked_fill(~mask, torch.inf)
    width = max(int(4 * min_phase_weight), 10)
    for phase in dead:  # a handful of phases at most, only when one dies
        chain, step = divmod(int(fit.argmin()), fit.shape[1])
        length = int(mask[chain].sum())
        start = max(0, min(step - width // 2, length - width))
        stop = min(length, start + width)
        gamma[chain, start:stop] = 0.0
        gamma[chain, start:stop, phase * states_per_phase] = 1.0
        lo, hi = max(start, 1), min(stop + 1, length)
        xi[chain, lo - 1 : hi - 1] = gamma[chain, lo - 1 : hi - 1, :, None] * gamma[chain, lo:hi, None, :]
        fit[chain, start:stop] = torch.inf
    return Posterior(posterior.log_likelihood, gamma, xi, mask), dead

