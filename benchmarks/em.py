"""EM speed and robustness on data sampled from a known input-driven AR-HMM.

Prints JSON: seconds per EM iteration (E-step + M-step) for each of the first
three after initialisation (at K = 3 the medians over ``--repeats`` runs from the
same start), and at K = 3 also at convergence, and
the final log-likelihood per step for 50 demonstrations x 20,000 steps (10^6
steps, m = 3, 3 force channels) at K = 3, 6 and 10, split into potentials,
smoother and M-step, and at K = 3 the first iteration in plain torch (the code
other devices and autograd run) as the baseline; the forward-backward
throughput (steps x K^2 per second) at T = 10^6; and, with --robustness, for
5 seeds of the 10^6-step K = 3 data, whether every phase is found and the frame
accuracy after the best label permutation.

    python benchmarks/em.py [--demos 50] [--steps 20000] [--phases 3 6 10] [--repeats 5] [--robustness]

Torch is asked to back large tensors with transparent huge pages
(``THP_MEM_ALLOC_ENABLE=1``, unless set otherwise): at 10^6 steps every EM
iteration allocates several tensors of tens of MB, whose first-touch page faults
then cost about half as much. The JSON reports the setting.
"""

import argparse
import json
import os
import time

# Read by torch at its first allocation, so set before torch is imported.
os.environ.setdefault("THP_MEM_ALLOC_ENABLE", "1")

import numpy as np
import torch

import inference
import phasemodels as pm
from inference.dispatch import torch_only
from phasemodels.metrics import best_permutation_accuracy
from phasemodels.synthetic import reference_model, sample_demonstrations


def time_iterations(model, data, iterations=3, method="auto"):
    """Seconds of each of ``iterations`` EM iterations from the model's parameters, split into parts."""
    timings = []
    for _ in range(iterations):
        start = time.perf_counter()
        potentials = model.potentials(data)
        smoothed = time.perf_counter()
        posterior = inference.forward_backward(potentials, method=method)
        updated = time.perf_counter()
        model.m_step(data, posterior)
        stop = time.perf_counter()
        timings.append({"total": stop - start, "potentials": smoothed - start, "smoother": updated - smoothed,
                        "m_step": stop - updated})
    return timings


def median_timings(runs):
    """Per iteration, the median over ``runs`` (lists of :func:`time_iterations` results) of every part."""
    return [{name: round(float(np.median([run[i][name] for run in runs])), 4) for name in runs[0][i]}
            for i in range(len(runs[0]))]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--demos", type=int, default=50)
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--phases", type=int, nargs="*", default=[3, 6, 10], help="K to time (none: skip the timing)")
    parser.add_argument("--repeats", type=int, default=5, help="runs of the first iterations at K = 3 (medians are reported)")
    parser.add_argument("--robustness", action="store_true")
    args = parser.parse_args()
    report = {"threads": torch.get_num_threads(), "THP_MEM_ALLOC_ENABLE": os.environ["THP_MEM_ALLOC_ENABLE"],
              "demos": args.demos, "steps_per_demo": args.steps}
    start = time.perf_counter()
    demos = sample_demonstrations(reference_model(3), args.demos, args.steps + 1, seed=0)
    report["sampling_seconds"] = round(time.perf_counter() - start, 2)
    for k in args.phases:
        model = pm.InputDrivenARHMM(k, preset="paper")
        data = model.prepare(demos)

        def initialize():
            # As fit_em starts a restart (the same seed gives the same start every time).
            model.initialize(data, torch.Generator().manual_seed(0))

        if k == 3:
            initialize()
            with torch_only():  # the first iteration in plain torch (the code other devices and autograd run)
                baseline = time_iterations(model, data, iterations=1, method="scan")[0]["total"]
        initialize()
        time_iterations(model, data, iterations=1)  # untimed: loads the compiled kernels (once per process)
        runs = []
        for _ in range(args.repeats if k == 3 else 1):
            initialize()
            runs.append(time_iterations(model, data))
        first = median_timings(runs)
        entry = {"seconds_per_iteration": [iteration["total"] for iteration in first], "parts": first}
        if k == 3:
            entry["torch_seconds_first_iteration"] = round(baseline, 4)
            entry["speedup_over_torch_first_iteration"] = round(baseline / first[0]["total"], 2)
            start = time.perf_counter()
            result = inference.fit_em(model, demos, restarts=1, seed=0, progress=False)
            entry.update(fit_seconds=round(time.perf_counter() - start, 2), iterations=result.num_iterations,
                         log_likelihood_per_step=result.log_likelihood / result.num_steps)
            # At convergence the warm-started Newton M-step needs a single pass. The first
            # iteration here computes the log transitions again (the fit had its own batch).
            converged = time_iterations(model, data, iterations=args.repeats + 1)[1:]
            entry["converged_parts"] = median_timings([[iteration] for iteration in converged])[0]
            entry["converged_seconds_per_iteration"] = entry["converged_parts"].pop("total")
        report[f"K={k}"] = entry
    long = pm.Demonstration(np.concatenate([d.time[:-1] + 200.0 * i for i, d in enumerate(demos)] + [[200.0 * len(demos)]]),
                            np.concatenate([d.state[:-1] for d in demos] + [demos[-1].state[-1:]]),
                            np.concatenate([d.wrench[:-1] for d in demos] + [demos[-1].wrench[-1:]]), name="long")
    model = pm.InputDrivenARHMM(3, preset="paper")
    inference.fit_em(model, demos[:2], restarts=1, seed=0, progress=False)
    potentials = model.potentials(model.prepare(long))
    for method in ("kernel", "scan"):
        start = time.perf_counter()
        inference.forward_backward(potentials, method=method)
        elapsed = time.perf_counter() - start
        report[f"forward_backward_{method}"] = {"steps": int(potentials.mask.sum()), "seconds": round(elapsed, 3),
                                                "steps_K2_per_second": float(potentials.mask.sum() * 9 / elapsed)}
    if args.robustness:
        runs = []
        for seed in range(5):
            sampled = sample_demonstrations(reference_model(3), args.demos, args.steps + 1, seed=100 + seed)
            model = pm.InputDrivenARHMM(3, preset="paper")
            inference.fit_em(model, sampled, seed=seed, progress=False)
            paths = inference.viterbi(model, sampled)
            truth = np.concatenate([d.phase[:-1] for d in sampled])
            predicted = np.concatenate([paths[n, : d.num_samples - 1].numpy() for n, d in enumerate(sampled)])
            runs.append({"seed": seed, "phases_found": int(np.unique(predicted).size),
                         "accuracy": best_permutation_accuracy(truth, predicted, 3)})
        report["robustness"] = runs
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
