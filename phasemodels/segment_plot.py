"""The figure a person checks a segmentation with (``phasemodels segment --plot``).

From top to bottom, on one time axis: the position (and the orientation's rotation
chart, and the torque, when the recording has them) and the force, each with the
Viterbi phases shaded; then the smoothed phase probabilities (what ``segment``
writes as ``p_k``) and the filtered ones (what an online filter knows at each
sample), stacked. Built on a :class:`matplotlib.figure.Figure` with the Agg
canvas, so no display and no pyplot state are needed.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.patches import Patch

import inference
from phasemodels.demonstration import Demonstration

__all__ = ["plot_segmentation"]

SHADE_ALPHA = 0.18


def plot_segmentation(model, demo: Demonstration, table: pd.DataFrame, title: str | None = None) -> Figure:
    """The recording with its phases shaded, and the smoothed and filtered phase probabilities beneath.

    Args:
        model: the fitted :class:`~phasemodels.model.InputDrivenARHMM` that segmented ``demo``.
        demo: the demonstration, as the model saw it.
        table: its segmentation (:func:`phasemodels.cli.segmentation_table`: ``time``,
            ``phase``, ``p_0 .. p_{K-1}``, one row per sample of ``demo``).
        title: the figure's title.

    Returns:
        The figure (draw it with ``figure.savefig``).
    """
    filtered = inference.filtered(model, demo).filtered.detach().cpu().numpy()
    filtered = np.concatenate([filtered, filtered[-1:]], 0)  # the last sample repeats the last step, as the table
    smoothed = table[[f"p_{k}" for k in range(model.n_phases)]].to_numpy()
    time, phase = table["time"].to_numpy(), table["phase"].to_numpy()
    signals = [("position (m)", demo.state[:, :3], demo.state_names[:3])]
    if demo.state_dim > 3:
        signals.append(("orientation (rad)", demo.state[:, 3:], demo.state_names[3:]))
    signals.append(("force (N)", demo.wrench[:, :3], demo.wrench_names[:3]))
    if demo.wrench_dim > 3:
        signals.append(("torque (N m)", demo.wrench[:, 3:], demo.wrench_names[3:]))
    rows = len(signals) + 2
    figure = Figure(figsize=(10, 1.9 * rows), layout="constrained")
    axes = figure.subplots(rows, 1, sharex=True)
    for ax, (label, values, names) in zip(axes, signals):
        _shade_phases(ax, time, phase)
        for column, name in zip(values.T, names):
            ax.plot(time, column, linewidth=1.0, label=name)
        ax.set_ylabel(label)
        ax.legend(loc="upper right", fontsize="small", ncols=len(names))
    colours = [_phase_colour(k) for k in range(model.n_phases)]
    for ax, probabilities, label in ((axes[-2], smoothed, "smoothed"), (axes[-1], filtered, "filtered")):
        ax.stackplot(time, probabilities.T, colors=colours, linewidth=0)
        ax.set_ylim(0.0, 1.0)
        ax.set_ylabel(f"{label}\nP(phase)")
    axes[-1].set_xlabel("time (s)")
    if title:
        figure.suptitle(title, fontsize="medium")
    figure.legend(
        handles=[Patch(color=colour, alpha=0.6, label=f"phase {k}") for k, colour in enumerate(colours)],
        loc="outside lower center", fontsize="small", ncols=model.n_phases, title="Viterbi phases",
    )
    return figure


def _shade_phases(ax: Axes, time: np.ndarray, phase: np.ndarray) -> None:
    """Shade each run of one phase from its first sample to the next run's first."""
    starts = np.flatnonzero(np.diff(phase)) + 1
    bounds = np.concatenate([[0], starts, [len(time) - 1]])
    for begin, end in zip(bounds[:-1], bounds[1:]):
        ax.axvspan(time[begin], time[end], color=_phase_colour(int(phase[begin])), alpha=SHADE_ALPHA, linewidth=0)


def _phase_colour(phase: int) -> str:
    """Phase ``k``'s colour: matplotlib's cycle from its fourth colour, so that no phase wears a signal's."""
    return f"C{(phase + 3) % 10}"
