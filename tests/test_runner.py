"""experiments.runner: saved results are loaded on resume, the pool matches inline runs, Ray works."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from experiments.runner import job_hash, run_jobs


def noisy_square(x: int, log: str, stop_at: str = "") -> dict:
    """A seeded 'experiment' that records every call in ``log`` (one line per call).

    It fails at ``x == 3`` while the file ``stop_at`` exists: an interrupted sweep.
    """
    if stop_at and x == 3 and Path(stop_at).exists():
        raise RuntimeError("interrupted")
    with open(log, "a", encoding="utf-8") as handle:
        handle.write(f"{x}\n")
    return {"x": x, "square": x * x, "root": math.sqrt(x)}


def _calls(log: Path) -> list[int]:
    return [int(line) for line in log.read_text().split()] if log.exists() else []


def test_resume_after_interruption_recomputes_nothing_saved(tmp_path):
    log, stop = tmp_path / "calls.txt", tmp_path / "stop"
    stop.touch()
    jobs = [{"x": x, "log": str(log), "stop_at": str(stop)} for x in range(6)]
    with pytest.raises(RuntimeError, match="interrupted"):
        run_jobs(noisy_square, jobs, tmp_path / "results", workers=1)
    assert _calls(log) == [0, 1, 2]
    assert len(list((tmp_path / "results").glob("*.json"))) == 3
    stop.unlink()
    results = run_jobs(noisy_square, jobs, tmp_path / "results", workers=1)
    assert _calls(log) == [0, 1, 2, 3, 4, 5]  # 0..2 were loaded, not rerun
    assert [r["square"] for r in results] == [x * x for x in range(6)]
    again = run_jobs(noisy_square, jobs, tmp_path / "results", workers=2)
    assert again == results and _calls(log) == [0, 1, 2, 3, 4, 5]


def test_saved_file_holds_job_and_result(tmp_path):
    job = {"x": 2, "log": str(tmp_path / "calls.txt")}
    run_jobs(noisy_square, [job], tmp_path, workers=1)
    saved = json.loads((tmp_path / f"{job_hash(noisy_square, job)}.json").read_text())
    assert saved["job"] == job and saved["result"]["square"] == 4
    assert job_hash(noisy_square, dict(reversed(job.items()))) == job_hash(noisy_square, job)


def test_pool_results_equal_inline_results(tmp_path):
    jobs = [{"x": x, "log": str(tmp_path / "calls.txt")} for x in (5, 1, 4, 1)]  # a duplicate job
    inline = run_jobs(noisy_square, jobs, workers=1)
    pooled = run_jobs(noisy_square, jobs, workers=2)
    assert pooled == inline  # bitwise: the same function on the same arguments
    assert [r["x"] for r in pooled] == [5, 1, 4, 1]
    assert sorted(_calls(tmp_path / "calls.txt")) == [1, 1, 4, 4, 5, 5]  # the duplicate ran once per sweep


def test_bad_jobs_are_rejected_with_their_index():
    with pytest.raises(ValueError, match=r"jobs\[1\] is not JSON-able"):
        run_jobs(noisy_square, [{"x": 1, "log": "a"}, {"x": object(), "log": "b"}], workers=1)
    with pytest.raises(ValueError, match=r"jobs\[0\] must be a dict"):
        run_jobs(noisy_square, [3], workers=1)
    with pytest.raises(ValueError, match="workers"):
        run_jobs(noisy_square, [], workers=0)


def test_ray_runs_the_jobs(tmp_path):
    ray = pytest.importorskip("ray")
    # Ray workers unpickle the job function by module name: let them import this test module.
    ray.init(num_cpus=1, runtime_env={"env_vars": {"PYTHONPATH": str(Path(__file__).parent)}})
    try:
        jobs = [{"x": x, "log": str(tmp_path / "calls.txt")} for x in range(3)]
        results = run_jobs(noisy_square, jobs, tmp_path / "results", ray_address="local")
    finally:
        ray.shutdown()
    assert results == run_jobs(noisy_square, jobs, workers=1)
    assert len(list((tmp_path / "results").glob("*.json"))) == 3
