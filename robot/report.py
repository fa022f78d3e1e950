"""Figures and a markdown summary of reproduction runs (matplotlib, no display needed).

Figures are built with :class:`matplotlib.figure.Figure` directly (the Agg canvas),
so nothing here touches pyplot or needs a display.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np
from matplotlib.figure import Figure

from phasemodels.files import write_atomically
from robot.safety import SafetyLimits
from robot.sequencer import RunLog

__all__ = ["force_figure", "path_figure", "phase_figure", "write_summary"]


def phase_figure(log: RunLog, title: str | None = None) -> Figure:
    """The predictive phase probabilities of one run over time, above the decided and true phase."""
    figure = Figure(figsize=(8, 4.5), layout="constrained")
    top, bottom = figure.subplots(2, 1, sharex=True, height_ratios=(3, 1.4))
    k = log.probabilities.shape[1]
    top.stackplot(log.time, log.probabilities.T, labels=[f"phase {j}" for j in range(k)], colors=[f"C{j}" for j in range(k)])
    top.set_ylim(0, 1)
    top.set_ylabel("p(phase of the next step)")
    top.legend(loc="upper right", fontsize="small")
    top.set_title(title or f"reproduction run: {log.stop_reason}")
    if np.any(log.true_phase >= 0):
        bottom.step(log.time, log.true_phase, where="post", color="k", label="true phase (simulator)")
    bottom.step(log.time, log.phase, where="post", color="C3", linestyle="--", label="sequencer's phase")
    bottom.set_yticks(range(k))
    bottom.set_xlabel("time (s)")
    bottom.set_ylabel("phase")
    bottom.legend(loc="lower right", fontsize="small")
    return figure


def path_figure(logs: Sequence[RunLog], scene=None, demos: Sequence = ()) -> Figure:
    """3-D tool paths of runs coloured by the sequencer's phase, with demonstrations in grey.

    ``scene``: a :class:`robot.sim.ValleyScene` draws the valley's bottom line and plate edges.
    """
    figure = Figure(figsize=(7, 6), layout="constrained")
    axes = figure.add_subplot(projection="3d")
    for demo in demos:
        axes.plot(*demo.state[:, :3].T, color="0.6", linewidth=1.0)
    for log in logs:
        for phase in np.unique(log.phase):
            where = log.phase == phase
            axes.scatter(*log.position[where].T, s=2, color=f"C{phase}")
    for phase in sorted({int(p) for log in logs for p in np.unique(log.phase)}):
        axes.scatter([], [], [], color=f"C{phase}", label=f"phase {phase}")
    if demos:
        axes.plot([], [], [], color="0.6", label="demonstrations")
    if scene is not None and hasattr(scene, "bottom_end"):
        origin, length, width = np.asarray(scene.origin), scene.length, scene.width
        for side in (-1.0, 1.0):
            edge = origin + np.array([side * width, 0.0, width])
            corners = np.array([origin, origin + [0, length, 0], edge + [0, length, 0], edge, origin])
            axes.plot(*corners.T, color="k", linewidth=0.8)
        axes.scatter(*scene.bottom_end, marker="*", s=120, color="k", label="goal")
    axes.set_xlabel("x (m)")
    axes.set_ylabel("y (m)")
    axes.set_zlabel("z (m)")
    axes.legend(loc="upper left", fontsize="small")
    axes.set_title(f"{len(logs)} reproduction runs, coloured by phase")
    return figure


def force_figure(log: RunLog) -> Figure:
    """Measured contact force and commanded force of one run over time, with its phases shaded."""
    figure = Figure(figsize=(8, 4.5), layout="constrained")
    measured, commanded = figure.subplots(2, 1, sharex=True)
    for axes, values, label in ((measured, log.wrench[:, :3], "measured contact force (N)"), (commanded, log.commanded[:, :3], "commanded force (N)")):
        for column, name in enumerate("xyz"):
            axes.plot(log.time, values[:, column], color=f"C{column}", label=f"f{name}")
        axes.set_ylabel(label)
        changes = np.flatnonzero(np.diff(log.phase)) + 1
        bounds = np.r_[0, changes, len(log.time) - 1]
        for start, end in zip(bounds[:-1], bounds[1:]):
            axes.axvspan(log.time[start], log.time[end], color=f"C{log.phase[start]}", alpha=0.08, linewidth=0)
        axes.legend(loc="upper right", fontsize="small", ncol=3)
    commanded.set_xlabel("time (s); shading: the sequencer's phase")
    return figure


def write_summary(
    path: str | os.PathLike,
    *,
    table,
    num_phases: int,
    accuracies: dict[str, float],
    primitives: Sequence,
    logs: Sequence[RunLog],
    sides: Sequence[str],
    model_options: dict,
    seconds: float,
    overwrite: bool = False,
) -> Path:
    """A markdown summary: BIC table, segmentation accuracy, primitives, reproduction numbers.

    Written through :func:`phasemodels.files.write_atomically`: without ``overwrite``
    an existing ``path`` raises :class:`FileExistsError` and is left as it was.
    """
    lines = ["# phasemodels demo: the simulated valley", ""]
    lines += [f"Model: `InputDrivenARHMM({num_phases}, {', '.join(f'{k}={v!r}' for k, v in model_options.items())})`.", ""]
    if table is not None:
        lines += ["## Number of phases (BIC)", "", _markdown_table(table), "", f"Chosen K = {num_phases}.", ""]
    lines += ["## Segmentation accuracy against the simulator's ground truth (Viterbi, best label permutation)", ""]
    lines += [f"- {name} demonstrations: {value:.3f}" for name, value in accuracies.items()] + [""]
    lines += ["## Impedance primitives", "", "| phase | v_d | speed (m/s) | compliant axes |", "| --- | --- | --- | --- |"]
    for primitive in primitives:
        axes = "; ".join(np.array2string(axis, precision=2) for axis in primitive.compliant_axes) or "none"
        lines.append(f"| {primitive.phase} | {np.array2string(primitive.direction, precision=2)} | {primitive.speed:.3f} | {axes} |")
    lines += ["", "## Reproduction from starts perturbed by up to 2 cm", ""]
    window = SafetyLimits().force_window
    lines += [f"| side | runs | reached the goal | median time (s) | largest {window:g} s mean force (N) |", "| --- | --- | --- | --- | --- |"]
    for side in dict.fromkeys(sides):
        mine = [log for log, s in zip(logs, sides) if s == side]
        good = [log for log in mine if log.stop_reason == "success"]
        median = f"{np.median([log.duration for log in good]):.2f}" if good else "-"
        force = max(_window_force(log, window) for log in mine)
        lines.append(f"| {side} | {len(mine)} | {len(good)} | {median} | {force:.1f} |")
    failures = [log.stop_reason for log in logs if log.stop_reason != "success"]
    if failures:
        lines += ["", "Runs that did not reach the goal: " + "; ".join(failures)]
    lines += ["", f"Whole demo: {seconds:.0f} s.", ""]
    text = "\n".join(lines)
    return write_atomically(path, lambda temporary: temporary.write_text(text), overwrite=overwrite)


def _window_force(log: RunLog, window: float) -> float:
    """The largest ``|f|`` of a run averaged over ``window`` s, as the force limit averages it."""
    magnitude = np.linalg.norm(log.wrench[:, :3], axis=1)
    period = float(np.median(np.diff(log.time))) if len(log.time) > 1 else window
    ticks = max(1, int(round(window / period)))
    if len(magnitude) < ticks:
        return float(magnitude.max(initial=0.0))
    return float(np.convolve(magnitude, np.ones(ticks) / ticks, mode="valid").max())


def _markdown_table(frame) -> str:
    header = "| " + " | ".join(str(c) for c in frame.columns) + " |"
    rule = "| " + " | ".join("---" for _ in frame.columns) + " |"
    rows = ["| " + " | ".join(_cell(v) for v in row) + " |" for row in frame.itertuples(index=False)]
    return "\n".join([header, rule, *rows])


def _cell(value) -> str:
    if isinstance(value, (float, np.floating)):
        return f"{value:.6g}"
    return str(value)
