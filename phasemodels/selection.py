"""Choosing the number of phases of an :class:`InputDrivenARHMM` for demonstrations.

A thin layer over :func:`inference.select_phases` that builds the models, splits a
single demonstration in time for held-out scoring, and plots the criterion.
"""

from __future__ import annotations

from typing import Any, Sequence

from matplotlib.axes import Axes
from matplotlib.figure import Figure

from inference.selection import DEFAULT_SPLIT_FRACTION, SelectionResult
from inference.selection import select_phases as select_phases_generic

from .demonstration import MIN_SAMPLES, Demonstration
from .features import FeatureFunction
from .model import InputDrivenARHMM

CRITERION_LABELS = {
    "bic": "BIC (lower is better)",
    "aic": "AIC (lower is better)",
    "heldout": "held-out log-likelihood per step (higher is better)",
}


def select_phases(
    demos: Sequence[Demonstration],
    max_phases: int = 8,
    criterion: str = "bic",
    transition_features: str | FeatureFunction = "force",
    restarts: int = 3,
    seed: int = 0,
    count: str = "model",
    *,
    min_phases: int = 1,
    heldout: Sequence[Demonstration] | None = None,
    progress: bool | None = None,
    fit_options: dict[str, Any] | None = None,
    **model_options: Any,
) -> SelectionResult:
    """Fit an :class:`InputDrivenARHMM` for each K in ``min_phases .. max_phases`` and choose K.

    See :func:`inference.select_phases` for the criteria. A single demonstration
    with ``criterion="heldout"`` is split in time by :func:`split_demonstration_in_time`.

    Args:
        demos: the demonstrations (all of one column layout).
        transition_features: passed to every model (``"force"``, ``"state"``, ...).
        fit_options: more options of :func:`inference.fit_em` (``max_iter``, ``tol``).
        model_options: more options of :class:`InputDrivenARHMM` (``l2``, ``ridge``, ...).

    Returns:
        The :class:`inference.selection.SelectionResult`; ``result.best_model`` is
        fitted to all the demonstrations.
    """

    def make_model(n_phases: int) -> InputDrivenARHMM:
        return InputDrivenARHMM(n_phases, transition_features, **model_options)

    return select_phases_generic(
        demos,
        make_model,
        max_phases=max_phases,
        criterion=criterion,
        restarts=restarts,
        seed=seed,
        count=count,
        heldout=heldout,
        min_phases=min_phases,
        progress=progress,
        split=split_demonstration_in_time,
        **(fit_options or {}),
    )


def split_demonstration_in_time(
    demo: Demonstration, fraction: float = DEFAULT_SPLIT_FRACTION
) -> tuple[Demonstration, Demonstration]:
    """``demo`` cut after ``fraction`` of its steps: ``(first part, rest)``.

    The two parts share the sample at the cut, so every step of ``demo`` belongs
    to exactly one part; each part keeps at least 3 samples. Note that the first
    part ends early, so state transition features (relative to a demonstration's
    final state) see a different goal there; prefer several demonstrations.
    """
    steps = demo.num_samples - 1
    if steps < 2 * (MIN_SAMPLES - 1):
        raise ValueError(
            f"{demo.name}: has {demo.num_samples} samples; splitting it in time needs at least {2 * MIN_SAMPLES - 1}"
        )
    if not 0.0 < fraction < 1.0:
        raise ValueError(f"fraction must lie strictly between 0 and 1, got {fraction}")
    cut = min(max(round(fraction * steps), MIN_SAMPLES - 1), steps - (MIN_SAMPLES - 1))
    percent = f"{100 * cut / steps:.0f}%"

    def part(rows: slice, label: str) -> Demonstration:
        return Demonstration(
            time=demo.time[rows],
            state=demo.state[rows],
            wrench=demo.wrench[rows],
            phase=None if demo.phase is None else demo.phase[rows],
            name=f"{demo.name} ({label})",
            state_names=demo.state_names,
            wrench_names=demo.wrench_names,
            orientation_reference=demo.orientation_reference,
        )

    return part(slice(0, cut + 1), f"first {percent}"), part(slice(cut, None), f"after the first {percent}")


def plot_selection(result: SelectionResult, ax: Axes | None = None) -> Axes:
    """Plot the criterion against K and mark the chosen K; returns the axes.

    Without ``ax`` a new figure is made (no pyplot, so this works without a display).
    """
    if ax is None:
        ax = Figure(figsize=(5, 3.5), layout="constrained").subplots()
    table, column = result.table, result.criterion_column
    ax.plot(table["K"], table[column], "o-", color="C0")
    chosen = table[table["K"] == result.best]
    ax.plot(chosen["K"], chosen[column], "*", color="C3", markersize=16, label=f"chosen K = {result.best}")
    unconverged = table[~table["converged"].astype(bool)]
    if len(unconverged):
        ax.plot(unconverged["K"], unconverged[column], "x", color="k", label="EM not converged")
    ax.set_xticks(table["K"].tolist())
    ax.set_xlabel("number of phases K")
    ax.set_ylabel(CRITERION_LABELS[result.criterion])
    ax.legend()
    return ax
