"""Model selection that does not refit from nothing: phase splits, warm starts, dropped restarts, progress."""

from __future__ import annotations

import math
import warnings

import pytest
import torch

import inference
from inference.em import _falls_behind
from inference.selection import PhaseFit, describe_phase_fit
from inference.warnings import LikelihoodDecreaseWarning
from phasemodels.model import InputDrivenARHMM
from phasemodels.selection import select_phases
from phasemodels.splitting import split_phase
from phasemodels.synthetic import reference_model, sample_demonstrations

# Configurations whose split is exact (no sticking sub-states, min_duration 1): the
# paper's model (phases in any order), the same ordered, the contact model without sub-states.
EXACT = {
    "paper": dict(preset="paper"),
    "paper ordered": dict(preset="paper", ordered=True),
    "contact without sticking": dict(sticking=False),
}


@pytest.fixture(scope="module")
def three_phase_demos():
    return sample_demonstrations(reference_model(3), 2, 400, seed=0)


def fitted(k, demos, **options):
    model = InputDrivenARHMM(k, **options)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", inference.ConvergenceWarning)
        inference.fit_em(model, demos, restarts=1, seed=0, max_iter=50, progress=False)
    return model


def log_likelihood(model, data) -> float:
    return float(inference.posterior(model, data).log_likelihood.sum())


@pytest.mark.parametrize("name", list(EXACT))
def test_a_split_phase_leaves_the_likelihood_unchanged(three_phase_demos, name):
    smaller = fitted(2, three_phase_demos, **EXACT[name])
    before = log_likelihood(smaller, three_phase_demos)
    for phase in range(2):
        for length in (3.0, 150.0):
            larger = split_phase(smaller, phase, length)
            assert larger.n_phases == 3 and larger.config == smaller.config
            assert log_likelihood(larger, three_phase_demos) == pytest.approx(before, rel=1e-12, abs=1e-8)
            weights = larger.transitions.transition_weights
            assert weights.diagonal(dim1=0, dim2=1).abs().max() == 0  # each row's reference: staying
            assert larger.transitions.initial_weights[0].abs().max() == 0
            if larger.ordered:  # the structural zeros stay zero
                assert weights[~larger.transitions.allowed].abs().max() == 0
            # a and b carry the split phase's emission terms
            dynamics = larger.dynamics.transition_matrix
            assert torch.equal(dynamics[phase], dynamics[phase + 1])
    # The smaller model is left alone.
    assert log_likelihood(smaller, three_phase_demos) == before


def test_a_split_with_sticking_substates_keeps_the_likelihood_nearly(three_phase_demos):
    # The move from a to b draws the sub-state afresh, which costs about one entry per visit.
    smaller = fitted(2, three_phase_demos)
    assert smaller.sticking
    before = log_likelihood(smaller, three_phase_demos)
    larger = split_phase(smaller, 1, 200.0)
    assert larger.num_hmm_states == 9
    assert log_likelihood(larger, three_phase_demos) == pytest.approx(before, abs=1e-3 * 2 * 399)


@pytest.mark.parametrize("options", [dict(preset="paper"), dict(sticking=False), dict()], ids=["paper", "no sticking", "contact"])
def test_em_from_a_warm_start_never_decreases(three_phase_demos, options):
    smaller = fitted(2, three_phase_demos, **options)
    model = InputDrivenARHMM(3, **options)
    phases = []
    with warnings.catch_warnings():
        warnings.simplefilter("error", LikelihoodDecreaseWarning)
        warnings.simplefilter("ignore", inference.ConvergenceWarning)
        result = inference.fit_em(
            model, three_phase_demos, restarts=0, max_iter=100, progress=False,
            warm_starts=[lambda batch: phases.append(model.initialize_from(smaller, batch))],
        )
    history = result.history
    assert phases and 0 <= phases[0] < 2
    assert result.num_warm_starts == 1 and result.best_restart == 0 and result.restart_objectives == [history[-1]]
    steps = result.num_steps
    assert all(b >= a - 1e-9 * (abs(b) + steps) for a, b in zip(history, history[1:]))
    if not model.sticking:  # exact split: EM starts at the smaller model's likelihood
        start = InputDrivenARHMM(3, **options)
        start.prepare(three_phase_demos)
        start.initialize_from(smaller, three_phase_demos, phases[0])
        assert history[0] == pytest.approx(log_likelihood(smaller, three_phase_demos) + float(start.log_prior()), rel=1e-10)


def test_one_restart_is_the_same_with_and_without_dropping(three_phase_demos):
    results = []
    for margin in (None, 0.0):
        model = InputDrivenARHMM(3, preset="paper")
        result = inference.fit_em(model, three_phase_demos, restarts=1, seed=2, progress=False, drop_margin=margin, drop_after=0)
        results.append((result.history, result.log_likelihood, model.state_dict()))
    assert results[0][0] == results[1][0] and results[0][1] == results[1][1]
    assert all(torch.equal(results[0][2][key], results[1][2][key]) for key in results[0][2])


@pytest.mark.filterwarnings("ignore::inference.ConvergenceWarning")
@pytest.mark.parametrize(
    "k, options, best, behind",
    [
        # Measured with every restart run to the end (seeds 0-5, this data): seed 1 ends 0.71
        # nats per step below the others, which tie (to round-off) for the best.
        (3, dict(sticking=False), None, [1]),
        # All six end within 0.03 nats per step; seed 4 is the best, but trails after 2
        # iterations: a margin of 0 would stop it (measured), the default must not.
        (4, dict(preset="paper"), 4, []),
    ],
    ids=["one far behind", "close race"],
)
def test_dropped_restarts_never_drop_the_best(three_phase_demos, k, options, best, behind):
    runs = {}
    for margin in (None, inference.em.DROP_MARGIN):
        model = InputDrivenARHMM(k, **options)
        runs[margin] = inference.fit_em(
            model, three_phase_demos, restarts=6, seed=0, max_iter=100, progress=False, drop_margin=margin, drop_after=2
        )
    full, dropping = runs[None], runs[inference.em.DROP_MARGIN]
    assert full.dropped == [] and best in (None, full.best_restart)
    assert best in (None, dropping.best_restart)
    assert dropping.objective == pytest.approx(full.objective, rel=1e-10)
    assert set(behind) <= set(dropping.dropped)
    for restart in dropping.dropped:  # stopped below where it would have ended, and below the best
        assert dropping.restart_objectives[restart] <= full.restart_objectives[restart] + 1e-6 * full.num_steps
        assert dropping.restart_objectives[restart] < dropping.objective


def test_falls_behind_only_with_a_gap_beyond_the_promised_gain():
    assert not _falls_behind([0.0, 1.0], 100.0, 0.0)  # too early to say
    assert _falls_behind([0.0, 8.0, 12.0], 100.0, 1.0)  # gains halve: about 4 more to come
    assert not _falls_behind([0.0, 8.0, 12.0], 20.0, 1.0)  # 12 + 2 x 4 + 1 > 20
    assert not _falls_behind([0.0, 1.0, 3.0], 100.0, 0.0)  # speeding up: no bound yet


def test_progress_is_reported_once_per_k(three_phase_demos):
    reports: list[PhaseFit] = []
    result = select_phases(three_phase_demos, max_phases=3, restarts=2, preset="paper", on_fit=reports.append,
                           warm_start=True, fit_options={"max_iter": 30})
    assert [fit.K for fit in reports] == [1, 2, 3]
    for fit, (_, row) in zip(reports, result.table.iterrows()):
        assert fit.log_likelihood == row["log_likelihood"] and fit.bic == row["bic"] and fit.aic == row["aic"]
        assert fit.num_parameters == row["num_parameters"] and fit.converged == row["converged"]
        assert fit.seconds >= 0 and fit.heldout is None
        assert describe_phase_fit(fit).startswith(f"K = {fit.K}: log-likelihood ")
    assert not reports[0].warm_started  # nothing to start K = 1 from
    # A warm-started K reports which start won (the table's fit).
    for fit in reports[1:]:
        assert fit.warm_started == (result.fits[fit.K].best_restart < result.fits[fit.K].num_warm_starts)


@pytest.mark.filterwarnings("ignore::inference.ConvergenceWarning")
@pytest.mark.parametrize("options", [dict(preset="paper"), dict()], ids=["paper", "contact"])
def test_warm_starts_choose_the_same_k_with_at_least_the_likelihood(options):
    # On data of a known K: the extra warm start gives the same choice and at every K a
    # log-likelihood no lower than from scratch (with restarts dropped early); in place of
    # a seeded restart ("replace") the same choice.
    demos = sample_demonstrations(reference_model(3), 3, 500, seed=1)
    fit_options = {"max_iter": 100}
    scratch = select_phases(demos, max_phases=4, restarts=2, warm_start=False, fit_options=dict(fit_options, drop_margin=None), **options)
    warm = select_phases(demos, max_phases=4, restarts=2, warm_start=True, fit_options=fit_options, **options)
    replaced = select_phases(demos, max_phases=4, restarts=2, warm_start="replace", fit_options=fit_options, **options)
    assert warm.best == scratch.best == replaced.best == 3
    slack = 1e-6 * warm.fits[1].num_steps
    assert (warm.table["log_likelihood"] >= scratch.table["log_likelihood"] - slack).all(), (warm.table, scratch.table)
    # (measured: "replace" lost 10 of 28250 nats at K = 4 with the contact model, seed 1 being the best there)
    assert [len(fit.restart_objectives) for fit in replaced.fits.values()] == [2, 2, 2, 2]
    assert [fit.num_warm_starts for fit in warm.fits.values()] == [0, 1, 1, 1]


def test_k_values_on_a_process_pool(three_phase_demos):
    reports = []
    serial = select_phases(three_phase_demos, max_phases=3, restarts=2, preset="paper", fit_options={"max_iter": 30},
                           warm_start=True)
    pooled = select_phases(three_phase_demos, max_phases=3, restarts=2, preset="paper", fit_options={"max_iter": 30},
                           warm_start=True, n_jobs=2, on_fit=reports.append)
    assert [fit.K for fit in reports] == [1, 2, 3]
    assert pooled.best == serial.best
    for k in (1, 2, 3):
        assert pooled.models[k].n_phases == k
        assert math.isfinite(pooled.fits[k].log_likelihood)
        assert len(pooled.fits[k].restart_objectives) == (2 if k == 1 else 3)  # K > 1: and the warm start
    # K = 1 has nothing to start from: its seeded restarts are the same in both.
    assert pooled.fits[1].log_likelihood == pytest.approx(serial.fits[1].log_likelihood, rel=1e-12)
    with pytest.raises(ValueError, match="n_jobs"):
        select_phases(three_phase_demos, max_phases=1, n_jobs=0)
    with pytest.raises(ValueError, match="warm_start"):
        select_phases(three_phase_demos, max_phases=1, warm_start="sometimes")
