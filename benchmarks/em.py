"""EM speed and robustness on data sampled from a known input-driven AR-HMM.

Prints JSON: seconds per EM iteration (E-step + M-step, after initialisation, and
at K = 3 also at convergence) and
the final log-likelihood per step for 50 demonstrations x 20,000 steps (10^6
steps, m = 3, 3 force channels) at K = 3, 6 and 10, split into potentials,
smoother and M-step, and at K = 3 the same iteration in plain torch (the code
other devices and autograd run) as the baseline; the forward-backward
throughput (steps x K^2 per second) at T = 10^6; and, with --robustness, for
5 seeds of the 10^6-step K = 3 data, whether every phase is found and the frame
accuracy after the best label permutation.

    python benchmarks/em.py [--demos 50] [--steps 20000] [--phases 3 6 10] [--robustness]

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


def seconds_per_iteration(model, data, iterations=3, method="auto"):
    """Median seconds of one EM iteration, and of its parts, over ``iterations``."""
    parts = {"potentials": [], "smoother": [], "m_step": [], "total": []}
    for _ in range(iterations):
        start = time.perf_counter()
        potentials = model.potentials(data)
        smoothed = time.perf_counter()
        posterior = inference.forward_backward(potentials, method=method)
        updated = time.perf_counter()
        model.m_step(data, posterior)
        stop = time.perf_counter()
        for name, seconds in zip(parts, (smoothed - start, updated - smoothed, stop - updated, stop - start)):
            parts[name].append(seconds)
    return {name: round(float(np.median(values)), 4) for name, values in parts.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--demos", type=int, default=50)
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--phases", type=int, nargs="*", default=[3, 6, 10], help="K to time (none: skip the timing)")
    parser.add_argument("--robustness", action="store_true")
    args = parser.parse_args()
    report = {"threads": torch.get_num_threads(), "THP_MEM_ALLOC_ENABLE": os.environ["THP_MEM_ALLOC_ENABLE"],
              "demos": args.demos, "steps_per_demo": args.steps}
    start = time.perf_counter()
    demos = sample_demonstrations(reference_model(3), args.demos, args.steps + 1, seed=0)
    report["sampling_seconds"] = round(time.perf_counter() - start, 2)
    for k in args.phases:
        model = pm.InputDrivenARHMM(k)
        data = model.prepare(demos)
        model.initialize(data, torch.Generator().manual_seed(0))
        timing = seconds_per_iteration(model, data)
        entry = {"seconds_per_iteration": timing.pop("total"), "parts": timing}
        if k == 3:
            # The same iteration in plain torch (the code other devices and autograd run).
            state = {name: value.clone() for name, value in model.state_dict().items()}
            with torch_only():
                baseline = seconds_per_iteration(model, data, iterations=1, method="scan")
            model.load_state_dict(state)
            entry["torch_seconds_per_iteration"] = baseline["total"]
            entry["speedup_over_torch"] = round(baseline["total"] / entry["seconds_per_iteration"], 2)
            start = time.perf_counter()
            result = inference.fit_em(model, demos, restarts=1, seed=0, progress=False)
            entry.update(fit_seconds=round(time.perf_counter() - start, 2), iterations=result.num_iterations,
                         log_likelihood_per_step=result.log_likelihood / result.num_steps)
            # At convergence the warm-started Newton M-step needs a single pass.
            converged = seconds_per_iteration(model, data)
            entry["converged_seconds_per_iteration"] = converged.pop("total")
            entry["converged_parts"] = converged
        report[f"K={k}"] = entry
    long = pm.Demonstration(np.concatenate([d.time[:-1] + 200.0 * i for i, d in enumerate(demos)] + [[200.0 * len(demos)]]),
                            np.concatenate([d.state[:-1] for d in demos] + [demos[-1].state[-1:]]),
                            np.concatenate([d.wrench[:-1] for d in demos] + [demos[-1].wrench[-1:]]), name="long")
    model = pm.InputDrivenARHMM(3)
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
            model = pm.InputDrivenARHMM(3)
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
