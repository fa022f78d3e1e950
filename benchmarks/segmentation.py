"""Segmentation of the simulated tasks by the paper's model and by the identifiable model.

Prints JSON: for each task and model, the mean and minimum over seeds of the
smoothed and filtered frame accuracy on unseen demonstrations, the median
detection delay, whether the valley's plates are one phase, and how often BIC
picks the true number of phases from one and from two demonstrations.

    python benchmarks/segmentation.py [--seeds 5] [--tasks valley corner hose] [--no-bic]
"""

import argparse
import json
import time

import numpy as np

from experiments.evaluation import bic_choice, evaluate_seeds, task_phases
from robot.sim.model_options import task_options


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--tasks", nargs="+", default=["valley", "corner", "hose"])
    parser.add_argument("--no-bic", action="store_true")
    args = parser.parse_args()
    report = {}
    for task in args.tasks:
        for name, options in (("paper", {"preset": "paper"}), ("identifiable", task_options(task))):
            start = time.perf_counter()
            runs = evaluate_seeds(task, range(args.seeds), options)
            entry = {key: {"mean": float(np.mean([r[key] for r in runs])), "min": float(np.min([r[key] for r in runs])),
                           "max": float(np.max([r[key] for r in runs]))} for key in runs[0]}
            if not args.no_bic:
                truth = task_phases(task)
                for count in (1, 2):
                    chosen = [bic_choice(task, seed, count, options) for seed in range(args.seeds)]
                    entry[f"bic_{count}_demos"] = {"true_k": truth, "chosen": chosen,
                                                   "rate": float(np.mean(np.array(chosen) == truth))}
            entry["seconds"] = round(time.perf_counter() - start, 1)
            report[f"{task}/{name}"] = entry
            print(json.dumps({f"{task}/{name}": entry}), flush=True)


if __name__ == "__main__":
    main()
