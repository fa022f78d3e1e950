"""Segment labelled demonstrations with a fitted model and score it against the ground truth."""

from __future__ import annotations

from typing import Sequence

import inference

from .demonstration import Demonstration
from .metrics import segmentation_report


def evaluate_segmentation(model, demos: Sequence[Demonstration]) -> dict[str, float]:
    """Smoothed (Viterbi) and filtered (online, predictive) accuracy and median detection delay.

    Every demonstration needs its ground-truth ``phase``. A demonstration of L
    samples has L - 1 steps; the label of step t is the phase of sample t.
    """
    demos = list(demos)
    missing = [d.name for d in demos if d.phase is None]
    if missing:
        raise ValueError(f"{missing[0]}: has no ground-truth phase column to evaluate against")
    paths = inference.viterbi(model, demos)
    online = inference.filtered(model, demos).predicted.argmax(-1)
    lengths = [d.num_samples - 1 for d in demos]
    return segmentation_report(
        [d.phase[:-1] for d in demos],
        [paths[n, :length].numpy() for n, length in enumerate(lengths)],
        [online[n, :length].numpy() for n, length in enumerate(lengths)],
        model.n_phases,
        demos[0].sample_period,
    )
