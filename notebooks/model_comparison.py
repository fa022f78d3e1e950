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
# # How many phases? BIC, AIC and held-out likelihood against K
#
# For simulated valley, corner and hose demonstrations we fit models with
# K = 1 .. K_max phases to **one** and to **two** demonstrations and score them with
#
# * BIC with the model's real free-parameter count (`count="model"`: dynamics,
#   covariances, transition weights) and with the paper's count `K^2 + 2K - 1`
#   (`count="paper"`, which reproduces the paper's BIC-1 / BIC-2 figure),
# * AIC (model count),
# * the log-likelihood per step of an unseen demonstration (no parameter count at all),
#
# for the paper's model and for the identifiable variant (wrench observation,
# ordered phases, the valley's mirror symmetry). The last section compares EM with
# Pyro's SVI on one task.
#
# Small sizes by default (a CI run takes well under a minute); set
# `PHASEMODELS_FULL=1` for the full sizes.

# %%
import os
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from matplotlib.figure import Figure
from matplotlib_inline.backend_inline import set_matplotlib_formats

import inference
from phasemodels import InputDrivenARHMM
from phasemodels.evaluation import evaluate_segmentation
from phasemodels.selection import select_phases
from robot.sim import make_scene, simulate_demonstrations
from robot.sim.model_options import task_options

set_matplotlib_formats("png")  # show Figure objects inline (the notebooks never use pyplot)
FULL = os.environ.get("PHASEMODELS_FULL") == "1"
TASKS = ("valley", "corner", "hose")
MAX_PHASES = 6 if FULL else 3
RESTARTS = 3 if FULL else 1
SPEED = 1.0 if FULL else 2.0  # the demonstrator's speed factor: 2 halves every demonstration
SVI_STEPS = 1000 if FULL else 50
# (model, number of fitted demonstrations) pairs; the small size skips the identifiable model on one.
FITS = (("paper", 1), ("paper", 2), ("identifiable", 1), ("identifiable", 2)) if FULL else (("paper", 1), ("paper", 2), ("identifiable", 2))
FIGURES = Path(os.environ.get("PHASEMODELS_FIGURES", "../docs/figures"))
warnings.simplefilter("ignore", inference.ConvergenceWarning)  # the tables' `converged` column says it


def model_options(task: str, variant: str) -> dict:
    """Options of the paper's model or of the identifiable (contact) variant for ``task``."""
    if variant == "paper":
        return {"preset": "paper"}
    return task_options(task)


# %% [markdown]
# Three demonstrations per task: the first one or two are fitted, the third is the
# unseen one that scores the held-out likelihood (valley: left, right, left).

# %%
demos = {task: simulate_demonstrations(task, 3, seed=0, speed=SPEED) for task in TASKS}
rows = []
for task in TASKS:
    for variant, count in FITS:
        result = select_phases(
            demos[task][:count], max_phases=MAX_PHASES, criterion="bic", restarts=RESTARTS, seed=0,
            heldout=[demos[task][2]], progress=False, **model_options(task, variant),
        )
        table = result.table.assign(task=task, model=variant, demos=count)
        steps = np.array([result.fits[k].num_steps for k in table["K"]])
        paper_count = np.array([result.models[k].num_free_parameters("paper") for k in table["K"]])
        table["bic_paper"] = -2.0 * table["log_likelihood"] + paper_count * np.log(steps)
        rows.append(table)
selection = pd.concat(rows, ignore_index=True)
selection[["task", "model", "demos", "K", "log_likelihood", "num_parameters", "bic", "bic_paper", "aic",
           "heldout_log_likelihood_per_step", "converged"]].round(2)

# %% [markdown]
# The K each criterion chooses (the true number of phases: valley 3, corner 4, hose 2).

# %%
def chosen(group: pd.DataFrame) -> pd.Series:
    return pd.Series({
        "BIC (model count)": int(group.loc[group["bic"].idxmin(), "K"]),
        "BIC (paper count)": int(group.loc[group["bic_paper"].idxmin(), "K"]),
        "AIC": int(group.loc[group["aic"].idxmin(), "K"]),
        "held-out": int(group.loc[group["heldout_log_likelihood_per_step"].idxmax(), "K"]),
        "true K": make_scene(group.name[0]).num_phases,
    })


choices = selection.groupby(["task", "model", "demos"]).apply(chosen, include_groups=False)
choices

# %% [markdown]
# ## The paper's figure: BIC against K for one (BIC-1) and two (BIC-2) demonstrations
#
# Each panel is one task and model; solid lines use the model's parameter count,
# dashed lines the paper's. The criteria are divided by the number of fitted steps,
# so that one and two demonstrations share an axis.

# %%
figure = Figure(figsize=(12, 6.5), layout="constrained")
axes = figure.subplots(2, len(TASKS), squeeze=False)
for column, task in enumerate(TASKS):
    for row, variant in enumerate(("paper", "identifiable")):
        ax = axes[row, column]
        for count, colour in ((1, "C0"), (2, "C1")):
            part = selection[(selection["task"] == task) & (selection["model"] == variant) & (selection["demos"] == count)]
            if part.empty:  # not fitted at the small size
                continue
            steps = sum(d.num_samples - 1 for d in demos[task][:count])
            ax.plot(part["K"], part["bic"] / steps, "o-", color=colour, label=f"BIC-{count} (model count)")
            ax.plot(part["K"], part["bic_paper"] / steps, "s--", color=colour, label=f"BIC-{count} (paper count)")
        ax.axvline(make_scene(task).num_phases, color="0.6", linestyle=":", label="true K")
        ax.set_title(f"{task}, {variant} model", fontsize=10)
        ax.set_xlabel("number of phases K")
        ax.set_ylabel("BIC per step")
        ax.set_xticks(range(1, MAX_PHASES + 1))
axes[0, 0].legend(fontsize=7)
FIGURES.mkdir(parents=True, exist_ok=True)
figure.savefig(FIGURES / "model_comparison.png", dpi=110)
figure

# %% [markdown]
# ## Held-out likelihood and AIC against K

# %%
figure = Figure(figsize=(12, 3.6), layout="constrained")
axes = figure.subplots(1, len(TASKS))
for ax, task in zip(axes, TASKS):
    for variant, colour in (("paper", "C0"), ("identifiable", "C2")):
        for count, style in ((1, ":"), (2, "-")):
            part = selection[(selection["task"] == task) & (selection["model"] == variant) & (selection["demos"] == count)]
            if part.empty:
                continue
            ax.plot(part["K"], part["heldout_log_likelihood_per_step"], "o" + style, color=colour,
                    label=f"{variant}, {count} demo(s)")
    ax.set_title(f"{task}: held-out log-likelihood per step", fontsize=10)
    ax.set_xlabel("number of phases K")
axes[0].legend(fontsize=7)
figure

# %% [markdown]
# ## EM against SVI
#
# The paper's model with the true K on two valley demonstrations: EM, and Pyro's
# SVI with a MAP guide started from the same k-means initialisation. Scored by the
# log-likelihood of the training data and the segmentation of the unseen third
# demonstration.

# %%
from functools import partial  # noqa: E402

from inference.svi import fit_svi  # noqa: E402  (imports Pyro)
from phasemodels.pyro_model import ARHMMPyroModel  # noqa: E402

train, test = demos["valley"][:2], demos["valley"][2:]
em_model = InputDrivenARHMM(3, preset="paper")
em_fit = inference.fit_em(em_model, train, restarts=RESTARTS, seed=0)
svi_model = InputDrivenARHMM(3, preset="paper")
svi_model.initialize(svi_model.prepare(train), torch.Generator().manual_seed(0))
svi_fit = fit_svi(svi_model, train, guide="map", steps=SVI_STEPS, lr=0.02, seed=0, progress=False,
                  pyro_model=partial(ARHMMPyroModel, svi_model))
comparison = pd.DataFrame([
    {"method": "EM", "training log-likelihood": em_fit.log_likelihood, **evaluate_segmentation(em_model, test)},
    {"method": f"SVI (MAP, {SVI_STEPS} steps)", "training log-likelihood": svi_fit.log_likelihood,
     **evaluate_segmentation(svi_model, test)},
])
comparison.round(3)
