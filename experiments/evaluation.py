"""Judge a phase model on the simulated tasks: accuracy, detection delay, BIC's choice of K.

Training uses two demonstrations (for the valley, one from each side); testing
uses unseen demonstrations drawn with another seed, so their start positions,
speeds, hand stiffness and tremor differ.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

import inference
from phasemodels import InputDrivenARHMM
from phasemodels.evaluation import evaluate_segmentation
from phasemodels.selection import select_phases
from robot.sim import simulate_demonstration_sets, simulate_demonstrations
from robot.sim.scenes import make_scene

__all__ = ["bic_choice", "evaluate_seeds", "task_phases"]


def task_phases(task: str) -> int:
    """Number of ground-truth phases of a simulated task."""
    return make_scene(task).num_phases


def evaluate_seeds(
    task: str, seeds: Sequence[int], model_options: dict[str, Any], num_test: int = 4, restarts: int = 5
) -> list[dict[str, float]]:
    """For every seed, fit on two demonstrations of ``task`` and score on ``num_test`` unseen ones.

    Besides the scores of :func:`phasemodels.evaluation.evaluate_segmentation`, for the
    valley ``plates_one_phase`` is 1.0 when the samples on the left plate and on the
    right plate get the same (majority) phase. The demonstrations of all seeds are
    simulated in one batch (the same ones each seed alone would give).
    """
    requests = [request for seed in seeds for request in ((2, seed), (num_test, seed + 1000))]
    demos = simulate_demonstration_sets(task, requests)
    return [_scores(task, seed, model_options, demos[2 * i], demos[2 * i + 1], restarts) for i, seed in enumerate(seeds)]


def _scores(task: str, seed: int, model_options: dict[str, Any], train, test, restarts: int) -> dict[str, float]:
    model = InputDrivenARHMM(task_phases(task), **model_options)
    inference.fit_em(model, train, restarts=restarts, seed=seed)
    scores = evaluate_segmentation(model, test)
    if task == "valley":
        paths = inference.viterbi(model, test)
        plate = [np.bincount(paths[n, : d.num_samples - 1].numpy()[d.phase[:-1] == 1]).argmax() for n, d in enumerate(test)]
        sides = [d.name.rsplit("-", 1)[-1] for d in test]
        left = {p for p, s in zip(plate, sides) if s == "left"}
        right = {p for p, s in zip(plate, sides) if s == "right"}
        scores["plates_one_phase"] = float(len(left | right) == 1)
    return scores


def bic_choice(
    task: str, seed: int, num_demos: int, model_options: dict[str, Any], max_phases: int | None = None, restarts: int = 4
) -> int:
    """The number of phases BIC picks from ``num_demos`` demonstrations of ``task`` (``restarts`` EM starts per K)."""
    demos = simulate_demonstrations(task, num_demos, seed)
    max_phases = max_phases or task_phases(task) + 2
    result = select_phases(demos, max_phases=max_phases, criterion="bic", restarts=restarts, seed=seed, progress=False, **model_options)
    return int(result.best)
