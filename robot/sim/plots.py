"""Plot simulated demonstrations: the 3-D path coloured by phase and the wrench over time.

``python -m robot.sim.plots --out DIR`` writes ``DIR/{valley,corner,hose}.png``, two
demonstrations per scene (valley: one from each side).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from phasemodels.demonstration import Demonstration  # noqa: E402
from robot.sim.demonstrator import simulate_demonstrations  # noqa: E402

PHASE_COLOURS = ("tab:gray", "tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple")


def plot_demonstration(demo: Demonstration, axes: Sequence[plt.Axes] | None = None) -> plt.Figure:
    """Draw ``demo``: path ``x, y, z`` coloured by ``demo.phase``, then each wrench component
    over time with the phases shaded (for a hose demo also the twist ``rz``).

    Args:
        demo: a demonstration with position state and (optionally) phase labels.
        axes: a 3-D axes and a 2-D axes to draw into; a new figure when ``None``.

    Returns:
        The figure holding the axes.
    """
    if axes is None:
        figure = plt.figure(figsize=(12, 4.5))
        axes = (figure.add_subplot(1, 2, 1, projection="3d"), figure.add_subplot(1, 2, 2))
    path_axes, wrench_axes = axes
    figure = path_axes.figure
    phase = demo.phase if demo.phase is not None else np.zeros(demo.num_samples, dtype=np.int64)
    position = demo.state[:, :3]
    for label in np.unique(phase):
        mask = phase == label
        path_axes.scatter(*position[mask].T, s=4, color=PHASE_COLOURS[label % len(PHASE_COLOURS)],
                          label=f"phase {label}")
    path_axes.set_xlabel("x [m]")
    path_axes.set_ylabel("y [m]")
    path_axes.set_zlabel("z [m]")
    path_axes.set_title(demo.name)
    path_axes.legend(loc="upper left", fontsize=8)
    changes = np.flatnonzero(np.diff(phase)) + 1
    bounds = np.concatenate(([0], changes, [demo.num_samples - 1]))
    for first, last in zip(bounds[:-1], bounds[1:]):
        wrench_axes.axvspan(demo.time[first], demo.time[last], alpha=0.12,
                            color=PHASE_COLOURS[phase[first] % len(PHASE_COLOURS)], lw=0)
    for column, name in enumerate(demo.wrench_names):
        unit_scale = 1.0 if name.startswith("f") else 10.0
        suffix = "" if unit_scale == 1.0 else " x10 [N m]"
        wrench_axes.plot(demo.time, demo.wrench[:, column] * unit_scale, lw=1, label=name + suffix)
    if "rz" in demo.state_names:
        twist = np.degrees(demo.state[:, demo.state_names.index("rz")]) / 10.0
        wrench_axes.plot(demo.time, twist, "k--", lw=1, label="rz / 10 [deg]")
    wrench_axes.set_xlabel("time [s]")
    wrench_axes.set_ylabel("wrench on the tool [N]")
    wrench_axes.legend(fontsize=8, ncol=2)
    wrench_axes.grid(alpha=0.3)
    return figure


def plot_scene_demonstrations(task: str, out_dir: Path, seed: int = 0, num_demos: int = 2) -> Path:
    """Simulate ``num_demos`` demonstrations of ``task`` and save them in one PNG."""
    demos = simulate_demonstrations(task, num_demos, seed)
    figure = plt.figure(figsize=(13, 4.5 * num_demos))
    for row, demo in enumerate(demos):
        axes = (
            figure.add_subplot(num_demos, 2, 2 * row + 1, projection="3d"),
            figure.add_subplot(num_demos, 2, 2 * row + 2),
        )
        plot_demonstration(demo, axes)
    figure.tight_layout()
    path = Path(out_dir) / f"{task}.png"
    figure.savefig(path, dpi=90)
    plt.close(figure)
    return path


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="Plot simulated demonstrations of every scene.")
    parser.add_argument("--out", required=True, type=Path, help="directory for the PNG files")
    parser.add_argument("--seed", type=int, default=0)
    arguments = parser.parse_args(argv)
    arguments.out.mkdir(parents=True, exist_ok=True)
    for task in ("valley", "corner", "hose"):
        print(plot_scene_demonstrations(task, arguments.out, seed=arguments.seed))


if __name__ == "__main__":
    main()
