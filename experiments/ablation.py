"""The force-vs-state ablation: which transition features segment compliant phases?

One job (:func:`ablation_job`) simulates training demonstrations of a task from two
starting positions and unseen test demonstrations from other starts, fits a model
with the given transition features (``force``, ``state``, ``force+state``, ``none``),
and scores it on the test demonstrations against the simulator's ground truth:

* ``segmentation_accuracy``: Viterbi labels, best label matching;
* ``filtered_accuracy``: argmax of the online filter's predictive probabilities
  (what drives the controller), with the same matching;
* ``detection_delay``: median seconds from a true phase change until the filter's
  argmax names the new phase (a miss counts the whole phase);
* ``reproduction_success``: the fraction of simulated reproductions from other
  starts that succeed (impedance primitives learned from the training
  demonstrations, run by the online sequencer); NaN when not asked for.

``model="paper"`` is the paper's model; ``model="identifiable"`` has the options
of the contact preset (with :func:`robot.sim.model_options.task_options`), which make
the phases identifiable; ``model="no-wrench-term"`` is that model without its wrench
observation term. Only there does the comparison test what the paper claims: with
the wrench term, what the tool feels tells the phase whatever drives the
transitions, and under the paper's model the phases are not identifiable; without
it, the wrench reaches the phase only through the transitions (and the dynamics'
input), on a model whose phases are otherwise identifiable.

:func:`run_ablation` runs the sweep over tasks, feature sets, models and seeds
with :func:`experiments.runner.run_jobs` (resumable, parallel), :func:`summarise`
gives mean and std per feature set, :func:`margins` the paired margins of force
over state with a signed-rank test, and :func:`plot_ablation` draws it.
``phasemodels ablate`` is :func:`run_ablate`.

Starting positions: the valley's two training demonstrations start on the left
and on the right; the corner and the hose have one nominal start, so their
demonstrations differ by the start jitter (``START_SPREAD``, wider than the
demonstrator's default). Test demonstrations draw their own starts from the
same spread (other indices of the seed), and reproductions start from further draws.
"""

from __future__ import annotations

import argparse
import functools
import math
import time
import warnings
from pathlib import Path
from typing import Sequence

import numpy as np
import pandas as pd
from matplotlib.figure import Figure
from scipy.stats import wilcoxon

import inference
from phasemodels import InputDrivenARHMM
from phasemodels.evaluation import evaluate_segmentation
from robot.sim.model_options import task_options

from .runner import run_jobs

__all__ = [
    "FEATURES",
    "METRICS",
    "MODELS",
    "START_SPREAD",
    "ablation_demonstrations",
    "ablation_job",
    "add_ablate_arguments",
    "margins",
    "model_options",
    "plot_ablation",
    "run_ablate",
    "run_ablation",
    "summarise",
]

FEATURES = ("force", "state", "force+state", "none")
MODELS = ("paper", "identifiable", "no-wrench-term")
TASKS = ("valley", "corner", "hose")
METRICS = ("segmentation_accuracy", "filtered_accuracy", "detection_delay", "reproduction_success")
METRIC_LABELS = {
    "segmentation_accuracy": "segmentation accuracy",
    "filtered_accuracy": "filtered-phase accuracy",
    "detection_delay": "median detection delay (s)",
    "reproduction_success": "reproduction success rate",
}
# Half-width (m) of the uniform start jitter of every demonstration and reproduction:
# with the demonstrator's default 1 cm, two demonstrations of the corner or the hose
# would start almost at the same place.
START_SPREAD = {"valley": 0.03, "corner": 0.03, "hose": 0.02}
NUM_TRAINING = 2
REPRODUCTION_TIME_LIMIT = 10.0  # s: a successful valley or corner run takes about 3 s


def ablation_job(
    task: str,
    features: str,
    seed: int,
    model: str = "paper",
    num_test: int = 4,
    reproduction_runs: int = 2,
    restarts: int = 3,
    speed: float = 1.0,
) -> dict:
    """Fit one model on two demonstrations and score it on unseen ones; one result row.

    Pure and seeded: the same arguments give the same row (but ``fit_seconds``).

    Args:
        task: ``"valley"``, ``"corner"`` or ``"hose"``; K is the task's number of phases.
        features: transition features of the model (``"force"``, ``"state"``, ...).
        seed: seeds the demonstrations (training: indices 0 and 1; test: 2 ..), EM's
            restarts, the reproduction starts and their sensor noise.
        model: one of :data:`MODELS` (see the module docstring).
        num_test: unseen test demonstrations.
        reproduction_runs: simulated reproductions (0: skip, ``reproduction_success`` NaN).
        restarts: EM restarts.
        speed: the demonstrator's speed factor (2 halves every demonstration: tests).

    Returns:
        A JSON-able dict: the arguments, ``num_phases``, ``log_likelihood`` of the
        training fit, ``converged``, the four :data:`METRICS`, ``fit_seconds``.
    """
    from robot.sim import make_scene

    options = model_options(task, model)
    if num_test < 1:
        raise ValueError(f"num_test must be at least 1, got {num_test}")
    scene = make_scene(task)
    demos = ablation_demonstrations(task, seed, NUM_TRAINING + num_test, speed)
    train, test = list(demos[:NUM_TRAINING]), list(demos[NUM_TRAINING:])
    fitted = InputDrivenARHMM(scene.num_phases, features, **options)
    started = time.perf_counter()
    with warnings.catch_warnings():
        # A restart that stops at max_iter is recorded in `converged`, not raised.
        warnings.simplefilter("ignore", inference.ConvergenceWarning)
        fit = inference.fit_em(fitted, train, restarts=restarts, seed=seed)
    fit_seconds = time.perf_counter() - started
    scores = evaluate_segmentation(fitted, test)
    return {
        "task": task,
        "features": features,
        "model": model,
        "seed": seed,
        "num_phases": scene.num_phases,
        "num_test": num_test,
        "log_likelihood": fit.log_likelihood,
        "converged": bool(fit.converged),
        "segmentation_accuracy": scores["smoothed_accuracy"],
        "filtered_accuracy": scores["filtered_accuracy"],
        "detection_delay": scores["median_delay"],
        "reproduction_success": _reproduction_success(fitted, train, scene, seed, reproduction_runs),
        "fit_seconds": fit_seconds,
    }


def model_options(task: str, model: str) -> dict:
    """The :class:`~phasemodels.InputDrivenARHMM` options of one of :data:`MODELS` for ``task``."""
    if model not in MODELS:
        raise ValueError(f"model must be one of {MODELS}, got {model!r}")
    if model == "paper":
        return {"preset": "paper"}
    options = task_options(task)  # the contact preset and what the task tells
    if model == "no-wrench-term":  # which also resets wrench_min_std and wrench_dof
        options["wrench_observation"] = False
    return options


@functools.lru_cache(maxsize=4)
def ablation_demonstrations(task: str, seed: int, num_demos: int, speed: float = 1.0) -> tuple:
    """The demonstrations of one seed: training (indices 0, 1), then test (cached: the jobs of
    one seed share them within a process). Starts jitter by ``START_SPREAD[task]``."""
    from robot.sim import simulate_demonstrations

    return tuple(simulate_demonstrations(task, num_demos, seed, start_spread=START_SPREAD[task], speed=speed))


def _reproduction_success(model, train, scene, seed: int, runs: int) -> float:
    """Fraction of ``runs`` simulated reproductions from jittered starts that succeed."""
    if runs == 0:
        return math.nan
    from robot import Sequencer, learn_primitives
    from robot.sim.batch import SimulatedBatch, run_batch

    primitives = learn_primitives(model, train)
    rng = np.random.default_rng([seed, 2])
    sides = [scene.sides[index % len(scene.sides)] for index in range(runs)]
    starts = np.stack([scene.default_start(side) for side in sides])
    starts = starts + rng.uniform(-START_SPREAD[scene.name], START_SPREAD[scene.name], starts.shape)
    batch = SimulatedBatch(scene, starts, [seed * 1000 + index for index in range(runs)], time_limit=REPRODUCTION_TIME_LIMIT)
    logs = run_batch([Sequencer(model, primitives, None) for _ in range(runs)], batch)
    return float(np.mean([bool(log.success) for log in logs]))


def run_ablation(
    tasks: Sequence[str] = ("valley",),
    features_list: Sequence[str] = FEATURES,
    seeds: int | Sequence[int] = 10,
    results_dir=None,
    workers: int | None = None,
    ray_address: str | None = None,
    models: Sequence[str] = MODELS,
    progress: bool | None = None,
    **job_options,
) -> pd.DataFrame:
    """Every combination of task, feature set, model and seed as :func:`ablation_job` rows.

    ``seeds`` is a count (seeds ``0 .. n-1``) or the seeds themselves. Results are
    saved per job in ``results_dir`` (a rerun resumes; see
    :func:`experiments.runner.run_jobs`). ``job_options`` go to every job
    (``num_test``, ``reproduction_runs``, ``restarts``, ``speed``).
    """
    seed_list = list(range(seeds)) if isinstance(seeds, int) else [int(s) for s in seeds]
    for name, values, known in (("tasks", tasks, TASKS), ("features", features_list, FEATURES), ("models", models, MODELS)):
        unknown = [value for value in values if value not in known]
        if unknown:
            raise ValueError(f"{name}: unknown {unknown}; choose from {list(known)}")
    if not seed_list or not tasks or not features_list or not models:
        raise ValueError("run_ablation needs at least one task, feature set, model and seed")
    # Seed-major order, so that the jobs sharing a seed's demonstrations tend to run together.
    jobs = [
        {"task": task, "features": features, "seed": seed, "model": model, **job_options}
        for task in tasks
        for seed in seed_list
        for model in models
        for features in features_list
    ]
    rows = run_jobs(ablation_job, jobs, results_dir, workers=workers, ray_address=ray_address, progress=progress)
    return pd.DataFrame(rows)


def summarise(frame: pd.DataFrame) -> pd.DataFrame:
    """Mean and standard deviation of every metric per task, model and feature set.

    Columns ``task, model, features, seeds`` and ``<metric>_mean``, ``<metric>_std``;
    feature sets in the order of :data:`FEATURES`.
    """
    groups = frame.groupby(["task", "model", "features"], sort=False)
    stats = groups[list(METRICS)].agg(["mean", "std"])
    stats.columns = [f"{metric}_{stat}" for metric, stat in stats.columns]
    stats.insert(0, "seeds", groups["seed"].nunique())
    table = stats.reset_index()
    order = {name: index for index, name in enumerate(FEATURES)}
    table = table.sort_values(["task", "model", "features"], key=lambda c: c.map(order) if c.name == "features" else c)
    return table.reset_index(drop=True)


def margins(frame: pd.DataFrame, first: str = "force", second: str = "state") -> pd.DataFrame:
    """Paired margins of feature set ``first`` over ``second`` per task, model and metric.

    Seeds are the pairs (one seed's two fits share their demonstrations). Columns
    ``task, model, metric, seeds``; ``margin_mean`` and ``margin_std`` of
    ``first - second``; ``first_better`` and ``second_better``, the seeds where each
    is better (a shorter detection delay is better); ``p_value``, the two-sided
    Wilcoxon signed-rank test of a zero median margin (seeds with no difference
    left out; 1 when no seed differs). Metrics that are NaN throughout are left out.
    """
    rows = []
    for (task, model), group in frame.groupby(["task", "model"], sort=False):
        pairs = group.pivot(index="seed", columns="features", values=list(METRICS))
        for metric in METRICS:
            if (metric, first) not in pairs or (metric, second) not in pairs:
                continue
            difference = (pairs[(metric, first)] - pairs[(metric, second)]).dropna().to_numpy()
            if len(difference) == 0:
                continue
            better = -difference if metric == "detection_delay" else difference
            differing = difference[difference != 0]
            rows.append({
                "task": task, "model": model, "metric": metric, "seeds": len(difference),
                "margin_mean": float(difference.mean()),
                "margin_std": float(difference.std(ddof=1)) if len(difference) > 1 else math.nan,
                "first_better": int((better > 0).sum()), "second_better": int((better < 0).sum()),
                "p_value": float(wilcoxon(differing).pvalue) if len(differing) else 1.0,
            })
    return pd.DataFrame(rows, columns=["task", "model", "metric", "seeds", "margin_mean", "margin_std",
                                       "first_better", "second_better", "p_value"])


def plot_ablation(frame: pd.DataFrame, path=None) -> Figure:
    """Bars of each metric's mean (± std over seeds, dots: single seeds) per feature set; a row per task.

    Models are side-by-side bars. Saved to ``path`` when given (format from its suffix).
    """
    table = summarise(frame)
    tasks = list(dict.fromkeys(table["task"]))
    metrics = [m for m in METRICS if table[f"{m}_mean"].notna().any()]
    figure = Figure(figsize=(3.4 * len(metrics), 2.9 * len(tasks)), layout="constrained")
    axes = np.atleast_2d(figure.subplots(len(tasks), len(metrics), squeeze=False))
    models = [model for model in MODELS if model in set(table["model"])]
    width = 0.8 / len(models)
    for row, task in enumerate(tasks):
        for column, metric in enumerate(metrics):
            ax = axes[row, column]
            features = [f for f in FEATURES if f in set(table.loc[table["task"] == task, "features"])]
            positions = np.arange(len(features))
            for index, model in enumerate(models):
                part = table[(table["task"] == task) & (table["model"] == model)].set_index("features").reindex(features)
                ax.bar(positions + (index - (len(models) - 1) / 2) * width, part[f"{metric}_mean"], width,
                       yerr=part[f"{metric}_std"].fillna(0.0), capsize=3, label=f"{model} model", color=f"C{index}",
                       alpha=0.6)
                seeds = frame[(frame["task"] == task) & (frame["model"] == model)]
                offsets = positions + (index - (len(models) - 1) / 2) * width
                x = seeds["features"].map(dict(zip(features, offsets)))
                ax.plot(x, seeds[metric], ".", color="k", markersize=3)  # one dot per seed
            ax.set_xticks(positions, features)
            ax.set_title(f"{task}: {METRIC_LABELS[metric]}", fontsize=9)
            if metric != "detection_delay":
                ax.set_ylim(0.0, 1.05)
            ax.grid(axis="y", alpha=0.3)
    axes[0, 0].legend(fontsize=8, loc="lower left")
    if path is not None:
        figure.savefig(path, dpi=120)
    return figure


def add_ablate_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``phasemodels ablate``."""
    parser.add_argument("--tasks", nargs="+", default=["valley"], choices=TASKS, help="tasks (default: valley)")
    parser.add_argument("--features", nargs="+", default=list(FEATURES), choices=FEATURES,
                        help="transition feature sets (default: all four)")
    parser.add_argument("--models", nargs="+", default=list(MODELS), choices=MODELS,
                        help="the paper's model, the identifiable one, and the identifiable one without its "
                             "wrench term (default: all three)")
    parser.add_argument("--seeds", type=int, default=10, help="number of seeds, 0 .. N-1 (default: 10)")
    parser.add_argument("--test-demos", type=int, default=4, help="unseen test demonstrations per seed (default: 4)")
    parser.add_argument("--reproduction-runs", type=int, default=2,
                        help="simulated reproductions per fit, 0 to skip (default: 2)")
    parser.add_argument("--restarts", type=int, default=3, help="EM restarts (default: 3)")
    parser.add_argument("--speed", type=float, default=1.0,
                        help="the simulated demonstrator's speed factor; 2 halves every demonstration (default: 1)")
    parser.add_argument("--out", required=True, help="output directory (per-job results are kept in OUT/jobs)")
    parser.add_argument("--workers", type=int, default=None, help="local worker processes (default: CPU count)")
    parser.add_argument("--ray", default=None, metavar="ADDRESS", help="run the jobs on this Ray cluster")


def run_ablate(args: argparse.Namespace) -> int:
    """Run the ablation; write ``OUT/ablation.csv``, ``OUT/summary.csv``, ``OUT/margins.csv``
    (force over state, :func:`margins`, when both ran) and ``OUT/ablation.png``.

    Resumable: finished jobs are kept in ``OUT/jobs`` and not rerun. Returns 0.
    """
    for name in ("seeds", "test_demos", "restarts"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be at least 1, got {getattr(args, name)}")
    if not args.speed > 0:
        raise ValueError(f"--speed must be positive, got {args.speed}")
    if args.reproduction_runs < 0:
        raise ValueError(f"--reproduction-runs must be non-negative, got {args.reproduction_runs}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    frame = run_ablation(
        args.tasks, args.features, args.seeds, out / "jobs", workers=args.workers, ray_address=args.ray,
        models=args.models, num_test=args.test_demos, reproduction_runs=args.reproduction_runs, restarts=args.restarts,
        speed=args.speed,
    )
    frame.to_csv(out / "ablation.csv", index=False)
    table = summarise(frame)
    table.to_csv(out / "summary.csv", index=False)
    plot_ablation(frame, out / "ablation.png")
    columns = ["task", "model", "features", "seeds"] + [f"{m}_mean" for m in METRICS]
    print(table[columns].to_string(index=False, float_format=lambda value: f"{value:.3f}"))
    if {"force", "state"} <= set(args.features):
        paired = margins(frame)
        paired.to_csv(out / "margins.csv", index=False)
        print("\nforce minus state, paired by seed (p: Wilcoxon signed-rank):")
        print(paired.to_string(index=False, float_format=lambda value: f"{value:.4f}"))
    return 0
