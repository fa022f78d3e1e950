"""What the model is: demonstrations and their files, features, the input-driven AR-HMM, model files.

The names below load their modules (and torch) when first used, so that the
command line answers ``--help`` and argument errors without importing torch.
"""

from __future__ import annotations

import importlib
from typing import Any

# Each public name and the module that defines it.
_EXPORTS = {
    "DemoBatch": "batch",
    "Demonstration": "demonstration",
    "near_duplicate_phases": "diagnostics",
    "posterior_entropy": "diagnostics",
    "prediction_error_matrix": "diagnostics",
    "evaluate_segmentation": "evaluation",
    "TransitionFeatures": "features",
    "resolve_features": "features",
    "DemonstrationFileError": "io",
    "load_demonstration": "io",
    "load_demonstrations": "io",
    "save_demonstration": "io",
    "save_demonstrations": "io",
    "InputDrivenARHMM": "model",
    "PreparedData": "model",
    "ModelFileError": "modelfile",
    "ModelHeader": "modelfile",
    "fit_summary": "modelfile",
    "load_model": "modelfile",
    "save_model": "modelfile",
    "load_rosbag": "rosbag",
    "plot_selection": "selection",
    "select_phases": "selection",
    "split_demonstration_in_time": "selection",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    """Import the module of a public name on first use, and keep the name."""
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'phasemodels' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
