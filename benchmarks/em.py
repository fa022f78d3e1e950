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
        [--presets paper contact] [--threads 1] [--timing-only] [--contact-demos 50]

For every preset of ``--presets`` and every K of ``--phases`` it also reports
``"<preset> K=<k>"``: the initialisation (``model.initialize`` as a restart of
``fit_em`` starts it: the k-means, the first M-step and the rest), and the first
``--iterations`` iterations after it, each split into the E-step (potentials and
smoother) and the M-step, in wall-clock seconds and (under ``"cpu"``) in the process's
CPU seconds, which on one thread are the work itself however busy the core is, with the
load average (``os.getloadavg``) before and after.
``--contact-demos`` takes fewer demonstrations for the contact preset (its sticking
sub-states make 3K states, whose pairwise posteriors at K = 10 and 10^6 steps need
7 GB each). ``--timing-only`` skips everything else (the torch baseline, the fit to
convergence, the forward-backward throughput). Pin it to one core
(``taskset -c 1 python benchmarks/em.py --threads 1``).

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


def time_iterations(model, data, iterations=3, method="auto", clock=time.perf_counter):
    """Seconds of each of ``iterations`` EM iterations from the model's parameters, split into parts."""
    timings = []
    for _ in range(iterations):
        start = clock()
        potentials = model.potentials(data)
        smoothed = clock()
        posterior = inference.forward_backward(potentials, method=method)
        updated = clock()
        model.m_step(data, posterior)
        stop = clock()
        timings.append({"total": stop - start, "potentials": smoothed - start, "smoother": updated - smoothed,
                        "m_step": stop - updated})
    return timings


def _clocks():
    """Wall-clock and process CPU seconds together: with ``--threads 1`` the CPU seconds are the
    work itself, whatever else shares the core (wall-clock counts the time the process waits)."""
    return np.array([time.perf_counter(), time.process_time()])


def time_initialization(model, data, seed=0):
    """Wall-clock and CPU seconds of ``model.initialize`` as a restart of ``fit_em`` with ``seed`` runs
    it, split into the k-means (plain or ordered), the first M-step and the rest (priors, features)."""
    spent = {"kmeans": np.zeros(2), "m_step": np.zeros(2)}

    def timed(function, part):
        def run(*args, **kwargs):
            start = _clocks()
            try:
                return function(*args, **kwargs)
            finally:
                spent[part] += _clocks() - start
        return run

    originals = inference.kmeans, inference.ordered_kmeans
    inference.kmeans, inference.ordered_kmeans = (timed(f, "kmeans") for f in originals)
    model.m_step = timed(type(model).m_step.__get__(model), "m_step")
    try:
        start = _clocks()
        model.initialize(data, torch.Generator().manual_seed(seed))
        total = _clocks() - start
    finally:
        inference.kmeans, inference.ordered_kmeans = originals
        del model.m_step
    parts = {"total": total, "kmeans": spent["kmeans"], "m_step": spent["m_step"], "other": total - spent["kmeans"] - spent["m_step"]}
    return {name: round(float(value[0]), 4) for name, value in parts.items()}, {name: round(float(value[1]), 4) for name, value in parts.items()}


def preset_timings(preset, k, demos, iterations):
    """Initialisation and per-iteration seconds of ``preset`` at K = ``k`` (E-step and M-step apart)."""
    load_before = os.getloadavg()
    model = pm.InputDrivenARHMM(k, preset=preset)
    data = model.prepare(demos)
    start = time.perf_counter()
    initialization, initialization_cpu = time_initialization(model, data)
    both = time_iterations(model, data, iterations, clock=_clocks)

    def parts(which):
        return [{"total": round(float(t["total"][which]), 4), "e_step": round(float(t["potentials"][which] + t["smoother"][which]), 4),
                 "m_step": round(float(t["m_step"][which]), 4), "potentials": round(float(t["potentials"][which]), 4),
                 "smoother": round(float(t["smoother"][which]), 4)} for t in both]

    steps, cpu = parts(0), parts(1)
    objective = float(inference.forward_backward(model.potentials(data)).log_likelihood.sum() + model.log_prior())
    per_iteration = float(np.median([s["total"] for s in steps]))
    cpu_per_iteration = float(np.median([s["total"] for s in cpu]))
    return {"steps": int(data.mask.sum()), "initialization": initialization,
            "initialization_over_iteration": round(initialization["total"] / per_iteration, 2),
            "iterations": steps, "seconds_per_iteration": round(per_iteration, 4),
            "cpu": {"initialization": initialization_cpu, "iterations": cpu, "seconds_per_iteration": round(cpu_per_iteration, 4),
                    "initialization_over_iteration": round(initialization_cpu["total"] / cpu_per_iteration, 2)},
            "objective_per_step_after": objective / int(data.mask.sum()),
            "seconds": round(time.perf_counter() - start, 2),
            "load_average_before": load_before, "load_average_after": os.getloadavg()}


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
    parser.add_argument("--presets", nargs="*", default=["paper", "contact"],
                        help="presets whose initialisation and iterations are timed at every K (none: skip)")
    parser.add_argument("--iterations", type=int, default=3, help="iterations timed after each initialisation")
    parser.add_argument("--contact-demos", type=int, default=None, help="demonstrations for the contact preset (default --demos)")
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    parser.add_argument("--timing-only", action="store_true", help="only the per-preset timings")
    args = parser.parse_args()
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    report = {"threads": torch.get_num_threads(), "THP_MEM_ALLOC_ENABLE": os.environ["THP_MEM_ALLOC_ENABLE"],
              "demos": args.demos, "steps_per_demo": args.steps, "load_average_start": os.getloadavg()}
    start = time.perf_counter()
    demos = sample_demonstrations(reference_model(3), args.demos, args.steps + 1, seed=0)
    report["sampling_seconds"] = round(time.perf_counter() - start, 2)
    for preset in args.presets:
        chosen = demos if preset != "contact" or args.contact_demos is None else demos[: args.contact_demos]
        # Untimed, on the same data: loads the compiled kernels (once per process and layout).
        warm = pm.InputDrivenARHMM(args.phases[0], preset=preset)
        warm_data = warm.prepare(chosen)
        warm.initialize(warm_data, torch.Generator().manual_seed(0))
        time_iterations(warm, warm_data, iterations=1)
        del warm, warm_data
        for k in args.phases:
            report[f"{preset} K={k}"] = preset_timings(preset, k, chosen, args.iterations)
            print(json.dumps({f"{preset} K={k}": report[f"{preset} K={k}"]}), flush=True)
    if args.timing_only:
        report["load_average_end"] = os.getloadavg()
        print(json.dumps(report, indent=1))
        return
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
    report["load_average_end"] = os.getloadavg()
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
