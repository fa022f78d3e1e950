"""Judge a phase model on the second simulated family (:mod:`robot.sim2`), which no option was tuned on.

For each task and seed one scene is drawn; the model is fitted on
``num_train`` of its demonstrations (indices 0, 1: the chamfer's two plates) and
scored on ``num_test`` others of the same scene (indices from ``num_train`` on,
with their own tool, contact, person, duration and recorder). The
demonstrations are recorded at rates from 10 Hz to 1 kHz; like ``phasemodels fit
--rate``, every one is resampled (:func:`phasemodels.resampling.regularise`) onto
the model's rate, by default 100 Hz (``rate="first"``: the first training
demonstration's, as ``phasemodels fit`` does by default).

Scores, with the label matching of :func:`phasemodels.metrics.segmentation_report`
(the Hungarian assignment on the smoothed labels of all test demonstrations,
applied to the filtered ones too):

* ``smoothed_accuracy``, ``filtered_accuracy``: frame accuracy of the Viterbi path
  and of the online filter's predictive argmax;
* ``median_delay_ms``: median over all true transitions of the time until the
  filter names the new phase (a miss counts the whole phase);
* ``no_missed_transition``: the share of test demonstrations in which the filter
  names every new phase before the next transition;
* ``plates_one_phase`` (chamfer): 1.0 when the samples on plate a and on plate b
  get the same majority phase over all test demonstrations.

:func:`bic_choice` is the number of phases BIC picks from the first one or two
demonstrations.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

import inference
from phasemodels import InputDrivenARHMM
from phasemodels.demonstration import Demonstration
from phasemodels.metrics import match_labels, segmentation_report
from phasemodels.resampling import recorded_period, regularise
from phasemodels.selection import select_phases
from robot.sim2.family import DURATION, RATE, simulate_family
from robot.sim2.scenes import SCENES

__all__ = ["DEFAULT_RATE", "bic_choice", "evaluate_family", "missed_transitions", "task_phases"]

DEFAULT_RATE = 100.0


def task_phases(task: str) -> int:
    """Number of ground-truth phases of a family task."""
    return len(SCENES[task].phase_names)


def _model_period(demos: Sequence[Demonstration], rate: float | str) -> float:
    """The period the model steps at: ``1 / rate``, or the first demonstration's with ``"first"``."""
    if rate == "first":
        return recorded_period(demos[0].time)
    if not isinstance(rate, (int, float)) or not rate > 0:
        raise ValueError(f"rate must be a positive number of Hz or 'first', got {rate!r}")
    return 1.0 / float(rate)


def missed_transitions(truth: np.ndarray, predicted: np.ndarray) -> int:
    """How many true phase changes ``predicted`` (mapped to true labels) never names before the next change."""
    changes = np.flatnonzero(np.diff(truth)) + 1
    bounds = np.append(changes, len(truth))
    return int(sum(not np.any(predicted[start:stop] == truth[start]) for start, stop in zip(changes, bounds[1:])))


def _plates_one_phase(test: Sequence[Demonstration], paths: Sequence[np.ndarray]) -> float:
    """1.0 when the chamfer's plate-a and plate-b samples (true phase 1) get one majority label."""
    plate = {}
    for demo, path in zip(test, paths):
        on_plate = path[demo.phase[:-1] == 1]
        if on_plate.size:
            plate.setdefault(demo.name.rsplit("-", 1)[-1], []).append(on_plate)
    majority = {side: int(np.bincount(np.concatenate(labels)).argmax()) for side, labels in plate.items()}
    return float(len(set(majority.values())) == 1)


def evaluate_family(
    task: str,
    seed: int,
    model_options: dict[str, Any],
    num_train: int = 2,
    num_test: int = 4,
    restarts: int = 5,
    rate: float | str = DEFAULT_RATE,
    duration: tuple[float, float] = DURATION,
    recorded_rate: tuple[float, float] = RATE,
) -> dict[str, float]:
    """Fit on ``num_train`` demonstrations of ``task``'s scene for ``seed`` and score ``num_test`` others.

    Args:
        model_options: options of :class:`InputDrivenARHMM` (``preset`` and the like).
        restarts: EM restarts (seeded ``seed, seed + 1, ...``).
        rate: the model's rate in Hz, or ``"first"`` (see the module docstring).
        duration, recorded_rate: ranges of the demonstrations' length (s) and recording rate (Hz).

    Returns:
        The scores of the module docstring (``plates_one_phase`` for the chamfer only).
    """
    options = dict(duration=duration, rate=recorded_rate)
    train = simulate_family(task, num_train, seed, **options)
    test = simulate_family(task, num_test, seed, start_index=num_train, **options)
    period = _model_period(train, rate)
    train, test = regularise(train, period), regularise(test, period)
    model = InputDrivenARHMM(task_phases(task), **model_options)
    inference.fit_em(model, train, restarts=restarts, seed=seed, progress=False)
    lengths = [demo.num_samples - 1 for demo in test]
    smoothed = [path[:length] for path, length in zip(inference.viterbi(model, test).numpy(), lengths)]
    online = inference.filtered(model, test).predicted.argmax(-1).numpy()
    filtered = [labels[:length] for labels, length in zip(online, lengths)]
    truth = [demo.phase[:-1] for demo in test]
    report = segmentation_report(truth, smoothed, filtered, model.n_phases, period)
    all_truth = np.concatenate(truth)
    num_true = max(model.n_phases, int(all_truth.max()) + 1)
    mapping = match_labels(all_truth, np.concatenate(smoothed), num_true, model.n_phases)
    misses = [missed_transitions(t, mapping[f]) for t, f in zip(truth, filtered)]
    scores = {
        "smoothed_accuracy": report["smoothed_accuracy"],
        "filtered_accuracy": report["filtered_accuracy"],
        "median_delay_ms": 1000.0 * report["median_delay"],
        "no_missed_transition": float(np.mean([miss == 0 for miss in misses])),
    }
    if task == "chamfer":
        scores["plates_one_phase"] = _plates_one_phase(test, smoothed)
    return scores


def bic_choice(
    task: str,
    seed: int,
    num_demos: int,
    model_options: dict[str, Any],
    max_phases: int | None = None,
    restarts: int = 4,
    rate: float | str = DEFAULT_RATE,
    duration: tuple[float, float] = DURATION,
    recorded_rate: tuple[float, float] = RATE,
) -> int:
    """The number of phases BIC picks (from 1 to ``max_phases``, by default the truth plus 2)
    from the first ``num_demos`` demonstrations of ``task``'s scene for ``seed``."""
    demos = simulate_family(task, num_demos, seed, duration=duration, rate=recorded_rate)
    demos = regularise(demos, _model_period(demos, rate))
    result = select_phases(demos, max_phases=max_phases or task_phases(task) + 2, criterion="bic", restarts=restarts,
                           seed=seed, progress=False, **model_options)
    return int(result.best)
