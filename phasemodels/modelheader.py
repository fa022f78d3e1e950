"""A model file's JSON header, read and validated without torch (see :mod:`phasemodels.modelfile`).

``phasemodels segment`` reads the header first: the columns the model was fitted on,
its orientation reference and its sample period are all a recording is checked
against, so a bad model file or a bad recording is refused in one line before torch
is imported; :func:`phasemodels.modelfile.load_model` reads the same header the same
way before it builds the model.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any, Mapping

from safetensors import SafetensorError, safe_open

from .config import OPTIONS
from .exceptions import ModelFileError

FORMAT = "phasemodels-model"
FORMAT_VERSION = 1
DTYPE_NAMES = ("float64", "float32")
# The header's entries of the configuration (phasemodels.config): the options that shape the
# model and the hyperparameters of its priors. Every field is stored; a file written before
# the configuration existed lacks those that were at the paper's values, which loading takes.
HYPERPARAMETERS = tuple(name for name, option in OPTIONS.items() if option.stored == "hyperparameters")
STRUCTURE_OPTIONS = tuple(name for name, option in OPTIONS.items() if option.stored == "options")
# Sizes a model file may describe. The safetensors header of a model is a few kilobytes (its
# JSON extras, the impedance primitives, a few more); 16 MiB bounds what is read before the
# file's own tensors are checked, and a header nests a few levels. The phases and coordinates
# are bounded by the file's tensors, whose shapes must be the model's: these bounds are for
# sanity (contact tasks have a handful of phases, a pose and a wrench 6 or 7 coordinates
# each); the configuration bounds the dynamics order and the minimum duration.
MAX_HEADER_BYTES = 16 * 2**20
MAX_JSON_DEPTH = 32
MAX_PHASES = 1000
# A recording samples at least once an hour (this also bounds an integer that float() could not hold).
MAX_SAMPLE_PERIOD = 3600.0
MAX_COORDINATES = 256

__all__ = ["FORMAT", "FORMAT_VERSION", "read_header"]


def read_header(path: str | os.PathLike) -> dict[str, Any]:
    """The validated JSON header of the model file ``path`` (its entries as stored, with
    ``orientation_reference`` and ``sample_period`` present, null where a file lacks them).

    Raises:
        ModelFileError: the file is missing, not a safetensors file, its header too long
            or not a model's header (one line naming the file and the entry).
    """
    path = Path(path)
    check_readable(path)
    try:
        with safe_open(str(path), framework="numpy") as handle:
            metadata = handle.metadata() or {}
    except SafetensorError as error:
        raise ModelFileError(path, f"is not a readable safetensors model file ({error})") from None
    return validated_header(path, metadata)


def check_readable(path: Path) -> None:
    """Refuse a path that is not a file, or whose safetensors header (its length in the first 8
    bytes, little endian) is longer than :data:`MAX_HEADER_BYTES` or than the file, before anything reads it."""
    if not path.is_file():
        raise ModelFileError(path, "model file does not exist" if not path.exists() else "is not a file")
    _check_header_length(path)


def _check_header_length(path: Path) -> None:
    unreadable = "is not a readable safetensors model file"
    try:
        size = path.stat().st_size
        with open(path, "rb") as file:
            prefix = file.read(8)
    except OSError as error:
        raise ModelFileError(path, f"cannot be read ({error.strerror or error})") from None
    if len(prefix) < 8:
        raise ModelFileError(path, f"{unreadable} ({size} bytes, shorter than the 8-byte length of a safetensors header)")
    length = int.from_bytes(prefix, "little")
    if length > MAX_HEADER_BYTES:
        raise ModelFileError(
            path, f"{unreadable} (its header would be {length} bytes, more than the {MAX_HEADER_BYTES} a model file's may have)"
        )
    if 8 + length > size:
        raise ModelFileError(
            path, f"{unreadable} (its header would be {length} bytes, but the file has {size - 8} after its length)"
        )


def _parse_json(path: Path, text: str) -> Any:
    """The JSON header ``text``, nested at most :data:`MAX_JSON_DEPTH` deep."""
    problem = f"the header is nested deeper than the {MAX_JSON_DEPTH} levels a model header may have"
    try:
        value = json.loads(text)
    except RecursionError:
        raise ModelFileError(path, problem) from None
    except ValueError as error:  # JSONDecodeError, and integers of more digits than Python converts
        raise ModelFileError(path, f"the header is not valid JSON ({error})") from None
    level = [value]  # breadth first: the values nested as deep as the loop has gone
    for _ in range(MAX_JSON_DEPTH):
        level = [item for node in level if isinstance(node, (dict, list)) for item in _children(node)]
    if any(isinstance(node, (dict, list)) for node in level):
        raise ModelFileError(path, problem)
    return value


def _children(node: dict | list) -> Any:
    """The values in a JSON object or array."""
    return node.values() if isinstance(node, dict) else node


def validated_header(path: Path, metadata: Mapping[str, str]) -> dict[str, Any]:
    """The validated JSON header of a file's safetensors metadata: types and ranges of every entry."""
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
    header = _parse_json(path, metadata.get("header", ""))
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
            raise ModelFileError(path, f"the header's {name!r} is {short(value)}, expected a {kind.__name__}")
    if header["format_version"] != FORMAT_VERSION:
        raise ModelFileError(path, f"the header's format_version {header['format_version']} contradicts the metadata's")
    if not 1 <= header["n_phases"] <= MAX_PHASES:
        raise ModelFileError(
            path, f"the header's n_phases is {short(header['n_phases'])}; it must be from 1 to {MAX_PHASES}"
        )
    for name in ("state_names", "wrench_names", "feature_names", "extra_tensors"):
        if not all(isinstance(item, str) for item in header[name]):
            raise ModelFileError(path, f"the header's {name!r} must be a list of strings")
    for name in ("state_names", "wrench_names"):
        names = header[name]
        if not 1 <= len(names) <= MAX_COORDINATES or len(set(names)) != len(names) or not all(names):
            raise ModelFileError(
                path, f"the header's {name!r} is {short(names)}; it must be 1 to {MAX_COORDINATES} distinct non-empty names"
            )
    if header["dtype"] not in DTYPE_NAMES:
        raise ModelFileError(path, f"the header's dtype {short(header['dtype'])} is not one of {sorted(DTYPE_NAMES)}")
    _check_hyperparameters(path, header["hyperparameters"])
    _check_options(path, header["options"])
    _check_orientation_reference(path, header)
    _check_sample_period(path, header)
    return header


def _check_orientation_reference(path: Path, header: dict[str, Any]) -> None:
    """The optional ``orientation_reference``: null, or a unit quaternion (files before it have none)."""
    reference = header.setdefault("orientation_reference", None)
    if reference is None:
        return
    if not (isinstance(reference, list) and len(reference) == 4 and all(
        isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in reference
    )) or abs(math.sqrt(sum(v * v for v in reference)) - 1.0) > 1e-6:
        raise ModelFileError(
            path, f"the header's orientation_reference is {short(reference)}; it must be null or a unit quaternion [qx, qy, qz, qw]"
        )


def _check_sample_period(path: Path, header: dict[str, Any]) -> None:
    """The optional ``sample_period``: null, or a positive finite number of seconds (files before it have none)."""
    period = header.setdefault("sample_period", None)
    if period is None:
        return
    number = isinstance(period, (int, float)) and not isinstance(period, bool)
    if not (number and 0.0 < period <= MAX_SAMPLE_PERIOD):
        raise ModelFileError(
            path, f"the header's sample_period is {short(period)}; it must be null or a number of seconds "
                  f"above 0 and at most {MAX_SAMPLE_PERIOD:g}"
        )
    header["sample_period"] = float(period)


def _check_hyperparameters(path: Path, hyperparameters: Mapping[str, Any]) -> None:
    """Every hyperparameter known and in its range (:data:`phasemodels.config.OPTIONS`)."""
    unknown = sorted(set(hyperparameters) - set(HYPERPARAMETERS))
    if unknown:
        raise ModelFileError(path, f"the header's hyperparameters {short(unknown)} are not known hyperparameters")
    for name, value in hyperparameters.items():
        if not OPTIONS[name].accepts(value):
            raise ModelFileError(
                path, f"the header's hyperparameter {name!r} is {short(value)}; it must be {OPTIONS[name].expected()}"
            )


def _check_options(path: Path, options: Mapping[str, Any]) -> None:
    """Every option known and in its range (:data:`phasemodels.config.OPTIONS`; combinations are the
    configuration's to refuse)."""
    for name, value in options.items():
        if name not in STRUCTURE_OPTIONS:
            raise ModelFileError(path, f"the header's option {short(name)} = {short(value)} is not a known model option")
        if not OPTIONS[name].accepts(value):
            expected = OPTIONS[name].expected().replace(" or None", " or null")
            raise ModelFileError(path, f"the header's option {name!r} is {short(value)}; it must be {expected}")



def short(value: Any, limit: int = 80) -> str:
    """``repr(value)`` cut to ``limit`` characters, so a hostile header cannot fill a message."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."
