"""Wall time of one control tick of the sequencer, without the physics (target: median < 100 us, p99 < 1 ms).

A tick is what :meth:`robot.Sequencer.control` does with one reading: the phase
filter's update,
the phase decision, the safety check and the impedance primitive's command. The
readings replay a simulated valley demonstration, so the filter sees realistic data.
Torch runs single-threaded, as in :meth:`robot.Sequencer.run`.

Prints JSON: per preset (the contact model, 3 K HMM states with its sticking
sub-states, and the paper's; both mirrored about the valley's x) and K (4 and 10),
the median and 99th percentile in microseconds of the whole tick (with the numpy
:class:`robot.fast_filter.FastPhaseFilter`, the sequencer's default, and with the
torch filter) and of each filter's update alone, and the load average beside them.
Pin it to a quiet core for the figures (``taskset -c 1``).

    python benchmarks/filter.py [--ticks 2000] [--phases 4 10]
"""

from __future__ import annotations

import argparse
import json
import os
import time
import warnings

import numpy as np
import torch

import inference
import phasemodels as pm
import robot
from robot.backend import RobotReading
from robot.fast_filter import FastPhaseFilter
from robot.sim import simulate_demonstrations

PRESETS = ("contact", "paper")


def readings(demo, ticks: int) -> list[RobotReading]:
    """``ticks`` readings replaying ``demo`` forwards and backwards."""
    rows = np.r_[np.arange(demo.num_samples), np.arange(demo.num_samples)[::-1]]
    rows = np.resize(rows, ticks)
    identity = np.array([0.0, 0.0, 0.0, 1.0])
    return [
        RobotReading(time=0.01 * (i + 1), position=demo.state[row], orientation=identity, wrench=np.r_[demo.wrench[row], np.zeros(3)])
        for i, row in enumerate(rows)
    ]


def _statistics(seconds: list[float]) -> dict[str, float]:
    micro = np.array(seconds[10:]) * 1e6  # the first ticks warm caches up
    return {"median_us": float(np.median(micro)), "p99_us": float(np.percentile(micro, 99))}


def time_ticks(model, primitives, samples: list[RobotReading]) -> dict[str, dict[str, float]]:
    """Median and p99 (us) of the full tick (fast and torch filter) and of each filter alone."""
    limits = robot.SafetyLimits(max_force=1e9, max_peak_force=1e9, max_speed=1e9, max_time=1e9)
    results = {}
    for label, fast in (("tick", True), ("tick_with_torch_filter", False)):
        sequencer = robot.Sequencer(model, primitives, None, limits, fast_filter=fast)
        ticks = []
        for reading in samples:
            begin = time.perf_counter()
            sequencer.control(reading, 0.01)
            ticks.append(time.perf_counter() - begin)
        results[label] = _statistics(ticks)
    for label, phase_filter in (("fast_filter_update", FastPhaseFilter(model)), ("torch_filter_update", inference.PhaseFilter(model))):
        updates = []
        for reading in samples:
            begin = time.perf_counter()
            phase_filter.update(reading.position, reading.wrench[:3])
            updates.append(time.perf_counter() - begin)
        results[label] = _statistics(updates)
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=2000, help="ticks per measurement")
    parser.add_argument("--phases", type=int, nargs="+", default=[4, 10], help="numbers of phases K")
    arguments = parser.parse_args()
    demos = simulate_demonstrations("valley", 2, 0)
    results = {"ticks": arguments.ticks, "load_average": os.getloadavg()}
    for preset in PRESETS:
        for num_phases in arguments.phases:
            model = pm.InputDrivenARHMM(num_phases, preset=preset, mirror="x")
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", inference.ConvergenceWarning)
                inference.fit_em(model, demos, restarts=1, seed=0, max_iter=20)
            primitives = robot.learn_primitives(model, demos)
            threads = torch.get_num_threads()
            torch.set_num_threads(1)
            try:
                entry = time_ticks(model, primitives, readings(demos[0], arguments.ticks))
            finally:
                torch.set_num_threads(threads)
            results[f"{preset} K={num_phases} ({model.num_hmm_states} states)"] = entry
    results["load_average_after"] = os.getloadavg()
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
