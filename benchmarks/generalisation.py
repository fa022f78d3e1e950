"""Segmentation of the second simulated family (robot.sim2) by the default (contact) preset and the paper's model.

No option of either model was chosen on this family. For every task and seed:
fit on two demonstrations, score four unseen ones of the same scene
(experiments.generalisation.evaluate_family), and, on the first --bic-seeds seeds,
the number of phases BIC picks from one and from two demonstrations. Prints one
JSON line per task and preset as they finish, then a table with the mean and, in
brackets, the worst seed (the minimum of a score, the maximum of a delay), and
the whole report as JSON.

    nice python benchmarks/generalisation.py [--seeds 30] [--tasks chamfer corner funnel] [--bic-seeds 5]
        [--restarts 5] [--rate 100 | --rate first] [--workers 1] [--results DIR]
"""

import argparse
import json
import time

import numpy as np

from experiments.generalisation import DEFAULT_RATE, bic_choice, evaluate_family, task_phases
from experiments.runner import run_jobs
from robot.sim2.family import TASKS, draw_scene

PRESETS = ("contact", "paper")
COLUMNS = (
    ("smoothed_accuracy", "smoothed acc."),
    ("filtered_accuracy", "filtered acc."),
    ("median_delay_ms", "median delay ms"),
    ("no_missed_transition", "no missed transition"),
    ("plates_one_phase", "plates one phase"),
)


def _rate(text: str) -> float | str:
    return text if text == "first" else float(text)


def _summary(runs: list[dict]) -> dict:
    keys = [key for key, _ in COLUMNS if key in runs[0]]
    return {key: {"mean": float(np.mean([r[key] for r in runs])), "min": float(np.min([r[key] for r in runs])),
                  "max": float(np.max([r[key] for r in runs])), "median": float(np.median([r[key] for r in runs])),
                  "seeds": [round(r[key], 4) for r in runs]} for key in keys}


def _cell(entry: dict, key: str) -> str:
    """Mean over seeds and, in brackets, the worst seed (the largest delay, the smallest score)."""
    if key not in entry:
        return "-"
    if key == "median_delay_ms":
        return f"{entry[key]['mean']:.0f} ({entry[key]['max']:.0f})"
    return f"{entry[key]['mean']:.3f} ({entry[key]['min']:.3f})"


def _bic_cell(entry: dict, count: int) -> str:
    bic = entry.get(f"bic_{count}_demos")
    if bic is None:
        return "-"
    return f"{bic['rate']:.2f} (K = {' '.join(map(str, bic['chosen']))})"


def _table(report: dict, bic: bool) -> str:
    header = ["task", "preset", *(title for _, title in COLUMNS)]
    header += ["BIC right, 1 demo", "BIC right, 2 demos"] if bic else []
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for name, entry in report.items():
        task, preset = name.split("/")
        row = [task, preset, *(_cell(entry, key) for key, _ in COLUMNS)]
        row += [_bic_cell(entry, count) for count in (1, 2)] if bic else []
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=30, help="seeds 0 .. N-1 (default 30)")
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    parser.add_argument("--bic-seeds", type=int, default=5,
                        help="BIC's choice of K on the first N seeds (default 5; 0: none). Each costs about ten fits")
    parser.add_argument("--restarts", type=int, default=5, help="EM restarts of each fit (BIC: one fewer per K)")
    parser.add_argument("--rate", type=_rate, default=DEFAULT_RATE, help="the model's rate in Hz, or 'first'")
    parser.add_argument("--workers", type=int, default=1, help="processes (default 1)")
    parser.add_argument("--results", default=None, help="directory that keeps each job's result, to resume")
    args = parser.parse_args()
    if args.seeds < 1 or args.bic_seeds < 0:
        parser.error("--seeds must be positive and --bic-seeds not negative")
    seeds = range(args.seeds)
    bic_seeds = range(min(args.bic_seeds, args.seeds))
    report = {}
    for task in args.tasks:
        for preset in PRESETS:
            start = time.perf_counter()
            common = dict(task=task, model_options={"preset": preset}, rate=args.rate)
            runs = run_jobs(evaluate_family, [dict(common, seed=seed, restarts=args.restarts) for seed in seeds],
                            args.results, workers=args.workers, progress=False)
            entry = _summary(runs)
            entry["scenes"] = [draw_scene(task, seed).summary() for seed in seeds]
            if bic_seeds:
                for count in (1, 2):
                    jobs = [dict(common, seed=seed, num_demos=count, restarts=max(args.restarts - 1, 1))
                            for seed in bic_seeds]
                    chosen = run_jobs(bic_choice, jobs, args.results, workers=args.workers, progress=False)
                    entry[f"bic_{count}_demos"] = {"true_k": task_phases(task), "chosen": chosen,
                                                   "rate": float(np.mean(np.array(chosen) == task_phases(task)))}
            entry["seconds"] = round(time.perf_counter() - start, 1)
            report[f"{task}/{preset}"] = entry
            print(json.dumps({f"{task}/{preset}": entry}), flush=True)
    print()
    rate = args.rate if args.rate == "first" else f"{args.rate:g} Hz"
    bic_note = f"; BIC on seeds 0..{len(bic_seeds) - 1}" if bic_seeds else ""
    print(f"seeds 0..{args.seeds - 1}{bic_note}; model rate {rate}; {args.restarts} EM restarts; "
          "mean over seeds (worst seed)")
    print(_table(report, bool(bic_seeds)))
    print(json.dumps(report))


if __name__ == "__main__":
    main()
