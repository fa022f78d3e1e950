"""Choosing the number of phases: BIC recovers the true K, parameter counts, held-out likelihood."""

from __future__ import annotations

import math
import warnings

import pandas as pd
import pytest

import inference
from inference.selection import HELDOUT_COLUMN, select_phases as select_phases_generic
from phasemodels.model import InputDrivenARHMM
from phasemodels.selection import plot_selection, select_phases, split_demonstration_in_time
from phasemodels.synthetic import reference_model, sample_demonstrations

# Samples per demonstration (3 demonstrations each): the least that separates K - 1 from K
# clearly (below, the BIC gaps). More phases need more data: every extra phase costs
# about 50 parameters and must be visited long enough in each demonstration.
SAMPLES = {2: 300, 3: 500, 4: 1000}
SEEDS = range(5)
REQUIRED_HITS = 4

# BIC must pick the true K in at least 4 of 5 seeds per K. Measured on this data
# (3 demonstrations, restarts=2, seeds 0-4), the margins by which the true K beats
# its neighbours are, in BIC units:
#   K = 2 (3 x 400 samples): K - 1 worse by 840 .. 1140, K + 1 worse by 300 .. 325
#   K = 3 (3 x 600 samples): K - 1 worse by 500 .. 780,  K + 1 worse by 380 .. 395
#   K = 4 (3 x 1000 samples): K - 1 worse by 200 .. 570, K + 1 worse by 470 .. 505
# (at 3 x 400 samples K = 4 lost to K = 3 in 3 of 3 seeds, hence the longer data).
# The test uses 300 and 500 samples for K = 2 and 3: the K - 1 margin grows about in
# proportion to the data (the likelihood gain does, the penalty only with log n), so
# there it is still about 600 and 400, while the K + 1 margin hardly changes.
# The K + 1 margin is the extra parameters' penalty (about 55 log n) minus twice a
# log-likelihood gain of only 1 .. 25 nats, so it is nearly deterministic; the
# K - 1 margin varies with how long each phase is visited: every measured seed
# chose the true K (15 of 15), but for K = 4 the smallest margin (200, seed 1) is
# only about 1.5 times the seed-to-seed spread (about 150), so a seed with an
# unusually short phase can lose; 4 of 5 allows that one miss.
# Fits of K + 1 phases are stopped after two EM iterations to keep this fast: a
# fully converged K + 1 fit gains about 20 nats over K (measured with 300
# iterations on 3 x 1000 samples of K = 3), a tenth of the 200 nats it would need
# to beat BIC's penalty, so stopping early cannot change the choice. K - 1 and K
# are fitted to convergence (a stopped K - 1 fit would favour the true K unfairly).
# Phase counts below K - 1 are not tried: they lose by thousands more (measured).
FIT_OPTIONS = {"max_iter": 2}
CONVERGED_OPTIONS = {"max_iter": 100}


def bic_choice(demos, true_k: int, seed: int) -> int:
    """The K among true_k - 1, true_k, true_k + 1 with the lowest BIC (fitted as described above)."""
    fair = select_phases(demos, true_k, min_phases=true_k - 1, restarts=2, seed=seed, fit_options=CONVERGED_OPTIONS)
    over = select_phases(demos, true_k + 1, min_phases=true_k + 1, restarts=2, seed=seed, fit_options=FIT_OPTIONS)
    assert fair.table["converged"].all(), fair.table
    table = pd.concat([fair.table, over.table], ignore_index=True)
    return int(table["K"][table["bic"].idxmin()])


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore::inference.ConvergenceWarning")  # the K + 1 fits, by design (above)
@pytest.mark.filterwarnings("ignore::inference.LargestPhaseCountWarning")  # each part tries up to its largest K
@pytest.mark.parametrize("true_k", [2, 3, 4])
def test_bic_chooses_the_true_number_of_phases(true_k):
    chosen = [
        bic_choice(sample_demonstrations(reference_model(true_k), 3, SAMPLES[true_k], seed), true_k, seed)
        for seed in SEEDS
    ]
    hits = sum(k == true_k for k in chosen)
    assert hits >= REQUIRED_HITS, f"BIC chose {chosen} for true K = {true_k}"


def test_parameter_count_matches_a_hand_count():
    model = InputDrivenARHMM(2, "force", preset="paper").build(("x", "y", "z"), ("fx", "fy", "fz"))
    k, m, w = 2, 3, 3
    d = w + 1  # force features [fx, fy, fz, 1]
    dynamics = k * (m * m + m * (w + 1) + m * (m + 1) // 2)  # A_k 9, B_k with offset 12, Sigma_k 6: 2 x 27 = 54
    initial = (k - 1) * d  # one reference class: 1 x 4 = 4
    transitions = k * (k - 1) * d  # each row has a reference class: 2 x 1 x 4 = 8
    assert dynamics + initial + transitions == 66
    assert model.num_free_parameters("model") == 66


@pytest.mark.parametrize("k", [1, 2, 3, 4, 8])
def test_paper_count_is_k_squared_plus_2k_minus_1(k):
    model = InputDrivenARHMM(k, preset="paper").build(("x", "y", "z"), ("fx", "fy", "fz"))
    assert model.num_free_parameters("paper") == k**2 + 2 * k - 1


@pytest.fixture(scope="module")
def two_phase_demos():
    return sample_demonstrations(reference_model(2), 3, 300, seed=0)


@pytest.mark.filterwarnings("ignore::inference.LargestPhaseCountWarning")  # K tried up to the true one, by design
def test_table_holds_the_criteria_and_the_chosen_model(two_phase_demos):
    result = select_phases(two_phase_demos, max_phases=2, restarts=1, count="paper")
    table = result.table
    assert list(table.columns) == ["K", "log_likelihood", "num_parameters", "bic", "aic", "converged"]
    assert table["K"].tolist() == [1, 2] and table["num_parameters"].tolist() == [2, 7]
    n = 3 * 299  # observed steps: each demonstration of L samples has L - 1
    assert result.fits[2].num_steps == n
    row = table.iloc[1]
    # The formulas exactly (same float operations up to rounding of the last bit).
    assert row["bic"] == pytest.approx(-2 * row["log_likelihood"] + 7 * math.log(n), rel=1e-15)
    assert row["aic"] == pytest.approx(-2 * row["log_likelihood"] + 14, rel=1e-15)
    assert result.best == 2 and result.best_model is result.models[2]
    assert result.best_model.n_phases == 2


@pytest.mark.filterwarnings("ignore::inference.ConvergenceWarning")  # K = 3 is stopped early, as above
def test_heldout_leave_one_out_picks_a_sensible_k():
    # Five demonstrations: with only two to fit on, each fold's free A_k extrapolates
    # badly to the left-out demonstration's start position (measured: a 2-phase model
    # then scores below a 1-phase one on held-out data).
    demos = sample_demonstrations(reference_model(2), 5, 300, seed=0)
    # The paper's model, which the figures below were measured with (the contact model
    # scores 16.08 vs 18.50 here: its wrench term adds the same to both).
    result = select_phases(demos, max_phases=3, criterion="heldout", restarts=1, fit_options=FIT_OPTIONS, preset="paper")
    scores = result.table.set_index("K")[HELDOUT_COLUMN]
    # One phase cannot explain two velocities: it loses about 9 nats per step here
    # (measured 13.95 vs 22.93), far beyond any fold-to-fold noise; a third phase ties (22.92).
    assert scores[2] > scores[1] + 3.0
    assert result.best in (2, 3)
    assert result.best_model.n_phases == result.best


def test_heldout_splits_a_single_demonstration_in_time(two_phase_demos):
    demo = sample_demonstrations(reference_model(2), 1, 600, seed=1)[0]
    first, rest = split_demonstration_in_time(demo, 0.7)
    assert (first.num_samples - 1) + (rest.num_samples - 1) == demo.num_samples - 1  # every step in one part
    assert first.time[-1] == rest.time[0]
    result = select_phases([demo], min_phases=2, max_phases=2, criterion="heldout", restarts=1, seed=3, preset="paper")
    # The score is that of a fit to the first 70 % on the rest (a fresh fit, same seed).
    model = InputDrivenARHMM(2, preset="paper")
    inference.fit_em(model, [first], restarts=1, seed=3)
    expected = float(inference.posterior(model, [rest]).log_likelihood.sum()) / (rest.num_samples - 1)
    assert result.table[HELDOUT_COLUMN].iloc[0] == pytest.approx(expected, rel=1e-12)
    # (A time split makes AR dynamics extrapolate to positions never seen in the fit;
    # on this data a 1-phase model even scores higher, so prefer several demonstrations.)
    # The generic driver needs a way to split, and says so.
    with pytest.raises(ValueError, match="split it in time"):
        select_phases_generic([demo], lambda k: InputDrivenARHMM(k, preset="paper"), max_phases=1, criterion="heldout", restarts=1)


@pytest.mark.filterwarnings("ignore::inference.LargestPhaseCountWarning")  # K tried up to the true one, by design
def test_separate_heldout_data_is_scored(two_phase_demos):
    heldout = sample_demonstrations(reference_model(2), 1, 300, seed=5)
    result = select_phases(two_phase_demos, max_phases=2, restarts=1, heldout=heldout)
    expected = float(inference.posterior(result.models[2], heldout).log_likelihood.sum()) / 299
    assert result.table[HELDOUT_COLUMN].iloc[1] == pytest.approx(expected, rel=1e-12)
    assert result.criterion == "bic" and result.best == 2


@pytest.mark.filterwarnings("ignore::inference.LargestPhaseCountWarning")  # K tried up to the true one, by design
def test_plot_marks_the_chosen_k(two_phase_demos):
    result = select_phases(two_phase_demos, max_phases=2, restarts=1)
    ax = plot_selection(result)
    lines = ax.get_lines()
    assert list(lines[0].get_xdata()) == [1, 2]
    assert list(lines[1].get_xdata()) == [2] and "chosen K = 2" in lines[1].get_label()


def test_bad_arguments(two_phase_demos):
    with pytest.raises(ValueError, match="criterion must be one of"):
        select_phases(two_phase_demos, criterion="mdl")
    with pytest.raises(ValueError, match="min_phases <= max_phases"):
        select_phases(two_phase_demos, max_phases=2, min_phases=3)
    with pytest.raises(ValueError, match="no data"):
        select_phases([], max_phases=2)


def test_choosing_the_largest_k_tried_warns(two_phase_demos):
    with pytest.warns(inference.LargestPhaseCountWarning, match="K = 2, the largest number of phases tried"):
        assert select_phases(two_phase_demos, max_phases=2, restarts=1, preset="paper").best == 2
    with warnings.catch_warnings():
        warnings.simplefilter("error", inference.LargestPhaseCountWarning)
        assert select_phases(two_phase_demos, max_phases=3, restarts=1, preset="paper").best == 2  # no warning
