"""Simulated seconds per wall-clock second of the torch simulator (valley scene).

Prints JSON: for 1 and for 256 parallel runs, each pushed down the left plate and
along the bottom line by a constant wrench, stepped at 1 kHz in float64: simulated
seconds per wall second of one run (``per_run``) and summed over the batch
(``all_runs``).

    python benchmarks/sim.py [--seconds 2.0] [--device cpu]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from robot.sim import Simulator, ValleyScene


def simulated_seconds_per_second(batch: int, seconds: float, device: str) -> float:
    """Run ``batch`` valley tools for ``seconds`` simulated seconds; return simulated s per wall s."""
    scene = ValleyScene()
    generator = np.random.default_rng(0)
    starts = scene.default_start("left") + generator.uniform(-0.01, 0.01, (batch, 3))
    sim = Simulator(
        scene.plate_set(torch.float64, device),
        torch.tensor(starts, device=device),
        robot=scene.robot_parameters(),
    )
    command = torch.tensor([0.0, 6.0, -8.0, 0.0, 0.0, 0.0], dtype=torch.float64, device=device)
    steps = int(round(seconds / sim.physics_period))
    for _ in range(10):  # warm-up
        sim.step(command)
    synchronise = torch.cuda.synchronize if sim.state.position.is_cuda else (lambda: None)
    synchronise()
    begin = time.perf_counter()
    for _ in range(steps):
        sim.step(command)
    synchronise()
    elapsed = time.perf_counter() - begin
    return seconds / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=2.0, help="simulated seconds per measurement")
    parser.add_argument("--device", default="cpu", help="torch device (cpu, cuda, ...)")
    arguments = parser.parse_args()
    results = {
        "scene": "valley",
        "device": arguments.device,
        "physics_period_s": 0.001,
        "dtype": "float64",
        "threads": torch.get_num_threads(),
    }
    for batch in (1, 256):
        per_run = simulated_seconds_per_second(batch, arguments.seconds, arguments.device)
        results[f"batch_{batch}"] = {"per_run": per_run, "all_runs": per_run * batch}
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
