"""robot.ablation: a tiny force-vs-state ablation runs, writes its files, and resumes."""

from __future__ import annotations

import argparse
import math

import pandas as pd
import pytest

from robot.ablation import METRICS, add_ablate_arguments, run_ablate, summarise


def _arguments(out) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_ablate_arguments(parser)
    return parser.parse_args([
        "--tasks", "valley", "--features", "force", "state", "--models", "paper", "--seeds", "2",
        "--test-demos", "1", "--reproduction-runs", "0", "--restarts", "1", "--speed", "2", "--workers", "1",
        "--out", str(out),
    ])


@pytest.mark.slow
def test_tiny_ablation_writes_csv_and_resumes(tmp_path):
    args = _arguments(tmp_path)
    assert run_ablate(args) == 0
    frame = pd.read_csv(tmp_path / "ablation.csv")
    assert len(frame) == 4  # 2 feature sets x 2 seeds x 1 model
    assert set(frame["features"]) == {"force", "state"} and set(frame["seed"]) == {0, 1}
    for metric in ("segmentation_accuracy", "filtered_accuracy"):
        assert frame[metric].between(0.0, 1.0).all()
    # Three phases in a valley demonstration: any fitted model beats labelling everything
    # with the longest phase (under 50% of the steps), and none exceeds chance by a miracle.
    assert (frame["segmentation_accuracy"] > 0.5).all()
    assert (frame["detection_delay"] >= 0).all() and frame["reproduction_success"].isna().all()
    summary = pd.read_csv(tmp_path / "summary.csv")
    assert list(summary["features"]) == ["force", "state"] and (summary["seeds"] == 2).all()
    assert (tmp_path / "ablation.png").stat().st_size > 0

    jobs = sorted((tmp_path / "jobs").glob("*.json"))
    assert len(jobs) == 4
    stamps = {path: path.stat().st_mtime_ns for path in jobs}
    assert run_ablate(args) == 0  # every job is loaded, none rerun
    assert {path: path.stat().st_mtime_ns for path in jobs} == stamps
    # fit_seconds too: the rows come from the saved results, not from new fits.
    pd.testing.assert_frame_equal(pd.read_csv(tmp_path / "ablation.csv"), frame)


def test_summarise_means_and_stds_per_feature_set():
    rows = [
        {"task": "valley", "model": "paper", "features": features, "seed": seed,
         **{metric: value + seed for metric in METRICS}}
        for features, value in (("state", 0.2), ("force", 0.5))
        for seed in (0, 1)
    ]
    table = summarise(pd.DataFrame(rows))
    assert list(table["features"]) == ["force", "state"]  # the FEATURES order
    assert table["segmentation_accuracy_mean"].tolist() == pytest.approx([1.0, 0.7])
    assert table["segmentation_accuracy_std"].tolist() == pytest.approx([math.sqrt(0.5)] * 2)


def test_bad_arguments_name_the_option(tmp_path):
    args = _arguments(tmp_path)
    args.seeds = 0
    with pytest.raises(ValueError, match="--seeds"):
        run_ablate(args)
