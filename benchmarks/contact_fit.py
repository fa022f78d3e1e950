"""Fit wall time of the contact model against the paper's model on simulated contact demonstrations.

Prints JSON: for the simulated corner task (4 phases) at 1 kHz, three demonstrations
(about 13,000 samples) and seven (about 29,000), the seconds of
``inference.fit_em(model, demos, restarts=3, seed=0)`` for the ``paper`` and
``contact`` presets (the median over ``--repeats`` fits), their ratio (contact over
paper, measured in the same run), the EM iterations of the best restart and the
fitted log-likelihood per sample. A two-iteration fit of each model on the smaller
data set runs first, untimed, so that the compiled kernels are loaded.

    python benchmarks/contact_fit.py [--repeats 3] [--restarts 3]

Pin it to one core (``taskset -c 1``) and note the load average beside the numbers.
"""

import argparse
import json
import os
import time
import warnings

import numpy as np

import inference
import phasemodels as pm
from robot.sim import simulate_demonstrations

PHASES = 4  # of the corner task


def fit_seconds(preset: str, demos, restarts: int, repeats: int) -> dict:
    """Median wall time of ``repeats`` fits of a fresh ``preset`` model, and what the last one found."""
    times, result = [], None
    for _ in range(repeats):
        model = pm.InputDrivenARHMM(PHASES, preset=preset)
        start = time.perf_counter()
        result = inference.fit_em(model, demos, restarts=restarts, seed=0, progress=False)
        times.append(time.perf_counter() - start)
    return {"seconds": round(float(np.median(times)), 3), "iterations": result.num_iterations,
            "log_likelihood_per_sample": result.log_likelihood / result.num_steps}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--restarts", type=int, default=3)
    args = parser.parse_args()
    report = {"load_average": os.getloadavg(), "restarts": args.restarts, "repeats": args.repeats}
    cases = {"corner_3_demos": simulate_demonstrations("corner", 3, seed=0, sample_period=0.001),
             "corner_7_demos": simulate_demonstrations("corner", 7, seed=0, sample_period=0.001)}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", inference.ConvergenceWarning)
        for preset in ("paper", "contact"):  # untimed: loads the compiled kernels
            inference.fit_em(pm.InputDrivenARHMM(PHASES, preset=preset), cases["corner_3_demos"], restarts=1,
                             max_iter=2, progress=False)
    for name, demos in cases.items():
        entry = {"samples": int(sum(d.num_samples for d in demos))}
        for preset in ("paper", "contact"):
            entry[preset] = fit_seconds(preset, demos, args.restarts, args.repeats)
        entry["contact_over_paper"] = round(entry["contact"]["seconds"] / entry["paper"]["seconds"], 3)
        report[name] = entry
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
