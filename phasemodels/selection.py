"""Choosing the number of phases of an :class:`InputDrivenARHMM` for demonstrations.

A thin layer over :func:`inference.select_phases` that builds the models, splits a
single demonstration in time for held-out scoring, and plots the criterion.
"""

from __future__ import annotations

import functools
import os
from typing import Any, Callable, NamedTuple, Sequence

from matplotlib.axes import Axes
from matplotlib.figure import Figure

from inference.selection import DEFAULT_SPLIT_FRACTION, PhaseFit, SelectionResult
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
    transition_features: str | FeatureFunction | None = None,
    restarts: int = 3,
    seed: int = 0,
    count: str = "model",
    *,
    min_phases: int = 1,
    heldout: Sequence[Demonstration] | None = None,
    progress: bool | None = None,
    fit_options: dict[str, Any] | None = None,
    warm_start: bool | str = False,
    n_jobs: int = 1,
    on_fit: Callable[[PhaseFit], Any] | None = None,
    **model_options: Any,
) -> SelectionResult:
    """Fit an :class:`InputDrivenARHMM` for each K in ``min_phases .. max_phases`` and choose K.

    See :func:`inference.select_phases` for the criteria. A single demonstration
    with ``criterion="heldout"`` is split in time by :func:`split_demonstration_in_time`.

    Args:
        demos: the demonstrations (all of one column layout).
        transition_features: passed to every model (``"force"``, ``"state"``, ...; default the preset's).
        fit_options: more options of :func:`inference.fit_em` (``max_iter``, ``tol``).
        warm_start: start one run of every K but the first from the fit of K - 1 with a
            phase split (:mod:`phasemodels.splitting`), besides the seeded restarts
            (``"replace"``: in place of the last of them; see :func:`inference.select_phases`).
        n_jobs: processes fitting the K values' seeded restarts in parallel (see
            :func:`inference.select_phases`).
        on_fit: called with an :class:`inference.selection.PhaseFit` as each K finishes
            (:func:`inference.selection.describe_phase_fit` makes it a line).
        model_options: more options of :class:`InputDrivenARHMM` (``preset``, ``ridge``, ...).

    Returns:
        The :class:`inference.selection.SelectionResult`; ``result.best_model`` is
        fitted to all the demonstrations.
    """
    # A partial, not a closure: worker processes (n_jobs > 1) unpickle it.
    make_model = functools.partial(InputDrivenARHMM, transition_features=transition_features, **model_options)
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
        warm_start=warm_start,
        n_jobs=n_jobs,
        on_fit=on_fit,
        **(fit_options or {}),
    )


class PhaseBound(NamedTuple):
    """The most phases a set of demonstrations supports (:func:`max_supported_phases`).

    Attributes:
        phases: the largest K (at least 1: a single phase is always fitted).
        reason: why ``phases + 1`` is too many, for an error message.
    """

    phases: int
    reason: str


# Bytes per float64 value, and how many (B, T, S, S) tensors an E-step holds at once:
# the log transitions, the pair posteriors xi and one temporary of the same size.
_FLOAT64_BYTES = 8
_E_STEP_COPIES = 3
# The transition M-step's Newton statistics (inference.softmax_regression): per-sample
# curvatures over chunks of at most this many samples, two such tensors at a time.
_NEWTON_CHUNK = 1 << 16
_NEWTON_COPIES = 2


def max_supported_phases(
    demos: Sequence[Demonstration],
    transition_features: str | FeatureFunction | None = None,
    memory_bytes: int | None = None,
    **model_options: Any,
) -> PhaseBound:
    """The largest number of phases that ``demos`` can support, and why not one more.

    K phases are too many when either

    - the model has more free parameters than the demonstrations have observed values
      (every step observes the state's increment, and with ``wrench_observation`` the
      wrench too): on average a phase would have fewer values than parameters; or
    - the E-step's ``(B, T, S, S)`` tensors and the transition M-step's Newton
      statistics would need more than ``memory_bytes`` (default: this machine's
      physical memory, when the system reports it).

    Args:
        demos: the demonstrations the model would be fitted to (one column layout).
        transition_features, model_options: as for :class:`InputDrivenARHMM`.
        memory_bytes: the memory available; ``None`` for the machine's physical memory.
    """
    first = demos[0]
    steps = [demo.num_samples - 1 for demo in demos]
    wrench_observed = InputDrivenARHMM(1, transition_features, **model_options).wrench_observation
    per_step = first.state_dim + (first.wrench_dim if wrench_observed else 0)
    observed = sum(steps) * per_step
    memory = _physical_memory() if memory_bytes is None else memory_bytes

    def too_many(n_phases: int) -> str | None:
        model = InputDrivenARHMM(n_phases, transition_features, **model_options).build(first.state_names, first.wrench_names)
        parameters = model.num_free_parameters()
        if parameters > observed:
            return (
                f"{n_phases} phases have {parameters} free parameters, more than the {observed} values observed "
                f"({sum(steps)} steps of {per_step})"
            )
        needed = _em_memory_bytes(model, len(demos), max(steps), sum(steps))
        if memory is not None and needed > memory:
            return (
                f"{n_phases} phases need about {needed / 1e9:.3g} GB for the E-step's tensors, more than the "
                f"{memory / 1e9:.3g} GB of memory"
            )
        return None

    # Both limits grow with K: double until one is hit, then bisect.
    low, high = 1, 2
    while (reason := too_many(high)) is None:
        low, high = high, 2 * high
    while high - low > 1:
        middle = (low + high) // 2
        if (middle_reason := too_many(middle)) is None:
            low = middle
        else:
            high, reason = middle, middle_reason
    return PhaseBound(low, f"these demonstrations support at most {low} phases: {reason}")


def _em_memory_bytes(model: InputDrivenARHMM, num_demos: int, max_steps: int, total_steps: int) -> int:
    """Bytes of the largest tensors of one EM iteration of ``model`` (built) on this data."""
    states, phases, features = model.num_hmm_states, model.n_phases, model.transitions.feature_dim
    e_step = _E_STEP_COPIES * num_demos * max_steps * states**2
    newton = _NEWTON_COPIES * phases * min(total_steps, _NEWTON_CHUNK) * phases**2 + 3 * phases * (phases * features) ** 2
    return _FLOAT64_BYTES * (e_step + newton)


def _physical_memory() -> int | None:
    """This machine's physical memory in bytes, or ``None`` where the system does not say."""
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (AttributeError, ValueError, OSError):
        return None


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
