"""Run a sweep of independent, seeded jobs in parallel, saving each result as it completes.

A job is a JSON-able dict of keyword arguments of a pure, seeded, module-level
function; its result (JSON-able) is written to ``results_dir/<hash>.json``, where
``<hash>`` is a stable hash of the function's name and the job. Rerunning the same
sweep loads the saved results instead of recomputing them, so a long sweep resumes
where an interruption left it. Jobs run inline, in a local process pool, or on a
Ray cluster (``ray`` is an optional dependency, imported only when asked for).

Generic: nothing here knows what the jobs compute.
"""

from __future__ import annotations

import concurrent.futures
import hashlib
import json
import multiprocessing
import os
import sys
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from tqdm.auto import tqdm

__all__ = ["job_hash", "run_jobs"]


def job_hash(function: Callable, job: Mapping[str, Any]) -> str:
    """Stable hex digest of ``function``'s qualified name and ``job`` (key order does not matter)."""
    text = json.dumps({"function": _function_name(function), "job": job}, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:32]


def run_jobs(
    function: Callable[..., Any],
    jobs: Sequence[Mapping[str, Any]],
    results_dir: str | os.PathLike | None = None,
    workers: int | None = None,
    ray_address: str | None = None,
    progress: bool | None = None,
) -> list:
    """Compute ``function(**job)`` for every job; results in the order of ``jobs``.

    Args:
        function: a pure, seeded, module-level function (it is pickled by name for
            the worker processes) returning a JSON-able value.
        jobs: JSON-able dicts of keyword arguments; equal jobs are computed once.
        results_dir: where each result is saved as ``<job_hash>.json`` when it
            completes; results already there are loaded, not recomputed. ``None``
            keeps nothing on disk.
        workers: local worker processes (default: the CPU count); ``1`` runs the
            jobs inline in this process. Workers run torch single-threaded.
        ray_address: run the jobs as Ray tasks (one CPU each) on this cluster
            (``"auto"``, ``"ray://host:10001"``, ``"local"``); a Ray instance already
            initialised in this process is used as it is.
        progress: show a progress bar; ``None`` shows one only on a terminal.

    Raises:
        ValueError: a job is not a JSON-able dict, or ``workers`` is not positive.
        TypeError: a result is not JSON-able (raised when that job completes).
        ImportError: ``ray_address`` is given but Ray is not installed.
    """
    jobs = [_checked_job(index, job) for index, job in enumerate(jobs)]
    if workers is not None and (int(workers) != workers or workers < 1):
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    directory = None if results_dir is None else Path(results_dir)
    if directory is not None:
        directory.mkdir(parents=True, exist_ok=True)
    keys = [job_hash(function, job) for job in jobs]
    results: dict[str, Any] = {}
    pending: dict[str, dict] = {}
    for key, job in zip(keys, jobs):
        saved = _load(directory, key, job) if directory is not None else None
        if saved is not None:
            results[key] = saved[0]
        else:
            pending.setdefault(key, job)
    show = sys.stderr.isatty() if progress is None else progress
    with tqdm(total=len(set(keys)), initial=len(results), disable=not show, desc=_function_name(function)) as bar:

        def finished(key: str, result: Any) -> None:
            results[key] = result
            if directory is not None:
                _save(directory, key, function, pending[key], result)
            bar.update(1)

        if pending:
            if ray_address is not None:
                _run_ray(function, pending, ray_address, finished)
            elif workers == 1:
                for key, job in pending.items():
                    finished(key, function(**job))
            else:
                _run_pool(function, pending, workers or os.cpu_count() or 1, finished)
    return [results[key] for key in keys]


def _function_name(function: Callable) -> str:
    return f"{function.__module__}.{function.__qualname__}"


def _checked_job(index: int, job: Any) -> dict:
    if not isinstance(job, Mapping):
        raise ValueError(f"jobs[{index}] must be a dict of keyword arguments, got {type(job).__name__}")
    try:
        # A round trip through JSON: what the saved file will hold, so a resumed run sees the same job.
        return json.loads(json.dumps(dict(job), sort_keys=True, allow_nan=False))
    except (TypeError, ValueError) as error:
        raise ValueError(f"jobs[{index}] is not JSON-able: {error}") from None


def _load(directory: Path, key: str, job: dict) -> tuple[Any] | None:
    """The saved result of ``job`` as a 1-tuple, or ``None`` if there is none (or it is unreadable)."""
    path = directory / f"{key}.json"
    try:
        saved = json.loads(path.read_text(encoding="utf-8"))
    except (FileNotFoundError, json.JSONDecodeError, UnicodeDecodeError):
        return None  # never finished, or cut off mid-write by an older writer: recompute
    if not isinstance(saved, dict) or saved.get("job") != job or "result" not in saved:
        raise ValueError(f"{path}: holds a different job than the one hashed to it; remove the file")
    return (saved["result"],)


def _save(directory: Path, key: str, function: Callable, job: dict, result: Any) -> None:
    try:
        # Not sort_keys: a loaded result keeps the key order the function gave it.
        text = json.dumps({"function": _function_name(function), "job": job, "result": result})
    except (TypeError, ValueError) as error:
        raise TypeError(f"{_function_name(function)}(**{job}) returned a result that is not JSON-able: {error}") from None
    path = directory / f"{key}.json"
    temporary = directory / f".{key}.{os.getpid()}.tmp"
    temporary.write_text(text, encoding="utf-8")
    os.replace(temporary, path)  # atomic: an interruption never leaves half a result


def _single_threaded_torch() -> None:
    """Worker initializer: one torch thread per process (the processes are the parallelism)."""
    try:
        import torch
    except ImportError:
        return
    torch.set_num_threads(1)


def _call(function: Callable, job: dict) -> Any:
    return function(**job)


def _run_pool(function: Callable, pending: dict[str, dict], workers: int, finished: Callable) -> None:
    # spawn, not fork: forking a process whose OpenMP threads have started can deadlock the child.
    context = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(
        max_workers=min(workers, len(pending)), mp_context=context, initializer=_single_threaded_torch
    ) as pool:
        futures = {pool.submit(_call, function, job): key for key, job in pending.items()}
        try:
            for future in concurrent.futures.as_completed(futures):
                finished(futures[future], future.result())
        except BaseException:
            for future in futures:
                future.cancel()
            raise


def _run_ray(function: Callable, pending: dict[str, dict], address: str, finished: Callable) -> None:
    try:
        import ray
    except ImportError:
        raise ImportError(
            "ray_address was given but Ray is not installed; install it with `pip install ray` "
            "or run the jobs locally (leave ray_address out)"
        ) from None
    if not ray.is_initialized():
        ray.init(address=address)
    remote = ray.remote(num_cpus=1)(_ray_call)
    refs = {remote.remote(function, job): key for key, job in pending.items()}
    waiting = list(refs)
    while waiting:
        done, waiting = ray.wait(waiting, num_returns=1)
        for ref in done:
            finished(refs[ref], ray.get(ref))


def _ray_call(function: Callable, job: dict) -> Any:
    _single_threaded_torch()
    return function(**job)
