"""Generic exact and approximate inference for HMM-structured models on tensors.

Nothing here knows about forces, robots or files: models hand over log
potentials (:class:`HMMPotentials`) and weighted M-steps, and receive posteriors.

:data:`__all__` is the user API. The other names imported here are the building
blocks that models' components use (weighted regressions, softmax regression,
k-means); like every internal, they are importable by module path as well
(``inference.regression``, ``inference.softmax_regression``, ``inference.kmeans``,
``inference.messages``, ``inference.em``).
"""

from typing import Any

from .em import EMModel, EMResult, fit_em
from .kmeans import kmeans, ordered_kmeans
from .messages import forward_backward, forward_filter, log_partition, most_likely_path
from .online import OnlineModel, PhaseFilter
from .queries import filtered, posterior, viterbi
from .potentials import Filtered, HMMPotentials, Posterior
from .selection import SelectionResult, select_phases
from .statespace import StateSpace
from .regression import (
    linear_gaussian_log_prior,
    padded_weighted_linear_regression,
    weighted_linear_regression,
    whitened_residual_log_density,
)
from .softmax_regression import fit_softmax_regression, softmax_log_probabilities, softmax_objective
from .warnings import ConvergenceWarning, LargestPhaseCountWarning, LikelihoodDecreaseWarning

# Variational inference and MCMC import Pyro: these names load their module on first use.
_LAZY = {
    "SVIResult": "svi", "fit_svi": "svi", "posterior_predictive_segmentation": "svi",
    "NUTSResult": "mcmc", "fit_nuts": "mcmc",
}

__all__ = [
    "ConvergenceWarning",
    "EMModel",
    "EMResult",
    "Filtered",
    "HMMPotentials",
    "LargestPhaseCountWarning",
    "LikelihoodDecreaseWarning",
    "NUTSResult",
    "OnlineModel",
    "PhaseFilter",
    "Posterior",
    "SVIResult",
    "SelectionResult",
    "StateSpace",
    "filtered",
    "fit_em",
    "fit_nuts",
    "fit_svi",
    "forward_backward",
    "forward_filter",
    "log_partition",
    "most_likely_path",
    "posterior",
    "posterior_predictive_segmentation",
    "select_phases",
    "viterbi",
]


def __getattr__(name: str) -> Any:
    """Variational inference and MCMC import Pyro, so they load only when first asked for."""
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module 'inference' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
