"""Choosing the number of phases: BIC, AIC or held-out log-likelihood over K.

BIC and AIC use the maximised log-likelihood of a fit to all the data and the
model's own free-parameter count; held-out likelihood fits without part of the
data and scores that part, which needs no parameter count at all.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import pandas as pd

from .em import EMModel, EMResult, fit_em
from .queries import posterior
from .warnings import ConvergenceWarning

CRITERIA = ("bic", "aic", "heldout")
HELDOUT_COLUMN = "heldout_log_likelihood_per_step"
DEFAULT_SPLIT_FRACTION = 0.7  # of a single item's steps used for fitting when splitting in time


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
    options = dict(restarts=restarts, seed=seed, progress=progress, **fit_options)
    rows, models, fits, unconverged = [], {}, {}, []
    for k in range(int(min_phases), int(max_phases) + 1):
        model = make_model(k)
        fit, converged = _fit(model, data, options)
        models[k], fits[k] = model, fit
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
            row[HELDOUT_COLUMN], folds_converged = _cross_validate(
                k, data, make_model, options, split or getattr(model, "split_in_time", None), split_fraction
            )
            converged = converged and folds_converged
        row["converged"] = converged
        if not converged:
            unconverged.append(k)
        rows.append(row)
    table = pd.DataFrame(rows)
    column = HELDOUT_COLUMN if criterion == "heldout" else criterion
    values = table[column]
    best = int(table["K"][values.idxmax() if criterion == "heldout" else values.idxmin()])
    if unconverged:
        warnings.warn(
            f"EM did not converge for K = {', '.join(map(str, unconverged))} (the table's 'converged' column); "
            "their scores understate those fits: raise max_iter or loosen tol",
            ConvergenceWarning,
            stacklevel=2,
        )
    return SelectionResult(table, best, criterion, models, fits)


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
) -> tuple[float, bool]:
    """Held-out log-likelihood per step of K phases, and whether every fold's fit converged."""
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
    total, steps, converged = 0.0, 0, True
    for train, test in folds:
        model = make_model(k)
        _, fold_converged = _fit(model, train, options)
        converged = converged and fold_converged
        result = posterior(model, test)
        total += float(result.log_likelihood.sum())
        steps += int(result.mask.sum())
    return total / steps, converged
