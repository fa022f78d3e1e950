"""FRI round-trip latency on loopback: fake KRC (own process) -> FRIBackend -> answer received.

Prints JSON: per rate, the round trip measured by the fake (measurement sent ->
its command received) and the client's own share (tick returned -> command sent),
median and 99th percentile in milliseconds, plus missed answers.

Run: ``python benchmarks/fri.py [--cycles-100hz N] [--cycles-1khz N]``.
"""

from __future__ import annotations

import argparse
import json
import logging
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from robot.fri import FRIBackend  # noqa: E402


def measure(cycle: float, cycles: int) -> dict:
    """Drive ``cycles`` cycles of a fake controller process at period ``cycle`` and summarise the timings."""
    with FRIBackend(port=0, host="127.0.0.1", timeout=10.0) as backend:
        fake = subprocess.Popen(
            [sys.executable, "-m", "robot.fri.fake", "--port", str(backend.address[1]), "--cycle", str(cycle),
             "--cycles", str(cycles)],
            stdout=subprocess.PIPE, text=True, cwd=Path(__file__).resolve().parents[1],
        )
        threading.Thread(target=lambda: (fake.wait(), backend.stop()), daemon=True).start()
        client_times = []
        wrench = np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
        while backend.tick():
            ticked = time.perf_counter()
            backend.read()
            backend.send(wrench)
            client_times.append(time.perf_counter() - ticked)
        output, _ = fake.communicate(timeout=30)
    summary = json.loads(output)
    client_ms = np.array(client_times) * 1e3
    return {
        "rate_hz": round(1.0 / cycle),
        "cycles": cycles,
        "round_trip_ms": summary["round_trip_ms"],
        "client_read_send_ms": {"median": float(np.median(client_ms)), "p99": float(np.percentile(client_ms, 99))},
        "missing_answers": summary["stats"]["missing_answers"],
        "late_answers": summary["stats"]["late"],
        "overruns": summary["stats"]["overruns"],
        "client_skipped": backend.stats.skipped,
        "client_hold_commands": backend.stats.hold_commands,
        "client_link_losses": backend.stats.link_losses,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles-100hz", type=int, default=500)
    parser.add_argument("--cycles-1khz", type=int, default=3000)
    args = parser.parse_args()
    logging.getLogger("robot.fri.client").setLevel(logging.ERROR)  # link losses are counted in the output instead
    results = [measure(0.01, args.cycles_100hz), measure(0.001, args.cycles_1khz)]
    print(json.dumps({"benchmark": "fri_loopback_round_trip", "results": results}, indent=2))


if __name__ == "__main__":
    main()
