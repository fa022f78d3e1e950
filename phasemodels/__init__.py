"""What the model is: demonstrations, features, the input-driven AR-HMM and its files."""

from .batch import DemoBatch
from .demonstration import Demonstration
from .features import TransitionFeatures, resolve_features
from .model import InputDrivenARHMM, PreparedData

__all__ = [
    "DemoBatch",
    "Demonstration",
    "InputDrivenARHMM",
    "PreparedData",
    "TransitionFeatures",
    "resolve_features",
]
