"""The user's pipeline end to end, for the contact and the paper preset side by side.

Prints a table (seconds; ratio = contact / paper) and then the same as JSON:

* ``fit 3 x 3k, K given``: ``phasemodels fit`` of three 3,000-sample demonstrations, ``--phases 3``;
* ``fit --phases auto 1 x 3k``: ``phasemodels fit --phases auto --max-phases 6`` of one;
* ``fit ~29k, K given``: ``phasemodels fit`` of seven whole demonstrations (about 29,000 samples), ``--phases 4``;
* ``segment 3.3k``: ``phasemodels segment MODEL FILE --out ...`` of a 3,300-sample file
  (the model of the first row), process start included;
* ``--help``: ``phasemodels --help``;
* ``EM iteration 10^6 steps, K = ...``: one EM iteration (E-step + M-step, the median of
  the first three after initialisation) on 50 x 20,000 steps sampled from
  :func:`phasemodels.synthetic.reference_model` (``benchmarks/em.py``'s timing).

The command-line figures are wall times of subprocesses, process start included. The
demonstrations are simulated corner demonstrations at 1 kHz (``robot.sim``), cut to
3,000 samples where a row says 3k (the first three of its four phases). ``--quick``
makes every row smaller (fewer demonstrations, K up to 3, 10^5 EM steps).

    python benchmarks/pipeline.py [--quick] [--rows fit auto long segment help em]

Pin it for timings (``taskset -c 1``) and report the machine's load beside it.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("THP_MEM_ALLOC_ENABLE", "1")  # as benchmarks/em.py

sys.path.insert(0, str(Path(__file__).resolve().parent))

PRESETS = ("contact", "paper")
ROWS = ("fit", "auto", "long", "segment", "help", "em")


def command_seconds(arguments: list[str]) -> float:
    """Wall time of ``phasemodels ARGUMENTS`` as a subprocess; raises with its output if it fails."""
    start = time.perf_counter()
    done = subprocess.run(["phasemodels", *arguments], capture_output=True, text=True)
    elapsed = time.perf_counter() - start
    if done.returncode != 0:
        raise RuntimeError(f"phasemodels {' '.join(arguments)} failed ({done.returncode}):\n{done.stdout}\n{done.stderr}")
    return elapsed


def write_demonstrations(directory: Path, quick: bool) -> dict[str, list[str]]:
    """Simulated corner demonstrations as CSV files: ``short`` (3,000 samples), ``long`` (whole), ``segment`` (3,300)."""
    from phasemodels.demonstration import Demonstration
    from phasemodels.io import save_demonstration
    from robot.sim import simulate_demonstrations

    demos = simulate_demonstrations("corner", 3 if quick else 7, seed=0, sample_period=0.001)

    def cut(demo, samples: int) -> Demonstration:
        rows = slice(0, min(samples, demo.num_samples))
        return Demonstration(time=demo.time[rows], state=demo.state[rows], wrench=demo.wrench[rows],
                             phase=None if demo.phase is None else demo.phase[rows], name=demo.name,
                             state_names=demo.state_names, wrench_names=demo.wrench_names,
                             orientation_reference=demo.orientation_reference)

    files: dict[str, list[str]] = {"short": [], "long": [], "segment": []}
    for index, demo in enumerate(demos):
        if index < 3:
            files["short"].append(str(save_demonstration(cut(demo, 3000), directory / f"short_{index}.csv")))
        files["long"].append(str(save_demonstration(demo, directory / f"long_{index}.csv")))
    files["segment"].append(str(save_demonstration(cut(demos[-1], 3300), directory / "segment.csv")))
    files["long_samples"] = [str(sum(demo.num_samples for demo in demos))]
    return files


def em_iteration_seconds(preset: str, phases: list[int], demos: int, steps: int) -> dict[str, float]:
    """Median seconds of the first three EM iterations at each K (benchmarks/em.py's ``time_iterations``)."""
    import torch

    import phasemodels as pm
    from em import median_timings, time_iterations
    from phasemodels.synthetic import reference_model, sample_demonstrations

    data_demos = sample_demonstrations(reference_model(3), demos, steps + 1, seed=0)
    result = {}
    for k in phases:
        model = pm.InputDrivenARHMM(k, preset=preset)
        data = model.prepare(data_demos)
        model.initialize(data, torch.Generator().manual_seed(0))
        time_iterations(model, data, iterations=1)  # untimed: loads the compiled kernels
        model.initialize(data, torch.Generator().manual_seed(0))
        timings = median_timings([time_iterations(model, data)])
        result[f"EM iteration {demos * steps:.0e} steps, K = {k}"] = sorted(t["total"] for t in timings)[1]
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a small run of every row")
    parser.add_argument("--rows", nargs="+", choices=ROWS, default=list(ROWS))
    args = parser.parse_args()
    quick = args.quick
    report: dict[str, dict[str, float]] = {preset: {} for preset in PRESETS}
    with tempfile.TemporaryDirectory() as folder:
        directory = Path(folder)
        files = write_demonstrations(directory, quick)
        short = files["short"]
        max_phases = "3" if quick else "6"
        for preset in PRESETS:
            row = report[preset]
            model = str(directory / f"{preset}.safetensors")
            # Untimed: compiles the kernels into numba's cache if they are not there yet.
            command_seconds(["fit", files["segment"][0], "--phases", "2", "--max-iter", "2", "--preset", preset,
                             "--no-primitives", "--out", str(directory / f"{preset}-warmup.safetensors")])
            if "fit" in args.rows or "segment" in args.rows:
                seconds = command_seconds(["fit", *short, "--phases", "3", "--preset", preset, "--out", model])
                if "fit" in args.rows:
                    row["fit 3 x 3k, K given"] = seconds
            if "auto" in args.rows:
                row[f"fit --phases auto 1 x 3k (K = 1..{max_phases})"] = command_seconds(
                    ["fit", short[0], "--phases", "auto", "--max-phases", max_phases, "--preset", preset,
                     "--out", str(directory / f"{preset}-auto.safetensors")])
            if "long" in args.rows:
                row[f"fit {files['long_samples'][0]} samples, K given"] = command_seconds(
                    ["fit", *files["long"], "--phases", "4", "--preset", preset,
                     "--out", str(directory / f"{preset}-long.safetensors")])
            if "segment" in args.rows:
                row["segment 3.3k"] = command_seconds(
                    ["segment", model, files["segment"][0], "--out", str(directory / f"{preset}-labels.csv")])
            if "help" in args.rows:
                row["--help"] = command_seconds(["--help"])
            if "em" in args.rows:
                demos, steps = (5, 20_000) if quick else (50, 20_000)
                row.update(em_iteration_seconds(preset, [3] if quick else [3, 6, 10], demos, steps))
    names = list(report[PRESETS[0]])
    width = max(map(len, names)) + 2
    print(f"{'':<{width}}{'contact':>10}{'paper':>10}{'ratio':>8}")
    for name in names:
        contact, paper = report["contact"][name], report["paper"][name]
        print(f"{name:<{width}}{contact:>10.2f}{paper:>10.2f}{contact / paper:>8.2f}")
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    print(json.dumps({"seconds": report, "load_average": load, "quick": quick}, indent=1))


if __name__ == "__main__":
    main()
