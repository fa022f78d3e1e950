"""experiments.ablation: a tiny force-vs-state ablation runs, writes its files, and resumes."""

from __future__ import annotations

import argparse
import math

import pandas as pd
import pytest

from experiments.ablation import METRICS, MODELS, add_ablate_arguments, margins, model_options, run_ablate, summarise
from phasemodels import InputDrivenARHMM
from phasemodels.config import PRESETS
from robot.sim.model_options import task_options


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
    paired = pd.read_csv(tmp_path / "margins.csv")
    accuracy = paired.set_index("metric").loc["segmentation_accuracy"]
    by_seed = frame.pivot(index="seed", columns="features", values="segmentation_accuracy")
    assert accuracy["margin_mean"] == pytest.approx((by_seed["force"] - by_seed["state"]).mean())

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


def test_margins_pair_the_seeds_and_test_the_median():
    # Force beats state by 0.1 .. 0.5 in five seeds: under the null every sign pattern of
    # the five ranks is equally likely, and all five positive (W+ = 15) has probability
    # 1/32, so the two-sided exact p-value is 2/32. The reproduction metric is NaN
    # throughout and left out; the delay is shorter with force, which counts as better.
    rows = [
        {"task": "valley", "model": "paper", "features": features, "seed": seed,
         "segmentation_accuracy": 0.4 + (0.1 * (seed + 1) if features == "force" else 0.0),
         "filtered_accuracy": 0.5, "detection_delay": 0.1 if features == "force" else 0.2,
         "reproduction_success": math.nan}
        for features in ("state", "force")
        for seed in range(5)
    ]
    table = margins(pd.DataFrame(rows)).set_index("metric")
    assert list(table.index) == ["segmentation_accuracy", "filtered_accuracy", "detection_delay"]
    accuracy = table.loc["segmentation_accuracy"]
    assert accuracy["seeds"] == 5 and accuracy["margin_mean"] == pytest.approx(0.3)
    assert accuracy["margin_std"] == pytest.approx(math.sqrt(0.025))  # of 0.1 .. 0.5, ddof 1
    assert (accuracy["first_better"], accuracy["second_better"]) == (5, 0)
    assert accuracy["p_value"] == pytest.approx(2 / 32)
    assert table.loc["filtered_accuracy", "p_value"] == 1.0  # no seed differs
    assert table.loc["filtered_accuracy", "first_better"] == 0
    assert (table.loc["detection_delay", "first_better"], table.loc["detection_delay", "second_better"]) == (5, 0)


@pytest.mark.parametrize("task", ["valley", "corner"])
def test_the_no_wrench_term_model_is_the_identifiable_one_without_its_wrench_term(task):
    def config(model):
        return InputDrivenARHMM(2, **model_options(task, model)).config

    identifiable, without = config("identifiable"), config("no-wrench-term")
    assert identifiable == PRESETS["contact"].replace(**task_options(task)) and identifiable.wrench_observation
    assert without == identifiable.replace(wrench_observation=False)
    assert (without.wrench_min_std, without.wrench_dof) == (0.0, None)
    assert config("paper") == PRESETS["paper"]
    assert set(MODELS) == {"paper", "identifiable", "no-wrench-term"}
    with pytest.raises(ValueError, match="model must be one of"):
        model_options(task, "identifable")


def test_bad_arguments_name_the_option(tmp_path):
    args = _arguments(tmp_path)
    args.seeds = 0
    with pytest.raises(ValueError, match="--seeds"):
        run_ablate(args)
