"""Model files: exact round trip, the checksum, permissions, and refusal of bad files without unpickling.

Files that load but are not models, damaged files and files that describe more
than they hold (a header contradicting the tensors, non-finite parameters, ...) are
refused through the command line in ``test_modelfile_validation.py``; the loader
under random input is in ``test_fuzz_modelfile.py``.
"""

from __future__ import annotations

import os
import pickle

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import save_file

import inference
from phasemodels.model import InputDrivenARHMM
from phasemodels.modelfile import FORMAT, ModelFileError, fit_summary, load_model, save_model, tensor_checksum
from phasemodels.synthetic import reference_model, sample_demonstrations


@pytest.fixture(scope="module")
def fitted():
    """A small 2-phase model fitted to 2 x 300 samples, with its data and fit."""
    demos = sample_demonstrations(reference_model(2), 2, 300, seed=0)
    model = InputDrivenARHMM(2, preset="paper")
    result = inference.fit_em(model, demos, restarts=1, seed=0)
    return model, demos, result


@pytest.fixture
def saved(fitted, tmp_path):
    model, demos, result = fitted
    path = save_model(model, tmp_path / "model.safetensors", fit_summary(result, restarts=1))
    return path, model, demos


def _file_parts(path):
    """The tensors and metadata of a safetensors file, to craft altered copies."""
    with safe_open(str(path), framework="pt") as handle:
        return {name: handle.get_tensor(name) for name in handle.keys()}, dict(handle.metadata())


def test_round_trip_gives_identical_tensors_and_posteriors(fitted, tmp_path):
    model, demos, result = fitted
    extras = {"primitives": [{"stiffness": [100.0, 200.0, 300.0], "speed": 0.02}]}
    path = save_model(
        model, tmp_path / "m.safetensors", fit_summary(result, 1), extras=extras, extra_tensors={"stiffness": torch.eye(3)}
    )
    loaded, header = load_model(path)
    original, restored = model.state_dict(), loaded.state_dict()
    assert original.keys() == restored.keys()
    for name in original:
        assert torch.equal(original[name], restored[name]), name  # bit-identical: safetensors stores raw bytes
    assert header.n_phases == 2 and header.transition_features == "force" and not header.custom_features
    assert header.state_names == ("x", "y", "z") and header.wrench_names == ("fx", "fy", "fz")
    assert header.feature_names == ("fx", "fy", "fz", "1")
    assert header.hyperparameters == {"l2": model.l2, "ridge": model.ridge, "covariance_floor": model.covariance_floor}
    assert header.fit["log_likelihood"] == result.log_likelihood and header.fit["restarts"] == 1
    assert header.extras == extras
    assert torch.equal(header.extra_tensors["stiffness"], torch.eye(3))
    before, after = inference.posterior(model, demos), inference.posterior(loaded, demos)
    # Identical parameters and the same deterministic computation: equal to the last bit.
    assert torch.equal(before.gamma, after.gamma)
    assert torch.equal(before.log_likelihood, after.log_likelihood)


def test_structural_options_round_trip(fitted, tmp_path):
    _, demos, _ = fitted
    options = {"wrench_observation": True, "ordered": True, "mirror": None}
    model = InputDrivenARHMM(2, "force+state", l2=2.0, **options, preset="paper")
    inference.fit_em(model, demos, restarts=1, seed=0, max_iter=20)
    loaded, header = load_model(save_model(model, tmp_path / "options.safetensors"))
    assert loaded.config == model.config == header.config and header.transition_features == "force+state"
    assert {name: header.options[name] for name in options} == options
    assert header.hyperparameters["l2"] == 2.0
    assert torch.equal(inference.posterior(model, demos).gamma, inference.posterior(loaded, demos).gamma)


def test_checksum_is_stored_and_files_without_one_still_load(saved):
    path, model, _ = saved
    tensors, metadata = _file_parts(path)
    assert metadata["checksum"] == tensor_checksum(tensors) == tensor_checksum(model.state_dict())
    del metadata["checksum"]  # a file written before the checksum existed
    save_file(tensors, str(path), metadata=metadata)
    loaded, _ = load_model(path)
    for name, value in model.state_dict().items():
        assert torch.equal(loaded.state_dict()[name], value), name


def test_checksum_covers_names_dtypes_shapes_and_bytes():
    base = {"a": torch.arange(6, dtype=torch.float64).reshape(2, 3), "b": torch.tensor([True, False])}
    variants = [
        {"c": base["a"], "b": base["b"]},  # a name
        {"a": base["a"].reshape(3, 2), "b": base["b"]},  # a shape, same bytes
        {"a": base["a"].view(torch.int64), "b": base["b"]},  # a dtype, same bytes
        {"a": base["a"].flip(0), "b": base["b"]},  # the bytes
        {"a": base["a"], "b": base["b"], "extras.c": torch.zeros(0)},  # one more (empty) tensor
    ]
    digests = {tensor_checksum(base), *(tensor_checksum(variant) for variant in variants)}
    assert len(digests) == 1 + len(variants)
    assert tensor_checksum(dict(reversed(base.items()))) == tensor_checksum(base)  # sorted by name
    assert tensor_checksum(base).startswith("sha256:") and len(tensor_checksum(base)) == len("sha256:") + 64


@pytest.mark.parametrize("umask", [0o022, 0o077, 0o002])
def test_model_files_get_the_users_umask(fitted, tmp_path, umask):
    model, _, _ = fitted
    previous = os.umask(umask)
    try:
        path = save_model(model, tmp_path / "model.safetensors")
    finally:
        os.umask(previous)
    assert os.stat(path).st_mode & 0o777 == 0o666 & ~umask


def test_custom_features_need_the_callable_at_load(fitted, tmp_path):
    _, demos, _ = fitted

    def vertical_force(state, wrench, goal):
        return wrench[..., 2:]

    model = InputDrivenARHMM(2, vertical_force, preset="paper")
    inference.fit_em(model, demos, restarts=1, seed=0)
    path = save_model(model, tmp_path / "custom.safetensors")
    with pytest.raises(ModelFileError, match="custom transition features 'vertical_force'"):
        load_model(path)
    loaded, header = load_model(path, transition_features=vertical_force)
    assert header.custom_features and header.feature_names == ("vertical_force[0]", "1")
    assert torch.equal(inference.posterior(model, demos).gamma, inference.posterior(loaded, demos).gamma)


def test_refuses_to_overwrite_without_flag(saved):
    path, model, _ = saved
    before = path.read_bytes()
    with pytest.raises(ModelFileError, match="exists already"):
        save_model(model, path)
    assert path.read_bytes() == before
    save_model(model, path, overwrite=True)
    assert [p.name for p in path.parent.iterdir()] == [path.name]  # no temporary file left


def test_refuses_unknown_version(saved):
    path, _, _ = saved
    tensors, metadata = _file_parts(path)
    metadata["format_version"] = "7"
    save_file(tensors, str(path), metadata=metadata)
    with pytest.raises(ModelFileError, match=r"model\.safetensors: has model format version '7'.*reads version 1"):
        load_model(path)


def test_refuses_other_formats(saved):
    path, _, _ = saved
    tensors, _ = _file_parts(path)
    save_file(tensors, str(path), metadata={"format": "someone-else"})
    with pytest.raises(ModelFileError, match="is not a phasemodels model file"):
        load_model(path)
    save_file(tensors, str(path))  # no metadata at all
    with pytest.raises(ModelFileError, match="no format entry"):
        load_model(path)


@pytest.mark.parametrize("keep", [0.5, 0.99, 8 / 10**9])
def test_refuses_truncated_file(saved, keep):
    path, _, _ = saved
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])
    with pytest.raises(ModelFileError, match="model.safetensors: is not a readable safetensors model file"):
        load_model(path)


def test_refuses_wrong_shape(saved):
    path, _, _ = saved
    tensors, metadata = _file_parts(path)
    tensors["emissions.0.input_matrix"] = torch.zeros(2, 3, 5, dtype=torch.float64)
    save_file(tensors, str(path), metadata=metadata)
    with pytest.raises(ModelFileError, match=r"'emissions.0.input_matrix' has shape \[2, 3, 5\], the header implies \[2, 3, 4\]"):
        load_model(path)


def test_refuses_missing_and_unexpected_tensors(saved):
    path, _, _ = saved
    tensors, metadata = _file_parts(path)
    weights = tensors.pop("transitions.transition_weights")
    save_file(tensors, str(path), metadata=metadata)
    with pytest.raises(ModelFileError, match="'transitions.transition_weights' is missing"):
        load_model(path)
    tensors["transitions.transition_weights"] = weights
    tensors["emissions.0.offset"] = torch.zeros(3, dtype=torch.float64)
    save_file(tensors, str(path), metadata=metadata)
    with pytest.raises(ModelFileError, match=r"unexpected tensors \['emissions.0.offset'\]"):
        load_model(path)


class _Bomb:
    """Unpickling this would run code; the test shows loading never gets that far."""

    def __reduce__(self):
        return (exec, ("raise SystemExit('unpickled!')",))


def test_never_unpickles(tmp_path):
    path = tmp_path / "model.safetensors"
    path.write_bytes(pickle.dumps({"emissions.0.transition_matrix": _Bomb(), "format": FORMAT}))
    with pytest.raises(ModelFileError, match="is not a readable safetensors model file"):
        load_model(path)
    # A torch.save file (a zip holding a pickle) is refused the same way.
    torch.save({"format": FORMAT}, path)
    with pytest.raises(ModelFileError, match="is not a readable safetensors model file"):
        load_model(path)


def test_missing_file_and_unbuilt_model(tmp_path):
    with pytest.raises(ModelFileError, match="does not exist"):
        load_model(tmp_path / "absent.safetensors")
    with pytest.raises(ModelFileError, match="no parameters yet"):
        save_model(InputDrivenARHMM(2, preset="paper"), tmp_path / "m.safetensors")
    assert not list(tmp_path.iterdir())
