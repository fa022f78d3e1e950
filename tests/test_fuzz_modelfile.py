"""The model-file loader under random input: a loaded model or one ModelFileError line, nothing else.

Hypothesis draws random bytes, truncations and bit flips of a valid file, safetensors
headers with random tensor entries, and JSON headers with random values at random
keys (or nested deep). Each goes to :func:`load_model` or through ``phasemodels
segment MODEL DEMO`` in this process (exit 0 with finite phase probabilities, or
exit 2 with one line on stderr); one subprocess checks the console script itself.
The example counts keep the whole module to a few seconds.
"""

from __future__ import annotations

import io
import json
from datetime import timedelta

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from safetensors import safe_open
from safetensors.torch import save_file

import inference
from helpers.processes import run_cli
from phasemodels import cli
from phasemodels.io import save_demonstrations
from phasemodels.model import InputDrivenARHMM
from phasemodels.modelfile import ModelFileError, load_model, save_model
from phasemodels.modelheader import HYPERPARAMETERS, STRUCTURE_OPTIONS
from phasemodels.synthetic import reference_model, sample_demonstrations

# Bounded runs: no example database in the checkout, and a deadline far above an example's
# tens of milliseconds (a load, or a segmentation of 30 samples) that a loaded machine still meets.
FUZZ = settings(
    max_examples=30, deadline=timedelta(seconds=10), database=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
SAFETENSORS_DTYPES = ["F64", "F32", "F16", "BF16", "I64", "I32", "I16", "I8", "U8", "BOOL", "X9"]
JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=6),
    lambda children: st.lists(children, max_size=3) | st.dictionaries(st.text(max_size=6), children, max_size=3),
    max_leaves=6,
)
DELETE = object()  # a key path's "value" that removes the entry


@pytest.fixture(scope="module")
def valid(tmp_path_factory):
    """A small fitted model's file (with options in its header), its parts, and a demonstration file."""
    directory = tmp_path_factory.mktemp("fuzz")
    demos = sample_demonstrations(reference_model(2), 1, 30, seed=0)
    model = InputDrivenARHMM(2, wrench_observation=True, ordered=True, preset="paper")
    inference.fit_em(model, demos, restarts=1, seed=0)
    path = save_model(model, directory / "model.safetensors")
    (demo,) = save_demonstrations(demos, directory)
    with safe_open(str(path), framework="pt") as handle:
        tensors, metadata = {name: handle.get_tensor(name) for name in handle.keys()}, dict(handle.metadata())
    return directory, path.read_bytes(), tensors, metadata, demo


def _load_or_refuse(path) -> None:
    """:func:`load_model` gives a built model or a one-line :class:`ModelFileError` naming the file."""
    try:
        model, _ = load_model(path)
    except ModelFileError as error:
        assert str(error).startswith(f"{path}: ") and "\n" not in str(error), str(error)
        return
    assert isinstance(model, InputDrivenARHMM) and model.is_built


def _segment_or_refuse(capsys, path, demo) -> None:
    """``phasemodels segment``: exit 0 with finite probabilities, or exit 2 with one error line."""
    capsys.readouterr()
    status = cli.main(["segment", str(path), str(demo)])
    captured = capsys.readouterr()
    assert status in (0, 2), captured.err
    if status == 2:
        assert captured.err.count("\n") == 1 and captured.err.startswith("phasemodels segment: error: "), captured.err
        assert "Traceback" not in captured.err and captured.out == ""
    else:
        probabilities = pd.read_csv(io.StringIO(captured.out)).filter(like="p_").to_numpy()
        assert probabilities.size and np.isfinite(probabilities).all()


@FUZZ
@given(data=st.binary(max_size=600), framed=st.booleans())
def test_random_bytes(valid, data, framed):
    """Noise, and noise framed as a safetensors header of its own length."""
    directory = valid[0]
    path = directory / "random.safetensors"
    path.write_bytes(len(data).to_bytes(8, "little") + data if framed else data)
    _load_or_refuse(path)


@FUZZ
@given(st.data())
def test_truncations_and_bit_flips(valid, capsys, data):
    directory, original, _, _, demo = valid
    damaged = bytearray(original)
    if data.draw(st.booleans(), label="truncate"):
        damaged = damaged[: data.draw(st.integers(0, len(original) - 1), label="length")]
    else:
        for bit in data.draw(st.lists(st.integers(0, 8 * len(original) - 1), min_size=1, max_size=3), label="bits"):
            damaged[bit // 8] ^= 1 << (bit % 8)
    path = directory / "damaged.safetensors"
    path.write_bytes(bytes(damaged))
    _segment_or_refuse(capsys, path, demo)


@FUZZ
@given(
    entries=st.dictionaries(
        st.text(max_size=12),
        st.fixed_dictionaries({
            "dtype": st.sampled_from(SAFETENSORS_DTYPES),
            "shape": st.lists(st.integers(0, 2**62), max_size=4),
            "data_offsets": st.lists(st.integers(0, 2**20), min_size=2, max_size=2),
        }),
        max_size=3,
    ),
    data=st.binary(max_size=64),
)
def test_safetensors_headers_with_random_tensors(valid, entries, data):
    """Tensor entries claiming any shape (2^62 elements) or offsets, under the valid file's metadata."""
    directory, _, _, metadata, _ = valid
    text = json.dumps({"__metadata__": metadata, **entries}).encode()
    path = directory / "entries.safetensors"
    path.write_bytes(len(text).to_bytes(8, "little") + text + data)
    _load_or_refuse(path)


def _key_paths(header: dict) -> list[tuple[str, ...]]:
    """Every entry of a model header, the option and hyperparameter entries it may have, and the primitives."""
    return sorted(
        {(key,) for key in header}
        | {("options", key) for key in STRUCTURE_OPTIONS}
        | {("hyperparameters", key) for key in HYPERPARAMETERS}
        | {("extras", "primitives")}
    )


@FUZZ
@given(st.data())
def test_mutated_json_headers(valid, capsys, data):
    """A random value (or deep nesting, or nothing) at a random key of the header; the tensors keep their checksum."""
    directory, _, tensors, metadata, demo = valid
    header = json.loads(metadata["header"])
    keys = data.draw(st.sampled_from(_key_paths(header)) | st.tuples(st.text(max_size=6)), label="key")
    depth = data.draw(st.none() | st.integers(1, 100_000), label="depth")
    value = "@nested@" if depth else data.draw(JSON_VALUES | st.just(DELETE), label="value")
    parent = header[keys[0]] if len(keys) == 2 else header  # options, hyperparameters, extras: objects
    if value is DELETE:
        parent.pop(keys[-1], None)
    else:
        parent[keys[-1]] = value
    text = json.dumps(header)  # floats as NaN and Infinity, as Python's json writes and reads them
    if depth:
        text = text.replace('"@nested@"', "[" * depth + "]" * depth)
    path = directory / "mutated.safetensors"
    save_file(tensors, str(path), metadata=dict(metadata, header=text))
    _segment_or_refuse(capsys, path, demo)


def test_console_script_refuses_a_damaged_model_in_one_line(valid):
    """The installed command, in its own process: exit 2, one stderr line, no traceback."""
    directory, original, _, _, demo = valid
    damaged = bytearray(original)
    damaged[-5] ^= 0x40  # the last tensor's data, under the file's own checksum
    path = directory / "console.safetensors"
    path.write_bytes(bytes(damaged))
    result = run_cli("segment", path, demo, cwd=directory)
    assert result.returncode == 2, result.stderr
    assert result.stderr.count("\n") == 1 and "Traceback" not in result.stderr, result.stderr
    assert result.stderr == f"phasemodels segment: error: {path}: tensor data do not match the file's checksum (the file is damaged)\n"
    assert result.stdout == "" and path.read_bytes() == bytes(damaged)
