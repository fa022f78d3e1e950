"""Model files: one ``.safetensors`` file with the parameters and a JSON header.

The tensors are the model's ``state_dict`` (plus optional tensors named
``extras.<name>``); the safetensors metadata holds ``format``
(``"phasemodels-model"``), ``format_version`` and ``header``, a JSON object::

    {"format": "phasemodels-model", "format_version": 1,
     "n_phases": 3, "transition_features": "force", "custom_features": false,
     "state_names": ["x", "y", "z"], "wrench_names": ["fx", "fy", "fz"],
     "feature_names": ["fx", "fy", "fz", "1"],
     "hyperparameters": {"l2": 1.0, "ridge": 0.01, "covariance_floor": 1e-06},
     "options": {"wrench_observation": true, "wrench_min_std": 0.2, "mirror": null, "ordered": true,
                 "min_duration": 10},
     "dtype": "float64",
     "fit": {"log_likelihood": ..., "converged": true, "iterations": 12, "restarts": 3, "method": "em", ...},
     "extras": {...}, "extra_tensors": ["extras.stiffness", ...]}

Loading never unpickles: safetensors holds raw numbers only, and the header is
JSON. A model with a custom (callable) transition feature function stores the
function's name; loading it needs the same callable passed as
``transition_features=``.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

from inference import EMResult

from .features import BUILTIN, FeatureFunction, resolve_features
from .files import write_atomically
from .model import InputDrivenARHMM

FORMAT = "phasemodels-model"
FORMAT_VERSION = 1
EXTRAS_PREFIX = "extras."
DTYPES = {"float64": torch.float64, "float32": torch.float32}
SAFETENSORS_DTYPES = {torch.float64: "F64", torch.float32: "F32", torch.bool: "BOOL", torch.int64: "I64", torch.int32: "I32"}
HYPERPARAMETERS = ("l2", "ridge", "covariance_floor")
# Constructor options that shape the model (stored when the model has them; those in
# OPTIONAL_DEFAULTS only when they differ from their default, so that older readers read
# files of models that do not use them).
STRUCTURE_OPTIONS = {
    "wrench_observation": (bool,),
    "wrench_min_std": (int, float),
    "wrench_dof": (int, float, type(None)),
    "mirror": (str, type(None)),
    "ordered": (bool,),
    "min_duration": (int,),
    "sticking": (bool,),
    "dynamics_order": (int,),
}
OPTIONAL_DEFAULTS = {"wrench_min_std": 0.0, "wrench_dof": None, "min_duration": 1, "sticking": False, "dynamics_order": 1}

__all__ = ["FORMAT", "FORMAT_VERSION", "ModelFileError", "ModelHeader", "fit_summary", "load_model", "save_model"]


class ModelFileError(ValueError):
    """A model file that cannot be written or read; the message starts with the path.

    Attributes:
        path: the file.
        problem: the description without the path.
    """

    def __init__(self, path: str | os.PathLike, problem: str) -> None:
        self.path, self.problem = str(path), problem
        super().__init__(f"{self.path}: {problem}")


@dataclass(frozen=True)
class ModelHeader:
    """What a model file says besides the model's parameters.

    Attributes:
        path: the file it was read from.
        format_version: the file's format version.
        n_phases: number of phases K.
        transition_features: the feature function's name.
        custom_features: whether that function is a user callable (not built in).
        state_names, wrench_names, feature_names: the layout the model was fitted on.
        hyperparameters: ``l2``, ``ridge``, ``covariance_floor``.
        options: the structural constructor options (``wrench_observation``, ``wrench_min_std``, ``wrench_dof``,
            ``mirror``, ``ordered``, ``min_duration``, ``sticking``, ``dynamics_order``).
        dtype: ``"float64"`` or ``"float32"``.
        fit: the fit summary saved with the model (empty when none was given).
        extras: the JSON extras (e.g. impedance primitives).
        extra_tensors: the ``extras.*`` tensors, by name without the prefix.
    """

    path: str
    format_version: int
    n_phases: int
    transition_features: str
    custom_features: bool
    state_names: tuple[str, ...]
    wrench_names: tuple[str, ...]
    feature_names: tuple[str, ...]
    hyperparameters: dict[str, float]
    options: dict[str, Any]
    dtype: str
    fit: dict[str, Any] = field(default_factory=dict)
    extras: dict[str, Any] = field(default_factory=dict)
    extra_tensors: dict[str, torch.Tensor] = field(default_factory=dict, repr=False)


def fit_summary(result: EMResult, restarts: int, method: str = "em", **more: Any) -> dict[str, Any]:
    """The JSON fit summary of an :class:`inference.EMResult` for :func:`save_model`."""
    summary = {
        "log_likelihood": float(result.log_likelihood),
        "log_likelihood_per_step": float(result.log_likelihood) / max(result.num_steps, 1),
        "num_steps": int(result.num_steps),
        "converged": bool(result.converged),
        "iterations": int(result.num_iterations),
        "restarts": int(restarts),
        "method": method,
    }
    summary.update(more)
    return summary


def save_model(
    model: InputDrivenARHMM,
    path: str | os.PathLike,
    fit_summary: Mapping[str, Any] | None = None,
    extras: Mapping[str, Any] | None = None,
    overwrite: bool = False,
    extra_tensors: Mapping[str, torch.Tensor | np.ndarray] | None = None,
) -> Path:
    """Write a fitted ``model`` to ``path`` (one ``.safetensors`` file); returns the path.

    Args:
        model: a built :class:`InputDrivenARHMM`.
        fit_summary: JSON-able facts about the fit (see :func:`fit_summary`).
        extras: a JSON-able dict stored as is (e.g. impedance primitives).
        overwrite: replace an existing file.
        extra_tensors: arrays stored as tensors ``extras.<name>``.

    The file is written beside the target and renamed into place, so a failure
    leaves nothing behind. Raises :class:`ModelFileError` naming the file.
    """
    path = Path(path)
    if not model.is_built:
        raise ModelFileError(path, "the model has no parameters yet: fit it before saving")
    if path.exists() and not overwrite:
        raise ModelFileError(path, "exists already; pass overwrite=True (on the command line --force) to replace it")
    if not path.parent.is_dir():
        raise ModelFileError(path, f"directory {path.parent} does not exist")
    dtype = {value: key for key, value in DTYPES.items()}.get(model.dtype)
    if dtype is None:
        raise ModelFileError(path, f"cannot store a model of dtype {model.dtype}; use float64 or float32")
    tensors = {name: value.detach().cpu().clone().contiguous() for name, value in model.state_dict().items()}
    for name, value in (extra_tensors or {}).items():
        if not isinstance(name, str) or not name:
            raise ModelFileError(path, f"extra tensor names must be non-empty strings, got {name!r}")
        tensors[EXTRAS_PREFIX + name] = torch.as_tensor(np.asarray(value)).clone().contiguous()
    header = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "n_phases": model.n_phases,
        "transition_features": model.features.name,
        "custom_features": model.features.name not in BUILTIN or BUILTIN[model.features.name] is not model.features,
        "state_names": list(model.state_names),
        "wrench_names": list(model.wrench_names),
        "feature_names": list(model.feature_names),
        "hyperparameters": {name: float(getattr(model, name)) for name in HYPERPARAMETERS},
        "options": {
            name: getattr(model, name)
            for name in STRUCTURE_OPTIONS
            if hasattr(model, name) and getattr(model, name) != OPTIONAL_DEFAULTS.get(name, object())
        },
        "dtype": dtype,
        "fit": dict(fit_summary or {}),
        "extras": dict(extras or {}),
        "extra_tensors": sorted(name for name in tensors if name.startswith(EXTRAS_PREFIX)),
    }
    try:
        text = json.dumps(header, allow_nan=False)
    except (TypeError, ValueError) as error:
        raise ModelFileError(path, f"the fit summary or extras are not plain JSON ({error})") from None
    metadata = {"format": FORMAT, "format_version": str(FORMAT_VERSION), "header": text}
    write_atomically(path, lambda temporary: save_file(tensors, str(temporary), metadata=metadata), overwrite=overwrite)
    return path


def load_model(
    path: str | os.PathLike, transition_features: FeatureFunction | None = None
) -> tuple[InputDrivenARHMM, ModelHeader]:
    """Read a model file written by :func:`save_model`: ``(model, header)``.

    Args:
        path: the ``.safetensors`` file.
        transition_features: the callable, for a model fitted with a custom one
            (its name must match the stored name; built-in names need nothing).

    Raises:
        ModelFileError: the file is missing, not a safetensors file, truncated, of
            another format or an unknown format version, or its tensors do not
            match (names, shapes, dtypes, finiteness) what its header describes.
    """
    path = Path(path)
    if not path.is_file():
        raise ModelFileError(path, "model file does not exist" if not path.exists() else "is not a file")
    try:
        with safe_open(str(path), framework="pt") as handle:
            metadata = handle.metadata() or {}
            header = _read_header(path, metadata)
            shapes = {name: (tuple(handle.get_slice(name).get_shape()), handle.get_slice(name).get_dtype()) for name in handle.keys()}
            model = _empty_model(path, header, transition_features)
            _check_tensors(path, model, header, shapes)
            tensors = {name: handle.get_tensor(name) for name in shapes}
    except SafetensorError as error:
        raise ModelFileError(path, f"is not a readable safetensors model file ({error})") from None
    for name, value in tensors.items():
        if not name.startswith(EXTRAS_PREFIX) and value.is_floating_point() and not torch.isfinite(value).all():
            raise ModelFileError(path, f"tensor {name!r} holds non-finite values")
    model.load_state_dict({name: value for name, value in tensors.items() if not name.startswith(EXTRAS_PREFIX)})
    extra = {name.removeprefix(EXTRAS_PREFIX): value for name, value in tensors.items() if name.startswith(EXTRAS_PREFIX)}
    return model, ModelHeader(
        path=str(path),
        format_version=header["format_version"],
        n_phases=header["n_phases"],
        transition_features=header["transition_features"],
        custom_features=header["custom_features"],
        state_names=tuple(header["state_names"]),
        wrench_names=tuple(header["wrench_names"]),
        feature_names=tuple(header["feature_names"]),
        hyperparameters=dict(header["hyperparameters"]),
        options=dict(header["options"]),
        dtype=header["dtype"],
        fit=header["fit"],
        extras=header["extras"],
        extra_tensors=extra,
    )


def _read_header(path: Path, metadata: Mapping[str, str]) -> dict[str, Any]:
    """The validated JSON header of a file's safetensors metadata."""
    if metadata.get("format") != FORMAT:
        found = f"format {metadata['format']!r}" if "format" in metadata else "no format entry"
        raise ModelFileError(path, f"is not a phasemodels model file ({found} in its metadata; expected {FORMAT!r})")
    version = metadata.get("format_version")
    if version != str(FORMAT_VERSION):
        raise ModelFileError(
            path,
            f"has model format version {version!r}, which this phasemodels cannot read "
            f"(it reads version {FORMAT_VERSION}); upgrade phasemodels or re-save the model",
        )
    try:
        header = json.loads(metadata.get("header", ""))
    except json.JSONDecodeError as error:
        raise ModelFileError(path, f"the header is not valid JSON ({error})") from None
    if not isinstance(header, dict):
        raise ModelFileError(path, "the header is not a JSON object")
    expected_types = {
        "format_version": int,
        "n_phases": int,
        "transition_features": str,
        "custom_features": bool,
        "state_names": list,
        "wrench_names": list,
        "feature_names": list,
        "hyperparameters": dict,
        "options": dict,
        "dtype": str,
        "fit": dict,
        "extras": dict,
        "extra_tensors": list,
    }
    for name, kind in expected_types.items():
        if name not in header:
            raise ModelFileError(path, f"the header has no {name!r} entry")
        value = header[name]
        if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
            raise ModelFileError(path, f"the header's {name!r} is {value!r}, expected a {kind.__name__}")
    if header["format_version"] != FORMAT_VERSION:
        raise ModelFileError(path, f"the header's format_version {header['format_version']} contradicts the metadata's")
    if header["n_phases"] < 1:
        raise ModelFileError(path, f"the header's n_phases is {header['n_phases']}; it must be at least 1")
    for name in ("state_names", "wrench_names", "feature_names", "extra_tensors"):
        if not all(isinstance(item, str) for item in header[name]):
            raise ModelFileError(path, f"the header's {name!r} must be a list of strings")
    if header["dtype"] not in DTYPES:
        raise ModelFileError(path, f"the header's dtype {header['dtype']!r} is not one of {sorted(DTYPES)}")
    for name in HYPERPARAMETERS:
        value = header["hyperparameters"].get(name)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ModelFileError(path, f"the header's hyperparameter {name!r} is {value!r}, expected a finite number")
    for name, value in header["options"].items():
        if name not in STRUCTURE_OPTIONS or not isinstance(value, STRUCTURE_OPTIONS[name]) or (
            isinstance(value, bool) and bool not in STRUCTURE_OPTIONS[name]
        ):
            raise ModelFileError(path, f"the header's option {name!r} = {value!r} is not a known model option")
    return header


def _empty_model(path: Path, header: dict[str, Any], transition_features: FeatureFunction | None) -> InputDrivenARHMM:
    """A built model with the header's layout, ready for the file's tensors."""
    name = header["transition_features"]
    if header["custom_features"]:
        if transition_features is None:
            raise ModelFileError(
                path, f"was fitted with the custom transition features {name!r}; pass that function as transition_features="
            )
        features = resolve_features(transition_features, name=name)
        if features.name != name:
            raise ModelFileError(path, f"was fitted with transition features {name!r}, not {features.name!r}")
    else:
        if name not in BUILTIN:
            raise ModelFileError(path, f"unknown transition features {name!r}; choose one of {sorted(BUILTIN)}")
        if transition_features is not None:
            raise ModelFileError(path, f"uses the built-in transition features {name!r}; do not pass transition_features=")
        features = BUILTIN[name]
    hyper = {key: float(header["hyperparameters"][key]) for key in HYPERPARAMETERS}
    try:
        model = InputDrivenARHMM(header["n_phases"], features, dtype=DTYPES[header["dtype"]], **hyper, **header["options"])
        model.build(header["state_names"], header["wrench_names"], feature_dim=len(header["feature_names"]))
        names = model.feature_names
    except (ValueError, TypeError, RuntimeError) as error:
        raise ModelFileError(path, f"the header does not describe a valid model ({error})") from None
    if list(names) != header["feature_names"]:
        raise ModelFileError(path, f"the header's feature_names {header['feature_names']} do not match the features' {names}")
    return model


def _check_tensors(path: Path, model: InputDrivenARHMM, header: dict[str, Any], found: dict[str, tuple]) -> None:
    """Names, shapes and dtypes of the file's tensors against the model the header describes."""
    expected = {name: (tuple(value.shape), value.dtype) for name, value in model.state_dict().items()}
    for name, (shape, dtype) in expected.items():
        if name not in found:
            raise ModelFileError(path, f"tensor {name!r} is missing")
        if found[name][0] != shape:
            raise ModelFileError(path, f"tensor {name!r} has shape {list(found[name][0])}, the header implies {list(shape)}")
        if found[name][1] != SAFETENSORS_DTYPES.get(dtype):
            raise ModelFileError(path, f"tensor {name!r} has dtype {found[name][1]}, the header implies {dtype}")
    extras = sorted(name for name in found if name.startswith(EXTRAS_PREFIX))
    unexpected = sorted(name for name in found if name not in expected and not name.startswith(EXTRAS_PREFIX))
    if unexpected:
        raise ModelFileError(path, f"unexpected tensors {unexpected} (not part of a {header['n_phases']}-phase model)")
    if extras != sorted(header["extra_tensors"]):
        raise ModelFileError(path, f"extra tensors {extras} do not match the header's list {sorted(header['extra_tensors'])}")
