"""How well a segmentation matches the ground-truth phases of labelled demonstrations."""

from __future__ import annotations

from typing import Sequence

import numpy as np
from scipy.optimize import linear_sum_assignment


def match_labels(truth: np.ndarray, predicted: np.ndarray, num_true: int, num_predicted: int) -> np.ndarray:
    """``(num_predicted,)`` the true phase each predicted label stands for (Hungarian matching).

    Predicted labels left over when the model has more phases than the truth go
    to the true phase they overlap most.
    """
    confusion = np.zeros((num_true, num_predicted))
    np.add.at(confusion, (truth, predicted), 1)
    rows, cols = linear_sum_assignment(-confusion)
    mapping = confusion.argmax(0)
    mapping[cols] = rows
    return mapping


def best_permutation_accuracy(truth: np.ndarray, predicted: np.ndarray, n_phases: int) -> float:
    """Frame accuracy after the label permutation that matches ``truth`` best."""
    mapping = match_labels(truth, predicted, max(n_phases, int(truth.max()) + 1), max(n_phases, int(predicted.max()) + 1))
    return float(np.mean(mapping[predicted] == truth))


def detection_delays(truth: np.ndarray, predicted: np.ndarray, sample_period: float) -> np.ndarray:
    """Seconds from each true phase change until ``predicted`` (already mapped to true labels) agrees.

    A change whose new phase is never detected before the next true change counts
    as the whole length of that phase.
    """
    changes = np.flatnonzero(np.diff(truth)) + 1
    bounds = np.append(changes, len(truth))
    delays = []
    for start, stop in zip(changes, bounds[1:]):
        hits = np.flatnonzero(predicted[start:stop] == truth[start])
        delays.append((hits[0] if hits.size else stop - start) * sample_period)
    return np.asarray(delays)


def segmentation_report(
    truth: Sequence[np.ndarray], smoothed: Sequence[np.ndarray], filtered: Sequence[np.ndarray], n_phases: int, sample_period: float
) -> dict[str, float]:
    """Accuracy of the smoothed and filtered labels and the median detection delay of the filter.

    The label matching is learned once on the smoothed labels of all demonstrations
    together and applied to both, so a phase must mean the same thing everywhere.
    """
    all_truth = np.concatenate(truth)
    all_smoothed = np.concatenate(smoothed)
    num_true = max(n_phases, int(all_truth.max()) + 1)
    mapping = match_labels(all_truth, all_smoothed, num_true, n_phases)
    smoothed_accuracy = float(np.mean(mapping[all_smoothed] == all_truth))
    filtered_mapped = [mapping[f] for f in filtered]
    filtered_accuracy = float(np.mean(np.concatenate(filtered_mapped) == all_truth))
    delays = np.concatenate([detection_delays(t, f, sample_period) for t, f in zip(truth, filtered_mapped)])
    return {
        "smoothed_accuracy": smoothed_accuracy,
        "filtered_accuracy": filtered_accuracy,
        "median_delay": float(np.median(delays)) if delays.size else 0.0,
    }
