"""Expectation-maximisation for models that expose log potentials and weighted M-steps."""

from __future__ import annotations

import copy
import math
import sys
import warnings
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol, Sequence, runtime_checkable

import torch
from torch import Tensor
from tqdm.auto import tqdm

from .potentials import HMMPotentials, Posterior
from .statespace import StateSpace
from .warnings import ConvergenceWarning, LikelihoodDecreaseWarning


@runtime_checkable
class EMModel(Protocol):
    """What :func:`fit_em` needs from a model (``InputDrivenARHMM`` implements it).

    ``prepare`` turns user data into whatever batch the model understands; the
    driver never looks inside it. ``log_prior`` is the log density of the priors
    the M-step maximises with, so that ``log_likelihood + log_prior`` never
    decreases.

    ``state_space`` (:class:`inference.StateSpace`) says what the potentials are over:
    the model's states (phases, or phases times the sub-states of each), and a
    minimum phase duration that inference adds. ``m_step`` receives posteriors over
    those states whose ``xi`` counts the free transitions (and ``forced`` the forced
    steps' sub-state moves, :mod:`inference.statespace`).
    """

    state_space: StateSpace

    def prepare(self, data: Any) -> Any: ...

    def initialize(self, batch: Any, generator: torch.Generator) -> None: ...

    def potentials(self, batch: Any) -> HMMPotentials: ...

    def m_step(self, batch: Any, posterior: Posterior) -> None: ...

    def log_prior(self) -> Tensor: ...

    def state_dict(self) -> dict: ...

    def load_state_dict(self, state: dict) -> Any: ...


# An EMModel may also have the warm-start hook ``initialize_from(smaller, batch) -> Any``:
# set its parameters from ``smaller``, the same kind of model fitted with one phase fewer,
# on ``batch`` (what its ``prepare`` returned), e.g. by splitting one of ``smaller``'s
# phases in two (:mod:`phasemodels.splitting`). :func:`inference.select_phases` starts one
# run of EM of every K from the fit of K - 1 through it (see ``warm_starts`` of :func:`fit_em`).

# Restarts that fall behind (``fit_em``'s ``drop_after`` and ``drop_margin``). After
# DROP_AFTER iterations, a restart whose objective trails the best finished restart's by
# more than DROP_MARGIN nats per step, even after adding twice the gain that geometric
# convergence at its current rate still promises, is stopped. EM converges linearly:
# with the last two gains g1 > g2 the remaining gain is about g2 r / (1 - r), r = g2 / g1.
# Measured on a simulated corner demonstration (1 kHz, 3,000 samples; both presets,
# K = 2 .. 6, seeds 0 .. 5, every restart run to convergence): after 5 iterations a
# restart still gained up to 0.13 nats per step (contact) before converging, and the
# paper preset's best restart trailed another's final objective by up to 0.15 there
# (close races: all six restarts end within 0.02). Replaying the rule on those
# histories, in every order of the six restarts, DROP_MARGIN 0.25 after 5 iterations
# never stopped a restart that would have ended within 0.001 nats per step of the
# best, while 0.1 after 3 iterations did (600 of the 7,200 orders); the restarts it
# stops end 0.28 .. 0.38 nats per step below the best (contact's local optima).
DROP_AFTER = 5
DROP_MARGIN = 0.25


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
        num_warm_starts: the first ``num_warm_starts`` restarts started from ``warm_starts``
            (then ``restart - num_warm_starts`` is a seeded restart's offset from ``seed``).
        dropped: restarts stopped early because they fell behind (``restart_objectives``
            holds their objective when stopped).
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
    num_warm_starts: int = 0
    dropped: list[int] = field(default_factory=list)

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
    warm_starts: Sequence[Callable[[Any], Any]] = (),
    drop_after: int = DROP_AFTER,
    drop_margin: float | None = DROP_MARGIN,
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
        warm_starts: extra initialisations run before the seeded ones: each is called
            with the prepared batch and sets the model's parameters (e.g. a fit with one
            phase fewer, split: ``lambda batch: model.initialize_from(smaller, batch)``).
            With warm starts, ``restarts`` may be 0.
        drop_after, drop_margin: a restart that, ``drop_after`` or more iterations in,
            trails the best finished restart by more than ``drop_margin`` nats per step
            plus twice its extrapolated remaining gain is stopped (``DROP_MARGIN`` above
            says why that margin); ``None`` runs every restart to the end. The first
            restart always runs to the end, so one restart gives the same fit either way.
    """
    num_warm = len(warm_starts)
    if restarts < (0 if num_warm else 1):
        raise ValueError(f"restarts must be at least 1, got {restarts}")
    if drop_margin is not None and not drop_margin >= 0:
        raise ValueError(f"drop_margin must be non-negative or None, got {drop_margin!r}")
    batch = model.prepare(data)
    show = sys.stderr.isatty() if progress is None else progress
    best: tuple[float, dict, dict] | None = None
    restart_objectives: list[float] = []
    reseeded: list[tuple[int, int, int]] = []
    dropped: list[int] = []
    total = num_warm + restarts
    bar = tqdm(total=total * max_iter, disable=not show, desc="EM", unit="it", leave=False)
    try:
        for restart in range(total):
            if restart < num_warm:
                warm_starts[restart](batch)
            else:
                generator = torch.Generator().manual_seed(seed + restart - num_warm)
                model.initialize(batch, generator)
            reference = None if best is None or drop_margin is None else (best[0], drop_after, drop_margin)
            history, converged, events = _run_em(
                model, batch, max_iter, tol, min_phase_weight, method, bar, restart, reference
            )
            if converged is None:
                dropped.append(restart)
                converged = False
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
    posterior = model.state_space.posterior(model.potentials(batch), method)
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
        num_warm_starts=num_warm,
        dropped=dropped,
    )


def _run_em(model, batch, max_iter, tol, min_phase_weight, method, bar, restart, reference=None):
    """One EM run from the model's current parameters; returns (history, converged, reseed events).

    ``reference``: ``(best objective, drop_after, drop_margin)`` of the restarts before;
    a run that falls behind it (:data:`DROP_MARGIN`) stops with converged ``None``.
    """
    history: list[float] = []
    events: list[tuple[int, int]] = []
    reseeded_last = False
    space = model.state_space
    for iteration in range(max_iter + 1):
        potentials = model.potentials(batch)
        posterior = space.smooth(potentials, method)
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
        if reference is not None and iteration >= reference[1] and not reseeded_last:
            if _falls_behind(history, reference[0], reference[2] * num_steps):
                return history, None, events
        posterior, dead = reseed_dead_phases(
            posterior, potentials, min_phase_weight, space.substates, frozenset(k for _, k in events)
        )
        events.extend((iteration, k) for k in dead)
        reseeded_last = bool(dead)
        model.m_step(batch, posterior)
        bar.update(1)
    return history, False, events


def _falls_behind(history: list[float], best: float, margin: float) -> bool:
    """Whether a run at ``history`` stays more than ``margin`` below ``best`` even with twice
    the gain that its geometric convergence still promises (DROP_MARGIN's comment)."""
    if len(history) < 3:
        return False
    last, before = history[-1] - history[-2], history[-2] - history[-3]
    if last <= 0 or before <= 0 or last >= before:
        remaining = 0.0 if last <= 0 else math.inf  # not (yet) converging geometrically: no bound
    else:
        rate = last / before
        remaining = last * rate / (1.0 - rate)
    return history[-1] + 2.0 * remaining + margin < best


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
    weights = posterior.gamma.sum((0, 1)).unflatten(-1, (-1, states_per_phase)).sum(-1)
    dead = [k for k in (weights < min_phase_weight).nonzero().flatten().tolist() if k not in exclude]
    if not dead:
        return posterior, []
    gamma, xi, mask = posterior.gamma.clone(), posterior.xi.clone(), posterior.mask
    forced = None if posterior.forced is None else posterior.forced.clone()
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
        if forced is not None:  # the stretch's steps are free stays of its first state
            forced[chain, lo - 1 : hi - 1] = 0.0
        fit[chain, start:stop] = torch.inf
    return Posterior(posterior.log_likelihood, gamma, xi, mask, forced), dead

