"""What the model is: demonstrations and their files, features, the input-driven AR-HMM, model files."""

from .batch import DemoBatch
from .demonstration import Demonstration
from .diagnostics import near_duplicate_phases, posterior_entropy, prediction_error_matrix
from .evaluation import evaluate_segmentation
from .features import TransitionFeatures, resolve_features
from .io import DemonstrationFileError, load_demonstration, load_demonstrations, save_demonstration, save_demonstrations
from .model import InputDrivenARHMM, PreparedData
from .modelfile import ModelFileError, ModelHeader, fit_summary, load_model, save_model
from .rosbag import load_rosbag
from .selection import plot_selection, select_phases, split_demonstration_in_time

__all__ = [
    "DemoBatch",
    "Demonstration",
    "DemonstrationFileError",
    "InputDrivenARHMM",
    "ModelFileError",
    "ModelHeader",
    "PreparedData",
    "TransitionFeatures",
    "evaluate_segmentation",
    "fit_summary",
    "load_demonstration",
    "load_demonstrations",
    "load_model",
    "load_rosbag",
    "near_duplicate_phases",
    "plot_selection",
    "posterior_entropy",
    "prediction_error_matrix",
    "resolve_features",
    "save_demonstration",
    "save_demonstrations",
    "save_model",
    "select_phases",
    "split_demonstration_in_time",
]
