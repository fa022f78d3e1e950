"""Choosing the number of phases: BIC, AIC or held-out log-likelihood over K.

BIC and AIC use the maximised log-likelihood of a fit to all the data and the
model's own free-parameter count; held-out likelihood fits without part of the
data and scores that part, which needs no parameter count at all.
"""

from __future__ import annotations

import dataclasses
import math
import multiprocessing
import os
import time
import warnings
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Callable, NamedTuple, Sequence

import pandas as pd

from .em import EMModel, EMResult, fit_em
from .queries import posterior
from .warnings import ConvergenceWarning, LargestPhaseCountWarning

CRITERIA = ("bic", "aic", "heldout")
HELDOUT_COLUMN = "heldout_log_likelihood_per_step"
DEFAULT_SPLIT_FRACTION = 0.7  # of a single item's steps used for fitting when splitting in time


class PhaseFit(NamedTuple):
    """One K of :func:`select_phases`, as it finishes (what ``on_fit`` receives).

    Attributes:
        K: the number of phases.
        log_likelihood: the best restart's maximised log-likelihood.
        bic, aic: the criteria from it (lower is better).
        num_parameters: the free-parameter count they used.
        seconds: wall time of this K's fits (with held-out folds, when scored).
        converged: whether the best restart (and every fold) converged.
        warm_started: whether the best restart started from the fit of K - 1.
        heldout: held-out log-likelihood per step, when scored (else None).
    """

    K: int
    log_likelihood: float
    bic: float
    aic: float
    num_parameters: int
    seconds: float
    converged: bool
    warm_started: bool
    heldout: float | None = None


def describe_phase_fit(fit: PhaseFit) -> str:
    """One line for a progress report: ``K = 3: log-likelihood 66994.2, BIC -132459, 4.1 s``."""
    heldout = "" if fit.heldout is None else f", held-out {fit.heldout:.6g} per step"
    notes = [note for note, on in (("from K - 1", fit.warm_started), ("not converged", not fit.converged)) if on]
    return (
        f"K = {fit.K}: log-likelihood {fit.log_likelihood:.6g}, BIC {fit.bic:.6g}{heldout}, {fit.seconds:.1f} s"
        + (f" ({', '.join(notes)})" if notes else "")
    )


@dataclass
class SelectionResult:
    """Outcome of :func:`select_phases`.

    Attributes:
        table: one row per K with ``K, log_likelihood, num_parameters, bic, aic``,
            ``heldout_log_likelihood_per_step`` (when held-out scores were asked
            for) and ``converged``.
        best: the chosen K.
        criterion: ``"bic"``, ``"aic"`` or ``"heldout"``.
        models: the model fitted to all the data, per K.
        fits: the :class:`EMResult` of each of those fits, per K.
    """

    table: pd.DataFrame
    best: int
    criterion: str
    models: dict[int, EMModel] = field(repr=False)
    fits: dict[int, EMResult] = field(repr=False)

    @property
    def best_model(self) -> EMModel:
        """The fitted model with the chosen number of phases."""
        return self.models[self.best]

    @property
    def criterion_column(self) -> str:
        """Name of the table column the choice was made on."""
        return HELDOUT_COLUMN if self.criterion == "heldout" else self.criterion


def select_phases(
    data: Sequence[Any],
    make_model: Callable[[int], EMModel],
    max_phases: int = 8,
    criterion: str = "bic",
    restarts: int = 3,
    seed: int = 0,
    count: str = "model",
    heldout: Sequence[Any] | None = None,
    min_phases: int = 1,
    progress: bool | None = None,
    split: Callable[[Any, float], tuple[Any, Any]] | None = None,
    split_fraction: float = DEFAULT_SPLIT_FRACTION,
    warm_start: bool | str = False,
    n_jobs: int = 1,
    on_fit: Callable[[PhaseFit], Any] | None = None,
    **fit_options: Any,
) -> SelectionResult:
    """Fit ``make_model(K)`` for K = ``min_phases`` .. ``max_phases`` and choose K.

    * ``"bic"``: minimise ``-2 LL + p log n`` (n: observed steps, p:
      ``model.num_free_parameters(count)``).
    * ``"aic"``: minimise ``-2 LL + 2 p``.
    * ``"heldout"``: maximise the held-out log-likelihood per step. With
      ``heldout`` data given, the models fitted to ``data`` score it. Otherwise,
      with two or more items, leave one item out at a time (fit on the others,
      score the one left out; every item is scored once); with a single item,
      fit on its first ``split_fraction`` and score the rest, split by
      ``split(item, fraction) -> (first, rest)`` or else ``model.split_in_time``.

    Args:
        data: a list of items (demonstrations) that the models' ``prepare`` accepts.
        make_model: returns a fresh, unfitted model with the given number of phases.
        max_phases, min_phases: the range of K tried (both included).
        criterion: ``"bic"``, ``"aic"`` or ``"heldout"``.
        restarts, seed, progress, fit_options: passed to :func:`inference.fit_em`
            (e.g. ``max_iter``, ``tol``).
        count: passed to ``model.num_free_parameters`` (``"model"`` or ``"paper"``).
        heldout: separate held-out items to score every K on.
        split: how to split one item in time (only for a single item, ``"heldout"``).
        split_fraction: share of a single item's steps used for fitting.

    Every K is fitted from ``restarts`` seeded initialisations (``seed``, ``seed + 1``,
    ...). With ``warm_start`` and a model that has ``initialize_from`` (the
    :class:`inference.EMModel` hook), every K but the first also starts one run, before
    them, from the fit of K - 1 with a phase split: an extra restart, so the table's
    log-likelihood (the best restart's maximised one) is never below what the seeded
    restarts alone reach (but for restarts dropped early), and about at least that of
    K - 1 (exactly, less the prior's change, for models without sub-states), which
    seeded restarts alone often miss. ``warm_start="replace"`` lets it take the last
    seeded restart's place instead (of two or more): faster, and on the tests' data it
    chose the same K, but one over-fitted K lost 10 nats (tests/test_warm_starts.py).
    Warm starts are off by default: they find better optima of the larger K, which
    changes what BIC chooses (on the simulated valley from two demonstrations, 4 phases
    instead of the 3 a person names, with the contact preset), and they saved about
    10 % of a contact selection's time.
    Restarts that fall behind the best stop early (``drop_after`` and ``drop_margin`` of
    :func:`inference.fit_em`).

    Args (more):
        warm_start: ``True`` (an extra run of every K but the first from the fit of
            K - 1), ``"replace"`` (that run in place of the last seeded restart) or
            ``False`` (the default).
        n_jobs: processes fitting the seeded restarts of the K values in parallel (1:
            all in this process; -1: one per CPU). With more than one, ``make_model``
            and the data must be picklable; the warm start of K then runs here once the
            fits of K - 1 and K are back (it is compared with the seeded restarts
            afterwards instead of being the reference they are stopped against, so
            the fits can differ slightly from ``n_jobs=1``'s).
        on_fit: called with a :class:`PhaseFit` as each K finishes, in order of K
            (e.g. ``lambda fit: print(describe_phase_fit(fit), file=sys.stderr)``).

    Fits that do not converge are recorded in the table's ``converged`` column
    and reported in one :class:`inference.ConvergenceWarning` at the end.
    """
    if criterion not in CRITERIA:
        raise ValueError(f"criterion must be one of {CRITERIA}, not {criterion!r}")
    if int(min_phases) != min_phases or min_phases < 1 or int(max_phases) != max_phases or max_phases < min_phases:
        raise ValueError(
            f"need integers 1 <= min_phases <= max_phases, got min_phases={min_phases!r}, max_phases={max_phases!r}"
        )
    data = list(data)
    if not data:
        raise ValueError("no data given to select the number of phases on")
    if not 0.0 < split_fraction < 1.0:
        raise ValueError(f"split_fraction must lie strictly between 0 and 1, got {split_fraction}")
    if warm_start not in (True, False, "replace"):
        raise ValueError(f"warm_start must be True, False or 'replace', not {warm_start!r}")
    jobs = _num_jobs(n_jobs)
    options = dict(restarts=restarts, seed=seed, progress=progress, **fit_options)
    rows, models, fits, unconverged = [], {}, {}, []
    phases = range(int(min_phases), int(max_phases) + 1)
    # Spawned, not forked: a fork of a process whose torch and numba thread pools have run
    # can deadlock in the child (a lock held by a thread that the child does not have).
    pool = ProcessPoolExecutor(min(jobs, len(phases)), mp_context=multiprocessing.get_context("spawn")) if jobs > 1 else None
    try:
        pending = {}
        if pool is not None:
            hook = warm_start and hasattr(make_model(phases[0]), "initialize_from")
            for k in phases:
                seeded = _seeded(restarts, [hook] * (hook and k > phases[0]), warm_start)
                pending[k] = pool.submit(_fit_new, make_model, k, data, dict(options, restarts=seeded))
        previous: EMModel | None = None
        fold_models: list | None = None
        for k in phases:
            start = time.perf_counter()
            if pool is None:
                model = make_model(k)
                warm = _warm_starts(model, previous) if warm_start else []
                fit, converged = _fit(model, data, dict(options, warm_starts=warm, restarts=_seeded(restarts, warm, warm_start)))
            else:
                model, fit = _better_of(pending.pop(k), make_model(k), previous if warm_start else None, data, options)
                converged = fit.converged
            models[k], fits[k] = model, fit
            previous = model
            num_parameters = int(model.num_free_parameters(count))
            row = {
                "K": k,
                "log_likelihood": fit.log_likelihood,
                "num_parameters": num_parameters,
                "bic": -2.0 * fit.log_likelihood + num_parameters * math.log(fit.num_steps),
                "aic": -2.0 * fit.log_likelihood + 2.0 * num_parameters,
            }
            if heldout is not None:
                row[HELDOUT_COLUMN] = _score(model, list(heldout))
            elif criterion == "heldout":
                row[HELDOUT_COLUMN], folds_converged, fold_models = _cross_validate(
                    k, data, make_model, options, split or getattr(model, "split_in_time", None), split_fraction,
                    fold_models if warm_start else None,
                )
                converged = converged and folds_converged
            row["converged"] = converged
            if not converged:
                unconverged.append(k)
            rows.append(row)
            if on_fit is not None:
                on_fit(
                    PhaseFit(
                        k, float(row["log_likelihood"]), float(row["bic"]), float(row["aic"]), num_parameters,
                        time.perf_counter() - start, bool(converged), fit.best_restart < fit.num_warm_starts,
                        row.get(HELDOUT_COLUMN),
                    )
                )
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    table = pd.DataFrame(rows)
    column = HELDOUT_COLUMN if criterion == "heldout" else criterion
    values = table[column]
    best = int(table["K"][values.idxmax() if criterion == "heldout" else values.idxmin()])
    if best == phases[-1] and len(phases) > 1:
        warnings.warn(
            f"{criterion} chose K = {best}, the largest number of phases tried: a larger max_phases may score "
            "better still (or the model lacks what the data show, so that every extra phase pays)",
            LargestPhaseCountWarning,
            stacklevel=2,
        )
    if unconverged:
        warnings.warn(
            f"EM did not converge for K = {', '.join(map(str, unconverged))} (the table's 'converged' column); "
            "their scores understate those fits: raise max_iter or loosen tol",
            ConvergenceWarning,
            stacklevel=2,
        )
    return SelectionResult(table, best, criterion, models, fits)


def _num_jobs(n_jobs: int) -> int:
    if isinstance(n_jobs, bool) or int(n_jobs) != n_jobs or n_jobs == 0 or n_jobs < -1:
        raise ValueError(f"n_jobs must be a positive integer or -1 (one per CPU), got {n_jobs!r}")
    return (os.cpu_count() or 1) if n_jobs == -1 else int(n_jobs)


def _seeded(restarts: int, warm: list, mode: bool | str) -> int:
    """Seeded restarts beside ``warm``: all of them, or with ``"replace"`` all but the last (of two or more)."""
    return restarts - 1 if warm and mode == "replace" and restarts >= 2 else restarts


def _warm_starts(model: EMModel, smaller: EMModel | None) -> list[Callable[[Any], Any]]:
    """The warm start of ``model`` from ``smaller`` (fitted, one phase fewer), when the model has the hook."""
    if smaller is None or not hasattr(model, "initialize_from"):
        return []
    return [lambda batch: model.initialize_from(smaller, batch)]


def _fit_new(make_model: Callable[[int], EMModel], k: int, data: list, options: dict) -> tuple[EMModel, EMResult]:
    """A worker's job: ``make_model(k)`` fitted from the seeded restarts only."""
    model = make_model(k)
    fit, _ = _fit(model, data, options)
    return model, fit


def _better_of(
    seeded: Future, model: EMModel, smaller: EMModel | None, data: list, options: dict
) -> tuple[EMModel, EMResult]:
    """The worker's fit of K, or the warm start of ``model`` from ``smaller`` run here, whichever is better.

    The result lists the warm start as restart 0, then the seeded restarts.
    """
    warm = _warm_starts(model, smaller)
    if warm:
        warm_fit, _ = _fit(model, data, dict(options, restarts=0, warm_starts=warm))
    seeded_model, seeded_fit = seeded.result()
    if not warm:
        return seeded_model, seeded_fit
    objectives = warm_fit.restart_objectives + seeded_fit.restart_objectives
    dropped = [1 + r for r in seeded_fit.dropped]
    reseeded = warm_fit.reseeded + [(1 + r, it, p) for r, it, p in seeded_fit.reseeded]
    if warm_fit.objective >= seeded_fit.objective:
        return model, dataclasses.replace(warm_fit, restart_objectives=objectives, dropped=dropped, reseeded=reseeded)
    return seeded_model, dataclasses.replace(
        seeded_fit, best_restart=1 + seeded_fit.best_restart, restart_objectives=objectives, dropped=dropped,
        reseeded=reseeded, num_warm_starts=1,
    )


def _fit(model: EMModel, data: list, options: dict) -> tuple[EMResult, bool]:
    """``fit_em`` with its convergence warning turned into a flag (the table reports it)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        fit = fit_em(model, data, **options)
    return fit, fit.converged


def _score(model: EMModel, items: list) -> float:
    """Total log-likelihood of ``items`` under ``model`` divided by their number of steps."""
    result = posterior(model, items)
    return float(result.log_likelihood.sum()) / int(result.mask.sum())


def _cross_validate(
    k: int,
    data: list,
    make_model: Callable[[int], EMModel],
    options: dict,
    split: Callable[[Any, float], tuple[Any, Any]] | None,
    fraction: float,
    previous: list | None = None,
) -> tuple[float, bool, list]:
    """Held-out log-likelihood per step of K phases, whether every fold's fit converged, and the
    folds' models (``previous``: those of K - 1, to warm-start from; None for no warm starts)."""
    if len(data) >= 2:
        folds = [([item for j, item in enumerate(data) if j != i], [data[i]]) for i in range(len(data))]
    else:
        if split is None:
            raise ValueError(
                "criterion 'heldout' with a single item needs a way to split it in time: "
                "pass split= or give the model a split_in_time(item, fraction) method"
            )
        first, rest = split(data[0], fraction)
        folds = [([first], [rest])]
    total, steps, converged, models = 0.0, 0, True, []
    for index, (train, test) in enumerate(folds):
        model = make_model(k)
        warm = _warm_starts(model, previous[index]) if previous else []
        _, fold_converged = _fit(model, train, dict(options, warm_starts=warm))
        converged = converged and fold_converged
        models.append(model)
        result = posterior(model, test)
        total += float(result.log_likelihood.sum())
        steps += int(result.mask.sum())
    return total / steps, converged, models
