"""The rotation chart of a model's training files travels in its model file, so segmenting a training file reproduces the fit."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from safetensors import safe_open
from safetensors.torch import save_file
from scipy.spatial.transform import Rotation

import inference
from phasemodels.cli import main
from phasemodels.io import load_demonstration, load_demonstrations
from phasemodels.modelfile import ModelFileError, load_model
from robot.sim import write_demonstrations

QUATERNION = ["qx", "qy", "qz", "qw"]


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    """Two hose demonstrations as files, the second turned by 20 degrees about z, and a model fitted on both."""
    directory = tmp_path_factory.mktemp("orientation")
    paths = write_demonstrations("hose", 2, 0, directory / "demos")
    table = pd.read_csv(paths[1])
    turned = Rotation.from_euler("z", 20, degrees=True) * Rotation.from_quat(table[QUATERNION].to_numpy())
    table[QUATERNION] = turned.as_quat()
    table.to_csv(paths[1], index=False)
    model_path = directory / "model.safetensors"
    argv = ["fit", *map(str, paths), "--phases", "2", "--restarts", "1", "--max-iter", "30", "--no-primitives",
            "--out", str(model_path)]
    assert main(argv) == 0
    return directory, [str(path) for path in paths], model_path


@pytest.mark.filterwarnings("ignore::inference.ConvergenceWarning")
def test_segmenting_a_training_file_reproduces_the_fits_own_posteriors(fitted, monkeypatch):
    from phasemodels import cli

    directory, paths, model_path = fitted
    segmented = []  # the demonstration segment hands to the segmentation, as it measured it
    original = cli.segmentation_table
    monkeypatch.setattr(cli, "segmentation_table", lambda model, demo: segmented.append(demo) or original(model, demo))
    model, header = load_model(model_path)
    together = load_demonstrations(paths)  # as fit read them: one chart, the first file's first orientation
    np.testing.assert_array_equal(header.orientation_reference, together[0].orientation_reference)
    # The second file measured from its own start is another chart: the test can tell them apart.
    assert np.abs(load_demonstration(paths[1]).state[:, 3:] - together[1].state[:, 3:]).max() > 0.3
    labels = directory / "labels.csv"
    assert main(["segment", str(model_path), paths[1], "--out", str(labels)]) == 0
    # The state segment used is the fit's (the posteriors below are too confident to tell on their own).
    np.testing.assert_array_equal(segmented[0].state, together[1].state)
    table = pd.read_csv(labels)
    gamma = inference.posterior(model, together[1]).gamma.numpy()
    expected = np.concatenate([gamma, gamma[-1:]])
    # CSV holds repr-exact floats of the same computation.
    np.testing.assert_allclose(table[["p_0", "p_1"]].to_numpy(), expected, rtol=0, atol=1e-9)
    path = inference.viterbi(model, together[1]).numpy()
    np.testing.assert_array_equal(table["phase"].to_numpy(), np.append(path, path[-1]))


@pytest.mark.parametrize("reference", [[0.0, 0.0, 0.0, 2.0], [0.0, 0.0, 1.0], "up"])
def test_a_model_file_with_a_bad_orientation_reference_is_refused(fitted, tmp_path, reference):
    _, _, model_path = fitted
    with safe_open(str(model_path), framework="pt") as handle:
        metadata, tensors = handle.metadata(), {name: handle.get_tensor(name) for name in handle.keys()}
    header = json.loads(metadata["header"])
    header["orientation_reference"] = reference
    bad = tmp_path / "bad.safetensors"
    save_file(tensors, str(bad), metadata=dict(metadata, header=json.dumps(header)))
    with pytest.raises(ModelFileError, match="orientation_reference .* must be null or a unit quaternion"):
        load_model(bad)
