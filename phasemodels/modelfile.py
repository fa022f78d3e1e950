"""Model files: one ``.safetensors`` file with the parameters and a JSON header.

The tensors are the model's ``state_dict`` (plus optional tensors named
``extras.<name>``); the safetensors metadata holds ``format``
(``"phasemodels-model"``), ``format_version``, ``checksum`` and ``header``, a JSON object::

    {"format": "phasemodels-model", "format_version": 1,
     "n_phases": 3, "transition_features": "force", "custom_features": false,
     "state_names": ["x", "y", "z"], "wrench_names": ["fx", "fy", "fz"],
     "feature_names": ["fx", "fy", "fz", "1"],
     "hyperparameters": {"l2": 1.0, "ridge": 1.0, "covariance_floor": 1e-06},
     "options": {"wrench_observation": true, "wrench_min_std": 0.2, "wrench_dof": 4.0, "mirror": null,
                 "ordered": true, "min_duration": 1, "sticking": true, "dynamics_order": 2, "init": "auto"},
     "dtype": "float64", "orientation_reference": null, "sample_period": 0.01,
     "fit": {"log_likelihood": ..., "converged": true, "iterations": 12, "restarts": 3, "method": "em", ...},
     "extras": {...}, "extra_tensors": ["extras.stiffness", ...]}

Loading never unpickles: safetensors holds raw numbers only, and the header is
JSON. A model with a custom (callable) transition feature function stores the
function's name; loading it needs the same callable passed as
``transition_features=``.

``sample_period`` is the period in seconds of the samples the model was fitted on
(null when unknown: files written before it was stored, or models saved without
it); ``phasemodels segment`` resamples a recording onto it.

``checksum`` is ``"sha256:<hex>"``, the SHA-256 of every tensor's name, dtype,
shape and bytes in sorted name order (:func:`tensor_checksum`); loading verifies
it, so a damaged file (a flipped bit in a parameter) is refused. Files written
before the checksum existed have no entry and load without that check.

A file is refused (:class:`ModelFileError`, one line naming the file and the
entry or tensor) unless it describes a model, checked in this order and before
anything the header describes is allocated:

- its size: the safetensors header's length (the file's first 8 bytes) is at
  most :data:`~phasemodels.modelheader.MAX_HEADER_BYTES` and within the file, and the JSON header is
  nested at most :data:`~phasemodels.modelheader.MAX_JSON_DEPTH` deep;
- its header: every entry of the right type, every hyperparameter and option in
  its range (``n_phases`` within :data:`~phasemodels.modelheader.MAX_PHASES`, every option and hyperparameter
  as :data:`phasemodels.config.OPTIONS` declares it: ``l2 >= 0``, ``ridge > 0``,
  ``wrench_dof > 0``, ``min_duration`` and ``dynamics_order`` bounded, ...);
- the size of the model the header describes against the file's tensors, before
  it is built: its transition weights and dynamics coefficients alone must not
  outnumber the values the file holds (:func:`_check_model_size`), so a small file
  cannot make the loader build a large model; then the built model's tensor
  names, shapes and dtypes against the file's;
- the checksum;
- its parameters as a model: finite and within ``sqrt`` of the dtype's largest
  number; covariance factors (``scale_tril``, ``bound_tril``) lower triangular
  with a diagonal above a floor (:func:`covariance_factor_floor`); covariance
  floors (``prior_scale``) symmetric positive semi-definite; prior precisions
  non-negative; log-probability vectors (``log_*``) normalised; the transition
  mask leaving every phase a successor (every phase can start: the initial
  distribution is a softmax over all of them), and every structural mask
  (``allowed``, the mirror's flips) the one the header's options imply.

The JSON extras and ``extras.*`` tensors are left as they are: their readers
(the impedance primitives of :mod:`robot`) validate them.
"""

from __future__ import annotations

import hashlib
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

from .config import ModelConfig, from_header
from .exceptions import ModelFileError
from .features import BUILTIN, FeatureFunction, resolve_features
from .files import write_atomically
from .model import InputDrivenARHMM
from .modelheader import (
    FORMAT,
    FORMAT_VERSION,
    HYPERPARAMETERS,
    MAX_SAMPLE_PERIOD,
    STRUCTURE_OPTIONS,
    check_readable,
    short,
    validated_header,
)

EXTRAS_PREFIX = "extras."
CHECKSUM_PREFIX = "sha256:"
DTYPES = {"float64": torch.float64, "float32": torch.float32}
SAFETENSORS_DTYPES = {torch.float64: "F64", torch.float32: "F32", torch.bool: "BOOL", torch.int64: "I64", torch.int32: "I32"}
# The smallest variance of a fitted covariance, relative to its covariance floor Psi (the
# component's ``prior_scale``, ``covariance_floor`` times the data's variance): every M-step
# gives (scatter + Psi) / W >= Psi / W (:mod:`inference.regression`; the Student t's and the
# rest covariance's too), W the weight of the class's training steps, so its factor's
# diagonal (square roots of conditional variances, each at least the covariance's smallest
# eigenvalue) is at least sqrt(lambda_min(Psi) / W). 2^64 bounds W with a margin of 2^24 over
# 2^40 steps (35 years at 1 kHz), for the rest covariance's clamp to its bound (sticking) and
# for variational fits; fitted phases lie near 10^4 Psi, a class without steps at Psi / 2. A
# factor below the floor puts a step of the data's own spread more than 2^32 /
# sqrt(covariance_floor) standard deviations away: a density with no meaning.
RELATIVE_VARIANCE_FLOOR = 2.0**-64
# Every density multiplies a parameter by data or by another parameter: magnitudes up to
# sqrt(largest finite number) keep those products finite.
LARGEST_PARAMETER = {dtype: math.sqrt(torch.finfo(dtype).max) for dtype in DTYPES.values()}

__all__ = [
    "FORMAT", "FORMAT_VERSION", "ModelFileError", "ModelHeader", "covariance_factor_floor", "fit_summary", "load_model",
    "save_model", "tensor_checksum",
]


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
        hyperparameters: ``l2``, ``ridge``, ``covariance_floor``, as stored.
        options: the structural options as stored (``wrench_observation``, ``sticking``, ...;
            a file written before the configuration existed holds only those that differ
            from the paper's model).
        config: the model's whole :class:`~phasemodels.config.ModelConfig`.
        dtype: ``"float64"`` or ``"float32"``.
        orientation_reference: the quaternion (scalar last) the state's rotation chart is
            relative to, which files segmented with the model are measured against (None:
            no orientation, or a file written before it was stored).
        sample_period: seconds between the samples the model was fitted on (None: not
            stored, as in files written before it was).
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
    config: ModelConfig
    dtype: str
    orientation_reference: np.ndarray | None = None
    sample_period: float | None = None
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


def tensor_checksum(tensors: Mapping[str, torch.Tensor]) -> str:
    """``"sha256:<hex>"`` of the tensors' names, dtypes, shapes and bytes, in sorted name order.

    Each tensor adds a JSON record ``[name, dtype, shape, number of bytes]`` and a newline,
    then its bytes in memory order (little endian, as safetensors stores them), so no two
    different sets of tensors hash the same bytes.
    """
    digest = hashlib.sha256()
    for name in sorted(tensors):
        value = tensors[name].detach().cpu().contiguous()
        data = value.reshape(-1).view(torch.uint8).numpy()
        record = [name, str(value.dtype).removeprefix("torch."), list(value.shape), int(data.nbytes)]
        digest.update(json.dumps(record).encode() + b"\n")
        digest.update(data.tobytes())
    return CHECKSUM_PREFIX + digest.hexdigest()


def covariance_factor_floor(dtype: torch.dtype, prior_scale: torch.Tensor | None = None) -> float:
    """The smallest diagonal entry a covariance factor of a model may have.

    The larger of two floors. In the model's own scale: ``sqrt(lambda_min(prior_scale) *``
    :data:`RELATIVE_VARIANCE_FLOOR` ``)``, from the component's covariance floor (zero before a
    fit sets it). In any scale: ``tiny ** (1/4)`` of the dtype, which keeps the squared
    whitened residual ``(r / L_ii) ** 2`` of the log-density finite for every residual ``r``
    up to ``tiny ** (1/4) * sqrt(max)`` (10^77 in float64, 10^10 in float32) and its
    ``-log L_ii`` term finite.
    """
    absolute = torch.finfo(dtype).tiny ** 0.25
    if prior_scale is None or prior_scale.numel() == 0:
        return absolute
    smallest = float(torch.linalg.eigvalsh(prior_scale.to(torch.float64)).min().clamp_min(0.0))
    return max(absolute, math.sqrt(smallest * RELATIVE_VARIANCE_FLOOR))


def save_model(
    model: InputDrivenARHMM,
    path: str | os.PathLike,
    fit_summary: Mapping[str, Any] | None = None,
    extras: Mapping[str, Any] | None = None,
    overwrite: bool = False,
    extra_tensors: Mapping[str, torch.Tensor | np.ndarray] | None = None,
    sample_period: float | None = None,
) -> Path:
    """Write a fitted ``model`` to ``path`` (one ``.safetensors`` file); returns the path.

    Args:
        model: a built :class:`InputDrivenARHMM`.
        fit_summary: JSON-able facts about the fit (see :func:`fit_summary`).
        extras: a JSON-able dict stored as is (e.g. impedance primitives).
        overwrite: replace an existing file.
        extra_tensors: arrays stored as tensors ``extras.<name>``.
        sample_period: seconds between the samples the model was fitted on (None: unknown).

    The file is written beside the target and put in place (:func:`~phasemodels.files.write_atomically`:
    exclusive creation without ``overwrite``, the user's umask), so a failure leaves nothing
    behind; its metadata holds the tensors' :func:`tensor_checksum`. Raises
    :class:`ModelFileError` naming the file.
    """
    path = Path(path)
    if not model.is_built:
        raise ModelFileError(path, "the model has no parameters yet: fit it before saving")
    if path.exists() and not overwrite:
        raise ModelFileError(path, "exists already; pass overwrite=True (on the command line --force) to replace it")
    if not path.parent.is_dir():
        raise ModelFileError(path, f"directory {path.parent} does not exist")
    if sample_period is not None and not 0.0 < sample_period <= MAX_SAMPLE_PERIOD:
        raise ModelFileError(
            path, f"sample_period must be a number of seconds above 0 and at most {MAX_SAMPLE_PERIOD:g}, got {sample_period!r}"
        )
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
        "hyperparameters": {name: model.config.to_dict()[name] for name in HYPERPARAMETERS},
        "options": {name: model.config.to_dict()[name] for name in STRUCTURE_OPTIONS},
        "dtype": dtype,
        "orientation_reference": None if model.orientation_reference is None else [float(v) for v in model.orientation_reference],
        "sample_period": None if sample_period is None else float(sample_period),
        "fit": dict(fit_summary or {}),
        "extras": dict(extras or {}),
        "extra_tensors": sorted(name for name in tensors if name.startswith(EXTRAS_PREFIX)),
    }
    try:
        text = json.dumps(header, allow_nan=False)
    except (TypeError, ValueError) as error:
        raise ModelFileError(path, f"the fit summary or extras are not plain JSON ({error})") from None
    metadata = {
        "format": FORMAT, "format_version": str(FORMAT_VERSION), "checksum": tensor_checksum(tensors), "header": text,
    }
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
        ModelFileError: the file is missing, not a safetensors file, truncated, larger
            than a model file's header may describe, of another format or an unknown
            format version, damaged (its checksum does not match), or not a model: a
            header entry out of its range, tensors that do not match (names, shapes,
            dtypes) what its header describes, or parameters that are not a model's
            (see the module docstring). The message is one line naming the file and the
            entry or tensor.
    """
    path = Path(path)
    check_readable(path)
    try:
        with safe_open(str(path), framework="pt") as handle:
            metadata = handle.metadata() or {}
            header = validated_header(path, metadata)
            slices = {name: handle.get_slice(name) for name in handle.keys()}
            found = {name: (tuple(piece.get_shape()), piece.get_dtype()) for name, piece in slices.items()}
            _check_model_size(path, header, found)
            model = _empty_model(path, header, transition_features)
            _check_tensors(path, model, header, found)
            tensors = {name: handle.get_tensor(name) for name in found}
    except SafetensorError as error:
        raise ModelFileError(path, f"is not a readable safetensors model file ({error})") from None
    _check_checksum(path, metadata, tensors)
    parameters = {name: value for name, value in tensors.items() if not name.startswith(EXTRAS_PREFIX)}
    _check_parameters(path, parameters)
    for name, value in model.state_dict().items():  # the masks the header's options imply
        if value.dtype == torch.bool and not torch.equal(parameters[name], value.cpu()):
            raise ModelFileError(
                path, f"tensor {name!r} is not the mask the header's options imply ({_options_text(header)})"
            )
    model.load_state_dict(parameters)
    if header["orientation_reference"] is not None:
        model.orientation_reference = np.asarray(header["orientation_reference"], dtype=np.float64)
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
        config=model.config,
        dtype=header["dtype"],
        orientation_reference=model.orientation_reference,
        sample_period=header["sample_period"],
        fit=header["fit"],
        extras=header["extras"],
        extra_tensors=extra,
    )


def _check_model_size(path: Path, header: dict[str, Any], found: Mapping[str, tuple]) -> None:
    """Refuse a header whose model would hold more values than the file's tensors.

    Every model of ``K`` phases over ``m`` state and ``w`` wrench coordinates with
    ``D`` transition features and dynamics of order ``p`` holds ``K x K x D``
    transition weights and ``K x m x (p m + w + 1)`` dynamics coefficients, and the
    file must hold every tensor of the model. Counting those two alone (a lower
    bound of the model's size; its other tensors are smaller than these) keeps the
    model built next within a few times the file's own values.
    """
    phases, state, wrench = header["n_phases"], len(header["state_names"]), len(header["wrench_names"])
    order = header["options"].get("dynamics_order", 1)
    needed = phases * phases * len(header["feature_names"]) + phases * state * (order * state + wrench + 1)
    held = sum(math.prod(shape) for name, (shape, _) in found.items() if not name.startswith(EXTRAS_PREFIX))
    if needed > held:
        raise ModelFileError(
            path, f"the header describes a model of at least {needed} values ({phases} phases, {state} state and "
                  f"{wrench} wrench coordinates), but the file's tensors hold {held}"
        )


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
            raise ModelFileError(path, f"unknown transition features {short(name)}; choose one of {sorted(BUILTIN)}")
        if transition_features is not None:
            raise ModelFileError(path, f"uses the built-in transition features {name!r}; do not pass transition_features=")
        features = BUILTIN[name]
    try:
        config = from_header(header["options"], header["hyperparameters"], features if header["custom_features"] else name)
        model = InputDrivenARHMM(header["n_phases"], preset=config, dtype=DTYPES[header["dtype"]])
        model.build(header["state_names"], header["wrench_names"], feature_dim=len(header["feature_names"]))
        names = model.feature_names
    except (ValueError, TypeError, RuntimeError) as error:
        raise ModelFileError(path, f"the header does not describe a valid model ({error})") from None
    if list(names) != header["feature_names"]:
        raise ModelFileError(
            path, f"the header's feature_names {short(header['feature_names'])} do not match the features' {short(names)}"
        )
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
        raise ModelFileError(
            path, f"unexpected tensors {short(unexpected)} (not part of a {header['n_phases']}-phase model)"
        )
    if extras != sorted(header["extra_tensors"]):
        raise ModelFileError(
            path, f"extra tensors {short(extras)} do not match the header's list {short(sorted(header['extra_tensors']))}"
        )


def _check_checksum(path: Path, metadata: Mapping[str, str], tensors: Mapping[str, torch.Tensor]) -> None:
    """The tensors against the metadata's checksum (files without one, written before it existed, pass)."""
    stored = metadata.get("checksum")
    if stored is None:
        return
    if not (stored.startswith(CHECKSUM_PREFIX) and len(stored) == len(CHECKSUM_PREFIX) + 64):
        raise ModelFileError(
            path, f"the metadata's checksum {short(stored)} is not a {CHECKSUM_PREFIX}<64 hex digits> checksum"
        )
    if tensor_checksum(tensors) != stored:
        raise ModelFileError(path, "tensor data do not match the file's checksum (the file is damaged)")


def _check_parameters(path: Path, parameters: Mapping[str, torch.Tensor]) -> None:
    """The values of a model's tensors (names, shapes and dtypes already checked), each kind by its name."""
    for name, value in parameters.items():
        if value.is_floating_point():
            if not torch.isfinite(value).all():
                raise ModelFileError(path, f"tensor {name!r} holds non-finite values")
            largest = LARGEST_PARAMETER[value.dtype]
            index = _first(value.abs() > largest)
            if index is not None:
                raise ModelFileError(
                    path, f"tensor {name!r} holds {_entry(value, index)}, beyond {largest:.3g}: its densities would overflow"
                )
    leaves = {name: name.rsplit(".", 1)[-1] for name in parameters}
    for name, leaf in leaves.items():  # the covariance floors first: the factors' floors derive from them
        if leaf == "prior_scale":
            _check_prior_scale(path, name, parameters[name])
    for name, leaf in leaves.items():
        value = parameters[name]
        if leaf in ("scale_tril", "bound_tril"):
            _check_covariance_factor(path, name, value, parameters.get(name.removesuffix(leaf) + "prior_scale"))
        elif leaf == "prior_precision" and (index := _first(value < 0)) is not None:
            raise ModelFileError(path, f"tensor {name!r} holds {_entry(value, index)}; a prior precision must be non-negative")
        elif leaf.startswith("log_"):
            _check_log_probabilities(path, name, value)
        elif leaf == "allowed" and (index := _first(~value.any(-1))) is not None:
            raise ModelFileError(path, f"tensor {name!r} allows phase {index[0]} no successor, not even itself: a dead end")


def _check_prior_scale(path: Path, name: str, value: torch.Tensor) -> None:
    """A covariance floor: a symmetric positive semi-definite matrix (zero before a fit sets it)."""
    if not torch.equal(value, value.transpose(-1, -2)):
        raise ModelFileError(path, f"tensor {name!r} is not symmetric; a covariance floor must be")
    values = torch.linalg.eigvalsh(value.to(torch.float64))
    # A positive semi-definite matrix rounded to its dtype, and eigvalsh's backward error, can
    # show eigenvalues down to about -(dim eps) times the largest.
    tolerance = value.shape[-1] * torch.finfo(value.dtype).eps * float(values.abs().max())
    if float(values.min()) < -tolerance:
        raise ModelFileError(
            path, f"tensor {name!r} has eigenvalue {float(values.min()):.3g}; a covariance floor must be positive semi-definite"
        )


def _check_covariance_factor(path: Path, name: str, value: torch.Tensor, prior_scale: torch.Tensor | None) -> None:
    """A Cholesky factor: exact zeros above the diagonal, a diagonal above :func:`covariance_factor_floor`."""
    index = _first(torch.triu(value, 1) != 0)
    if index is not None:
        raise ModelFileError(path, f"tensor {name!r} is not lower triangular: its {_entry(value, index)} lies above the diagonal")
    floor = covariance_factor_floor(value.dtype, prior_scale)
    diagonal = torch.diagonal(value, dim1=-2, dim2=-1)
    index = _first(diagonal < floor)
    if index is not None:
        raise ModelFileError(
            path,
            f"tensor {name!r} has diagonal {_entry(value, (*index, index[-1]))}; a covariance factor's diagonal must be at "
            f"least {floor:.3g} for a finite, meaningful log-density (the floor of this model's scale)",
        )


def _check_log_probabilities(path: Path, name: str, value: torch.Tensor) -> None:
    """Log-probabilities over the last dimension: they sum to 1.

    The M-step writes ``log c - log sum(c)`` in the model's dtype, each log within a few ulps
    of its magnitude (below 50 for any counts), so the log-sum-exp is 0 within about 100
    eps; 1000 eps leaves a margin and refuses any probability off by more (2e-13 in float64).
    """
    total = torch.logsumexp(value.to(torch.float64), -1)
    index = _first(total.abs() > 1000 * torch.finfo(value.dtype).eps)
    if index is not None:
        raise ModelFileError(
            path, f"tensor {name!r} holds log-probabilities whose probabilities sum to {math.exp(float(total[index])):.6g}, not 1"
        )


def _first(mask: torch.Tensor) -> tuple[int, ...] | None:
    """The index of the first True entry of ``mask``, or None."""
    found = mask.nonzero()
    return tuple(int(i) for i in found[0]) if len(found) else None


def _entry(value: torch.Tensor, index: tuple[int, ...]) -> str:
    """``"entry [i, j] = v"`` of ``value``."""
    return f"entry {list(index)} = {float(value[index]):.6g}"


def _options_text(header: Mapping[str, Any]) -> str:
    """The header's options as ``name=value`` for messages."""
    return ", ".join(f"{key}={value!r}" for key, value in sorted(header["options"].items())) or "no options"
