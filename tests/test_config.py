"""The model configuration: presets, rules, and one round trip per field through the command line and the model file."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest
from safetensors import safe_open
from safetensors.torch import save_file

import inference
from helpers.processes import ROOT, child_environment
from phasemodels.cli import main
from phasemodels.config import OPTIONS, PRESETS, ModelConfig, resolve_config
from phasemodels.io import save_demonstrations
from phasemodels.model import InputDrivenARHMM
from phasemodels.modelfile import load_model, save_model
from phasemodels.synthetic import reference_model, sample_demonstrations

def _changed_value(name: str, base: ModelConfig):
    """A value of option ``name`` other than ``base``'s, valid once the flag it needs is on."""
    option, value = OPTIONS[name], getattr(base, name)
    if option.kind == "flag":
        return not value
    if option.kind == "choice":
        return next(choice for choice in option.choices if choice != value)
    if option.kind == "count":
        return value + 1
    return 3.0 if value is None else value * 2 + 0.5


def _changes(name: str, base: ModelConfig) -> dict:
    """``name`` changed from ``base``, with the flag it needs turned on."""
    changes = {name: _changed_value(name, base)}
    if OPTIONS[name].needs:
        changes[OPTIONS[name].needs] = True
    return changes


def _flags(changes: dict) -> list[str]:
    flags = []
    for name, value in changes.items():
        flag = "--" + name.replace("_", "-")
        if isinstance(value, bool):
            flags.append(flag if value else "--no-" + flag[2:])
        else:
            flags += [flag, "none" if value is None else str(value)]
    return flags


# One case per field changed from each preset (the options a preset already has on are
# changed, not turned on); every field of the configuration is covered twice.
CASES = [(preset, name) for preset in PRESETS for name in OPTIONS]


@pytest.fixture(scope="module")
def demo_files(tmp_path_factory):
    """Two 120-sample demonstrations of a 2-phase paper model, as CSV files."""
    directory = tmp_path_factory.mktemp("config")
    return [str(path) for path in save_demonstrations(sample_demonstrations(reference_model(2), 2, 120, seed=0), directory)]


@pytest.mark.filterwarnings("ignore::inference.ConvergenceWarning")  # three iterations: enough to write a file
@pytest.mark.parametrize(("preset", "name"), CASES, ids=[f"{preset}-{name}" for preset, name in CASES])
def test_every_field_goes_from_its_flag_through_the_file_to_the_loaded_model(demo_files, tmp_path, preset, name):
    base = PRESETS[preset]
    changes = _changes(name, base)
    expected = base.replace(**changes)
    assert getattr(expected, name) != getattr(base, name)
    out = tmp_path / "model.safetensors"
    argv = ["fit", *demo_files, "--phases", "2", "--restarts", "1", "--max-iter", "3", "--no-primitives",
            "--preset", preset, *_flags(changes), "--out", str(out)]
    assert main(argv) == 0
    loaded, header = load_model(out)
    assert loaded.config == expected == header.config
    assert getattr(loaded, name) == getattr(expected, name) if name != "transition_features" else loaded.features.name == expected.transition_features
    assert InputDrivenARHMM(2, preset=preset, **changes).config == expected  # the Python API says the same


def test_the_default_model_is_the_contact_preset_and_paper_is_one_flag_away():
    assert InputDrivenARHMM(3).config == PRESETS["contact"] == ModelConfig()
    paper = InputDrivenARHMM(3, preset="paper")
    assert not (paper.wrench_observation or paper.ordered or paper.sticking) and paper.dynamics_order == 1
    assert paper.ridge == 1e-2 and paper.config.preset_name() == "paper"
    assert repr(InputDrivenARHMM(3, mirror="x")).count("preset='contact', mirror='x'") == 1


def test_files_written_before_the_configuration_load_with_the_paper_values_they_left_out(demo_files, tmp_path):
    """Older files stored only the options that differed from the paper's model (then the default)."""
    from phasemodels.io import load_demonstrations

    model = InputDrivenARHMM(2, preset="paper", wrench_observation=True, ordered=True)
    inference.fit_em(model, load_demonstrations(demo_files), restarts=1, seed=0, max_iter=5)
    path = save_model(model, tmp_path / "new.safetensors")
    with safe_open(str(path), framework="pt") as handle:
        metadata, tensors = handle.metadata(), {name: handle.get_tensor(name) for name in handle.keys()}
    header = json.loads(metadata["header"])
    header["options"] = {"wrench_observation": True, "mirror": None, "ordered": True}  # what such a file held
    old = tmp_path / "old.safetensors"
    save_file(tensors, str(old), metadata=dict(metadata, header=json.dumps(header)))
    loaded, _ = load_model(old)
    assert loaded.config == model.config


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"wrench_observation": False, "wrench_dof": 4.0}, "wrench_dof=4.0 needs wrench_observation=True"),
        ({"ordered": False, "min_duration": 3}, "min_duration=3 needs ordered=True"),
        ({"dynamics_order": 0}, "dynamics_order must be an integer from 1 to 32, not 0"),
        ({"mirror": "w"}, "mirror must be one of 'x', 'y', 'z' or None, not 'w'"),
        ({"wrench_min_std": -0.1}, "wrench_min_std must be a finite non-negative number, not -0.1"),
        ({"sticking": 1}, "sticking must be True or False, not 1"),
    ],
)
def test_each_rule_is_checked_once_and_names_the_option(overrides, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        resolve_config("contact", **overrides)
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        InputDrivenARHMM(2, **overrides)


def test_turning_a_flag_off_resets_what_needs_it_and_unknown_options_are_refused():
    config = resolve_config("contact", wrench_observation=False, ordered=False)
    assert (config.wrench_min_std, config.wrench_dof, config.min_duration) == (0.0, None, 1)
    assert resolve_config("paper", ordered=True, min_duration=4).min_duration == 4
    with pytest.raises(TypeError, match="unknown model option 'sticky'"):
        InputDrivenARHMM(2, sticky=True)
    with pytest.raises(ValueError, match="unknown preset 'fast'"):
        resolve_config("fast")


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--preset", "paper", "--min-duration", "3"], "--min-duration=3 needs --ordered=True"),
        (["--no-wrench-observation", "--wrench-dof", "4"], "--wrench-dof=4.0 needs --wrench-observation=True"),
        (["--method", "svi"], "--method svi: sticking=True, dynamics_order=2, wrench_min_std=0.2 not supported"),
        (["--dynamics-order", "0"], "argument --dynamics-order: expected an integer from 1 to 32, got '0'"),
        (["--wrench-dof", "-1"], "argument --wrench-dof: expected a finite positive number, or none, got '-1'"),
        (["--jobs", "0"], "argument --jobs: expected a positive integer or -1, got '0'"),
    ],
)
def test_the_command_line_refuses_what_the_configuration_or_a_path_cannot_honour(demo_files, tmp_path, capsys, flags, message):
    out = tmp_path / "model.safetensors"
    try:
        status = main(["fit", *demo_files, "--phases", "2", *flags, "--out", str(out)])
    except SystemExit as exit:  # argparse's own errors
        status = exit.code
    error = capsys.readouterr().err
    assert status == 2 and message in error and "Traceback" not in error, error
    assert not out.exists()


def test_exact_inference_with_every_option_on_never_imports_pyro(tmp_path):
    """Fit, smooth, decode and filter the contact model mirrored, and the paper's with every option
    sticking excludes, in a fresh interpreter: Pyro must stay out of ``sys.modules``."""
    script = textwrap.dedent(
        """
        import sys
        import inference, phasemodels as pm
        from phasemodels.synthetic import reference_model, sample_demonstrations
        demos = sample_demonstrations(reference_model(2), 2, 120, seed=0)
        for options in ({"mirror": "x"}, {"preset": "paper", "wrench_observation": True, "wrench_dof": 4.0,
                        "wrench_min_std": 0.2, "ordered": True, "min_duration": 3, "mirror": "x", "dynamics_order": 2}):
            model = pm.InputDrivenARHMM(2, **options)
            inference.fit_em(model, demos, restarts=1, seed=0, max_iter=3)
            inference.posterior(model, demos[0]); inference.viterbi(model, demos[0])
            online = inference.PhaseFilter(model)
            for state, wrench in zip(demos[0].state[:5], demos[0].wrench[:5]):
                online.update(state, wrench)
        assert "pyro" not in sys.modules, sorted(name for name in sys.modules if name.startswith("pyro"))
        """
    )
    result = subprocess.run([sys.executable, "-c", script], env=child_environment(PYTHONWARNINGS="ignore"),
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr


def test_the_documentation_lists_every_option_with_both_presets_values():
    from phasemodels.config import _show

    text = (ROOT / "docs" / "model.md").read_text()
    rows = {line.split("|")[1].strip(" `"): [cell.strip() for cell in line.split("|")[3:5]]
            for line in text.splitlines() if line.startswith("| `")}
    assert set(rows) >= set(OPTIONS)
    for name in OPTIONS:
        assert rows[name] == [_show(getattr(PRESETS["contact"], name)), _show(getattr(PRESETS["paper"], name))], name
