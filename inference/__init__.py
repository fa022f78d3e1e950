"""Generic exact and approximate inference for HMM-structured models on tensors.

Nothing here knows about forces, robots or files: models hand over log
potentials (:class:`HMMPotentials`) and weighted M-steps, and receive posteriors.
"""

from .em import EMModel, EMResult, fit_em, reseed_dead_phases
from .kmeans import KMeansResult, kmeans, ordered_kmeans
from .messages import filter_predict, filter_update, forward_backward, forward_filter, log_partition, most_likely_path
from .online import OnlineModel, PhaseFilter
from .queries import filtered, posterior, viterbi
from .potentials import Filtered, HMMPotentials, Posterior
from .runner import job_hash, run_jobs
from .selection import SelectionResult, select_phases
from .regression import (
    LinearGaussianFit,
    linear_gaussian_log_prior,
    padded_weighted_linear_regression,
    weighted_linear_regression,
    whitened_residual_log_density,
)
from .softmax_regression import (
    SoftmaxFit,
    fit_softmax_regression,
    masked_log_softmax,
    softmax_log_probabilities,
    softmax_objective,
)
from .warnings import ConvergenceWarning, LikelihoodDecreaseWarning

__all__ = [
    "ConvergenceWarning",
    "EMModel",
    "EMResult",
    "Filtered",
    "HMMPotentials",
    "KMeansResult",
    "LikelihoodDecreaseWarning",
    "LinearGaussianFit",
    "OnlineModel",
    "PhaseFilter",
    "Posterior",
    "SelectionResult",
    "SoftmaxFit",
    "filter_predict",
    "filter_update",
    "fit_em",
    "fit_softmax_regression",
    "forward_backward",
    "filtered",
    "forward_filter",
    "job_hash",
    "kmeans",
    "linear_gaussian_log_prior",
    "log_partition",
    "masked_log_softmax",
    "most_likely_path",
    "ordered_kmeans",
    "padded_weighted_linear_regression",
    "posterior",
    "reseed_dead_phases",
    "run_jobs",
    "select_phases",
    "softmax_log_probabilities",
    "softmax_objective",
    "viterbi",
    "weighted_linear_regression",
    "whitened_residual_log_density",
]


def __getattr__(name: str):
    """Variational inference imports Pyro, so it loads only when first asked for."""
    if name in ("fit_svi", "SVIResult", "posterior_predictive_segmentation"):
        from . import svi

        return getattr(svi, name)
    raise AttributeError(f"module 'inference' has no attribute {name!r}")
