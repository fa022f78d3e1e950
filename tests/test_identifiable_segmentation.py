"""The identifiable model finds the phases a person would name on the simulated tasks.

Trained on two demonstrations (the valley's from both sides), scored on four
unseen ones drawn with another seed (other starts, speeds, hand stiffness and
tremor). The thresholds are the ones the project promises: 95 % smoothed and
90 % filtered frame accuracy, a median detection delay of at most 50 ms, and
the two plates of the valley as one phase, in every seed. The corner needs the
wrench observation's spread (``wrench_min_std``): a test demonstration that presses
harder than both training ones is otherwise pushed out of the corner phase.

BIC must choose the true number of phases from one and from two demonstrations.
With four EM restarts per K it does in all 30 cases of seeds 0-4 (the closing
measurements of the identifiable options, whose Student-t wrench term keeps a
contact's impact sample from costing an extra phase); the test runs seed 0 of
every task, which guards the choice without the hour the full table takes.
"""

import pytest

from experiments.evaluation import bic_choice, evaluate_seeds, task_phases
from robot.sim.model_options import task_options

pytestmark = pytest.mark.slow

SEEDS = range(5)


@pytest.mark.parametrize("task", ["valley", "corner", "hose"])
def test_segmentation_of_unseen_demonstrations(task):
    for seed, scores in zip(SEEDS, evaluate_seeds(task, SEEDS, task_options(task))):
        assert scores["smoothed_accuracy"] >= 0.95, (seed, scores)
        assert scores["filtered_accuracy"] >= 0.90, (seed, scores)
        assert scores["median_delay"] <= 0.05, (seed, scores)
        if task == "valley":
            assert scores["plates_one_phase"] == 1.0, (seed, scores)


@pytest.mark.parametrize("num_demos", [1, 2])
@pytest.mark.parametrize("task", ["valley", "corner", "hose"])
def test_bic_chooses_the_true_number_of_phases(task, num_demos):
    assert bic_choice(task, 0, num_demos, task_options(task)) == task_phases(task)
