"""Every writer of the command line keeps what the user had: one table of output cases.

Each case must end with exit status 2, one line on stderr and no traceback, and
leave every file of the workspace byte for byte as it was, with nothing new beside
it (no temporary). Most cases run ``phasemodels.cli.main`` in this process; a second
process is used where it is the point: two writers racing for one model path, and
directories this process may not write.
"""

from __future__ import annotations

import ctypes
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from helpers.processes import ROOT, child_environment
from phasemodels.cli import main
from phasemodels.io import save_demonstrations
from phasemodels.synthetic import reference_model, sample_demonstrations

# Linux capabilities that let root ignore permission bits (linux/capability.h), and
# prctl's request to drop one from the bounding set, which exec then applies.
CAP_DAC_OVERRIDE, CAP_DAC_READ_SEARCH, PR_CAPBSET_DROP = 1, 2, 24


@pytest.fixture(scope="module")
def workspace(tmp_path_factory) -> Path:
    """Two small demonstrations, a model fitted on them, a plot, labels and simulated and demo output."""
    directory = tmp_path_factory.mktemp("outputs")
    save_demonstrations(sample_demonstrations(reference_model(2), 2, 120, seed=0), directory)
    fit = ["fit", *_demos(directory), "--phases", "1", "--restarts", "1", "--max-iter", "5", "--preset", "paper", "--no-primitives"]
    assert main([*fit, "--out", str(directory / "model.safetensors")]) == 0
    os.link(directory / "demo_000.csv", directory / "alias.csv")  # the same file by another name
    for name, text in (("labels.csv", "keep me\n"), ("bic.png", "keep me too\n"),
                       ("sim/valley_000.csv", "a demonstration\n"), ("demo-out/summary.md", "# an earlier report\n")):
        (directory / name).parent.mkdir(exist_ok=True)
        (directory / name).write_text(text)
    return directory


def _demos(directory: Path) -> list[str]:
    return [str(directory / "demo_000.csv"), str(directory / "demo_001.csv")]


def _snapshot(directory: Path) -> dict[str, bytes]:
    return {str(path.relative_to(directory)): path.read_bytes() for path in sorted(directory.rglob("*")) if path.is_file()}


FIT = ["fit", "DEMOS", "--phases", "1", "--restarts", "1", "--max-iter", "5", "--preset", "paper", "--no-primitives"]
CASES = {
    # --force never replaces a file the same command reads
    "fit --out a demonstration": (FIT + ["--out", "demo_000.csv", "--force"], "is also an input"),
    "fit --out a link to a demonstration": (FIT + ["--out", "alias.csv", "--force"], "is also an input"),
    "segment --out its demonstration": (["segment", "model.safetensors", "demo_000.csv", "--out", "demo_000.csv", "--force"],
                                        "is also an input"),
    "segment --out its model": (["segment", "model.safetensors", "demo_000.csv", "--out", "model.safetensors", "--force"],
                                "is also an input"),
    "select --plot a demonstration": (["select", "DEMOS", "--plot", "demo_001.csv", "--force"], "is also an input"),
    "simulate --out a demonstration": (["simulate", "valley", "--demos", "1", "--out", "demo_000.csv", "--force"],
                                       "is not a directory"),
    "demo --out a demonstration": (["demo", "--out", "demo_000.csv", "--force"], "is not a directory"),
    "reproduce --out its model": (["reproduce", "model.safetensors", "--task", "valley", "--out", "model.safetensors",
                                   "--force"], "is also an input"),
    # no existing file is replaced without --force
    "fit --out an existing model": (FIT + ["--out", "model.safetensors"], "exists already"),
    "segment --out existing labels": (["segment", "model.safetensors", "demo_000.csv", "--out", "labels.csv"], "exists already"),
    "select --plot an existing plot": (["select", "DEMOS", "--plot", "bic.png"], "exists already"),
    "simulate into existing demonstrations": (["simulate", "valley", "--demos", "1", "--out", "sim"], "exists already"),
    "demo into an existing report": (["demo", "--out", "demo-out"], "exists already"),
    "reproduce --out existing labels": (["reproduce", "model.safetensors", "--task", "valley", "--out", "labels.csv"],
                                        "exists already"),
}


@pytest.mark.parametrize("case", CASES)
def test_output_is_refused_and_nothing_changes(workspace, case, capsys, monkeypatch):
    argv, words = CASES[case]
    monkeypatch.chdir(workspace)
    argv = [word for item in argv for word in (_demos(workspace) if item == "DEMOS" else [item])]
    before = _snapshot(workspace)
    status = main(argv)
    captured = capsys.readouterr()
    lines = captured.err.splitlines()
    assert status == 2, captured
    assert len(lines) == 1 and "Traceback" not in captured.err, captured.err
    assert words in lines[0], lines[0]
    assert _snapshot(workspace) == before


def _run(code: str, *arguments: str, cwd: Path, privileged: bool = True, **environment) -> subprocess.CompletedProcess:
    """``python -c code ARGUMENTS`` in a second process; without ``privileged`` root obeys permission bits."""
    env = child_environment(**environment)
    drop = None if privileged or os.geteuid() != 0 else _drop_dac_capabilities
    return subprocess.run([sys.executable, "-c", code, *arguments], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=300, preexec_fn=drop)


def _drop_dac_capabilities() -> None:
    """In the child before exec: root then obeys permission bits, as any other user does."""
    libc = ctypes.CDLL(None, use_errno=True)
    for capability in (CAP_DAC_OVERRIDE, CAP_DAC_READ_SEARCH):
        if libc.prctl(PR_CAPBSET_DROP, capability, 0, 0, 0) != 0:
            raise OSError(ctypes.get_errno(), "prctl(PR_CAPBSET_DROP) failed")


def unprivileged_or_skip(directory: Path) -> None:
    """Skip unless a second process can be made to obey ``directory``'s missing write permission."""
    if os.geteuid() == 0:
        try:
            probe = _run(f"open({str(directory / 'probe')!r}, 'w')", cwd=directory.parent, privileged=False)
        except (OSError, subprocess.SubprocessError) as error:
            pytest.skip(f"running as root and cannot drop CAP_DAC_OVERRIDE for a child process ({error})")
        if probe.returncode == 0:
            pytest.skip("running as root and the child process still writes into a directory of mode 0o555")


# Runs each command line in turn in the unprivileged process; prints [status, stderr] per case.
UNWRITABLE_SCRIPT = """
import contextlib, io, json, sys
from phasemodels.cli import main
results = []
for argv in json.loads(sys.argv[1]):
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        results.append([main(argv), err.getvalue()])
print(json.dumps(results))
"""


def test_outputs_into_an_unwritable_directory_are_refused_before_the_work(workspace, tmp_path):
    readable = tmp_path / "inputs"  # readable by anyone: 0o755 and 0o644
    readable.mkdir(mode=0o755)
    for name in ("demo_000.csv", "demo_001.csv", "model.safetensors"):
        (readable / name).write_bytes((workspace / name).read_bytes())
        (readable / name).chmod(0o644)
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o555)
    unprivileged_or_skip(locked)
    demos = _demos(readable)
    cases = [
        ["fit", *demos, "--phases", "1", "--out", str(locked / "model.safetensors")],
        ["segment", str(readable / "model.safetensors"), demos[0], "--out", str(locked / "labels.csv")],
        ["select", *demos, "--plot", str(locked / "bic.png")],
        ["simulate", "valley", "--demos", "1", "--out", str(locked)],
        ["simulate", "valley", "--demos", "1", "--out", str(locked / "new")],
        ["demo", "--out", str(locked / "report")],
    ]
    before = _snapshot(tmp_path)
    completed = _run(UNWRITABLE_SCRIPT, json.dumps(cases), cwd=tmp_path, privileged=False)
    assert completed.returncode == 0, completed.stderr
    for argv, (status, err) in zip(cases, json.loads(completed.stdout.splitlines()[-1])):
        lines = err.splitlines()
        assert status == 2 and len(lines) == 1 and "Traceback" not in err, (argv, err)
        assert "is not writable" in lines[0] and str(locked) in lines[0], (argv, lines[0])
    assert _snapshot(tmp_path) == before


# Two processes fit and save the same model path at the same moment.
CONCURRENT_FIT = ["fit", "DEMOS", "--phases", "1", "--restarts", "1", "--max-iter", "5", "--preset", "paper", "--no-primitives"]


def test_two_writers_of_one_model_path_one_succeeds(workspace, tmp_path):
    from phasemodels.modelfile import load_model

    out = tmp_path / "model.safetensors"
    argv = [word for item in CONCURRENT_FIT for word in (_demos(workspace) if item == "DEMOS" else [item])]
    env = child_environment()
    command = [sys.executable, "-m", "phasemodels.cli", *argv, "--out", str(out)]
    writers = [subprocess.Popen(command, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
               for _ in range(2)]
    results = [(writer.wait(timeout=300), *writer.communicate()) for writer in writers]
    assert sorted(status for status, _, _ in results) == [0, 2], results
    (_, _, err), = [result for result in results if result[0] == 2]
    assert len(err.splitlines()) == 1 and "exists already" in err and "Traceback" not in err, err
    assert sorted(path.name for path in tmp_path.iterdir()) == ["model.safetensors"]  # no temporary left
    model, header = load_model(out)  # one complete model
    assert model.n_phases == 1 and header.fit["restarts"] == 1


NUMBA_CACHE_SCRIPT = """
import warnings
warnings.simplefilter("error")  # no warning either: a writable directory was found
import numba, inference.kernels as kernels
assert kernels.exp_nonpositive(0.0) == 1.0  # compiled, and its cache written
print(numba.config.CACHE_DIR)
"""


def test_numba_cache_of_a_read_only_install_goes_to_a_writable_directory(tmp_path):
    """A read-only install, an unwritable home and NUMBA_CACHE_DIR unwritable: the kernels still load and cache."""
    import shutil

    site = tmp_path / "site"
    shutil.copytree(ROOT / "inference", site / "inference", ignore=shutil.ignore_patterns("__pycache__"))
    for path in [*site.rglob("*"), site]:
        path.chmod(0o555 if path.is_dir() else 0o444)
    home, temporary = tmp_path / "home", tmp_path / "tmp"
    home.mkdir(mode=0o555)
    temporary.mkdir(mode=0o755)
    unprivileged_or_skip(home)
    environment = {name: value for name, value in os.environ.items() if name != "XDG_CACHE_HOME"}
    environment.update(PYTHONPATH=str(site), HOME=str(home), NUMBA_CACHE_DIR=str(home / "numba"), TMPDIR=str(temporary))
    completed = subprocess.run([sys.executable, "-c", NUMBA_CACHE_SCRIPT], cwd=tmp_path, env=environment,
                               capture_output=True, text=True, timeout=300,
                               preexec_fn=_drop_dac_capabilities if os.geteuid() == 0 else None)
    assert completed.returncode == 0, completed.stderr
    cache = Path(completed.stdout.split()[-1])
    assert cache.parent == temporary and any(cache.rglob("*.nbi")), completed.stdout
    assert not list(site.rglob("__pycache__"))
