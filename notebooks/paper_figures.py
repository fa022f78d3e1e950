# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # The paper's figures, on simulated demonstrations
#
# 1. the normalised forward variable alpha (the filtered phase probabilities) over
#    time, for a model fitted to one and to two valley demonstrations;
# 2. the 3-D tool path coloured by phase;
# 3. the prediction-error matrix E_j(theta_i): the mean squared one-step error
#    |s_{t+1}(theta_i) - s_{t+1}|^2 of phase i's dynamics on the steps of phase j;
# 4. the hose task's force, torque, phase and orientation during a reproduction.
#
# The paper's model (force-driven transitions) throughout, except the reproduction,
# which uses the identifiable variant (the one that segments the tasks correctly).
# Small sizes by default; `PHASEMODELS_FULL=1` for full ones.

# %%
import os
import warnings
from pathlib import Path

import numpy as np
import torch
from matplotlib.figure import Figure
from matplotlib_inline.backend_inline import set_matplotlib_formats

import inference
import robot
from phasemodels import InputDrivenARHMM
from robot.sim import Hose, simulate_demonstrations
from robot.sim.model_options import task_options

set_matplotlib_formats("png")  # show Figure objects inline (the notebooks never use pyplot)
FULL = os.environ.get("PHASEMODELS_FULL") == "1"
PHASE_COLOURS = ("tab:gray", "tab:blue", "tab:orange", "tab:green")  # shading of the true phases
RESTARTS = 3 if FULL else 1
SPEED = 1.0 if FULL else 2.0  # the demonstrator's speed factor: 2 halves every demonstration
REPRODUCTION_TIME = 10.0 if FULL else 5.0  # s of simulated reproduction (a hose run takes about 3 s)
FIGURES = Path(os.environ.get("PHASEMODELS_FIGURES", "../docs/figures"))
warnings.simplefilter("ignore", inference.ConvergenceWarning)

demos = simulate_demonstrations("valley", 2, seed=0, speed=SPEED)  # one from the left, one from the right
models = {}
for count in (1, 2):
    models[count] = InputDrivenARHMM(3, preset="paper")
    inference.fit_em(models[count], demos[:count], restarts=RESTARTS, seed=0)

# %% [markdown]
# ## 1. The normalised forward variable alpha
#
# `inference.filtered(...).filtered[t, j]` is alpha_t(j) normalised over j:
# p(rho_t = j | z_1 .. z_{t+1}). The true phases are shaded (grey free motion,
# blue on one plate, orange in the bottom line); model phases are numbered in the
# order they appear.

# %%
figure = Figure(figsize=(13, 8), layout="constrained")
grid = figure.add_gridspec(2, 2)
alpha_axes = [figure.add_subplot(grid[0, 0]), figure.add_subplot(grid[0, 1])]
for ax, count in zip(alpha_axes, (1, 2)):
    demo = demos[0]
    alpha = inference.filtered(models[count], demo).filtered.numpy()
    time = demo.time[: len(alpha)]
    for phase in range(3):
        ax.fill_between(time, 0, 1, where=demo.phase[: len(alpha)] == phase, color=PHASE_COLOURS[phase],
                        alpha=0.15, step="post", linewidth=0)
    for k in range(3):
        ax.plot(time, alpha[:, k], color=f"C{k + 3}", label=f"alpha (phase {k})")
    ax.set_title(f"normalised alpha, model fitted to {count} demonstration{'s' if count > 1 else ''}", fontsize=10)
    ax.set_xlabel("time (s)")
    ax.legend(fontsize=7, loc="center right")

# %% [markdown]
# ## 2. The tool path coloured by phase (Viterbi, two-demonstration model)

# %%
path_axes = figure.add_subplot(grid[1, 0], projection="3d")
paths = inference.viterbi(models[2], demos).numpy()
for demo, path in zip(demos, paths):
    labels = path[: demo.num_samples - 1]
    for k in range(3):
        rows = labels == k
        path_axes.scatter(*(demo.state[:-1][rows] * 1000).T, s=3, color=f"C{k + 3}", label=f"phase {k}" if demo is demos[0] else None)
path_axes.set_xlabel("x (mm)")
path_axes.set_ylabel("y (mm)")
path_axes.set_zlabel("z (mm)")
path_axes.set_title("tool path by phase (left and right start)", fontsize=10)
path_axes.legend(fontsize=7)

# %% [markdown]
# ## 3. The prediction-error matrix E_j(theta_i)
#
# One-step prediction with phase i's dynamics, s_{t+1} = A_i s_t + B_i [w_t, 1],
# scored on the steps Viterbi assigns to phase j. A phase's own dynamics should
# predict its steps best (the smallest bar of each group is its own colour).

# %%
def prediction_error_matrix(model: InputDrivenARHMM, demos, labels: np.ndarray) -> np.ndarray:
    """``(K, K)``: ``[j, i]`` mean |s_{t+1}(theta_i) - s_{t+1}|^2 over the steps labelled j."""
    data = model.prepare(demos)
    mask = data.mask
    predicted = model.dynamics.mean_increment(data)[mask]  # (n, K, m)
    squared = ((predicted - data.increment[mask][:, None]) ** 2).sum(-1).numpy()  # (n, K)
    flat = labels[mask.numpy()]
    return np.stack([squared[flat == j].mean(0) if np.any(flat == j) else np.full(model.n_phases, np.nan)
                     for j in range(model.n_phases)])


errors = prediction_error_matrix(models[2], demos, paths) * 1e6  # m^2 -> mm^2
error_axes = figure.add_subplot(grid[1, 1])
width = 0.8 / 3
for i in range(3):
    error_axes.bar(np.arange(3) + (i - 1) * width, errors[:, i], width, color=f"C{i + 3}", label=f"theta_{i} (phase {i}'s dynamics)")
error_axes.set_yscale("log")
error_axes.set_xticks(range(3), [f"steps of phase {j}" for j in range(3)])
error_axes.set_ylabel("E_j(theta_i), mm^2 per step")
error_axes.set_title("one-step prediction error", fontsize=10)
error_axes.legend(fontsize=7)
FIGURES.mkdir(parents=True, exist_ok=True)
figure.savefig(FIGURES / "paper_figures.png", dpi=110)
figure

# %% [markdown]
# ## 4. The hose task during reproduction
#
# The identifiable model fitted to two hose demonstrations, one impedance primitive
# per phase, and the online sequencer on the simulated coupler.

# %%
hose_demos = simulate_demonstrations("hose", 2, seed=0, speed=SPEED)
hose_model = InputDrivenARHMM(2, **task_options("hose"))
inference.fit_em(hose_model, hose_demos, restarts=RESTARTS, seed=0)
primitives = robot.learn_primitives(hose_model, hose_demos)
run = robot.Sequencer(hose_model, primitives, backend=Hose(seed=1, time_limit=REPRODUCTION_TIME)).run()
log = run.to_dataframe()
twist = np.degrees(2 * np.arctan2(log["qz"], log["qw"]))

figure = Figure(figsize=(12, 7), layout="constrained")
axes = figure.subplots(4, 1, sharex=True)
for name in ("fx", "fy", "fz"):
    axes[0].plot(log["time"], log[name], label=name)
for name in ("tx", "ty", "tz"):
    axes[1].plot(log["time"], log[name], label=name)
axes[2].step(log["time"], log["phase"], where="post", label="sequencer's phase")
axes[2].step(log["time"], log["true_phase"], where="post", linestyle="--", label="true phase")
axes[3].plot(log["time"], twist, label="twist about z")
for ax, unit in zip(axes, ("force (N)", "torque (N m)", "phase", "orientation (deg)")):
    ax.set_ylabel(unit)
    ax.legend(fontsize=7, loc="upper left")
axes[-1].set_xlabel("time (s)")
axes[0].set_title(f"hose reproduction: stopped on {run.stop_reason!r}, success = {run.success}", fontsize=10)
figure
