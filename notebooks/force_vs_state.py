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
# # Force- or state-driven transitions?
#
# The paper claims that transitions driven by the measured force segment compliant
# phases better than transitions driven by the position relative to the goal
# (Kroemer et al. 2014) when the demonstrations start from different places. We
# train on two valley demonstrations (one from the left, one from the right),
# test on unseen demonstrations from other starts, and compare the transition
# features `force`, `state`, `force+state` and `none` (a homogeneous AR-HMM):
#
# * segmentation accuracy (Viterbi, best label matching) and filtered-phase
#   accuracy (the online filter's argmax, what drives the controller),
# * the median delay from a true phase change until the filter names the new phase,
# * the reproduction success rate of the learned primitives in the simulator.
#
# Three models: the paper's; the identifiable one (the contact preset, with `robot.sim.model_options.task_options`),
# whose wrench observation term tells the phase from what the tool feels whatever
# drives the transitions; and that model without its wrench term, where the wrench
# reaches the phase only through the transitions (and the dynamics' input) of a model
# whose phases are otherwise identifiable: the comparison the paper's claim is about.
#
# See `experiments.ablation` (also `phasemodels ablate`). Small sizes by default; set
# `PHASEMODELS_FULL=1` for 10 seeds, the three models and reproductions.

# %%
import os
import warnings
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from matplotlib_inline.backend_inline import set_matplotlib_formats

import inference
from experiments.ablation import FEATURES, METRICS, MODELS, margins, plot_ablation, run_ablation, summarise
from experiments.ablation import ablation_demonstrations
from phasemodels import InputDrivenARHMM

set_matplotlib_formats("png")  # show Figure objects inline (the notebooks never use pyplot)
FULL = os.environ.get("PHASEMODELS_FULL") == "1"
PHASE_COLOURS = ("tab:gray", "tab:blue", "tab:orange", "tab:green")  # shading of the true phases
SIZES = (
    dict(seeds=10, models=MODELS, num_test=4, reproduction_runs=2, restarts=3, speed=1.0)
    if FULL
    else dict(seeds=1, models=("paper",), num_test=1, reproduction_runs=0, restarts=1, speed=2.0)
)
FIGURES = Path(os.environ.get("PHASEMODELS_FIGURES", "../docs/figures"))
RESULTS = Path("../results/force_vs_state") if FULL else None  # FULL runs resume from here

# %% [markdown]
# ## The ablation table (mean and std over seeds)

# %%
frame = run_ablation(
    ("valley",), FEATURES, SIZES["seeds"], RESULTS, workers=None if FULL else 1, models=SIZES["models"],
    progress=False, num_test=SIZES["num_test"], reproduction_runs=SIZES["reproduction_runs"],
    restarts=SIZES["restarts"], speed=SIZES["speed"],
)
table = summarise(frame)
table[["task", "model", "features", "seeds"] + [f"{m}_{s}" for m in METRICS for s in ("mean", "std")]].round(3)

# %% [markdown]
# ## The margin of force over state, paired by seed
#
# `p_value` is the two-sided Wilcoxon signed-rank test of a zero median margin.

# %%
margins(frame).round(4)

# %%
figure = plot_ablation(frame)
figure

# %% [markdown]
# ## Phase probabilities over time: force against state
#
# The same two training demonstrations and the first test demonstration of seed 0;
# the online filter's predictive probabilities of each phase, with the true phase
# shaded underneath (phase labels are matched to the truth by overlap).

# %%
from phasemodels.metrics import match_labels  # noqa: E402

demos = ablation_demonstrations("valley", 0, 2 + SIZES["num_test"], SIZES["speed"])
train, test = list(demos[:2]), demos[2]
figure = Figure(figsize=(12, 3.6), layout="constrained")
axes = figure.subplots(1, 2, sharey=True)
for ax, features in zip(axes, ("force", "state")):
    model = InputDrivenARHMM(3, features, preset="paper")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", inference.ConvergenceWarning)
        inference.fit_em(model, train, restarts=SIZES["restarts"], seed=0)
    predicted = inference.filtered(model, test).predicted.numpy()
    steps = len(predicted)
    truth = test.phase[:steps]
    mapping = match_labels(truth, predicted.argmax(-1), 3, 3)  # model phase -> true phase
    time = test.time[:steps]
    for phase in range(3):
        ax.fill_between(time, 0, 1, where=truth == phase, color=PHASE_COLOURS[phase], alpha=0.15, step="post", linewidth=0)
    for k in np.argsort(mapping):
        ax.plot(time, predicted[:, k], color=PHASE_COLOURS[mapping[k]], label=f"p(phase {k}) ~ true phase {mapping[k]}")
    accuracy = np.mean(mapping[predicted.argmax(-1)] == truth)
    ax.set_title(f"{features} transitions: filtered accuracy {accuracy:.2f}", fontsize=10)
    ax.set_xlabel("time (s)")
    ax.legend(fontsize=7, loc="center right")
axes[0].set_ylabel("predictive phase probability")
FIGURES.mkdir(parents=True, exist_ok=True)
figure.savefig(FIGURES / "force_vs_state.png", dpi=110)
figure
