"""Model files that load but are not models, or are damaged or too large: every one is refused.

Each corruption goes through ``phasemodels segment MODEL DEMO --out LABELS``: exit
status 2, one line on stderr naming the file and the tensor or entry, no traceback,
no output file, and the model and demonstration files byte for byte as they were.
Tensor corruptions are written with a checksum that matches them (as a hostile or
hand-edited file would have), so it is the validation that refuses them; the damage
case keeps the file's own checksum.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import save_file

import inference
from phasemodels import cli
from phasemodels.io import save_demonstrations
from phasemodels.model import InputDrivenARHMM
from phasemodels.modelfile import (
    RELATIVE_VARIANCE_FLOOR,
    covariance_factor_floor,
    load_model,
    save_model,
    tensor_checksum,
)
from phasemodels.modelheader import MAX_HEADER_BYTES
from phasemodels.synthetic import reference_model, sample_demonstrations

# Every kind of tensor a model has: dynamics of order 2 (lags, prior precision and scale), a
# Student-t wrench term, sticking sub-states (rest and bound factors, log-probabilities) and
# the ordered transition mask.
OPTIONS = dict(wrench_observation=True, wrench_dof=4.0, ordered=True, sticking=True, dynamics_order=2)


@pytest.fixture(scope="module")
def original(tmp_path_factory):
    """A model with every kind of tensor fitted to one short demonstration (saved), and that demonstration's file."""
    directory = tmp_path_factory.mktemp("validation")
    demos = sample_demonstrations(reference_model(2), 1, 80, seed=0)
    model = InputDrivenARHMM(2, **OPTIONS, preset="paper")
    with pytest.warns(inference.ConvergenceWarning):  # five iterations are enough for a model to corrupt
        inference.fit_em(model, demos, restarts=1, seed=0, max_iter=5)
    path = save_model(model, directory / "model.safetensors")
    (demo,) = save_demonstrations(demos, directory)
    with safe_open(str(path), framework="pt") as handle:
        tensors, metadata = {name: handle.get_tensor(name) for name in handle.keys()}, dict(handle.metadata())
    return path, demo, tensors, metadata


def _segment(capsys, model, demo, out):
    """``phasemodels segment MODEL DEMO --out OUT`` in this process: exit status, stdout, stderr."""
    capsys.readouterr()
    status = cli.main(["segment", str(model), str(demo), "--out", str(out)])
    captured = capsys.readouterr()
    return status, captured.out, captured.err


# -- the corruptions ------------------------------------------------------------------------
# Each changes the tensors (in place) or the header (a dict), or returns the header's new
# text (a str) or the file's new bytes.


def _scaled(name, factor):
    def corrupt(tensors, header, data):
        tensors[name] *= factor

    return corrupt


def _set(name, index, value):
    def corrupt(tensors, header, data):
        tensors[name][index] = value

    return corrupt


def _filled(name, value):
    def corrupt(tensors, header, data):
        tensors[name] = torch.full_like(tensors[name], value)

    return corrupt


def _entry(path, value):
    def corrupt(tensors, header, data):
        *parents, key = path
        for parent in parents:
            header = header[parent]
        header[key] = value

    return corrupt


def _flip_data_bit(tensors, header, data):
    """One high exponent bit of the tensor data (how 0.0375 became 6.7e306), under the file's own checksum."""
    start = 8 + int.from_bytes(data[:8], "little")
    damaged = bytearray(data)
    damaged[start + 8 * 3 + 6] ^= 0x40  # the 4th float64 of the first tensor's data, a high exponent bit
    return bytes(damaged)


def _header_length(length):
    def corrupt(tensors, header, data):
        return length.to_bytes(8, "little") + data[8:]

    return corrupt


def _deep_json(tensors, header, data):
    """A JSON header nested 100,000 deep (a RecursionError traceback once)."""
    header["extras"] = {"deep": "@"}
    return json.dumps(header).replace('"@"', "[" * 100_000 + "]" * 100_000)


def _not_json(tensors, header, data):
    return "{not json"


CASES = {
    # covariance factors
    "negative diagonal": (_set("emissions.0.scale_tril", (0, 1, 1), -1e-4), "'emissions.0.scale_tril' has diagonal entry [0, 1, 1] = -0.0001"),
    "zero diagonal": (_set("emissions.0.scale_tril", (1, 2, 2), 0.0), "'emissions.0.scale_tril' has diagonal entry [1, 2, 2] = 0"),
    "all-zero factor": (_filled("emissions.1.scale_tril", 0.0), "'emissions.1.scale_tril' has diagonal entry [0, 0, 0] = 0"),
    "garbage above the diagonal": (_set("sticking_state.bound_tril", (0, 2), 0.5), "'sticking_state.bound_tril' is not lower triangular: its entry [0, 2]"),
    "factors of 1e-300": (_scaled("emissions.0.scale_tril", 1e-300), "'emissions.0.scale_tril' has diagonal entry [0, 0, 0]"),
    # above the absolute floor (1e-77), 10^40 below the model's scale: under its relative floor
    "factor far below the model's scale": (_scaled("sticking_state.scale_tril", 1e-40), "'sticking_state.scale_tril' has diagonal entry"),
    # priors
    "negative dynamics prior precision": (_set("emissions.0.prior_precision", 0, -1.0), "'emissions.0.prior_precision' holds entry [0] = -1"),
    "negative transition prior precision": (_set("transitions.prior_precision", 3, -2.0), "'transitions.prior_precision' holds entry [3] = -2"),
    "negative covariance floor": (_scaled("emissions.0.prior_scale", -1.0), "'emissions.0.prior_scale' has eigenvalue"),
    "asymmetric covariance floor": (_set("emissions.1.prior_scale", (0, 1), 1e-3), "'emissions.1.prior_scale' is not symmetric"),
    # masks and log-probabilities
    "mask with nothing allowed": (_filled("transitions.allowed", False), "'transitions.allowed' allows phase 0 no successor"),
    "backward move in an ordered model": (_set("transitions.allowed", (1, 0), True), "'transitions.allowed' is not the mask the header's options imply"),
    "log-probabilities summing to 2": (_filled("sticking_state.log_entry", 0.0), "'sticking_state.log_entry' holds log-probabilities whose probabilities sum to 2"),
    "log-probabilities summing to less than 1": (_set("sticking_state.log_moving_next", 1, -30.0), "'sticking_state.log_moving_next' holds log-probabilities"),
    # values
    "NaN": (_set("transitions.transition_weights", (0, 1, 2), math.nan), "'transitions.transition_weights' holds non-finite values"),
    "infinity": (_set("goal", 1, math.inf), "'goal' holds non-finite values"),
    "a flipped exponent's size": (_set("emissions.0.input_matrix", (0, 1, 3), 6.7e306), "'emissions.0.input_matrix' holds entry [0, 1, 3] = 6.7e+306, beyond"),
    "damaged tensor data": (_flip_data_bit, "tensor data do not match the file's checksum (the file is damaged)"),
    # hyperparameters and options
    "l2 = -1": (_entry(("hyperparameters", "l2"), -1), "hyperparameter 'l2' is -1; it must be a finite non-negative number"),
    "ridge = 0": (_entry(("hyperparameters", "ridge"), 0.0), "hyperparameter 'ridge' is 0.0; it must be a finite positive number"),
    "negative covariance_floor": (_entry(("hyperparameters", "covariance_floor"), -1e-6), "hyperparameter 'covariance_floor' is -1e-06"),
    "unknown hyperparameter": (_entry(("hyperparameters", "momentum"), 0.9), "hyperparameters ['momentum'] are not known"),
    "min_duration 10^9": (_entry(("options", "min_duration"), 10**9), "option 'min_duration' is 1000000000; it must be an integer from 1 to"),
    "min_duration 0": (_entry(("options", "min_duration"), 0), "option 'min_duration' is 0"),
    "dynamics_order 10^6": (_entry(("options", "dynamics_order"), 10**6), "option 'dynamics_order' is 1000000"),
    "dynamics_order the tensors do not have": (_entry(("options", "dynamics_order"), 3), "'emissions.0.lag_matrix' has shape [2, 3, 3], the header implies [2, 3, 6]"),
    "wrench_dof 0": (_entry(("options", "wrench_dof"), 0), "option 'wrench_dof' is 0; it must be a finite positive number or null"),
    "negative wrench_min_std": (_entry(("options", "wrench_min_std"), -0.2), "option 'wrench_min_std' is -0.2"),
    "unknown mirror axis": (_entry(("options", "mirror"), "w"), "option 'mirror' is 'w'"),
    "n_phases 10^9": (_entry(("n_phases",), 10**9), "n_phases is 1000000000; it must be from 1 to"),
    "n_phases 0": (_entry(("n_phases",), 0), "n_phases is 0"),
    "n_phases the tensors do not have": (_entry(("n_phases",), 3), "'emissions.0.transition_matrix' has shape [2, 3, 3], the header implies [3, 3, 3]"),
    # K^2 D + K m (p m + w + 1) = 1000^2 * 4 + 1000 * 3 * (2 * 3 + 3 + 1) for the file's order-2 model
    "n_phases larger than the file": (_entry(("n_phases",), 1000), "the header describes a model of at least 4030000 values (1000 phases"),
    "repeated state names": (_entry(("state_names",), ["x", "x", "z"]), "'state_names' is ['x', 'x', 'z']"),
    # sizes and structure of the file
    "header length of 2^60": (_header_length(2**60), f"more than the {MAX_HEADER_BYTES} a model file's may have"),
    "header length past the end": (_header_length(MAX_HEADER_BYTES), "but the file has"),
    "JSON header nested 100,000 deep": (_deep_json, "the header is nested deeper than the 32 levels"),
    "header not JSON": (_not_json, "the header is not valid JSON"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_segment_refuses_corrupted_model_files(case, original, tmp_path, capsys):
    path, demo, tensors, metadata = original
    corrupt, message = CASES[case]
    tensors = {name: value.clone() for name, value in tensors.items()}
    header = json.loads(metadata["header"])
    result = corrupt(tensors, header, path.read_bytes())
    bad = tmp_path / "bad.safetensors"
    if isinstance(result, bytes):
        bad.write_bytes(result)
    else:
        text = result if isinstance(result, str) else json.dumps(header)
        # A checksum that matches the changed tensors: validation, not the checksum, must refuse them.
        save_file(tensors, str(bad), metadata=dict(metadata, header=text, checksum=tensor_checksum(tensors)))
    model_bytes, demo_bytes = bad.read_bytes(), demo.read_bytes()
    out = tmp_path / "labels.csv"
    status, stdout, stderr = _segment(capsys, bad, demo, out)
    assert status == 2, stderr
    assert stderr.count("\n") == 1 and "Traceback" not in stderr, stderr
    assert stderr.startswith(f"phasemodels segment: error: {bad}: ") and message in stderr, stderr
    assert stdout == "" and not out.exists()
    assert bad.read_bytes() == model_bytes and demo.read_bytes() == demo_bytes


def test_the_uncorrupted_model_segments(original, tmp_path, capsys):
    """The control of the table: the same command on the file as saved succeeds, with probabilities."""
    path, demo, _, _ = original
    out = tmp_path / "labels.csv"
    status, _, stderr = _segment(capsys, path, demo, out)
    assert status == 0, stderr
    probabilities = pd.read_csv(out).filter(like="p_").to_numpy()
    assert np.isfinite(probabilities).all()
    # Posteriors sum to 1 up to the rounding of the CSV's shortest repr and of the forward-backward sums.
    np.testing.assert_allclose(probabilities.sum(1), 1.0, atol=1e-9)


def test_fitted_factors_lie_far_above_their_floor(original):
    """The relative floor's argument: a fitted factor's variances are at least Psi / W, W <= 2^40 steps.

    The floor itself is Psi / 2^64, so this leaves the 2^24 margin the floor's comment claims.
    """
    _, _, tensors, _ = original
    for name in ("emissions.0.scale_tril", "emissions.1.scale_tril", "sticking_state.scale_tril", "sticking_state.bound_tril"):
        prior_scale = tensors[name.rsplit(".", 1)[0] + ".prior_scale"]
        smallest = float(torch.linalg.eigvalsh(prior_scale).min())
        assert smallest > 0, name  # a fit sets every covariance floor
        variances = torch.diagonal(tensors[name], dim1=-2, dim2=-1).square()
        assert float(variances.min()) >= smallest * 2.0**-40, name
        assert covariance_factor_floor(tensors[name].dtype, prior_scale) == pytest.approx(
            math.sqrt(smallest * RELATIVE_VARIANCE_FLOOR), rel=1e-12
        )


def test_unfitted_and_hand_built_models_load(tmp_path):
    """Without a fit the covariance floors are zero: the absolute floor alone applies (and passes real scales)."""
    for n, model in enumerate([reference_model(2), InputDrivenARHMM(3, **OPTIONS, preset="paper").build(("x", "y", "z"), ("fx", "fy", "fz"))]):
        loaded, _ = load_model(save_model(model, tmp_path / f"{n}.safetensors"))
        for name, value in model.state_dict().items():
            assert torch.equal(loaded.state_dict()[name], value), name
    assert covariance_factor_floor(torch.float64) == torch.finfo(torch.float64).tiny ** 0.25
